//! The pool a check's STAC computation is split over (`[compute] threads`).
//!
//! With one thread no pool exists and every check runs on the event-loop thread alone, as
//! before. With more, a rayon pool is built once at start-up that counts the event-loop thread
//! as its first member (rayon's `use_current_thread`): a check's blocks are handed to the other
//! members through the loop thread's own work queue, which was allocated when the pool was
//! built, so the check path still allocates nothing. Results are bit-identical for any thread
//! count (the core cuts the work into fixed blocks and adds their partial sums in block order).
//!
//! Only episodes whose checks reach `[compute] min_parallel_work` get the pool
//! ([`ComputePool::for_episode`]); the others compute on the loop thread alone. Between checks
//! the other members sleep in rayon, or, with `[compute] keep_ready` (off by default), each runs
//! a keeper ([`keeper`]) that spins while a check or a preparation runs and around each
//! episode's expected next check, and parks otherwise.

pub mod keeper;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use keeper::{KeeperStats, Keepers, Schedule};
use sentinel_core::stac::DEFAULT_MIN_PARALLEL_WORK;

/// Why the pool could not be built.
#[derive(Debug, thiserror::Error)]
#[error("cannot start the compute pool of {threads} threads: {cause}")]
pub struct ComputeError {
    threads: usize,
    cause: rayon::ThreadPoolBuildError,
}

/// The pool and, when its members are kept ready, their keepers.
#[derive(Debug)]
struct Pool {
    pool: rayon::ThreadPool,
    keepers: Option<Arc<Keepers>>,
}

impl Drop for Pool {
    fn drop(&mut self) {
        // The keepers' jobs return, so rayon's threads can end with the pool.
        if let Some(k) = &self.keepers {
            k.stop();
        }
    }
}

/// The compute threads of one daemon; [`ComputePool::for_episode`] gives each episode its
/// handle (the same threads, plus the episode's arrival schedule for the keepers).
#[derive(Debug, Clone)]
pub struct ComputePool {
    pool: Option<Arc<Pool>>,
    schedule: Option<Arc<Schedule>>,
    /// `[compute] min_parallel_work`: checks smaller than this stay on the calling thread.
    min_parallel_work: usize,
}

/// Marks a computation as running for the keepers until dropped (a panic included).
struct Running<'k>(&'k Keepers);

impl Drop for Running<'_> {
    fn drop(&mut self) {
        self.0.end();
    }
}

impl ComputePool {
    /// A pool of `threads` threads, the calling thread (the one that serves checks) among them;
    /// none for one thread. With `keep_ready`, the other members run keepers ([`keeper`]).
    /// When the calling thread already belongs to a pool (a second daemon started on one
    /// thread, as tests do), all `threads` are new threads, each check is handed to them
    /// (rayon's `install`: its job queue allocates a block every 63 checks) and none is kept
    /// ready.
    pub fn new(threads: usize, keep_ready: bool) -> Result<Self, ComputeError> {
        if threads <= 1 {
            return Ok(Self { pool: None, schedule: None, min_parallel_work: DEFAULT_MIN_PARALLEL_WORK });
        }
        let build = |current: bool| {
            let builder =
                rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("sentineld-compute-{i}"));
            if current { builder.use_current_thread() } else { builder }.build()
        };
        let pool = match build(rayon::current_thread_index().is_none()) {
            Ok(pool) => {
                warm_up();
                let keepers = keep_ready.then(|| {
                    let keepers = Keepers::new();
                    let k = keepers.clone();
                    // Every member but this thread (member 0) runs its keeper until the pool goes.
                    pool.spawn_broadcast(move |ctx| {
                        if ctx.index() != 0 {
                            k.keep();
                        }
                    });
                    keepers
                });
                Pool { pool, keepers }
            }
            Err(_) => Pool { pool: build(false).map_err(|cause| ComputeError { threads, cause })?, keepers: None },
        };
        Ok(Self { pool: Some(Arc::new(pool)), schedule: None, min_parallel_work: DEFAULT_MIN_PARALLEL_WORK })
    }

    /// The same threads, splitting only checks of at least `work` (`n^2 D`:
    /// [`sentinel_core::stac::StacWorkspace::set_min_parallel_work`]).
    pub fn with_min_parallel_work(mut self, work: usize) -> Self {
        self.min_parallel_work = work;
        self
    }

    /// The least work (`n^2 D`) of a check split over the threads.
    pub fn min_parallel_work(&self) -> usize {
        self.min_parallel_work
    }

    /// The handle of one episode whose checks pool `pooled` samples of dimension `dim`: the
    /// same threads, and the episode's own arrival schedule, learnt from its checks
    /// ([`ComputePool::run_check`]), so the keepers are spinning when its next check is due.
    /// An episode whose checks are under `min_parallel_work` gets no threads (and no keepers
    /// spinning for it): its checks run on the calling thread alone. Called at BEGIN
    /// (allocates); dropping the handle forgets it.
    pub fn for_episode(&self, pooled: usize, dim: usize) -> Self {
        let splits = sentinel_core::stac::splits_over_threads(pooled, dim, self.min_parallel_work);
        let pool = self.pool.clone().filter(|_| splits);
        let keepers = pool.as_ref().and_then(|p| p.keepers.as_ref());
        Self { schedule: keepers.map(|k| k.schedule()), pool, min_parallel_work: self.min_parallel_work }
    }

    /// Number of threads a check may use.
    pub fn threads(&self) -> usize {
        self.pool.as_ref().map_or(1, |p| p.pool.current_num_threads())
    }

    /// Whether checks are split over several threads.
    pub fn parallel(&self) -> bool {
        self.pool.is_some()
    }

    /// What the keepers spent so far (all zero without them).
    pub fn keeper_stats(&self) -> KeeperStats {
        self.pool.as_ref().and_then(|p| p.keepers.as_ref()).map_or_else(KeeperStats::default, |k| k.stats())
    }

    /// Runs `f` where the STAC kernels see this pool: directly when the calling thread is one of
    /// its members (the event-loop thread), else through `install`, or directly with no pool.
    /// The keepers spin while it runs.
    pub fn run<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.run_as(false, f)
    }

    /// [`ComputePool::run`] for an episode's check: its start also tells the keepers when this
    /// episode's next check is due (its cadence, learnt from the interval since its last).
    pub fn run_check<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.run_as(true, f)
    }

    fn run_as<R: Send>(&self, check: bool, f: impl FnOnce() -> R + Send) -> R {
        let Some(p) = &self.pool else { return f() };
        if p.pool.current_thread_index().is_none() {
            return p.pool.install(f);
        }
        let Some(k) = &p.keepers else { return f() };
        k.begin(if check { self.schedule.as_deref() } else { None });
        let _running = Running(k);
        f()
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
        let c = ComputePool::new(1, true).unwrap();
        assert!(!c.parallel());
        assert_eq!(c.threads(), 1);
        assert_eq!(c.run(rayon::current_thread_index), None);
        assert_eq!(c.keeper_stats(), KeeperStats::default());
    }

    #[test]
    fn the_building_thread_joins_the_pool() {
        std::thread::spawn(|| {
            let c = ComputePool::new(2, false).unwrap();
            assert_eq!(c.threads(), 2);
            // The calling thread is member 0: work runs here, not through install.
            assert_eq!(c.run(rayon::current_thread_index), Some(0));
            assert_eq!(c.run(rayon::current_num_threads), 2);
            // A second pool on the same thread falls back to threads of its own.
            let d = ComputePool::new(3, true).unwrap();
            assert_eq!(d.run(rayon::current_num_threads), 3);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn an_episode_under_min_parallel_work_gets_no_threads() {
        std::thread::spawn(|| {
            let pool = ComputePool::new(2, false).unwrap();
            // pusht (n = 512, D = 16: 4.2e6) and B = 256 at D = 128 (3.4e7), default 2^25.
            let small = pool.for_episode(512, 16);
            assert!(!small.parallel());
            assert_eq!(small.run(rayon::current_num_threads), 2, "still on the pool's member thread");
            assert_eq!(small.threads(), 1);
            let big = pool.for_episode(512, 128);
            assert!(big.parallel());
            assert_eq!(big.threads(), 2);
            assert!(pool.clone().with_min_parallel_work(0).for_episode(512, 16).parallel());
        })
        .join()
        .unwrap();
    }

    #[test]
    fn kept_ready_members_take_work_and_learn_a_cadence() {
        std::thread::spawn(|| {
            let pool = ComputePool::new(2, true).unwrap().with_min_parallel_work(0);
            let episode = pool.for_episode(512, 16);
            // Checks 5 ms apart until a window opened before one (how soon depends on the
            // machine's load: a keeper descheduled while spinning backs off for a second).
            for _ in 0..400 {
                // The second half runs on the other member (the first waits for it to): a
                // keeper, spinning or unparked by the check, takes it.
                let taken = AtomicBool::new(false);
                let other = episode.run_check(|| {
                    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
                    rayon::join(
                        || {
                            while !taken.load(Ordering::Acquire) && std::time::Instant::now() < deadline {
                                std::hint::spin_loop();
                            }
                        },
                        || {
                            taken.store(true, Ordering::Release);
                            rayon::current_thread_index()
                        },
                    )
                    .1
                });
                assert_eq!(other, Some(1));
                if pool.keeper_stats().windows > 0 {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            let stats = pool.keeper_stats();
            assert!(stats.windows > 0 && stats.spin_ns > 0, "{stats:?}");
        })
        .join()
        .unwrap();
    }

    #[test]
    fn a_dropped_pool_stops_its_keepers() {
        std::thread::spawn(|| {
            let pool = ComputePool::new(3, true).unwrap();
            let keepers = pool.pool.as_ref().and_then(|p| p.keepers.clone()).unwrap();
            drop(pool);
            // The keepers left their loops: nothing spins any more.
            std::thread::sleep(std::time::Duration::from_millis(50));
            let before = keepers.stats().spin_ns;
            std::thread::sleep(std::time::Duration::from_millis(50));
            assert_eq!(keepers.stats().spin_ns, before);
        })
        .join()
        .unwrap();
    }
}
