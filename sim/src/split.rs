//! The test splits: in distribution, and the two distribution shifts.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::Start;
use crate::expert::Side;
use crate::model::{ModelParams, OBJECT_RADIUS, PUSHER_RADIUS};

/// Where rollouts come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
pub enum Split {
    /// The demonstrations' randomisation.
    InDistribution,
    /// An object 1.8x as wide: the policy's states leave the demonstrations' and its chunks
    /// turn erratic (the paper's PushT object-scale shift).
    LargeObject,
    /// The object drags 400x harder on the table (stuck): the policy keeps pushing calmly
    /// and makes no progress (a task-progress failure).
    StuckObject,
}

impl Split {
    /// Every split, in report order.
    pub const ALL: [Split; 3] = [Split::InDistribution, Split::LargeObject, Split::StuckObject];

    /// The split's name in tables, JSON and folders.
    pub fn name(self) -> &'static str {
        match self {
            Split::InDistribution => "in_distribution",
            Split::LargeObject => "large_object",
            Split::StuckObject => "stuck_object",
        }
    }

    /// Parses [`Split::name`].
    pub fn from_name(name: &str) -> Option<Split> {
        Split::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The physics of the split.
    pub fn params(self) -> ModelParams {
        let nominal = ModelParams::default();
        match self {
            Split::InDistribution => nominal,
            Split::LargeObject => ModelParams { object_radius: 1.8 * OBJECT_RADIUS, ..nominal },
            Split::StuckObject => ModelParams { object_damping: 400.0 * nominal.object_damping, ..nominal },
        }
    }

    /// A seeded start (the same for every split) and the side an expert would take.
    pub fn start(self, seed: u64) -> (Start, Side) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005e_ed0f_57a7);
        let object: [f64; 2] = [rng.random_range(-0.1..0.1), rng.random_range(-0.34..-0.26)];
        let side = if rng.random_bool(0.5) { Side::Left } else { Side::Right };
        let keep_out = self.params().object_radius + PUSHER_RADIUS + 0.02;
        loop {
            let pusher: [f64; 2] = [rng.random_range(-0.3..0.3), rng.random_range(-0.46..-0.4)];
            if (pusher[0] - object[0]).hypot(pusher[1] - object[1]) > keep_out {
                return (Start { pusher, object }, side);
            }
        }
    }
}
