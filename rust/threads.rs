//! The rayon pool every kernel runs on. Sized from `VFMPC_THREADS` when set (else all
//! cores) and replaceable at run time (`set_num_threads`) so benchmarks can compare 1 vs 2
//! threads in one process. Kernels call `install(|| ...)`; nothing here touches Python.
//!
//! The pool is built on first use. Building can fail (the operating system refuses the
//! threads: a process or address-space limit); that is reported as `CoreError::Runtime`, and
//! a failed `set_num_threads` keeps the previous pool.
use crate::error::{CoreError, CoreResult};
use rayon::{ThreadPool, ThreadPoolBuilder};
use std::sync::{Arc, RwLock};

/// Most worker threads a pool may have (far above any core count; a typo such as
/// `set_num_threads(10**6)` is refused before any thread starts).
pub const MAX_THREADS: usize = 4096;

fn default_threads() -> usize {
    std::env::var("VFMPC_THREADS")
        .ok()
        .and_then(|s| s.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
        .map(|n| n.min(MAX_THREADS))
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

fn build(n: usize) -> CoreResult<Arc<ThreadPool>> {
    ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("vfmpc-{i}"))
        .build()
        .map(Arc::new)
        .map_err(|e| CoreError::runtime(format!("cannot start a pool of {n} worker threads: {e}")))
}

static POOL: RwLock<Option<Arc<ThreadPool>>> = RwLock::new(None);

/// The current pool (cheap clone of an `Arc`), built on first use.
pub fn pool() -> CoreResult<Arc<ThreadPool>> {
    if let Some(pool) = POOL.read().unwrap_or_else(|e| e.into_inner()).as_ref() {
        return Ok(pool.clone());
    }
    let mut slot = POOL.write().unwrap_or_else(|e| e.into_inner());
    if let Some(pool) = slot.as_ref() {
        return Ok(pool.clone());
    }
    let pool = build(default_threads())?;
    *slot = Some(pool.clone());
    Ok(pool)
}

/// Run `f` on the vfmpc pool.
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> CoreResult<R> {
    Ok(pool()?.install(f))
}

/// Number of worker threads of the current pool.
pub fn num_threads() -> CoreResult<usize> {
    Ok(pool()?.current_num_threads())
}

/// Replace the pool by one of `n` threads (`n = 0`: back to the default sizing), at most
/// `MAX_THREADS`. If the new pool cannot be built the old one stays.
pub fn set_num_threads(n: usize) -> CoreResult<()> {
    if n > MAX_THREADS {
        return Err(CoreError::value("n", format!("must be in [0, {MAX_THREADS}], got {n}")));
    }
    let n = if n == 0 { default_threads() } else { n };
    let pool = build(n)?;
    *POOL.write().unwrap_or_else(|e| e.into_inner()) = Some(pool);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn too_many_threads_are_refused_and_the_pool_stays() {
        let before = num_threads().unwrap();
        assert!(matches!(set_num_threads(MAX_THREADS + 1), Err(CoreError::InvalidValue { arg: "n", .. })));
        assert_eq!(num_threads().unwrap(), before);
    }
}
