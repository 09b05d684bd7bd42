//! One policy rollout watched by `sentineld`: every query's full batch and executed chunk go
//! to the daemon, every control step's camera frame too.

use anyhow::{Context, Result};
use sentinel_client::{EpisodeSpec, Monitor, wire};

use crate::daemon::TASK;
use crate::demos::TIME_LIMIT_STEPS;
use crate::env::{FRAME_BYTES, FrameRenderer, PusherEnv, State};
use crate::model::FRAME_SIZE;
use crate::policy::{ACTION_DIM, CHUNK_LEN, DiffusionPolicy, EXEC_HORIZON, HORIZON, OBS_HORIZON};
use crate::split::Split;

/// The task description given to the daemon (for a VLM monitor).
pub const DESCRIPTION: &str = "A black disc pusher must push the blue disc around either end of the red wall \
into the green goal circle at the far end of the table, within 20 seconds.";

/// What happened in one rollout.
#[derive(Debug, Clone)]
pub struct RolloutResult {
    /// The split.
    pub split: Split,
    /// The start seed.
    pub seed: u64,
    /// The daemon's episode id.
    pub episode_id: u64,
    /// The success test on the final state.
    pub success: bool,
    /// Control steps run.
    pub steps: usize,
    /// Queries checked.
    pub queries: usize,
    /// Per query: the daemon's cumulative score of each fixed detector.
    pub live_scores: Vec<[f64; 5]>,
    /// The first query at which the daemon raised the (combined) alarm.
    pub first_alarm: Option<usize>,
    /// Whether the daemon had no calibration for the task.
    pub uncalibrated: bool,
}

/// Reusable buffers of a rollout (allocated once).
pub struct Rollout {
    batch: usize,
    samples: Vec<f32>,
    frame: Vec<u8>,
    /// Frames of the last rollout, when kept (`[F, H, W, 3]`).
    pub frames: Vec<u8>,
    keep_frames: bool,
}

impl Rollout {
    /// Buffers for `batch` samples per query; `keep_frames` keeps the last rollout's frames.
    pub fn new(batch: usize, keep_frames: bool) -> Self {
        let frames = if keep_frames { Vec::with_capacity((TIME_LIMIT_STEPS + 1) * FRAME_BYTES) } else { Vec::new() };
        Self { batch, samples: vec![0.0; batch * CHUNK_LEN], frame: vec![0; FRAME_BYTES], frames, keep_frames }
    }

    /// Runs the policy from `split`'s start `seed` until success or the time limit.
    pub fn run(
        &mut self,
        monitor: &Monitor,
        env: &mut PusherEnv,
        renderer: &mut FrameRenderer,
        policy: &mut DiffusionPolicy,
        split: Split,
        seed: u64,
    ) -> Result<RolloutResult> {
        let (start, _) = split.start(seed);
        env.reset(&start);
        policy.reseed(seed ^ 0xd1ff_u64.rotate_left(40));
        let spec = EpisodeSpec {
            task: TASK.into(),
            description: DESCRIPTION.into(),
            time_limit_s: Some(TIME_LIMIT_STEPS as f64 / 10.0),
            rate_hz: Some(10.0),
            horizon: HORIZON,
            exec_horizon: EXEC_HORIZON,
            batch: self.batch,
            action_dim: ACTION_DIM,
            scalars: Vec::new(),
        };
        let mut episode = monitor.begin(spec).context("beginning an episode")?;
        self.frames.clear();
        self.publish_frame(&episode, env, renderer)?;
        let mut history: [State; OBS_HORIZON] = [env.state(); OBS_HORIZON];
        let mut live_scores = Vec::new();
        let mut first_alarm = None;
        let mut queries = 0;
        while env.steps() < TIME_LIMIT_STEPS && !env.success() {
            policy.sample(&history, self.batch, &mut self.samples)?;
            // The policy executes one of its samples: the medoid over the executed steps.
            let chosen = medoid(&self.samples, self.batch);
            let exec = chosen * CHUNK_LEN..(chosen + 1) * CHUNK_LEN;
            let mut buffer = episode.loan(true)?;
            buffer.batch_mut().copy_from_slice(&self.samples);
            buffer.executed_mut().expect("loaned with the executed chunk").copy_from_slice(&self.samples[exec.clone()]);
            let verdict = episode.check(buffer).with_context(|| format!("check of query {queries}"))?;
            let mut s = [0.0; 5];
            s.copy_from_slice(&verdict.scores[..5]);
            live_scores.push(s);
            if verdict.alarm() && first_alarm.is_none() {
                first_alarm = Some(queries);
            }
            queries += 1;
            for j in 0..EXEC_HORIZON {
                if env.steps() >= TIME_LIMIT_STEPS || env.success() {
                    break;
                }
                let a = &self.samples[exec.start + j * ACTION_DIM..exec.start + (j + 1) * ACTION_DIM];
                env.step([f64::from(a[0]), f64::from(a[1])]);
                history.rotate_left(1);
                history[OBS_HORIZON - 1] = env.state();
                self.publish_frame(&episode, env, renderer)?;
            }
        }
        let success = env.success();
        let uncalibrated = episode.uncalibrated();
        let episode_id = episode.id();
        episode.end(Some(success)).context("ending the episode")?;
        Ok(RolloutResult {
            split,
            seed,
            episode_id,
            success,
            steps: env.steps(),
            queries,
            live_scores,
            first_alarm,
            uncalibrated,
        })
    }

    fn publish_frame(
        &mut self,
        episode: &sentinel_client::Episode,
        env: &mut PusherEnv,
        renderer: &mut FrameRenderer,
    ) -> Result<()> {
        env.render(renderer, &mut self.frame)?;
        episode.frame(env.steps() as u64, FRAME_SIZE, FRAME_SIZE, 3, &self.frame)?;
        if self.keep_frames {
            self.frames.extend_from_slice(&self.frame);
        }
        Ok(())
    }
}

/// The sample whose first `EXEC_HORIZON` steps have the smallest summed distance to every
/// other sample's: a sample from the batch's dominant mode, never an average of modes.
pub fn medoid(samples: &[f32], batch: usize) -> usize {
    let n = EXEC_HORIZON * ACTION_DIM;
    let row = |i: usize| &samples[i * CHUNK_LEN..i * CHUNK_LEN + n];
    let mut best = (f32::INFINITY, 0);
    for i in 0..batch {
        let mut total = 0.0;
        for j in 0..batch {
            let d2: f32 = row(i).iter().zip(row(j)).map(|(a, b)| (a - b) * (a - b)).sum();
            total += d2.sqrt();
        }
        if total < best.0 {
            best = (total, i);
        }
    }
    best.1
}

/// Index of the combined alarm slot check (re-exported for the report).
pub const MMD_SLOT: usize = wire::detector::STAC_MMD;
