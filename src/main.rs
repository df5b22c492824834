//! The `groundstation` binary: see `groundstation::cli` for commands and exit codes.

/// mimalloc keeps freed memory for the next allocation (Cargo.toml says why).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    groundstation::cli::main()
}
