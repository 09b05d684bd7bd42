//! `sentinel vlm EPISODE [--at SECONDS] [--config VLM.toml]`: asks the configured VLM, once,
//! about a recorded episode (its frames.npy and frame_steps.npy, the description and time
//! limit of its episode.json) and prints the answer and the parsed verdict.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, bail};
use sentinel_core::episode::Episode;
use sentinel_vlm::{
    EpisodeInfo, Frame, ReferenceFrames, StampedFrame, VlmConfig, VlmState, ask_once, references_from_recordings,
};

/// Arguments of `sentinel vlm`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The recorded episode's folder (sentinel.episode.v1 with frames.npy).
    pub episode: PathBuf,
    /// Ask about the episode at this time in seconds (default: its last frame).
    #[arg(long, value_name = "SECONDS")]
    pub at: Option<f64>,
    /// The VLM configuration (docs/vlm.md); the API key comes from the variable it names. The
    /// default, relative to the current folder, is the shipped example: a local
    /// OpenAI-compatible server at http://localhost:8000/v1 that needs no key.
    #[arg(long, value_name = "VLM.toml", default_value = "config/vlm.toml")]
    pub config: PathBuf,
    /// Successful recorded episodes of the task (episode folders inside), for the success-video
    /// and goal-image prompts (default: the episode's sibling folders).
    #[arg(long, value_name = "DIR")]
    pub references: Option<PathBuf>,
    /// The time limit in seconds, when episode.json has none.
    #[arg(long, value_name = "SECONDS")]
    pub time_limit: Option<f64>,
    /// The task description, when episode.json has none.
    #[arg(long)]
    pub description: Option<String>,
    /// Print the query record (every answer, the decision) as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs `sentinel vlm`: exit status 2 when the VLM's verdict is `unavailable`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    if !args.config.exists() {
        bail!(
            "no VLM configuration at {} (relative to {}): give one with --config FILE \
             (config/vlm.toml in the repository is an example; docs/vlm.md has others)",
            args.config.display(),
            std::env::current_dir().map(|d| d.display().to_string()).unwrap_or_else(|_| "the current folder".into())
        );
    }
    let config = VlmConfig::load(&args.config).with_context(|| format!("loading {}", args.config.display()))?;
    let episode = Episode::load(&args.episode).with_context(|| format!("loading {}", args.episode.display()))?;
    let meta = &episode.meta;
    let Some(recorded) = &episode.frames else {
        bail!("{} has no frames (frames.npy); the VLM needs the camera's video", args.episode.display());
    };
    let frames: Vec<StampedFrame> = (0..recorded.len())
        .map(|f| {
            let frame = Frame::new(recorded.height, recorded.width, recorded.frame(f))?;
            Ok(StampedFrame { step: recorded.steps[f], frame })
        })
        .collect::<Result<_, sentinel_vlm::FrameError>>()
        .context("frames.npy")?;
    let description = args.description.clone().or_else(|| meta.description.clone()).unwrap_or_default();
    let Some(time_limit_s) = args.time_limit.or(meta.time_limit_s) else {
        bail!("episode.json has no time_limit_s; give one with --time-limit SECONDS");
    };
    let task = config.task_settings(&meta.task);
    let references = if task.variants.iter().any(|v| v.needs_success_video() || v.needs_goal_images()) {
        let dir = match &args.references {
            Some(d) => d.clone(),
            None => args.episode.parent().map(PathBuf::from).unwrap_or_default(),
        };
        let (references, n) = references_from_recordings(&dir, &meta.task, 4);
        eprintln!("reference frames from {n} successful episode(s) in {}", dir.display());
        references
    } else {
        ReferenceFrames::default()
    };
    let info = EpisodeInfo {
        task: meta.task.clone(),
        description,
        time_limit_s,
        rate_hz: meta.rate_hz,
        k: meta.k,
        references: Arc::new(references),
    };
    let record = ask_once(&config, &info, &frames, args.at).context("asking the VLM")?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&record)?);
    } else {
        outln!(
            "{} at t = {:.2} s (step {}), {} frame(s) of video, model {}",
            args.episode.display(),
            record.time_s,
            record.step,
            record.video_steps.len(),
            config.provider.model
        );
        for answer in &record.answers {
            outln!("\n--- {} ({} image(s), {:.1} s) ---", answer.variant, answer.images, answer.latency_s);
            match (&answer.text, &answer.error) {
                (Some(text), _) => outln!("{}", text.trim_end()),
                (None, Some(error)) => outln!("no answer: {error}"),
                (None, None) => outln!("no answer"),
            }
        }
        outln!(
            "\nverdict: {}{}",
            record.state,
            if record.counts_as_failure { " (counts as failure: the VLM alarm)" } else { "" }
        );
    }
    Ok(if record.state == VlmState::Unavailable { ExitCode::from(2) } else { ExitCode::SUCCESS })
}
