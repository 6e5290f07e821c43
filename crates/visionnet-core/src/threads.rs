//! The engine's own thread pool. Work is split by tile, channel or agent, never by the number
//! of threads, so the outputs are identical whatever the pool size.

use crate::error::{Error, Result};

/// Builds a rayon pool of `threads` workers; `None` reads `RAYON_NUM_THREADS`, then falls
/// back to the number of logical CPUs.
pub fn build_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    let n = match threads {
        Some(0) => return Err(Error::invalid("threads", "must be at least 1")),
        Some(n) => n,
        None => std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|s| s.trim().parse::<usize>().ok())
            .filter(|&n| n > 0)
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .map_err(|e| Error::invalid("threads", e.to_string()))
}
