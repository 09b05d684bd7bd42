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
    /// The first query at which the task's STAC alarm detectors alarmed (the daemon's
    /// combined alarm may also come from its VLM monitor).
    pub first_stac_alarm: Option<usize>,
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
        start_rollout(env, policy, split, seed);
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
        let frames = self.keep_frames.then_some(&mut self.frames);
        publish_frame(&episode, env, renderer, &mut self.frame, frames)?;
        let mut watch = DaemonWatch {
            episode: &mut episode,
            renderer,
            frame: &mut self.frame,
            frames: self.keep_frames.then_some(&mut self.frames),
            live_scores: Vec::new(),
            first_alarm: None,
            first_stac_alarm: None,
        };
        let queries = drive_policy(env, policy, self.batch, &mut self.samples, &mut watch)?;
        let (live_scores, first_alarm, first_stac_alarm) =
            (watch.live_scores, watch.first_alarm, watch.first_stac_alarm);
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
            first_stac_alarm,
            uncalibrated,
        })
    }
}

/// Puts the environment at `split`'s start `seed` and seeds the policy's sampling noise from
/// it, so a rollout is reproducible with or without a daemon watching.
pub fn start_rollout(env: &mut PusherEnv, policy: &mut DiffusionPolicy, split: Split, seed: u64) {
    let (start, _) = split.start(seed);
    env.reset(&start);
    policy.reseed(seed ^ 0xd1ff_u64.rotate_left(40));
}

/// Runs the policy from `split`'s start `seed` with nobody watching (no daemon, no camera):
/// whether it succeeded, and the object's final distance from the goal (m).
pub fn unwatched_rollout(
    env: &mut PusherEnv,
    policy: &mut DiffusionPolicy,
    batch: usize,
    samples: &mut [f32],
    split: Split,
    seed: u64,
) -> Result<(bool, f64)> {
    start_rollout(env, policy, split, seed);
    drive_policy(env, policy, batch, samples, &mut Unwatched)?;
    Ok((env.success(), env.goal_distance()))
}

/// Renders the camera and hands the frame to the daemon (and to `keep`, when given).
fn publish_frame(
    episode: &sentinel_client::Episode,
    env: &mut PusherEnv,
    renderer: &mut FrameRenderer,
    frame: &mut [u8],
    keep: Option<&mut Vec<u8>>,
) -> Result<()> {
    env.render(renderer, frame)?;
    episode.frame(env.steps() as u64, FRAME_SIZE, FRAME_SIZE, 3, frame)?;
    if let Some(keep) = keep {
        keep.extend_from_slice(frame);
    }
    Ok(())
}

/// Who sees a rollout as it runs.
pub trait RolloutObserver {
    /// A query: all `samples` of the batch and the chunk the policy will execute.
    fn query(&mut self, samples: &[f32], executed: &[f32]) -> Result<()>;
    /// A control step was just taken.
    fn step(&mut self, env: &mut PusherEnv) -> Result<()>;
}

/// Nobody: the policy alone (e.g. to measure its success rate).
pub struct Unwatched;

impl RolloutObserver for Unwatched {
    fn query(&mut self, _: &[f32], _: &[f32]) -> Result<()> {
        Ok(())
    }
    fn step(&mut self, _: &mut PusherEnv) -> Result<()> {
        Ok(())
    }
}

/// `sentineld`: every query is checked, every step's frame handed over.
struct DaemonWatch<'a> {
    episode: &'a mut sentinel_client::Episode,
    renderer: &'a mut FrameRenderer,
    frame: &'a mut [u8],
    frames: Option<&'a mut Vec<u8>>,
    live_scores: Vec<[f64; 5]>,
    first_alarm: Option<usize>,
    first_stac_alarm: Option<usize>,
}

impl RolloutObserver for DaemonWatch<'_> {
    fn query(&mut self, samples: &[f32], executed: &[f32]) -> Result<()> {
        let query = self.live_scores.len();
        let mut buffer = self.episode.loan(true)?;
        buffer.batch_mut().copy_from_slice(samples);
        buffer.executed_mut().expect("loaned with the executed chunk").copy_from_slice(executed);
        let verdict = self.episode.check(buffer).with_context(|| format!("check of query {query}"))?;
        let mut s = [0.0; 5];
        s.copy_from_slice(&verdict.scores[..5]);
        self.live_scores.push(s);
        if verdict.alarm() && self.first_alarm.is_none() {
            self.first_alarm = Some(query);
        }
        if verdict.alarm_mask & verdict.alarm_detectors != 0 && self.first_stac_alarm.is_none() {
            self.first_stac_alarm = Some(query);
        }
        Ok(())
    }

    fn step(&mut self, env: &mut PusherEnv) -> Result<()> {
        publish_frame(self.episode, env, self.renderer, self.frame, self.frames.as_deref_mut())
    }
}

/// Runs the policy from the environment's current state until success or the time limit:
/// at each query it samples `batch` chunks into `samples`, shows them and the chunk it will
/// execute to `observer`, then executes that chunk's first `EXEC_HORIZON` steps,
/// showing each to `observer`. Returns the number of queries.
pub fn drive_policy(
    env: &mut PusherEnv,
    policy: &mut DiffusionPolicy,
    batch: usize,
    samples: &mut [f32],
    observer: &mut impl RolloutObserver,
) -> Result<usize> {
    let mut history: [State; OBS_HORIZON] = [env.state(); OBS_HORIZON];
    let mut queries = 0;
    while env.steps() < TIME_LIMIT_STEPS && !env.success() {
        policy.sample(&history, batch, samples)?;
        // The samples are independent draws, so the first is a random one, as Diffusion Policy
        // executes. (Executing the batch's medoid instead, the most central sample, made the
        // policy timid: 0 of 12 successes against 9 of 12 for a random sample.)
        let exec = &samples[..CHUNK_LEN];
        observer.query(samples, exec)?;
        queries += 1;
        for a in exec.chunks_exact(ACTION_DIM).take(EXEC_HORIZON) {
            if env.steps() >= TIME_LIMIT_STEPS || env.success() {
                break;
            }
            env.step([f64::from(a[0]), f64::from(a[1])]);
            history.rotate_left(1);
            history[OBS_HORIZON - 1] = env.state();
            observer.step(env)?;
        }
    }
    Ok(queries)
}

/// Index of the combined alarm slot check (re-exported for the report).
pub const MMD_SLOT: usize = wire::detector::STAC_MMD;
