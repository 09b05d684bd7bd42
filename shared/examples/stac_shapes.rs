//! Min-of-N wall microseconds per STAC query on the shapes and sweeps, interleaved, on
//! rayon pools of one thread and of two: the full evaluation (`distances`), its critical path
//! when the previous batch was prepared in the idle time before the query
//! (`distances_from_prepared`), and that preparation (`prepare_next`).
//! `cargo run --release -p sentinel-core --example stac_shapes [-- ROUNDS [sweep]]`.

use std::hint::black_box;
use std::time::Instant;

use sentinel_core::stac::{BandwidthRule, ChunkBatch, GammaRule, OverlapGeometry, StacSettings, StacWorkspace};

struct Shape {
    name: String,
    b: usize,
    h: usize,
    k: usize,
    a: usize,
    kept: Option<Vec<usize>>,
    settings: StacSettings,
}

fn data(n: usize, seed: u64, shift: f32, per_sample: usize) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|i| {
            let mode = if (i / per_sample).is_multiple_of(2) { 1.0 } else { -1.0 };
            let mut g = 0.0f32;
            for _ in 0..4 {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                g += (s >> 40) as f32 / (1u64 << 24) as f32;
            }
            mode + shift + 0.5 * (g - 2.0)
        })
        .collect()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let rounds: usize = args.first().map_or(9, |s| s.parse().expect("rounds"));
    let paper = StacSettings { mmd_gamma: GammaRule::Median, kde_bandwidth: BandwidthRule::MaxEig };
    let mut shapes = vec![
        Shape { name: "pusht".into(), b: 256, h: 16, k: 8, a: 2, kept: None, settings: paper },
        Shape {
            name: "close_box".into(),
            b: 32,
            h: 16,
            k: 4,
            a: 14,
            kept: Some(vec![1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13]),
            settings: StacSettings { mmd_gamma: GammaRule::InverseDim, kde_bandwidth: BandwidthRule::Fixed(1.0) },
        },
        Shape {
            name: "push_chair".into(),
            b: 256,
            h: 16,
            k: 4,
            a: 7,
            kept: Some(vec![1, 2, 3, 4, 5, 6]),
            settings: paper,
        },
        Shape { name: "stress".into(), b: 256, h: 50, k: 25, a: 32, kept: None, settings: paper },
    ];
    if args.get(1).is_some_and(|s| s == "sweep") {
        for b in [32, 64, 128, 256, 512, 1024] {
            shapes.push(Shape { name: format!("B{b}_D16"), b, h: 16, k: 8, a: 2, kept: None, settings: paper });
        }
        for d in [2, 8, 32, 64, 128, 256, 384, 512, 520, 640, 768, 1024] {
            shapes.push(Shape { name: format!("B256_D{d}"), b: 256, h: 2, k: 1, a: d, kept: None, settings: paper });
        }
    }
    let pools: Vec<(usize, rayon::ThreadPool)> =
        [1, 2].iter().map(|&t| (t, rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap())).collect();
    struct Prepared {
        ws: StacWorkspace,
        prev: Vec<f32>,
        curr: Vec<f32>,
        g: OverlapGeometry,
        /// Per pool: best full, critical-path and preparation times.
        best: Vec<[f64; 3]>,
    }
    let mut prepared: Vec<Prepared> = shapes
        .iter()
        .map(|s| {
            let g = OverlapGeometry::new(s.h, s.k, s.a, s.kept.as_deref()).unwrap();
            let n = s.b * s.h * s.a;
            Prepared {
                ws: StacWorkspace::new(g.clone(), s.b),
                prev: data(n, 7, 0.0, s.h * s.a),
                curr: data(n, 8, 0.1, s.h * s.a),
                g,
                best: vec![[f64::INFINITY; 3]; pools.len()],
            }
        })
        .collect();
    let time = |f: &mut dyn FnMut()| {
        let t = Instant::now();
        f();
        t.elapsed().as_secs_f64() * 1e6
    };
    for _ in 0..rounds {
        for (s, p) in shapes.iter().zip(prepared.iter_mut()) {
            let (pb, cb) = (ChunkBatch::new(&p.prev, s.b, &p.g).unwrap(), ChunkBatch::new(&p.curr, s.b, &p.g).unwrap());
            let reps = (2_000_000 / (s.b * s.b * p.g.dim().max(8))).clamp(1, 200);
            for (k, (_, pool)) in pools.iter().enumerate() {
                let (ws, best) = (&mut p.ws, &mut p.best[k]);
                pool.install(|| {
                    for _ in 0..reps {
                        best[0] = best[0].min(time(&mut || {
                            black_box(ws.distances(pb, cb, &s.settings).unwrap());
                        }));
                        best[2] = best[2].min(time(&mut || ws.prepare_next(pb, &s.settings).unwrap()));
                        // A preparation serves one query.
                        best[1] = best[1].min(time(&mut || {
                            black_box(ws.distances_from_prepared(cb, &s.settings).unwrap());
                        }));
                    }
                });
            }
        }
    }
    print!("{:<12} {:>5} {:>5}", "shape", "B", "D");
    for (t, _) in &pools {
        print!(" {:>9} {:>9} {:>6} {:>9}", format!("full t{t}"), format!("crit t{t}"), "crit/f", format!("prep t{t}"));
    }
    println!();
    for (s, p) in shapes.iter().zip(&prepared) {
        print!("{:<12} {:>5} {:>5}", s.name, s.b, p.g.dim());
        for b in &p.best {
            print!(" {:>9.1} {:>9.1} {:>6.2} {:>9.1}", b[0], b[1], b[1] / b[0], b[2]);
        }
        println!();
    }
    println!("(min-of-N wall us per query; full = distances(prev, curr); crit = distances_from_prepared(curr)");
    println!(" after prepare_next(prev), the daemon's critical path; prep = prepare_next(prev), in the idle time)");
}
