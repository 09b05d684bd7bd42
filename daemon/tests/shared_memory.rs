//! The daemon's shared memory stays within its documented bound, and the small pool of
//! `<prefix>/vlm` responses (`VLM_RESPONSE_POOL`) is recycled: many more status queries than
//! it holds, each from a new client that reads its answer and leaves (as `sentinel status`
//! does, and `sentinel top` every refresh), are all answered. (iceoryx2 would otherwise
//! preallocate responses for every client's every buffered answer, and each leaving client
//! cost a scan of them in all 255 segments: milliseconds of the event loop per status query;
//! that cost is shown by `sentinel-bench --observers`, not timed here.)

mod common;

use std::collections::BTreeMap;
use std::time::Duration;

use common::DaemonProcess;
use sentinel_client::query_status_detail;
use sentineld::ports::VLM_RESPONSE_POOL;

/// The daemon's bound at the default limits (`docs/sentineld.md`, "Limits": shared memory).
const BOUND_BYTES: u64 = 64 << 20;

/// Bytes of `/dev/shm` files `pid` maps, each file counted once at its largest mapping.
fn mapped_shared_memory(pid: i32) -> u64 {
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).unwrap();
    let mut files: BTreeMap<String, u64> = BTreeMap::new();
    for line in maps.lines() {
        let mut fields = line.split_whitespace();
        let range = fields.next().unwrap_or("");
        let path = fields.nth(4).unwrap_or("");
        if !path.starts_with("/dev/shm/") {
            continue;
        }
        let (start, end) = range.split_once('-').unwrap();
        let size = u64::from_str_radix(end, 16).unwrap() - u64::from_str_radix(start, 16).unwrap();
        let entry = files.entry(path.to_owned()).or_default();
        *entry = (*entry).max(size);
    }
    files.values().sum()
}

#[test]
fn shared_memory_is_bounded_and_status_queries_are_all_answered() {
    let d = DaemonProcess::start_serving("shm-bound", "");
    // Three times the pool: each query is a new client whose answer is read, then it leaves.
    for i in 0..3 * VLM_RESPONSE_POOL {
        let detail = query_status_detail(&d.prefix, Duration::from_secs(10))
            .unwrap_or_else(|e| panic!("status query {i} not answered: {e}"));
        assert!(detail.json.is_object());
    }
    let mapped = mapped_shared_memory(d.pid());
    println!("sentineld maps {:.1} MiB of shared memory at the default limits", mapped as f64 / (1 << 20) as f64);
    assert!(mapped > 0, "no /dev/shm mapping found: the check would pass vacuously");
    assert!(mapped <= BOUND_BYTES, "sentineld maps {mapped} bytes of shared memory, over its bound of {BOUND_BYTES}");
}
