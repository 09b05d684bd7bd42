//! Keeps the compute pool's other members ready for a check (`[compute] threads` > 1).
//!
//! An idle rayon worker goes to sleep after a few microseconds without work; waking it is a
//! futex call whose cost, on a virtual machine whose other vCPU has been halted for tens of
//! milliseconds, is the host's wake-up of that vCPU: often longer than the half of a parallel
//! section the worker was to take over. A check then waits for it, once per parallel section
//! (the distances, the kernel sums, ...), which is why two threads made every 10 Hz check slower
//! than one (issue 24). So each member other than the event-loop thread runs a *keeper*: a
//! job that never returns while the pool lives and, in it,
//!
//! - **spins** (looking for the pool's work with `rayon::yield_now` between pause hints) while
//!   a check or a preparation runs on the pool and for [`GRACE`] after, and from [`LEAD`]
//!   before an episode's next check is due (its last check plus its last interval) until
//!   [`LATE`] after, so a check's blocks are picked up within a microsecond;
//! - **parks** otherwise (`park_timeout` until the next window opens), using no CPU. A check
//!   that comes while every keeper is parked unparks them (one futex call) and runs its first
//!   blocks on the loop thread alone until a keeper arrives.
//!
//! Spinning before an arrival costs CPU for nothing when the check comes late, so windows
//! opened by the schedule (not by a running check) stop once they took [`SPIN_BUDGET`] of the
//! last [`BUDGET_PERIOD`]; the time spent spinning is counted ([`KeeperStats`]). And spinning
//! only pays when the keeper has a core to itself: on a machine with more runnable threads than
//! cores a spinning keeper takes CPU from the loop thread, the client and everyone else, and a
//! keeper preempted in the middle of a block makes the check wait for it. So a keeper that
//! finds itself descheduled while spinning (two looks at the clock more than [`PREEMPTED`]
//! apart with no work between) **backs off** for [`BACKOFF`]: it parks, checks do not unpark
//! it, and every block runs on the loop thread, as with one thread.
//! The keepers change no result: the blocks and their order of summation are the core's.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::thread::Thread;
use std::time::{Duration, Instant};

/// How long before an episode's next check is due a keeper starts spinning (it must be awake
/// and its vCPU running when the check arrives; a parked thread's timer fires up to 50 us late).
pub const LEAD: Duration = Duration::from_micros(600);
/// How long after the due time a keeper keeps spinning for a check that has not come.
pub const LATE: Duration = Duration::from_micros(1500);
/// How long a keeper spins after a computation on the pool ends (the idle-time preparation of
/// the next query follows the verdict within tens of microseconds).
pub const GRACE: Duration = Duration::from_micros(300);
/// Intervals between two checks of an episode longer than this are not a cadence.
const MAX_PERIOD: Duration = Duration::from_secs(2);
/// Spinning on the schedule's behalf stops for the rest of a period once it took this long
/// in it (a fifth of a core); spinning while a computation runs is not limited.
pub const SPIN_BUDGET: Duration = Duration::from_millis(200);
/// The period [`SPIN_BUDGET`] is counted over.
pub const BUDGET_PERIOD: Duration = Duration::from_secs(1);
/// A gap between two idle looks at the clock this long means the keeper was descheduled:
/// the machine has no core to spare for it.
pub const PREEMPTED: Duration = Duration::from_micros(100);
/// How long a keeper that was descheduled while spinning stays parked.
pub const BACKOFF: Duration = Duration::from_secs(1);

/// One episode's arrivals, as the keepers see them.
#[derive(Debug, Default)]
pub struct Schedule {
    /// Its last check's start, in nanoseconds since the keepers' epoch (0: none yet).
    last_ns: AtomicU64,
    /// The interval between its last two checks in nanoseconds (0: unknown).
    period_ns: AtomicU64,
}

impl Schedule {
    /// When the next check is expected, in nanoseconds since the epoch.
    fn next_due(&self) -> Option<u64> {
        let (last, period) = (self.last_ns.load(Ordering::Relaxed), self.period_ns.load(Ordering::Relaxed));
        (last > 0 && period > 0).then(|| last + period)
    }
}

/// What the keepers spent, for `sentinel status`-style reporting and the bench.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct KeeperStats {
    /// Nanoseconds the keepers spun (all keepers together), work they found included.
    pub spin_ns: u64,
    /// Windows opened by an episode's schedule, before its check arrived.
    pub windows: u64,
    /// Checks that found every keeper parked and woke them.
    pub unparks: u64,
    /// Times a keeper was descheduled while spinning and backed off ([`BACKOFF`]).
    pub backoffs: u64,
}

/// State shared by the loop thread (the pool's first member) and the keepers.
#[derive(Debug)]
pub struct Keepers {
    epoch: Instant,
    /// Computations running on the pool (a check, a preparation).
    busy: AtomicUsize,
    /// Spin until this instant (nanoseconds since the epoch) even when nothing runs.
    spin_until: AtomicU64,
    /// Keepers parked now.
    parked: AtomicUsize,
    stop: AtomicBool,
    /// A keeper backs off (parked, not unparked by checks) until this instant, in nanoseconds
    /// since the epoch.
    backoff_until: AtomicU64,
    /// The keepers' threads (to unpark them), and every episode's schedule.
    threads: Mutex<Vec<Thread>>,
    schedules: Mutex<Vec<Weak<Schedule>>>,
    spin_ns: AtomicU64,
    windows: AtomicU64,
    unparks: AtomicU64,
    backoffs: AtomicU64,
}

impl Keepers {
    /// State for keepers that have not started yet.
    pub fn new() -> Arc<Self> {
        Arc::new(Self {
            epoch: Instant::now(),
            busy: AtomicUsize::new(0),
            spin_until: AtomicU64::new(0),
            parked: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
            backoff_until: AtomicU64::new(0),
            threads: Mutex::new(Vec::new()),
            schedules: Mutex::new(Vec::new()),
            spin_ns: AtomicU64::new(0),
            windows: AtomicU64::new(0),
            unparks: AtomicU64::new(0),
            backoffs: AtomicU64::new(0),
        })
    }

    fn now_ns(&self) -> u64 {
        // Never 0, which means "none" in a schedule.
        (self.epoch.elapsed().as_nanos() as u64).max(1)
    }

    /// A schedule for one more episode (at BEGIN: allocates; dropping it removes the episode).
    pub fn schedule(&self) -> Arc<Schedule> {
        let s = Arc::new(Schedule::default());
        let mut all = self.schedules.lock().unwrap_or_else(|p| p.into_inner());
        all.retain(|w| w.strong_count() > 0);
        all.push(Arc::downgrade(&s));
        s
    }

    /// On the loop thread, when a computation starts: keeps (or gets) the keepers spinning
    /// until it ends. With `arrival`, it is that episode's check: its cadence is learnt.
    pub fn begin(&self, arrival: Option<&Schedule>) {
        self.busy.fetch_add(1, Ordering::SeqCst);
        if let Some(s) = arrival {
            let now = self.now_ns();
            let last = s.last_ns.swap(now, Ordering::Relaxed);
            let period = now.saturating_sub(last);
            let period = if last > 0 && period < MAX_PERIOD.as_nanos() as u64 { period } else { 0 };
            s.period_ns.store(period, Ordering::Relaxed);
        }
        // SeqCst with the keeper's `parked` increment before its last look at `busy`: either it
        // sees this computation, or this sees it parked and unparks it (unless it backs off:
        // then the loop thread takes every block).
        if self.parked.load(Ordering::SeqCst) > 0 && self.now_ns() >= self.backoff_until.load(Ordering::Relaxed) {
            self.unparks.fetch_add(1, Ordering::Relaxed);
            self.unpark_all();
        }
    }

    /// On the loop thread, when a computation ends.
    pub fn end(&self) {
        let until = self.now_ns() + GRACE.as_nanos() as u64;
        self.spin_until.fetch_max(until, Ordering::Relaxed);
        self.busy.fetch_sub(1, Ordering::SeqCst);
    }

    fn unpark_all(&self) {
        for t in self.threads.lock().unwrap_or_else(|p| p.into_inner()).iter() {
            t.unpark();
        }
    }

    /// Stops the keepers (the pool is going away).
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
        self.unpark_all();
    }

    /// What the keepers spent so far.
    pub fn stats(&self) -> KeeperStats {
        KeeperStats {
            spin_ns: self.spin_ns.load(Ordering::Relaxed),
            windows: self.windows.load(Ordering::Relaxed),
            unparks: self.unparks.load(Ordering::Relaxed),
            backoffs: self.backoffs.load(Ordering::Relaxed),
        }
    }

    /// The earliest next due time over the open episodes with a cadence, leaving out those
    /// whose window has passed at `now` (a check that did not come hides no later one).
    fn earliest_due(&self, now: u64) -> Option<u64> {
        let late = LATE.as_nanos() as u64;
        let all = self.schedules.lock().unwrap_or_else(|p| p.into_inner());
        all.iter().filter_map(|w| w.upgrade()).filter_map(|s| s.next_due()).filter(|&due| due + late > now).min()
    }

    /// The keeper's loop, run on a pool member other than the loop thread until [`stop`].
    ///
    /// [`stop`]: Keepers::stop
    pub fn keep(&self) {
        self.threads.lock().unwrap_or_else(|p| p.into_inner()).push(std::thread::current());
        let (lead, late) = (LEAD.as_nanos() as u64, LATE.as_nanos() as u64);
        // Schedule-opened spinning in the current budget period.
        let (mut period_start, mut budget_used) = (self.now_ns(), 0u64);
        // The due time whose window was opened last (each opens once).
        let mut opened = 0u64;
        while !self.stop.load(Ordering::Relaxed) {
            let now = self.now_ns();
            if now - period_start >= BUDGET_PERIOD.as_nanos() as u64 {
                (period_start, budget_used) = (now, 0);
            }
            let backoff_until = self.backoff_until.load(Ordering::Relaxed);
            if now < backoff_until {
                std::thread::park_timeout(Duration::from_nanos(backoff_until - now));
                continue;
            }
            if self.busy.load(Ordering::SeqCst) > 0 || now < self.spin_until.load(Ordering::Relaxed) {
                self.spin(now, None);
                continue;
            }
            let due = self.earliest_due(now);
            let within_budget = budget_used < SPIN_BUDGET.as_nanos() as u64;
            match due {
                Some(due) if within_budget && due != opened && now + lead >= due && now < due + late => {
                    opened = due;
                    self.windows.fetch_add(1, Ordering::Relaxed);
                    budget_used += self.spin(now, Some(due + late));
                }
                _ => {
                    // Park until the next window opens, the budget is renewed or the window
                    // already used passes (so a later episode's is seen), or a computation
                    // unparks us; without any cadence, look again now and then.
                    let wake = match due {
                        Some(_) if !within_budget => period_start + BUDGET_PERIOD.as_nanos() as u64,
                        Some(due) if due == opened => due + late,
                        Some(due) => due.saturating_sub(lead),
                        None => now + BUDGET_PERIOD.as_nanos() as u64,
                    };
                    self.parked.fetch_add(1, Ordering::SeqCst);
                    if self.busy.load(Ordering::SeqCst) == 0 && !self.stop.load(Ordering::SeqCst) {
                        let left = wake.saturating_sub(self.now_ns()).min(BUDGET_PERIOD.as_nanos() as u64);
                        std::thread::park_timeout(Duration::from_nanos(left));
                    }
                    self.parked.fetch_sub(1, Ordering::SeqCst);
                }
            }
        }
    }

    /// Spins, running the pool's work as it comes, while a computation runs, within the grace
    /// after one, or until `until` unless a computation came first; returns the nanoseconds
    /// spent before any computation came (what a schedule's window cost for nothing).
    fn spin(&self, start: u64, mut until: Option<u64>) -> u64 {
        let (mut waited, mut last) = (None, start);
        let now = loop {
            let idle = matches!(rayon::yield_now(), Some(rayon::Yield::Idle) | None);
            if idle {
                std::hint::spin_loop();
            }
            let now = self.now_ns();
            if idle && now - last > PREEMPTED.as_nanos() as u64 {
                // Descheduled while spinning: no core to spare. Back off (see the module doc).
                self.backoff_until.store(now + BACKOFF.as_nanos() as u64, Ordering::Relaxed);
                self.backoffs.fetch_add(1, Ordering::Relaxed);
                break now;
            }
            last = now;
            let busy = self.busy.load(Ordering::Relaxed) > 0;
            if busy && waited.is_none() {
                // The check the window waited for came: from here on, spin as for any other.
                (waited, until) = (Some(now - start), None);
            }
            let running = busy || now < self.spin_until.load(Ordering::Relaxed);
            if self.stop.load(Ordering::Relaxed) || (!running && until.is_none_or(|u| now >= u)) {
                break now;
            }
        };
        self.spin_ns.fetch_add(now - start, Ordering::Relaxed);
        waited.unwrap_or(now - start)
    }
}
