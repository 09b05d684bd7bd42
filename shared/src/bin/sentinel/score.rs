//! `sentinel score EPISODE`: per-query STAC distances and cumulative scores of one episode.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use sentinel_core::episode::Episode;
use sentinel_core::score::{Detector, EpisodeScorer};
use serde_json::{Map, Value, json};

use crate::settings::StacArgs;
use crate::table::{Table, num};

/// Flags of `sentinel score`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The episode directory.
    pub episode: PathBuf,
    /// Print JSON instead of a table: {"queries", "distances": {"mmd", "kl_forward",
    /// "kl_reverse"}, "scores": {same keys, cumulative}, "gamma", "bandwidth", "baselines"}.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub stac: StacArgs,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let setup = args.stac.resolve()?;
    let episode = Episode::load(&args.episode)?;
    if episode.queries == 0 {
        anyhow::bail!(
            "{}: no queries (Q = 0): the episode ended before its first check, nothing to score",
            args.episode.join(sentinel_core::episode::ACTIONS_FILE).display()
        );
    }
    setup.check_episode(&episode.meta).with_context(|| args.episode.display().to_string())?;
    let scores = EpisodeScorer::new()
        .score(&episode, &setup.options())
        .with_context(|| format!("scoring {}", args.episode.display()))?;
    let meta = &episode.meta;

    if args.json {
        let pick = |map: &std::collections::BTreeMap<Detector, Vec<f64>>| {
            Detector::STAC.iter().map(|d| (d.score_key(), json!(map[d]))).collect::<Map<String, Value>>()
        };
        let baselines: Map<String, Value> = scores
            .values
            .iter()
            .filter(|(d, _)| !d.is_stac())
            .map(|(d, v)| (d.to_string(), json!({"values": v, "scores": scores.scores[d]})))
            .collect();
        let mut out = json!({
            "episode": args.episode,
            "task": meta.task,
            "success": meta.success,
            "queries": scores.queries,
            "samples": scores.samples,
            "time_s": (0..scores.queries).map(|q| meta.query_seconds(q)).collect::<Vec<_>>(),
            "distances": pick(&scores.values),
            "scores": pick(&scores.scores),
            "gamma": scores.gamma,
            "bandwidth": scores.bandwidth,
            "baselines": baselines,
        });
        if let Some(rows) = &scores.rows {
            out["rows"] = json!({
                "prev": rows.iter().map(|r| &r.0).collect::<Vec<_>>(),
                "curr": rows.iter().map(|r| &r.1).collect::<Vec<_>>(),
            });
        }
        outln!("{}", serde_json::to_string(&out)?);
        return Ok(ExitCode::SUCCESS);
    }

    let success = match meta.success {
        Some(true) => "success",
        Some(false) => "failure",
        None => "unlabelled",
    };
    outln!(
        "{}: task {}, {} queries x {} samples, h = {}, k = {}, |A| = {}, {} Hz, {success}",
        args.episode.display(),
        meta.task,
        episode.queries,
        episode.batch,
        meta.h,
        meta.k,
        meta.action_dim,
        meta.rate_hz
    );
    outln!("settings: {}\n", setup.describe());
    let mut t = Table::new([
        "query",
        "step",
        "time_s",
        "mmd",
        "kl_fwd",
        "kl_rev",
        "eta_mmd",
        "eta_kl_fwd",
        "eta_kl_rev",
        "gamma",
        "bw",
    ]);
    let [mmd, klf, klr] = Detector::STAC;
    for q in 0..scores.queries {
        let v = |d: &Detector| num(Some(scores.values[d][q]));
        let s = |d: &Detector| num(Some(scores.scores[d][q]));
        t.row(vec![
            q.to_string(),
            (q * meta.k).to_string(),
            format!("{:.1}", meta.query_seconds(q)),
            v(&mmd),
            v(&klf),
            v(&klr),
            s(&mmd),
            s(&klf),
            s(&klr),
            num(Some(scores.gamma[q])),
            num(Some(scores.bandwidth[q])),
        ]);
    }
    out!("{}", t.render());
    outln!("\nterminal cumulative scores:");
    let mut t = Table::new(["detector", "score"]);
    for d in scores.scores.keys() {
        t.row(vec![d.to_string(), num(scores.terminal(d))]);
    }
    out!("{}", t.render());
    Ok(ExitCode::SUCCESS)
}
