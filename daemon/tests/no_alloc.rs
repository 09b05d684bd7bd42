//! The check path allocates nothing of its own: the daemon's event-loop body serves checks
//! (validation, distances, baselines, verdict, keeping the previous request) under an
//! allocation counter that attributes each allocation by its backtrace. Allocations inside
//! iceoryx2 (an `Arc` per received request and per response in 0.10) are counted and
//! reported, not ours to remove here; the STAC kernels count as ours. With recording on, each
//! query is copied into a recording block reserved at BEGIN, full blocks go to the writer
//! through a preallocated channel and come back through a pool: still nothing of ours.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::{Duration, Instant};

use sentineld::config::DaemonConfig;
use sentineld::server::{Daemon, SignalFlags};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
    static FOREIGN: Cell<usize> = const { Cell::new(0) };
    static OURS: std::cell::RefCell<Vec<String>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Attributes one allocation (with counting paused: the backtrace allocates).
fn attribute() {
    COUNTING.with(|c| c.set(false));
    let bt = std::backtrace::Backtrace::force_capture().to_string();
    let frames: Vec<&str> =
        bt.lines().filter(|l| l.trim_start().chars().next().is_some_and(|c| c.is_ascii_digit())).collect();
    // Frames up to the daemon's own code: is the allocating call inside a dependency?
    let upto = frames.iter().position(|l| l.contains("sentineld::")).unwrap_or(frames.len());
    if frames[..upto].iter().any(|l| l.contains("iceoryx2")) {
        FOREIGN.with(|f| f.set(f.get() + 1));
    } else {
        ALLOCATIONS.with(|a| a.set(a.get() + 1));
        OURS.with(|o| o.borrow_mut().push(bt));
    }
    COUNTING.with(|c| c.set(true));
}

// SAFETY: forwards to the system allocator; only counts calls on the counting thread.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            attribute();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            attribute();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Runs `f` counting allocations: `(result, ours, in dependencies)`.
fn counted<T>(f: impl FnOnce() -> T) -> (T, usize, usize) {
    ALLOCATIONS.with(|a| a.set(0));
    FOREIGN.with(|a| a.set(0));
    COUNTING.with(|c| c.set(true));
    let out = f();
    COUNTING.with(|c| c.set(false));
    (out, ALLOCATIONS.with(Cell::get), FOREIGN.with(Cell::get))
}

/// Begins an episode (B = 64, h = 16, k = 8, |A| = 2) on a daemon started in this process from
/// `config` (TOML without the `[service]` prefix line), sends `queries` checks one at a time,
/// each served by one counted `drain()`, sleeping `pace` between them; asserts that no check
/// after the first allocates anything of ours, and returns the daemon for the caller to stop.
fn serve_counted_checks(tag: &str, config: &str, queries: u64, pace: Duration) -> Daemon {
    let prefix = format!("sentinel-test/noalloc-{tag}-{}", std::process::id());
    let config = DaemonConfig::parse(&format!("[service]\nprefix = \"{prefix}\"\n{config}"), "test").unwrap();
    let (mut daemon, _wake) = Daemon::start(config, SignalFlags::default()).unwrap();

    // The raw client's ports, used without its blocking helpers: this thread drives the daemon.
    let raw = common::RawClient::open(&prefix);
    let (node, control, check) = (&raw.node, &raw.control, &raw.check);
    let wait = |f: &dyn Fn() -> bool| {
        let deadline = Instant::now() + Duration::from_secs(5);
        while !f() {
            assert!(Instant::now() < deadline, "no answer");
        }
    };

    let (b, h, k, a) = (64usize, 16usize, 8usize, 2usize);
    let mut begin = common::begin_request("noalloc", h, k, b, a);
    begin.set_node_id(node.id().value());
    let pending = control.send_copy(begin).unwrap();
    daemon.drain();
    let mut episode_id = 0;
    wait(&|| pending.has_response());
    if let Some(r) = pending.receive().unwrap() {
        assert_eq!(r.error, 0);
        episode_id = r.episode_id;
    }

    let mut counts = Vec::new();
    let mut foreign = Vec::new();
    for q in 0..queries {
        let mut request = check.loan_slice(b * h * a).unwrap();
        *request.user_header_mut() = common::check_header(episode_id, q, b, h, a);
        for (i, v) in request.payload_mut().iter_mut().enumerate() {
            *v = ((i as f32) * 0.37 + q as f32 * 0.05).sin();
        }
        let pending = request.send().unwrap();
        let (served, allocations, in_dependencies) = counted(|| daemon.drain());
        foreign.push(in_dependencies);
        assert_eq!(served, 1);
        wait(&|| pending.has_response());
        let verdict = *pending.receive().unwrap().unwrap().payload();
        assert_eq!((verdict.error, verdict.query_index), (0, q));
        assert_eq!(verdict.flags & sentinel_core::wire::verdict_flags::RECORDING_FAILED, 0, "query {q}");
        counts.push(allocations);
        std::thread::sleep(pace);
    }
    eprintln!("{tag}: allocations per check inside iceoryx2: {foreign:?}");
    let first_ours = OURS.with(|o| o.borrow().first().cloned()).unwrap_or_default();
    // The first check may set up state for the new client; afterwards nothing of ours.
    assert!(counts[1..].iter().all(|&n| n == 0), "{tag}: our allocations per check: {counts:?}\n{first_ours}");
    daemon
}

#[test]
fn serving_a_check_allocates_nothing_of_its_own() {
    let config = "[tasks]\ndir = \"\"\ncalibration_dir = \"\"\n[recording]\ndir = \"\"\n";
    serve_counted_checks("plain", config, 12, Duration::ZERO).shutdown();
}

#[test]
fn serving_a_check_on_two_compute_threads_allocates_nothing_of_its_own() {
    // B = 64: 128 pooled samples, enough for the kernels to split a check over the pool when
    // min_parallel_work lets them (0: every such check); 100
    // checks, more than the 63 a rayon injector block holds, so handing work over through the
    // injector (rather than the loop thread's own queue) would be seen.
    let config = "[tasks]\ndir = \"\"\ncalibration_dir = \"\"\n[recording]\ndir = \"\"\n[compute]\nthreads = 2\nmin_parallel_work = 0\n";
    serve_counted_checks("threads2", config, 100, Duration::ZERO).shutdown();
}

#[test]
fn serving_a_check_with_metrics_on_allocates_nothing_of_its_own() {
    use std::io::{Read, Write};
    let config = "[tasks]\ndir = \"\"\ncalibration_dir = \"\"\n[recording]\ndir = \"\"\n\
                  [metrics]\nlisten = \"127.0.0.1:0\"\n";
    let mut daemon = serve_counted_checks("metrics", config, 12, Duration::ZERO);
    // The handles the check path counted with are the endpoint's: a scrape shows the 12 checks.
    let address = daemon.metrics_address().expect("the endpoint is on");
    let mut s = std::net::TcpStream::connect(address).unwrap();
    write!(s, "GET /metrics HTTP/1.1\r\nHost: {address}\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    for line in [
        "sentinel_checks_total{task=\"noalloc\",outcome=\"ok\"} 12",
        "sentinel_check_compute_seconds_count{task=\"noalloc\"} 12",
        "sentinel_open_episodes 1",
    ] {
        assert!(text.lines().any(|l| l == line), "{line} not in\n{text}");
    }
    daemon.shutdown();
}

#[test]
fn serving_a_recorded_check_allocates_nothing_of_its_own() {
    let rec = tempfile::tempdir().unwrap();
    // 256 KiB: 32 KiB of queries per block, 3 queries of B = 64, h = 16, |A| = 2 each, so the
    // 24 checks hand 7 full blocks to the writer.
    let config = format!(
        "[tasks]\ndir = \"\"\ncalibration_dir = \"\"\n[recording]\ndir = \"{}\"\nbuffer_bytes = 262144\n",
        rec.path().display()
    );
    // Paced like a policy: the writer hands blocks back between checks.
    let mut daemon = serve_counted_checks("recorded", &config, 24, Duration::from_millis(5));
    daemon.shutdown();
    let task = rec.path().join("noalloc");
    let dirs: Vec<_> = std::fs::read_dir(&task).unwrap().flatten().map(|e| e.path()).collect();
    assert_eq!(dirs.len(), 1, "{dirs:?}");
    let episode = sentinel_core::episode::Episode::load(&dirs[0]).unwrap();
    assert_eq!(episode.queries, 24);
}
