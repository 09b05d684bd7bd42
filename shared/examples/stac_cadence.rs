//! The cold-check probe, in process: one shape's critical path (`distances_from_prepared`, with
//! the previous batch prepared right after each query, as the daemon does) timed back to back
//! (`b2b`) and at a paced rate, with what the thread does in the last LEAD_US before each paced
//! query varied: `sleep` (nothing: it sleeps the whole period), `spin` (a busy loop),
//! `read` (reads the batches' cache lines), `avx` (512-bit FMAs), `tiny` (a whole query on 16
//! samples: the same code, little data), `other` (prepares the previous batch in another
//! workspace: the same code and amount of work, other memory), `touch` (prepares the previous
//! batch again, in this workspace); each then spins to the due time. Percentiles of wall
//! microseconds per query; no daemon, no IPC (docs/latency.md, "The cold check").
//! `cargo run --release -p sentinel-core --example stac_cadence -- [SHAPE] [QUERIES] [RATE_HZ] [LEAD_US] [THREADS] [MODES]`
//! with SHAPE one of pusht, close_box, push_chair, stress (default pusht 200 10 1000).

use std::hint::black_box;
use std::time::{Duration, Instant};

use sentinel_core::stac::{ChunkBatch, OverlapGeometry, StacSettings, StacWorkspace};

#[allow(dead_code)] // the sweeps are stac_shapes'
mod common;

use common::{data, issue_shapes};

fn percentiles(mut v: Vec<f64>) -> String {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    format!("{:>8.1} {:>8.1} {:>8.1} {:>8.1}", v[0], q(0.5), q(0.9), q(0.99))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let shape = args.first().map_or("pusht", |s| s.as_str());
    let queries: usize = args.get(1).map_or(200, |s| s.parse().expect("queries"));
    let rate: f64 = args.get(2).map_or(10.0, |s| s.parse().expect("rate"));
    let lead = Duration::from_micros(args.get(3).map_or(1000, |s| s.parse().expect("lead us")));
    // Threads: 1 (the daemon's default, no pool) or more (a rayon pool of that size).
    let threads: usize = args.get(4).map_or(1, |s| s.parse().expect("threads"));
    let shapes = issue_shapes();
    let Some(common::Shape { b, h, k, a, kept, settings, .. }) = shapes.into_iter().find(|s| s.name == shape) else {
        panic!("unknown shape {shape} (pusht, close_box, push_chair, stress)")
    };
    let g = OverlapGeometry::new(h, k, a, kept.as_deref()).unwrap();
    let n = b * h * a;
    // Two batches taking turns as previous and current, as a live episode's do.
    let batches = [data(n, 7, 0.0, h * a), data(n, 8, 0.1, h * a), data(n, 9, -0.1, h * a)];
    let mut ws = StacWorkspace::new(g.clone(), b);
    ws.set_parallel(threads > 1);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| run(&mut ws, &g, &batches, &settings, queries, rate, lead, threads));
}

#[allow(clippy::too_many_arguments)]
fn run(
    ws: &mut StacWorkspace,
    g: &OverlapGeometry,
    batches: &[Vec<f32>; 3],
    settings: &StacSettings,
    queries: usize,
    rate: f64,
    lead: Duration,
    threads: usize,
) {
    let b = ws.max_batch();
    let per = g.chunk_len();
    let mut tiny = StacWorkspace::new(g.clone(), 16);
    let mut other = StacWorkspace::new(g.clone(), b);
    other.set_parallel(false);
    tiny.set_parallel(false);
    let period = Duration::from_secs_f64(1.0 / rate);
    let mut sink = 0.0f32;
    println!(
        "B {b}, D {}, {queries} queries per mode, {rate} Hz, lead {} us, {threads} thread(s)",
        g.dim(),
        lead.as_micros()
    );
    println!("{:<14} {:>8} {:>8} {:>8} {:>8}", "mode", "min", "p50", "p90", "p99");
    let modes = std::env::args().nth(6).unwrap_or_else(|| "b2b,sleep,spin,read,avx,tiny,other,touch,b2b".into());
    for mode in modes.split(',') {
        let mut times = Vec::with_capacity(queries);
        let start = Instant::now();
        for q in 0..queries + 3 {
            let (prev, curr) = (&batches[q % 3], &batches[(q + 1) % 3]);
            let (pb, cb) = (ChunkBatch::new(prev, b, g).unwrap(), ChunkBatch::new(curr, b, g).unwrap());
            ws.prepare_next(pb, settings).unwrap();
            if mode != "b2b" {
                let due = start + period * (q as u32 + 1);
                let wake = due.checked_sub(if mode == "sleep" { Duration::ZERO } else { lead }).unwrap();
                if let Some(d) = wake.checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
                if mode == "touch" {
                    ws.prepare_next(pb, settings).unwrap();
                }
                if mode == "other" {
                    other.prepare_next(pb, settings).unwrap();
                }
                if mode == "avx" {
                    sink += avx512_burst(lead);
                }
                if mode == "tiny" {
                    let (tp, tc) = (
                        ChunkBatch::new(&prev[..16 * per], 16, g).unwrap(),
                        ChunkBatch::new(&curr[..16 * per], 16, g).unwrap(),
                    );
                    black_box(tiny.distances(tp, tc, settings).unwrap());
                }
                if mode == "read" {
                    sink += read_lines(curr);
                    for batch in batches {
                        sink += read_lines(batch);
                    }
                }
                // No `spin_loop` hint: a PAUSE loop may make a VM's host deschedule the vCPU.
                while mode != "sleep" && Instant::now() < due {}
            }
            let t = Instant::now();
            black_box(ws.distances_from_prepared(cb, settings).unwrap());
            if q >= 3 {
                times.push(t.elapsed().as_secs_f64() * 1e6);
            }
        }
        println!("{mode:<14} {}", percentiles(times));
    }
    black_box(sink);
}

/// 512-bit FMAs for `d` (AVX-512 machines; elsewhere a plain spin).
fn avx512_burst(d: Duration) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        #[target_feature(enable = "avx512f")]
        unsafe fn burst(d: Duration) -> f32 {
            use std::arch::x86_64::*;
            let end = Instant::now() + d;
            let (mut a, b, c) = (_mm512_set1_ps(1.0), _mm512_set1_ps(0.999), _mm512_set1_ps(0.001));
            while Instant::now() < end {
                for _ in 0..256 {
                    a = _mm512_fmadd_ps(a, b, c);
                }
            }
            _mm512_reduce_add_ps(a)
        }
        return unsafe { burst(d) };
    }
    let end = Instant::now() + d;
    while Instant::now() < end {}
    0.0
}

/// Sums one value per cache line of `v`.
fn read_lines(v: &[f32]) -> f32 {
    v.iter().step_by(16).sum()
}
