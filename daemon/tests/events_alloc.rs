//! Publishing an event allocates nothing of ours: the daemon's [`EventPublisher`] loans a
//! sample from shared memory preallocated at start, writes it in place and sends it, with no
//! subscriber, with one that reads and with one whose queue is full (safe overflow). Every heap
//! allocation on the publishing thread is counted and attributed by its backtrace, as in
//! `no_alloc.rs`: iceoryx2 0.10 itself allocates one `Arc` per loaned sample (its
//! `ChunkMutSharedState`, as it does per request and response), asserted to stay exactly one.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use iceoryx2::prelude::*;
use sentinel_core::wire::{Event, ServiceNames, event_kind};
use sentineld::config::EventsConfig;
use sentineld::events::EventPublisher;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
    static FOREIGN: Cell<usize> = const { Cell::new(0) };
}

/// Attributes one allocation (with counting paused: the backtrace allocates): inside iceoryx2
/// when a frame before the publisher's own code is iceoryx2's.
fn attribute() {
    COUNTING.with(|c| c.set(false));
    let bt = std::backtrace::Backtrace::force_capture().to_string();
    let frames: Vec<&str> =
        bt.lines().filter(|l| l.trim_start().chars().next().is_some_and(|c| c.is_ascii_digit())).collect();
    let upto = frames.iter().position(|l| l.contains("sentineld::")).unwrap_or(frames.len());
    if frames[..upto].iter().any(|l| l.contains("iceoryx2")) {
        FOREIGN.with(|f| f.set(f.get() + 1));
    } else {
        ALLOCATIONS.with(|a| a.set(a.get() + 1));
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

/// Runs `f` counting allocations: `(ours, inside iceoryx2)`.
fn counted(f: impl FnOnce()) -> (usize, usize) {
    ALLOCATIONS.with(|a| a.set(0));
    FOREIGN.with(|a| a.set(0));
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    (ALLOCATIONS.with(Cell::get), FOREIGN.with(Cell::get))
}

fn publish_one(events: &mut EventPublisher, q: u64) {
    events.publish(|e| {
        e.kind = event_kind::CHECK;
        e.episode_id = 7;
        e.query_index = q;
        e.scores[0] = q as f64;
    });
}

#[test]
fn publishing_an_event_allocates_nothing() {
    let prefix = format!("sentinel-test/events-alloc-{}", std::process::id());
    let names = ServiceNames::new(&prefix).unwrap();
    let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().unwrap();
    let config = EventsConfig { buffer: 4, ..EventsConfig::default() };
    let mut events = EventPublisher::create(&node, &names, &config);
    assert!(events.enabled());

    // No subscriber.
    publish_one(&mut events, 0); // the first send sets up the connection bookkeeping
    let alone: Vec<(usize, usize)> = (1..20).map(|q| counted(|| publish_one(&mut events, q))).collect();

    // A subscriber that reads everything (its connection is set up at the first send after it).
    let sub_node =
        NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().unwrap();
    let subscriber = sub_node
        .service_builder(&ServiceName::new(&names.events()).unwrap())
        .publish_subscribe::<Event>()
        .open()
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    publish_one(&mut events, 20);
    while subscriber.receive().unwrap().is_some() {}
    let mut read = Vec::new();
    for q in 21..40 {
        read.push(counted(|| publish_one(&mut events, q)));
        let sample = subscriber.receive().unwrap().expect("the event arrives");
        assert_eq!((sample.payload().query_index, sample.payload().sequence), (q, q + 1));
    }

    // The same subscriber stops reading: its queue of 4 overflows, the oldest is replaced.
    let full: Vec<(usize, usize)> = (40..60).map(|q| counted(|| publish_one(&mut events, q))).collect();
    let mut left = Vec::new();
    while let Some(s) = subscriber.receive().unwrap() {
        left.push(s.payload().query_index);
    }
    assert_eq!(left, vec![56, 57, 58, 59], "the newest `buffer` events are kept");
    assert_eq!(events.failed(), 0);

    // (ours, iceoryx2's) per event: none of ours, iceoryx2's one Arc per loan and no more.
    for (case, counts) in [("no subscriber", &alone), ("a reading subscriber", &read), ("a full subscriber", &full)] {
        assert!(counts.iter().all(|&c| c == (0, 1)), "{case}: (ours, iceoryx2's) allocations per event {counts:?}");
    }
}
