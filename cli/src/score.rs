//! `sentinel score EPISODE`: per-query STAC distances and cumulative scores of one episode.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use sentinel_core::episode::Episode;
use sentinel_core::score::{Detector, EpisodeScorer};
use serde_json::{Map, Value, json};

use crate::settings::StacArgs;
use sentinel_core::table::{Table, number};

/// Flags of `sentinel score`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The episode directory.
    pub episode: PathBuf,
    /// Print JSON instead of a table: {"queries", "distances": {"mmd", "kl_forward",
    /// "kl_reverse"}, "scores": {same keys, cumulative}, "gamma", "bandwidth", "baselines",
    /// "settings"}.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub stac: StacArgs,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let episode = Episode::load(&args.episode)?;
    if episode.queries == 0 {
        anyhow::bail!(
            "{}: no queries (Q = 0): the episode ended before its first check, nothing to score",
            args.episode.join(sentinel_core::episode::ACTIONS_FILE).display()
        );
    }
    let (setup, note) = args.stac.resolve_for_episode(&episode.meta, episode.batch)?;
    if let Some(note) = note {
        eprintln!("note: {note}");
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
            "settings": {
                "task": setup.task.as_ref().map(|t| &t.name),
                "task_from_episode": setup.from_episode,
                "mmd_gamma": setup.stac.mmd_gamma.to_string(),
                "kde_bandwidth": setup.stac.kde_bandwidth.to_string(),
                "mask": setup.stac.mask,
                "samples": setup.samples,
                "seed": setup.seed,
            },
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
    let defaults = if setup.task.is_none() { "no task preset, built-in defaults: " } else { "" };
    outln!("settings: {defaults}{}\n", setup.describe());
    let mut t = Table::numeric([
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
    ])
    .without_header_rule();
    let [mmd, klf, klr] = Detector::STAC;
    let columns: Vec<Vec<String>> = [
        &scores.values[&mmd],
        &scores.values[&klf],
        &scores.values[&klr],
        &scores.scores[&mmd],
        &scores.scores[&klf],
        &scores.scores[&klr],
        &scores.gamma,
        &scores.bandwidth,
    ]
    .into_iter()
    .map(|c| column(c.iter().copied()))
    .collect();
    for q in 0..scores.queries {
        let mut row = vec![q.to_string(), (q * meta.k).to_string(), format!("{:.1}", meta.query_seconds(q))];
        row.extend(columns.iter().map(|c| c[q].clone()));
        t.row(row)?;
    }
    out!("{}", t.render());
    outln!("\nterminal cumulative scores:");
    let mut t = Table::numeric(["detector", "score"]).without_header_rule();
    let terminal: Vec<(String, Option<f64>)> =
        scores.scores.keys().map(|d| (d.to_string(), scores.terminal(d))).collect();
    let cells = column(terminal.iter().map(|(_, v)| v.unwrap_or(f64::NAN)));
    for ((name, v), cell) in terminal.iter().zip(cells) {
        t.row(vec![name.clone(), if v.is_some() { cell } else { number(None) }])?;
    }
    out!("{}", t.render());
    Ok(ExitCode::SUCCESS)
}

/// One table column's cells, all in one format: 4 decimals when every finite nonzero value has
/// `1e-3 <= |x| < 1e5`, else scientific with 4 significant digits (`2.790e-4`) for every value;
/// exact zeros print `0`, infinities `inf`/`-inf`, NaN `nan`.
fn column(values: impl Iterator<Item = f64> + Clone) -> Vec<String> {
    let fixed = values.clone().filter(|x| x.is_finite() && *x != 0.0).all(|x| (1e-3..1e5).contains(&x.abs()));
    values
        .map(|x| match x {
            0.0 => "0".into(),
            x if x.is_nan() => "nan".into(),
            x if x.is_infinite() => number(Some(x)),
            x if fixed => format!("{x:.4}"),
            x => format!("{x:.3e}"),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::column;

    #[test]
    fn a_column_has_one_number_format() {
        assert_eq!(column([0.0, 0.0072, 1.5].into_iter()), ["0", "0.0072", "1.5000"]);
        assert_eq!(column([0.0, 2.79e-4, 0.0072].into_iter()), ["0", "2.790e-4", "7.200e-3"]);
        assert_eq!(column([f64::INFINITY, 2e5].into_iter()), ["inf", "2.000e5"]);
    }
}
