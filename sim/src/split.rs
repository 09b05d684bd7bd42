//! The test splits: in distribution, and the three distribution shifts (docs/sim.md says
//! why each is erratic or calm for the policy).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::Start;
use crate::expert::Side;
use crate::model::{ModelParams, OBJECT_RADIUS, PUSHER_RADIUS};

/// Where the `moved_goal` split draws the goal (m): the table's far right corner, 0.3 m from
/// the trained goal and 0.2 m from any path the demonstrations take to it.
pub const MOVED_GOAL: [f64; 2] = [0.3, 0.3];

/// Where rollouts come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
pub enum Split {
    /// The demonstrations' randomisation.
    InDistribution,
    /// An object 1.8x as wide: the policy's states leave the demonstrations' and its chunks
    /// turn erratic (the paper's PushT object-scale shift).
    LargeObject,
    /// The object drags 400x harder on the table (stuck): meant as a task-progress failure,
    /// but the pusher, held back, leaves the demonstrations' states and its chunks turn
    /// erratic too (STAC catches it).
    StuckObject,
    /// The goal is drawn where the policy was never trained to go ([`MOVED_GOAL`]): the
    /// state-only policy calmly pushes the object to where the goal used to be. Its chunks stay
    /// as consistent as in distribution, so STAC has little to see; only a monitor that looks
    /// at the task (the VLM) can tell (the calm task-progress failure).
    MovedGoal,
}

impl Split {
    /// Every split, in report order.
    pub const ALL: [Split; 4] = [Split::InDistribution, Split::LargeObject, Split::StuckObject, Split::MovedGoal];

    /// The split's name in tables, JSON and folders.
    pub fn name(self) -> &'static str {
        match self {
            Split::InDistribution => "in_distribution",
            Split::LargeObject => "large_object",
            Split::StuckObject => "stuck_object",
            Split::MovedGoal => "moved_goal",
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
            Split::MovedGoal => ModelParams { goal: MOVED_GOAL, ..nominal },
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
