//! Min-of-N thread-CPU microseconds per STAC query on the shapes and sweeps, interleaved:
//! `cargo run --release -p sentinel-core --example stac_shapes [-- ROUNDS [sweep]]`.
//! Uses rayon's global pool (set `RAYON_NUM_THREADS`); with more than one thread the figure is wall time.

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
    struct Prepared {
        ws: StacWorkspace,
        prev: Vec<f32>,
        curr: Vec<f32>,
        g: OverlapGeometry,
        best: f64,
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
                best: f64::INFINITY,
            }
        })
        .collect();
    for _ in 0..rounds {
        for (s, p) in shapes.iter().zip(prepared.iter_mut()) {
            let (pb, cb) = (ChunkBatch::new(&p.prev, s.b, &p.g).unwrap(), ChunkBatch::new(&p.curr, s.b, &p.g).unwrap());
            let reps = (2_000_000 / (s.b * s.b * p.g.dim().max(8))).clamp(1, 200);
            for _ in 0..reps {
                let t = Instant::now();
                black_box(p.ws.distances(pb, cb, &s.settings).unwrap());
                p.best = p.best.min(t.elapsed().as_secs_f64() * 1e6);
            }
        }
    }
    println!("{:<12} {:>5} {:>5} {:>10}", "shape", "B", "D", "min us");
    for (s, p) in shapes.iter().zip(&prepared) {
        println!("{:<12} {:>5} {:>5} {:>10.1}", s.name, s.b, p.g.dim(), p.best);
    }
}
