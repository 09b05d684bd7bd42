//! Runs one STAC shape in a loop, for profilers (`perf stat`, `perf record`, callgrind):
//! `cargo run --release -p sentinel-core --example stac_loop -- B H K A ITERS [GAMMA BW]`.

use sentinel_core::stac::{ChunkBatch, OverlapGeometry, StacSettings, StacWorkspace};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize| args[i].parse::<usize>().expect("a number");
    let (b, h, k, a, iters) = (num(0), num(1), num(2), num(3), num(4));
    let settings = StacSettings {
        mmd_gamma: args.get(5).map_or("median", |s| s).parse().expect("gamma"),
        kde_bandwidth: args.get(6).map_or("max_eig", |s| s).parse().expect("bw"),
    };
    let geometry = OverlapGeometry::new(h, k, a, None).expect("geometry");
    let n = b * h * a;
    let wave = |shift: f32| (0..n).map(|i| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) + shift).collect::<Vec<f32>>();
    let (prev, curr) = (wave(0.0), wave(0.1));
    let mut ws = StacWorkspace::new(geometry.clone(), b);
    let (p, c) = (ChunkBatch::new(&prev, b, &geometry).unwrap(), ChunkBatch::new(&curr, b, &geometry).unwrap());
    let mut total = 0.0;
    for _ in 0..iters {
        total += ws.distances(p, c, &settings).expect("distances").mmd;
    }
    println!("{total}");
}
