//! Min-of-N wall microseconds per STAC query on the issue's shapes and sweeps, interleaved, on
//! rayon pools of one thread and of two: the full evaluation (`distances`), its critical path
//! when the previous batch was prepared in the idle time before the query
//! (`distances_from_prepared`), and that preparation (`prepare_next`).
//! Every shape is split on the two-thread pool (`set_min_parallel_work(0)`), small ones too.
//! `cargo run --release -p sentinel-core --example stac_shapes [-- ROUNDS [sweep]]`.

use std::hint::black_box;
use std::time::Instant;

use sentinel_core::stac::{ChunkBatch, OverlapGeometry, StacWorkspace};

mod common;

use common::{data, issue_shapes, sweep_shapes};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let rounds: usize = args.first().map_or(9, |s| s.parse().expect("rounds"));
    let mut shapes = issue_shapes();
    if args.get(1).is_some_and(|s| s == "sweep") {
        shapes.extend(sweep_shapes());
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
                ws: {
                    // Split on the two-thread pool whatever the size: the t2 columns say what the
                    // split gives (the data behind `DEFAULT_MIN_PARALLEL_WORK`).
                    let mut ws = StacWorkspace::new(g.clone(), s.b);
                    ws.set_min_parallel_work(0);
                    ws
                },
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
