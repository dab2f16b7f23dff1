//! The rayon pool every kernel runs on. Sized from `VFMPC_THREADS` when set (else all
//! cores) and replaceable at run time (`set_num_threads`) so benchmarks can compare 1 vs 2
//! threads in one process. Kernels call `install(|| ...)`; nothing here touches Python.
use rayon::{ThreadPool, ThreadPoolBuilder};
use std::sync::{Arc, OnceLock, RwLock};

fn default_threads() -> usize {
    std::env::var("VFMPC_THREADS")
        .ok()
        .and_then(|s| s.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

fn build(n: usize) -> Arc<ThreadPool> {
    Arc::new(
        ThreadPoolBuilder::new()
            .num_threads(n)
            .thread_name(|i| format!("vfmpc-{i}"))
            .build()
            .expect("building a rayon pool cannot fail for n >= 1"),
    )
}

fn slot() -> &'static RwLock<Arc<ThreadPool>> {
    static POOL: OnceLock<RwLock<Arc<ThreadPool>>> = OnceLock::new();
    POOL.get_or_init(|| RwLock::new(build(default_threads())))
}

/// The current pool (cheap clone of an `Arc`).
pub fn pool() -> Arc<ThreadPool> {
    slot().read().unwrap_or_else(|e| e.into_inner()).clone()
}

/// Run `f` on the vfmpc pool.
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    pool().install(f)
}

/// Number of worker threads of the current pool.
pub fn num_threads() -> usize {
    pool().current_num_threads()
}

/// Replace the pool by one of `n` threads (`n = 0`: back to the default sizing).
pub fn set_num_threads(n: usize) {
    let n = if n == 0 { default_threads() } else { n };
    *slot().write().unwrap_or_else(|e| e.into_inner()) = build(n);
}
