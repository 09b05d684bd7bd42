//! Expert demonstrations and the (observation, chunk) training pairs cut from them.

use crate::env::{PusherEnv, SimError, State};
use crate::expert::{Expert, Side};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::policy::{ACTION_DIM, CHUNK_LEN, HORIZON, OBS_HORIZON, OBS_LEN, STATE_DIM, fill_normal, normalise_state};
use crate::split::Split;

/// Control steps before an episode times out (20 s at 10 Hz).
pub const TIME_LIMIT_STEPS: usize = 200;

/// One expert episode.
#[derive(Debug, Clone)]
pub struct Demo {
    /// State before each action.
    pub states: Vec<State>,
    /// Pusher targets.
    pub actions: Vec<[f64; 2]>,
    /// The side taken.
    pub side: Side,
    /// Whether the object reached the goal.
    pub success: bool,
}

/// Runs the expert from `split`'s start of `seed`.
pub fn expert_episode(env: &mut PusherEnv, split: Split, seed: u64) -> Demo {
    noisy_expert_episode(env, split, seed, 0.0)
}

/// Runs the expert from `split`'s start of `seed`, executing its actions with Gaussian noise
/// of `noise` m (per axis, per step; seeded by `seed`) but recording the actions it chose
/// (DART, Laskey et al. 2017: the demonstrations also show how the expert recovers). With
/// chunked labels the later actions of a chunk then answer noise the policy cannot foresee;
/// at 2 cm this made the policy worse (docs/sim.md), so training uses none by default.
pub fn noisy_expert_episode(env: &mut PusherEnv, split: Split, seed: u64, noise: f64) -> Demo {
    let (start, side) = split.start(seed);
    env.reset(&start);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xda27_0000);
    let mut expert = Expert::new(side, env.params().object_radius, env.params().goal);
    let mut states = Vec::new();
    let mut actions = Vec::new();
    let mut jitter = [0f32; 2];
    while env.steps() < TIME_LIMIT_STEPS && !env.success() {
        let s = env.state();
        let a = expert.act(&s);
        states.push(s);
        actions.push(a);
        if noise > 0.0 {
            fill_normal(&mut rng, &mut jitter);
            env.step([a[0] + noise * f64::from(jitter[0]), a[1] + noise * f64::from(jitter[1])]);
        } else {
            env.step(a);
        }
    }
    Demo { states, actions, side, success: env.success() }
}

/// Training pairs: normalised observations `[N, OBS_LEN]` and chunks `[N, CHUNK_LEN]`.
#[derive(Debug, Default, Clone)]
pub struct Dataset {
    /// Observations.
    pub obs: Vec<f32>,
    /// Action chunks.
    pub chunks: Vec<f32>,
}

impl Dataset {
    /// Pairs.
    pub fn len(&self) -> usize {
        self.obs.len() / OBS_LEN
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// One pair per step of every demo: the states at t-1 and t (t-1 clamped to the start)
    /// and the actions t..t+h (the last action repeated past the end, as the policy would
    /// hold still).
    pub fn from_demos(demos: &[Demo]) -> Self {
        let mut d = Dataset::default();
        let mut buf = [0f32; STATE_DIM];
        for demo in demos {
            let n = demo.actions.len();
            for t in 0..n {
                for j in 0..OBS_HORIZON {
                    let idx = (t + j + 1).saturating_sub(OBS_HORIZON);
                    normalise_state(&demo.states[idx], &mut buf);
                    d.obs.extend_from_slice(&buf);
                }
                for j in 0..HORIZON {
                    let a = demo.actions[(t + j).min(n - 1)];
                    for v in a.iter().take(ACTION_DIM) {
                        d.chunks.push((*v / crate::model::ARENA_HALF) as f32);
                    }
                }
            }
        }
        debug_assert_eq!(d.chunks.len(), d.len() * CHUNK_LEN);
        d
    }
}

/// Successful expert demos from seeds `first..`, `count` of them, executed with `noise` (see
/// [`noisy_expert_episode`]); also returns how many starts were tried.
pub fn collect(first_seed: u64, count: usize, noise: f64) -> Result<(Vec<Demo>, u64), SimError> {
    let mut env = PusherEnv::new(Split::InDistribution.params())?;
    let mut out = Vec::with_capacity(count);
    let mut seed = first_seed;
    while out.len() < count {
        let demo = noisy_expert_episode(&mut env, Split::InDistribution, seed, noise);
        if demo.success {
            out.push(demo);
        }
        seed += 1;
    }
    Ok((out, seed - first_seed))
}
