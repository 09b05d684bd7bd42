//! STAC per-query cost on the paper's shapes, beside the machine's compute floor and two
//! other ways of computing the same distances: ten lines of vectorised NumPy float32
//! (`stac_numpy.py`) and the authors' NumPy + scikit-learn way (`stac_sklearn.py`).
//!
//! `cargo bench -p sentinel-core --bench stac` prints criterion's estimates (rayon's global
//! pool), then a summary table: min-of-N wall microseconds per query (all three distances) on a
//! pool of one thread and of two, interleaved (the workspace's default `min_parallel_work`:
//! shapes under it, the paper's three, run on one thread in both; `examples/stac_shapes.rs`
//! forces the split); the compute floor (3 B^2 D multiply-adds at the machine's single-thread
//! SGEMM rate plus 3 B^2 exps at NumPy's float32 exp rate, both measured
//! now by `stac_numpy.py --floor`) and our one-thread time over it; the NumPy f32 and sklearn
//! times on the very same inputs and their ratio to ours (set `SENTINEL_PYTHON` to a Python with
//! numpy, scipy and scikit-learn; default `.venv/bin/python`; `SENTINEL_BENCH_NO_PYTHON=1` skips
//! them). `SENTINEL_BENCH_SWEEP=1` adds the sweeps B = 32..1024 at D = 16 and D = 2..1024 at B = 256.

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use criterion::Criterion;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sentinel_core::stac::{ChunkBatch, OverlapGeometry, StacWorkspace};

#[path = "../examples/common/mod.rs"]
#[allow(dead_code)] // `data` is the examples'
mod common;

use common::{Shape as Case, issue_shapes as cases, sweep_shapes as sweeps};

fn batches(case: &Case, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = case.b * case.h * case.a;
    let mut make = |shift: f32| -> Vec<f32> {
        (0..n)
            .map(|i| {
                let sample = i / (case.h * case.a);
                let mode = if sample.is_multiple_of(2) { 1.0 } else { -1.0 };
                let g: f32 = (0..4).map(|_| rng.random::<f32>()).sum::<f32>() - 2.0;
                mode + shift + 0.5 * g
            })
            .collect()
    };
    let prev = make(0.0);
    let curr = make(0.1);
    (prev, curr)
}

/// CPU time of the calling thread: unlike wall time, it does not count the time this
/// shared machine's other tenants hold the core.
fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid timespec to write into.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Median wall time and mean thread CPU time of one call.
fn median_time<T>(mut f: impl FnMut() -> T, min_total: Duration) -> (Duration, Duration) {
    let mut times = Vec::new();
    let start = Instant::now();
    let cpu_start = thread_cpu_time();
    while times.len() < 15 || (start.elapsed() < min_total && times.len() < 10_000) {
        let t = Instant::now();
        black_box(f());
        times.push(t.elapsed());
    }
    let cpu = (thread_cpu_time() - cpu_start) / times.len() as u32;
    times.sort();
    (times[times.len() / 2], cpu)
}

/// The machine's single-thread SGEMM rate (matrixmultiply, 512^3), GFLOP/s.
fn sgemm_gflops() -> f64 {
    let n = 512;
    let a = vec![1.0f32; n * n];
    let b = vec![0.5f32; n * n];
    let mut c = vec![0.0f32; n * n];
    let (_, t) = median_time(
        || unsafe {
            // SAFETY: all three buffers are n x n, row-major.
            matrixmultiply::sgemm(
                n,
                n,
                n,
                1.0,
                a.as_ptr(),
                n as isize,
                1,
                b.as_ptr(),
                n as isize,
                1,
                0.0,
                c.as_mut_ptr(),
                n as isize,
                1,
            );
        },
        Duration::from_secs(1),
    );
    black_box(&c);
    2.0 * (n * n * n) as f64 / t.as_secs_f64() / 1e9
}

fn write_f32(path: &Path, data: &[f32]) {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).expect("write bench input");
}

fn python() -> Option<(PathBuf, PathBuf)> {
    if std::env::var_os("SENTINEL_BENCH_NO_PYTHON").is_some() {
        return None;
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let python =
        std::env::var_os("SENTINEL_PYTHON").map(PathBuf::from).unwrap_or_else(|| root.join(".venv/bin/python"));
    Some((root, python))
}

/// `(SGEMM GFLOP/s, exps per second)` of NumPy float32 on one thread, if Python is there.
fn floor_rates() -> Option<(f64, f64)> {
    let (root, python) = python()?;
    let out = Command::new(&python)
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("OMP_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .arg(root.join("shared/benches/stac_numpy.py"))
        .arg("--floor")
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let mut it = text.split_whitespace().map(|v| v.parse::<f64>().ok());
    Some((it.next()??, it.next()??))
}

/// Microseconds per query of `script` (stac_sklearn.py or stac_numpy.py) on the same inputs.
fn python_us(script: &str, case: &Case, dir: &Path, prev: &[f32], curr: &[f32]) -> Option<f64> {
    let (root, python) = python()?;
    let (p, c) = (dir.join(format!("{}-prev.f32", case.name)), dir.join(format!("{}-curr.f32", case.name)));
    write_f32(&p, prev);
    write_f32(&c, curr);
    let kept = case.kept.clone().unwrap_or_else(|| (0..case.a).collect());
    let kept: Vec<String> = kept.iter().map(|v| v.to_string()).collect();
    let out = Command::new(&python)
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("OMP_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .arg(root.join("shared/benches").join(script))
        .args([&p, &c])
        .args([case.b, case.h, case.k, case.a].map(|v| v.to_string()))
        .arg(kept.join(","))
        .arg(case.settings.mmd_gamma.to_string())
        .arg(case.settings.kde_bandwidth.to_string())
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!("{script} failed for {}: {}", case.name, String::from_utf8_lossy(&out.stderr));
        return None;
    }
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

/// Min-of-`rounds` wall time of `f` on each pool, the pools taking turns.
fn min_wall_interleaved<T>(pools: &[rayon::ThreadPool], rounds: usize, mut f: impl FnMut() -> T + Send) -> Vec<f64> {
    let mut best = vec![f64::INFINITY; pools.len()];
    for _ in 0..rounds {
        for (b, pool) in best.iter_mut().zip(pools) {
            pool.install(|| {
                let t = Instant::now();
                black_box(f());
                *b = b.min(t.elapsed().as_secs_f64() * 1e6);
            });
        }
    }
    best
}

fn main() {
    let mut criterion = Criterion::default()
        .configure_from_args()
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    let dir = std::env::temp_dir().join(format!("sentinel-stac-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("bench dir");
    let gemm = sgemm_gflops();
    let floor = floor_rates();
    let pools: Vec<rayon::ThreadPool> =
        [1, 2].iter().map(|&t| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap()).collect();
    let mut all = cases();
    let sweep_from = all.len();
    if std::env::var_os("SENTINEL_BENCH_SWEEP").is_some() {
        all.extend(sweeps());
    }
    let mut rows = Vec::new();
    for (index, case) in all.iter().enumerate() {
        let geometry = OverlapGeometry::new(case.h, case.k, case.a, case.kept.as_deref()).unwrap();
        let (prev, curr) = batches(case, 7);
        let mut ws = StacWorkspace::new(geometry.clone(), case.b);
        let p = ChunkBatch::new(&prev, case.b, &geometry).unwrap();
        let c = ChunkBatch::new(&curr, case.b, &geometry).unwrap();
        if index < sweep_from {
            let mut run = || black_box(ws.distances(black_box(p), black_box(c), &case.settings).unwrap());
            criterion.bench_function(&format!("stac/{}", case.name), |b| b.iter(&mut run));
        }
        let (b, d) = (case.b as f64, geometry.dim() as f64);
        let rounds = ((2e8 / (b * b * d.max(8.0))) as usize).clamp(9, 400);
        let t = min_wall_interleaved(&pools, rounds, || ws.distances(p, c, &case.settings).unwrap());
        let floor_us = floor.map(|(gf, exps)| (2.0 * 3.0 * b * b * d / (gf * 1e9) + 3.0 * b * b / exps) * 1e6);
        let numpy = python_us("stac_numpy.py", case, &dir, &prev, &curr);
        let sk = if index < sweep_from { python_us("stac_sklearn.py", case, &dir, &prev, &curr) } else { None };
        rows.push((case.name.clone(), case.b, geometry.dim(), t[0], t[1], floor_us, numpy, sk));
    }
    let _ = std::fs::remove_dir_all(&dir);
    let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.0}"));
    let ratio = |a: Option<f64>, b: f64| a.map_or("n/a".to_string(), |a| format!("{:.1}x", a / b));
    println!(
        "\nSTAC per query (min of N wall us, pools of 1 and 2 threads taking turns; matrixmultiply SGEMM {gemm:.1} GFLOP/s):"
    );
    match floor {
        Some((gf, exps)) => println!(
            "compute floor = 3 B^2 D multiply-adds at NumPy's SGEMM {gf:.1} GFLOP/s + 3 B^2 exps at {:.2} G/s (one thread, measured now)",
            exps / 1e9
        ),
        None => println!("compute floor: n/a (no Python)"),
    }
    println!(
        "{:<11} {:>5} {:>5} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>9}",
        "case", "B", "D", "1 thr us", "2 thr us", "floor us", "1t/floor", "numpy us", "numpy/1t", "sklearn us", "sk/1t"
    );
    for (name, b, d, t1, t2, fl, np, sk) in rows {
        let over_floor = fl.map_or("n/a".to_string(), |f| format!("{:.2}", t1 / f));
        println!(
            "{name:<11} {b:>5} {d:>5} {t1:>9.1} {t2:>9.1} {:>9} {over_floor:>9} {:>9} {:>9} {:>10} {:>9}",
            fmt(fl),
            fmt(np),
            ratio(np, t1),
            fmt(sk),
            ratio(sk, t1),
        );
    }
    criterion.final_summary();
}
