//! The `groundstation` binary: see `groundstation::cli` for commands and exit codes.

use std::ffi::{c_int, c_long};

/// mimalloc keeps freed memory for the next allocation (Cargo.toml says why).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc's `mi_option_purge_delay`: milliseconds a freed span stays committed before
/// it is handed back to the kernel (-1: never). Its index in `mi_option_e`
/// (`include/mimalloc.h` of the v3 sources libmimalloc-sys 0.1.49 builds by default).
const MI_OPTION_PURGE_DELAY: c_int = 15;

/// That option's default in those sources (`src/options.c`: 1000 ms), read back before
/// it is changed.
const MI_PURGE_DELAY_DEFAULT_MS: c_long = 1000;

unsafe extern "C" {
    /// `long mi_option_get(mi_option_t)`, from the mimalloc library the allocator links.
    fn mi_option_get(option: c_int) -> c_long;
    /// `void mi_option_set(mi_option_t, long)`.
    fn mi_option_set(option: c_int, value: c_long);
}

/// Freed memory stays committed for the life of the process. With the default delay a
/// GNN training step's tensors (the process peaks at 1.8 GB on maze) went back to the
/// kernel and came back as fresh pages it had to zero: 37 % of `perf`'s samples of GNN
/// training on maze were the kernel's `clear_page`, and a step took 3.4–4.5 s of CPU
/// with the default against 1.7–1.8 s without the purge. Neural-NF training reuses its
/// buffers and is unchanged. The process's footprint stays at its peak instead.
/// `MIMALLOC_PURGE_DELAY` in the environment still decides, and an option that does not
/// read back as [`MI_PURGE_DELAY_DEFAULT_MS`] (another mimalloc layout) is left alone.
fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
        return;
    }
    // SAFETY: both functions only read and write mimalloc's option table (an atomic per
    // option); any option index is accepted by them.
    unsafe {
        if mi_option_get(MI_OPTION_PURGE_DELAY) == MI_PURGE_DELAY_DEFAULT_MS {
            mi_option_set(MI_OPTION_PURGE_DELAY, -1);
        }
    }
}

/// Candle's element-wise kernels run on the calling thread unless `CANDLE_NUM_THREADS`
/// says otherwise. Every training here is parallel over the samples of a batch on the
/// rayon pool, and candle's own pool (one spinning worker per core but one, with one
/// call at a time) only contends with it: 30 GNN steps on maze on 2 cores took 583–659
/// ms a step with candle's pool against 283–391 ms without it (`models/README.md`).
/// Set before any thread starts, since candle reads the variable when its pool is made.
fn candle_on_the_calling_thread() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

fn main() -> std::process::ExitCode {
    keep_freed_memory();
    candle_on_the_calling_thread();
    groundstation::cli::main()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fails when a mimalloc upgrade moves the option or its default, which would leave
    /// [`keep_freed_memory`] doing nothing.
    #[test]
    fn the_purge_delay_option_has_the_index_and_default_of_mimallocs_sources() {
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
            return;
        }
        // SAFETY: as in `keep_freed_memory`.
        let before = unsafe { mi_option_get(MI_OPTION_PURGE_DELAY) };
        assert_eq!(before, MI_PURGE_DELAY_DEFAULT_MS);
        keep_freed_memory();
        // SAFETY: as above.
        assert_eq!(unsafe { mi_option_get(MI_OPTION_PURGE_DELAY) }, -1);
    }
}
