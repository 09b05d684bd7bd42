//! Prints the STAC distances of two raw float32 batch files (`B x h x |A|` each), for checking
//! the kernels against another implementation by hand:
//! `cargo run --release -p sentinel-core --example stac_pair -- PREV CURR B H K A GAMMA BW [MASK]`.

use sentinel_core::stac::{ChunkBatch, OverlapGeometry, StacSettings, StacWorkspace};

fn read_f32(path: &str) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize| args[i].parse::<usize>().expect("a number");
    let (b, h, k, a) = (num(2), num(3), num(4), num(5));
    let mask: Option<Vec<usize>> = args.get(8).map(|m| m.split(',').map(|x| x.parse().unwrap()).collect());
    let geometry = OverlapGeometry::new(h, k, a, mask.as_deref()).expect("geometry");
    let settings =
        StacSettings { mmd_gamma: args[6].parse().expect("gamma"), kde_bandwidth: args[7].parse().expect("bw") };
    let (prev, curr) = (read_f32(&args[0]), read_f32(&args[1]));
    let mut ws = StacWorkspace::new(geometry.clone(), b);
    let d = ws
        .distances(
            ChunkBatch::new(&prev, b, &geometry).unwrap(),
            ChunkBatch::new(&curr, b, &geometry).unwrap(),
            &settings,
        )
        .expect("distances");
    println!("{} {} {} {} {}", d.mmd, d.kl_forward, d.kl_reverse, d.gamma, d.bandwidth);
}
