//! The pool a check's STAC computation is split over (`[compute] threads`).
//!
//! With one thread no pool exists and every check runs on the event-loop thread alone, as
//! before. With more, a rayon pool is built once at start-up that counts the event-loop thread
//! as its first member (rayon's `use_current_thread`): a check's blocks are handed to the other
//! members through the loop thread's own work queue, which was allocated when the pool was
//! built, so the check path still allocates nothing. Idle members sleep; waking one is a
//! futex call inside rayon. Results are bit-identical for any thread count (the core cuts the
//! work into fixed blocks and adds their partial sums in block order).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Why the pool could not be built.
#[derive(Debug, thiserror::Error)]
#[error("cannot start the compute pool of {threads} threads: {cause}")]
pub struct ComputeError {
    threads: usize,
    cause: rayon::ThreadPoolBuildError,
}

/// The compute threads of one daemon.
#[derive(Debug, Clone)]
pub struct ComputePool {
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl ComputePool {
    /// A pool of `threads` threads, the calling thread (the one that serves checks) among them;
    /// none for one thread. When the calling thread already belongs to a pool (a second daemon
    /// started on one thread, as tests do), all `threads` are new threads and each check is
    /// handed to them (rayon's `install`: its job queue allocates a block every 63 checks).
    pub fn new(threads: usize) -> Result<Self, ComputeError> {
        if threads <= 1 {
            return Ok(Self { pool: None });
        }
        let build = |current: bool| {
            let builder =
                rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("sentineld-compute-{i}"));
            if current { builder.use_current_thread() } else { builder }.build()
        };
        let pool = match build(rayon::current_thread_index().is_none()) {
            Ok(pool) => {
                warm_up();
                pool
            }
            Err(_) => build(false).map_err(|cause| ComputeError { threads, cause })?,
        };
        Ok(Self { pool: Some(Arc::new(pool)) })
    }

    /// Number of threads a check may use.
    pub fn threads(&self) -> usize {
        self.pool.as_ref().map_or(1, |p| p.current_num_threads())
    }

    /// Whether checks are split over several threads.
    pub fn parallel(&self) -> bool {
        self.pool.is_some()
    }

    /// Runs `f` where the STAC kernels see this pool: directly when the calling thread is one of
    /// its members (the event-loop thread), else through `install`, or directly with no pool.
    pub fn run<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            Some(pool) if pool.current_thread_index().is_none() => pool.install(f),
            _ => f(),
        }
    }
}

/// On the pool's first member (the calling thread): one join whose second half surely runs on
/// another member, so what rayon sets up lazily on the first steal (crossbeam's epoch handle
/// for this thread) is set up now, not in the first check that splits.
fn warm_up() {
    let stolen = AtomicBool::new(false);
    rayon::join(
        || {
            while !stolen.load(Ordering::Acquire) {
                std::hint::spin_loop();
            }
        },
        || {
            stolen.store(true, Ordering::Release);
            // Still running when the first half ends: the first member then looks for work in
            // its own queue by stealing, which is what registers it.
            std::thread::sleep(std::time::Duration::from_millis(20));
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_thread_builds_no_pool() {
        let c = ComputePool::new(1).unwrap();
        assert!(!c.parallel());
        assert_eq!(c.threads(), 1);
        assert_eq!(c.run(rayon::current_thread_index), None);
    }

    #[test]
    fn the_building_thread_joins_the_pool() {
        std::thread::spawn(|| {
            let c = ComputePool::new(2).unwrap();
            assert_eq!(c.threads(), 2);
            // The calling thread is member 0: work runs here, not through install.
            assert_eq!(c.run(rayon::current_thread_index), Some(0));
            assert_eq!(c.run(rayon::current_num_threads), 2);
            // A second pool on the same thread falls back to threads of its own.
            let d = ComputePool::new(3).unwrap();
            assert_eq!(d.run(rayon::current_num_threads), 3);
        })
        .join()
        .unwrap();
    }
}
