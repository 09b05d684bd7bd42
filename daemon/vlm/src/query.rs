//! One query: encode the frames it needs, ask each prompt variant in turn (so an episode never has
//! more than one request in flight), and decide by majority vote.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use crate::prompts;
use sentinel_core::vlm::PromptVariant;

use crate::config::TaskVlmConfig;
use crate::ensemble::{self, Vote};
use crate::error::VlmError;
use crate::frames::{self, EncodedImage, Frame, StampedFrame};
use crate::request::Prompt;
use crate::status::{VlmAnswer, VlmQueryRecord};
use crate::transport::Transport;

/// Frames of successful rollouts of a task, for the ensemble's reference prompts. Share one per
/// task (`Arc`) across its episodes.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReferenceFrames {
    /// A video of one successful rollout (for `video_qa_success_video`), first to last frame.
    pub success_video: Vec<Frame>,
    /// Final frames of successful rollouts (for `video_qa_goal_images`).
    pub goal_images: Vec<Frame>,
}

/// What a query needs to know about its episode.
#[derive(Debug, Clone)]
pub struct EpisodeInfo {
    /// The task's name (picks `[tasks.NAME]` in the config).
    pub task: String,
    /// The task description completing "The robot's current task is to ...".
    pub description: String,
    /// The episode's time budget in seconds ({TIME_LIMIT}).
    pub time_limit_s: f64,
    /// Environment steps per second: a frame's time is `step / rate_hz`.
    pub rate_hz: f64,
    /// The policy's execution horizon k in environment steps (the video keeps a frame every nu * k).
    pub k: usize,
    /// Reference frames, required by the success-video and goal-image variants.
    pub references: Arc<ReferenceFrames>,
}

impl ReferenceFrames {
    /// References from the camera frames of successful rollouts (each first to last frame): the
    /// success video is the first rollout, the goal images are every rollout's last frame.
    pub fn from_successful_rollouts(rollouts: &[Vec<Frame>]) -> ReferenceFrames {
        ReferenceFrames {
            success_video: rollouts.first().cloned().unwrap_or_default(),
            goal_images: rollouts.iter().filter_map(|r| r.last().cloned()).collect(),
        }
    }
}

impl EpisodeInfo {
    /// Checks the fields and that `task` has the references its variants need.
    pub fn validate(&self, task: &TaskVlmConfig) -> Result<(), VlmError> {
        if self.description.trim().is_empty() {
            return Err(VlmError::Episode { field: "description", message: "is empty; the prompt needs it".into() });
        }
        if !(self.time_limit_s.is_finite() && self.time_limit_s > 0.0) {
            return Err(VlmError::Episode {
                field: "time_limit_s",
                message: format!("{} is not positive", self.time_limit_s),
            });
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(VlmError::Episode { field: "rate_hz", message: format!("{} is not positive", self.rate_hz) });
        }
        if self.k == 0 {
            return Err(VlmError::Episode { field: "k", message: "must be at least 1".into() });
        }
        for &variant in &task.variants {
            if variant.needs_success_video() && self.references.success_video.is_empty() {
                return Err(VlmError::MissingReference { variant, what: "a success video" });
            }
            if variant.needs_goal_images() && self.references.goal_images.is_empty() {
                return Err(VlmError::MissingReference { variant, what: "goal images" });
            }
        }
        Ok(())
    }

    /// The video stride nu * k in environment steps.
    pub fn stride(&self, task: &TaskVlmConfig) -> i64 {
        (task.nu as i64).saturating_mul(self.k as i64).max(1)
    }
}

/// Which image an encoded JPEG is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum ImageKey {
    Current(i64),
    Success(usize),
    Goal(usize),
}

/// JPEGs already encoded for an episode (frames of the grid are reused by later queries).
pub(crate) type EncodeCache = Mutex<HashMap<ImageKey, Arc<EncodedImage>>>;

/// What to ask about.
pub(crate) struct QueryInput {
    pub index: u32,
    pub step: i64,
    pub time_s: f64,
    pub video: Vec<StampedFrame>,
}

const SUCCESS_VIDEO_LABEL: &str = "Example video of a successful execution of the task:";
const GOAL_IMAGES_LABEL: &str = "Example images of successfully completed tasks:";
const CURRENT_VIDEO_LABEL: &str = "Current video:";

/// Runs one query to its decision; never fails (errors become unavailable answers).
pub(crate) async fn run_query(
    transport: &Transport,
    task: &TaskVlmConfig,
    info: &EpisodeInfo,
    cache: &EncodeCache,
    input: QueryInput,
) -> VlmQueryRecord {
    let video_steps: Vec<i64> = input.video.iter().map(|f| f.step).collect();
    let images = match encode_needed(task, info, cache, &input.video).await {
        Ok(images) => Some(images),
        Err(error) => {
            tracing::warn!(%error, "VLM query: frames could not be encoded");
            None
        }
    };
    let mut answers = Vec::with_capacity(task.variants.len());
    for &variant in &task.variants {
        let Some(images) = &images else {
            answers.push(failed_answer(transport, variant, "frames could not be encoded".into(), 0, 0.0));
            continue;
        };
        let prompt = build_prompt(variant, info, input.time_s, images);
        let started = Instant::now();
        let answer = match transport.ask(&prompt).await {
            Ok(reply) => VlmAnswer {
                variant,
                model: transport.provider().model.clone(),
                images: prompt.image_count(),
                assessment: prompts::parse_assessment(&reply.text),
                text: Some(reply.text),
                error: None,
                attempts: reply.attempts,
                latency_s: started.elapsed().as_secs_f64(),
            },
            Err(gave_up) => {
                tracing::warn!(%variant, error = %gave_up.error, attempts = gave_up.attempts, "VLM query gave up");
                let mut a = failed_answer(
                    transport,
                    variant,
                    gave_up.error.to_string(),
                    gave_up.attempts,
                    started.elapsed().as_secs_f64(),
                );
                a.images = prompt.image_count();
                a
            }
        };
        answers.push(answer);
    }
    let votes: Vec<Vote> =
        answers.iter().map(|a| if a.text.is_some() { Vote::from(a.assessment) } else { Vote::Unavailable }).collect();
    let (state, counts_as_failure) = ensemble::decide(&votes, task.unparsable);
    VlmQueryRecord {
        index: input.index,
        step: input.step,
        time_s: input.time_s,
        video_steps,
        state,
        counts_as_failure,
        answers,
    }
}

fn failed_answer(
    transport: &Transport,
    variant: PromptVariant,
    error: String,
    attempts: u32,
    latency_s: f64,
) -> VlmAnswer {
    VlmAnswer {
        variant,
        model: transport.provider().model.clone(),
        images: 0,
        text: None,
        assessment: None,
        error: Some(error),
        attempts,
        latency_s,
    }
}

/// The encoded images of one query.
struct QueryImages {
    video: Vec<Arc<EncodedImage>>,
    success: Vec<Arc<EncodedImage>>,
    goal: Vec<Arc<EncodedImage>>,
}

async fn encode_needed(
    task: &TaskVlmConfig,
    info: &EpisodeInfo,
    cache: &EncodeCache,
    video: &[StampedFrame],
) -> Result<QueryImages, VlmError> {
    let sends_video = task.variants.iter().any(|v| v.sends_video());
    let current: Vec<(ImageKey, Frame)> = if sends_video {
        video.iter().map(|f| (ImageKey::Current(f.step), f.frame.clone())).collect()
    } else {
        video.last().map(|f| (ImageKey::Current(f.step), f.frame.clone())).into_iter().collect()
    };
    let pick = |frames: &[Frame], needed: bool, key: fn(usize) -> ImageKey| -> Vec<(ImageKey, Frame)> {
        if !needed {
            return Vec::new();
        }
        let indexed: Vec<(ImageKey, Frame)> = frames.iter().enumerate().map(|(i, f)| (key(i), f.clone())).collect();
        frames::thin(indexed, task.max_reference_frames)
    };
    let success =
        pick(&info.references.success_video, task.variants.iter().any(|v| v.needs_success_video()), ImageKey::Success);
    let goal = pick(&info.references.goal_images, task.variants.iter().any(|v| v.needs_goal_images()), ImageKey::Goal);

    let missing: Vec<(ImageKey, Frame)> = {
        let cache = cache.lock().unwrap_or_else(|p| p.into_inner());
        current.iter().chain(&success).chain(&goal).filter(|(k, _)| !cache.contains_key(k)).cloned().collect()
    };
    if !missing.is_empty() {
        let quality = task.jpeg_quality;
        // JPEG encoding is CPU work: keep it off the runtime's I/O threads.
        let encoded = tokio::task::spawn_blocking(move || {
            missing
                .into_iter()
                .map(|(key, frame)| frames::encode_jpeg(&frame, quality).map(|e| (key, Arc::new(e))))
                .collect::<Result<Vec<_>, _>>()
        })
        .await
        .map_err(|e| VlmError::Frame(crate::error::FrameError::Encode(e.to_string())))??;
        let mut cache = cache.lock().unwrap_or_else(|p| p.into_inner());
        cache.extend(encoded);
    }
    let cache = cache.lock().unwrap_or_else(|p| p.into_inner());
    let get = |list: &[(ImageKey, Frame)]| list.iter().filter_map(|(k, _)| cache.get(k).cloned()).collect::<Vec<_>>();
    Ok(QueryImages { video: get(&current), success: get(&success), goal: get(&goal) })
}

fn build_prompt(variant: PromptVariant, info: &EpisodeInfo, time_s: f64, images: &QueryImages) -> Prompt {
    let mut prompt = Prompt::default();
    prompt.text(prompts::render(variant, &info.description, info.time_limit_s, time_s));
    match variant {
        PromptVariant::VideoQa => prompt.images(&images.video),
        PromptVariant::ImageQa => prompt.images(images.video.last()),
        PromptVariant::VideoQaSuccessVideo => {
            prompt.text(SUCCESS_VIDEO_LABEL);
            prompt.images(&images.success);
            prompt.text(CURRENT_VIDEO_LABEL);
            prompt.images(&images.video);
        }
        PromptVariant::VideoQaGoalImages => {
            prompt.text(GOAL_IMAGES_LABEL);
            prompt.images(&images.goal);
            prompt.text(CURRENT_VIDEO_LABEL);
            prompt.images(&images.video);
        }
    }
    prompt
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn references_from_rollouts() {
        let f = |v: u8| Frame::new(1, 1, vec![v; 3]).unwrap();
        let refs = ReferenceFrames::from_successful_rollouts(&[vec![f(1), f(2)], vec![], vec![f(3), f(4), f(5)]]);
        assert_eq!(refs.success_video, vec![f(1), f(2)]);
        assert_eq!(refs.goal_images, vec![f(2), f(5)]);
        assert_eq!(ReferenceFrames::from_successful_rollouts(&[]), ReferenceFrames::default());
    }
}
