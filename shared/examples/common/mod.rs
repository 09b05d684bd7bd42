//! What the STAC examples and the `stac` bench share: the issue's shapes and sweeps, and seeded
//! data for the examples.

use sentinel_core::stac::{BandwidthRule, GammaRule, StacSettings};

/// One query shape: B samples of h-step chunks of |A| dimensions, k steps executed.
pub struct Shape {
    pub name: String,
    pub b: usize,
    pub h: usize,
    pub k: usize,
    pub a: usize,
    pub kept: Option<Vec<usize>>,
    pub settings: StacSettings,
}

/// The paper's median / max_eig rules.
pub const PAPER: StacSettings = StacSettings { mmd_gamma: GammaRule::Median, kde_bandwidth: BandwidthRule::MaxEig };

/// pusht, close_box, push_chair and the D = 800 stress shape.
pub fn issue_shapes() -> Vec<Shape> {
    vec![
        Shape { name: "pusht".into(), b: 256, h: 16, k: 8, a: 2, kept: None, settings: PAPER },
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
            settings: PAPER,
        },
        Shape { name: "stress".into(), b: 256, h: 50, k: 25, a: 32, kept: None, settings: PAPER },
    ]
}

/// The issue's sweeps: B = 32..1024 at D = 16 (B = 256 is pusht), D = 2..1024 at B = 256.
pub fn sweep_shapes() -> Vec<Shape> {
    let by_b = [32, 64, 128, 512, 1024].map(|b| Shape {
        name: format!("B{b}_D16"),
        b,
        h: 16,
        k: 8,
        a: 2,
        kept: None,
        settings: PAPER,
    });
    let by_d = [2, 8, 32, 64, 128, 256, 384, 512, 520, 640, 768, 1024].map(|d| Shape {
        name: format!("B256_D{d}"),
        b: 256,
        h: 2,
        k: 1,
        a: d,
        kept: None,
        settings: PAPER,
    });
    by_b.into_iter().chain(by_d).collect()
}

/// `n` seeded values: two modes (+1, -1) alternating every `per_sample` values, moved by `shift`,
/// plus a smooth noise.
pub fn data(n: usize, seed: u64, shift: f32, per_sample: usize) -> Vec<f32> {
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
