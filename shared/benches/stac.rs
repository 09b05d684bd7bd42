//! STAC per-query cost on the paper's shapes, beside the machine's SGEMM rate and the
//! authors' NumPy + scikit-learn way of computing the same distances.
//!
//! `cargo bench -p sentinel-core --bench stac` prints criterion's estimates, then a summary
//! table: microseconds per query (all three distances), achieved GFLOP/s of the distance
//! GEMMs, the machine's SGEMM GFLOP/s, and the ratio to `stac_sklearn.py` run on the very same
//! inputs (set `SENTINEL_PYTHON` to a Python with numpy + scikit-learn; default `.venv/bin/python`).

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use criterion::Criterion;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sentinel_core::stac::{BandwidthRule, ChunkBatch, GammaRule, OverlapGeometry, StacSettings, StacWorkspace};

struct Case {
    name: &'static str,
    batch: usize,
    h: usize,
    k: usize,
    action_dim: usize,
    kept: Option<Vec<usize>>,
    settings: StacSettings,
}

fn cases() -> Vec<Case> {
    let paper = StacSettings { mmd_gamma: GammaRule::Median, kde_bandwidth: BandwidthRule::MaxEig };
    vec![
        Case { name: "pusht", batch: 256, h: 16, k: 8, action_dim: 2, kept: None, settings: paper },
        Case {
            name: "close_box",
            batch: 32,
            h: 16,
            k: 4,
            action_dim: 14,
            kept: Some(vec![1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13]),
            settings: StacSettings { mmd_gamma: GammaRule::InverseDim, kde_bandwidth: BandwidthRule::Fixed(1.0) },
        },
        Case {
            name: "push_chair",
            batch: 256,
            h: 16,
            k: 4,
            action_dim: 7,
            kept: Some(vec![1, 2, 3, 4, 5, 6]),
            settings: paper,
        },
        Case { name: "stress", batch: 256, h: 50, k: 25, action_dim: 32, kept: None, settings: paper },
    ]
}

/// Two bimodal batches whose modes drift a little between queries, like a policy's.
fn batches(case: &Case, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = case.batch * case.h * case.action_dim;
    let mut make = |shift: f32| -> Vec<f32> {
        (0..n)
            .map(|i| {
                let sample = i / (case.h * case.action_dim);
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

/// Microseconds per query of the scikit-learn path on the same inputs, if Python is there.
fn sklearn_us(case: &Case, dir: &Path, prev: &[f32], curr: &[f32]) -> Option<f64> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let python =
        std::env::var_os("SENTINEL_PYTHON").map(PathBuf::from).unwrap_or_else(|| root.join(".venv/bin/python"));
    let (p, c) = (dir.join(format!("{}-prev.f32", case.name)), dir.join(format!("{}-curr.f32", case.name)));
    write_f32(&p, prev);
    write_f32(&c, curr);
    let kept = case.kept.clone().unwrap_or_else(|| (0..case.action_dim).collect());
    let kept: Vec<String> = kept.iter().map(|v| v.to_string()).collect();
    if std::env::var_os("SENTINEL_BENCH_NO_PYTHON").is_some() {
        return None;
    }
    let out = Command::new(&python)
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("OMP_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .arg(root.join("shared/benches/stac_sklearn.py"))
        .args([&p, &c])
        .args([case.batch, case.h, case.k, case.action_dim].map(|v| v.to_string()))
        .arg(kept.join(","))
        .arg(case.settings.mmd_gamma.to_string())
        .arg(case.settings.kde_bandwidth.to_string())
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!("stac_sklearn.py failed for {}: {}", case.name, String::from_utf8_lossy(&out.stderr));
        return None;
    }
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

fn main() {
    let mut criterion = Criterion::default()
        .configure_from_args()
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    let dir = std::env::temp_dir().join(format!("sentinel-stac-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("bench dir");
    let gemm = sgemm_gflops();
    let mut rows = Vec::new();
    for case in cases() {
        let geometry = OverlapGeometry::new(case.h, case.k, case.action_dim, case.kept.as_deref()).unwrap();
        let (prev, curr) = batches(&case, 7);
        let mut ws = StacWorkspace::new(geometry.clone(), case.batch);
        let p = ChunkBatch::new(&prev, case.batch, &geometry).unwrap();
        let c = ChunkBatch::new(&curr, case.batch, &geometry).unwrap();
        let mut run = || black_box(ws.distances(black_box(p), black_box(c), &case.settings).unwrap());
        criterion.bench_function(&format!("stac/{}", case.name), |b| b.iter(&mut run));
        let (wall, t) = median_time(&mut run, Duration::from_secs(2));
        let us = t.as_secs_f64() * 1e6;
        let wall_us = wall.as_secs_f64() * 1e6;
        let (b, d) = (case.batch as f64, geometry.dim() as f64);
        let flops = 2.0 * d * 3.0 * b * b; // Gxx, Gxy, Gyy
        let achieved = flops / t.as_secs_f64() / 1e9;
        let sk = sklearn_us(&case, &dir, &prev, &curr);
        rows.push((case.name, case.batch, geometry.dim(), us, wall_us, achieved, sk));
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!("\nSTAC per query, one thread (machine SGEMM {gemm:.1} GFLOP/s, matrixmultiply 512^3):");
    println!("(us/query: thread CPU time per query; wall: median wall time, inflated when the machine is shared)");
    println!(
        "{:<11} {:>4} {:>4} {:>10} {:>10} {:>14} {:>16} {:>9}",
        "case", "B", "D", "us/query", "wall us", "GEMM GFLOP/s", "sklearn us/query", "speedup"
    );
    for (name, b, d, us, wall_us, gf, sk) in rows {
        let (sk_s, ratio) = match sk {
            Some(s) => (format!("{s:.0}"), format!("{:.0}x", s / us)),
            None => ("n/a".into(), "n/a".into()),
        };
        println!("{name:<11} {b:>4} {d:>4} {us:>10.1} {wall_us:>10.1} {gf:>14.1} {sk_s:>16} {ratio:>9}");
    }
    criterion.final_summary();
}
