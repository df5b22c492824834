//! The `groundstation` binary: see `groundstation::cli` for commands and exit codes.

fn main() -> std::process::ExitCode {
    groundstation::cli::main()
}
