//! `pearl`: the PearlVLA command line (see the `pearl_cli` library).

use clap::Parser;
use pearl_cli::{run, Cli};

// candle allocates a fresh buffer for every op's result. The system allocator hands large
// buffers back to the OS on free, so the next op page-faults on fresh, kernel-zeroed pages:
// ~250K faults and about half the time of a small-preset query (docs/results.md, "Allocator").
#[cfg(feature = "mimalloc")]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc v3's `mi_option_purge_delay` (`mimalloc.h`, enum `mi_option_e`; the Rust bindings
/// name no constant for it). Its default is 1000 ms (`src/options.c`); the test below checks
/// the index by that default.
#[cfg(feature = "mimalloc")]
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Never return freed pages to the OS: a training step or a query frees and re-allocates the
/// same sizes every iteration, so keeping them resident removes the page faults.
fn keep_freed_memory() {
    #[cfg(feature = "mimalloc")]
    // SAFETY: sets an integer option of the allocator; valid at any time.
    unsafe {
        libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1)
    };
}

/// Log lines go to stderr, filtered by `RUST_LOG` (e.g. `info`, `pearl_serve=debug`);
/// warnings and errors only when it is unset.
fn init_logging() {
    use std::io::IsTerminal as _;
    let filter = tracing_subscriber::EnvFilter::builder()
        .with_default_directive(tracing::level_filters::LevelFilter::WARN.into())
        .from_env_lossy();
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

fn main() {
    keep_freed_memory();
    init_logging();
    let cli = Cli::parse();
    tracing::info!(
        version = env!("CARGO_PKG_VERSION"),
        args = ?std::env::args().skip(1).collect::<Vec<_>>(),
        "pearl starting"
    );
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

#[cfg(all(test, feature = "mimalloc"))]
mod tests {
    use super::MI_OPTION_PURGE_DELAY;

    #[test]
    fn the_purge_delay_option_index_matches_the_linked_mimalloc() {
        // mimalloc v3's purge delay defaults to 1000 (ms), a value no neighbouring option has;
        // a wrong index reads another option's default.
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            let v = unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) };
            assert_eq!(v, 1000);
        }
        super::keep_freed_memory();
        let v = unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) };
        assert_eq!(v, -1);
    }
}
