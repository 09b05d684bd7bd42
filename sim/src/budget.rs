//! The sample-budget study (`sentinel-sim budget`): how STAC's detection quality and cost
//! change with the number of samples B the policy draws per query.
//!
//! It re-scores the recordings of one demo run (`sentinel demo --batch 128 --out DIR`) with
//! the first B of each query's samples, for every B asked. The policy's samples are
//! independent draws and it executes the first, so the first B of a recorded batch are
//! distributed exactly as the batch of a policy that draws B: every B is scored on the same
//! rollouts (same seeds, same trajectories), which compares budgets without the noise of
//! different rollouts. For each B it calibrates on the run's successful calibration episodes
//! (conformal, at the run's delta), then reports TPR, FPR, AUROC and the detection time, the
//! policy's sampling time per query (measured here, on this machine) and STAC's compute time
//! per query (one thread).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use sentinel_core::calibration::CalibrationFile;
use sentinel_core::episode::Episode;
use sentinel_core::episode_search::find_episodes;
use sentinel_core::score::{Detector, EpisodeScorer, ScoreOptions};
use sentinel_core::table::Table;
use sentinel_core::vlm::VlmRecord;
use serde_json::{Map, Value, json};

use crate::env::PusherEnv;
use crate::evaluation::{self, ScoredEpisode};
use crate::policy::{CHUNK_LEN, DiffusionPolicy, OBS_HORIZON};
use crate::rollout::start_rollout;
use crate::split::Split;

/// Re-score a demo run's recordings at smaller sample budgets B (docs/sim.md, "How many
/// samples per query").
#[derive(Debug, Clone, clap::Args)]
pub struct BudgetArgs {
    /// A `sentinel demo` output folder (its episodes/ and calibration.toml), recorded with at
    /// least the largest B (e.g. `sentinel demo --batch 128 --out DIR`).
    #[arg(long, value_name = "DIR")]
    pub from: PathBuf,
    /// The budgets B to compare, comma-separated.
    #[arg(long, value_name = "B,...", value_delimiter = ',', default_values_t = [8, 16, 32, 64, 128])]
    pub batches: Vec<usize>,
    /// Conformal false-alarm level delta [default: the run's calibration.toml].
    #[arg(long, value_name = "DELTA")]
    pub delta: Option<f64>,
    /// Policy weights for the sampling-time measurement [default: as for `demo`].
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Policy queries timed per B (after two warm-up queries).
    #[arg(long, value_name = "N", default_value_t = 20)]
    pub timed_queries: usize,
    /// Write the JSON summary to FILE too (it is always written to DIR/budget.json).
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// One recorded episode, loaded once (without its frames).
struct Recorded {
    path: PathBuf,
    split: String,
    success: bool,
    query_s: f64,
    episode: Episode,
}

/// The episode with only the first `b` samples of each query (and no frames).
pub fn first_samples(ep: &Episode, b: usize) -> Episode {
    let chunk = ep.chunk_len();
    let mut actions = Vec::with_capacity(ep.queries * b * chunk);
    for q in 0..ep.queries {
        actions.extend_from_slice(&ep.query_batch(q)[..b * chunk]);
    }
    Episode {
        meta: ep.meta.clone(),
        batch: b,
        queries: ep.queries,
        actions,
        executed: ep.executed.clone(),
        scalars: ep.scalars.clone(),
        frames: None,
    }
}

/// Loads every labelled episode of `dir/episodes/<group>/`, in name order.
fn load_group(dir: &Path, group: &str) -> Result<Vec<Recorded>> {
    let folder = dir.join("episodes").join(group);
    let (paths, none) = find_episodes(std::slice::from_ref(&folder));
    if let Some(none) = none.first() {
        bail!("{}: {} (a `sentinel demo --out` folder?)", none.path.display(), none.problem);
    }
    let mut out = Vec::with_capacity(paths.len());
    for path in paths {
        let mut episode = Episode::load(&path).with_context(|| format!("loading {}", path.display()))?;
        episode.frames = None;
        let Some(success) = episode.meta.success else { bail!("{} has no success label", path.display()) };
        let query_s = episode.meta.query_seconds(1) - episode.meta.query_seconds(0);
        out.push(Recorded { path, split: group.to_string(), success, query_s, episode });
    }
    Ok(out)
}

/// Scores `episodes` at budget `b` on this thread: the scored episodes and the mean
/// seconds of STAC compute per query.
fn score_at(episodes: &[Recorded], b: usize, options: &ScoreOptions) -> Result<(Vec<ScoredEpisode>, f64)> {
    let mut scorer = EpisodeScorer::new();
    scorer.set_serial(true);
    let (mut seconds, mut queries) = (0.0, 0usize);
    let mut out = Vec::with_capacity(episodes.len());
    for r in episodes {
        let ep = first_samples(&r.episode, b);
        let t0 = Instant::now();
        let scores = scorer.score(&ep, options).with_context(|| format!("scoring {} at B = {b}", r.path.display()))?;
        seconds += t0.elapsed().as_secs_f64();
        queries += ep.queries;
        out.push(ScoredEpisode {
            path: r.path.clone(),
            split: r.split.clone(),
            success: r.success,
            query_s: r.query_s,
            scores,
            vlm: None::<VlmRecord>,
        });
    }
    Ok((out, seconds / queries.max(1) as f64))
}

/// Median seconds the policy takes to sample a batch of `b` chunks at a test start.
fn sampling_seconds(policy: &mut DiffusionPolicy, b: usize, timed: usize) -> Result<f64> {
    let mut env = PusherEnv::new(Split::InDistribution.params())?;
    start_rollout(&mut env, policy, Split::InDistribution, crate::demo::TEST_SEED);
    let history = [env.state(); OBS_HORIZON];
    let mut out = vec![0f32; b * CHUNK_LEN];
    for _ in 0..2 {
        policy.sample(&history, b, &mut out)?;
    }
    let mut times = Vec::with_capacity(timed);
    for _ in 0..timed.max(1) {
        let t0 = Instant::now();
        policy.sample(&history, b, &mut out)?;
        times.push(t0.elapsed().as_secs_f64());
    }
    Ok(sentinel_core::quantile::reference_quantile(&times, 0.5))
}

/// The episodes of one split.
fn in_split<'a>(scored: &'a [ScoredEpisode], name: &'a str) -> impl Iterator<Item = &'a ScoredEpisode> {
    scored.iter().filter(move |e| e.split == name)
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.digits$}"))
}

/// Runs the study these options say, prints its table and writes `budget.json`.
pub fn run(args: &BudgetArgs) -> Result<Value> {
    let cal_path = args.from.join("calibration.toml");
    let recorded_cal =
        CalibrationFile::load(&cal_path).with_context(|| format!("reading the run's {}", cal_path.display()))?;
    let delta = args.delta.unwrap_or(recorded_cal.delta);
    let stac = evaluation::task_stac();
    let calibration = load_group(&args.from, "calibration")?;
    let mut test = Vec::new();
    for split in Split::ALL {
        test.extend(load_group(&args.from, split.name())?);
    }
    let recorded_b = calibration.iter().chain(&test).map(|r| r.episode.batch).min().unwrap_or(0);
    let mut batches = args.batches.clone();
    batches.sort_unstable();
    batches.dedup();
    if let Some(&b) = batches.iter().find(|&&b| b < 2 || b > recorded_b) {
        bail!(
            "--batches: B = {b} is not in 2..={recorded_b} (the run recorded {recorded_b} samples per query; \
             record with `sentinel demo --batch {}` for more)",
            batches.last().copied().unwrap_or(b)
        );
    }
    let weights = match &args.weights {
        Some(w) => w.clone(),
        None => crate::weights::default_weights(true)?,
    };
    let mut policy = DiffusionPolicy::load(&weights, 0)
        .with_context(|| format!("loading the policy weights {}", weights.display()))?;
    let options = ScoreOptions { settings: stac.settings(), mask: stac.mask.clone(), samples: None, seed: 0 };
    let det: Detector = "stac_mmd".parse().expect("a fixed name");
    let stac_detectors: Vec<Detector> = evaluation::detectors().into_iter().filter(Detector::is_stac).collect();
    println!(
        "sample budget: {} calibration and {} test episodes from {} (recorded B = {recorded_b}), delta = {delta}",
        calibration.iter().filter(|r| r.success).count(),
        test.len(),
        args.from.display()
    );

    let mut table = Table::numeric([
        "B",
        "sampling ms/query",
        "STAC us/query",
        "TPR",
        "TPR large_object",
        "TPR moved_goal",
        "FPR in_dist",
        "AUROC",
        "det med s",
    ]);
    let mut rows = Vec::new();
    for &b in &batches {
        let sampling = sampling_seconds(&mut policy, b, args.timed_queries)?;
        let (cal_scored, _) = score_at(&calibration, b, &options)?;
        let cal = evaluation::calibrate(&cal_scored, delta, &stac)?;
        let (scored, stac_s) = score_at(&test, b, &options)?;
        let split = |name: &'static str| in_split(&scored, name);
        let mut detectors = Map::new();
        for d in &stac_detectors {
            let mut m = Map::new();
            let all = evaluation::metrics(&scored, d, &cal);
            m.insert("combined".into(), serde_json::to_value(all)?);
            m.insert("auroc".into(), json!(evaluation::auroc(&scored, d)));
            for s in Split::ALL {
                m.insert(s.name().into(), serde_json::to_value(evaluation::metrics(split(s.name()), d, &cal))?);
            }
            m.insert("threshold".into(), json!(cal.thresholds.get(&d.to_string())));
            detectors.insert(d.to_string(), Value::Object(m));
        }
        let all = evaluation::metrics(&scored, &det, &cal);
        let tpr = |name: &'static str| evaluation::metrics(split(name), &det, &cal).tpr;
        table.row([
            b.to_string(),
            format!("{:.1}", sampling * 1e3),
            format!("{:.0}", stac_s * 1e6),
            opt(all.tpr, 3),
            opt(tpr("large_object"), 3),
            opt(tpr("moved_goal"), 3),
            opt(evaluation::metrics(split("in_distribution"), &det, &cal).fpr(), 3),
            opt(evaluation::auroc(&scored, &det), 3),
            opt(all.detection_time_median_s, 1),
        ])?;
        rows.push(json!({
            "batch": b,
            "sampling_ms_per_query": sampling * 1e3,
            "stac_us_per_query": stac_s * 1e6,
            "detectors": detectors,
        }));
    }
    println!("\nstac_mmd (the task's alarm) at each budget, calibrated at each B on the same episodes:\n{table}");
    let json = json!({
        "from": args.from.display().to_string(),
        "recorded_batch": recorded_b,
        "delta": delta,
        "calibration_episodes": calibration.iter().filter(|r| r.success).count(),
        "test_episodes": test.len(),
        "rows": rows,
    });
    let text = serde_json::to_string_pretty(&json)? + "\n";
    let out = args.from.join("budget.json");
    std::fs::write(&out, &text).with_context(|| format!("writing {}", out.display()))?;
    if let Some(p) = &args.json {
        std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
    }
    println!("wrote {}", out.display());
    Ok(json)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sentinel_core::episode::EpisodeMeta;

    #[test]
    fn first_samples_keeps_the_first_b_chunks_of_every_query() {
        let (q, b, h, a) = (3, 4, 2, 2);
        let chunk = h * a;
        let actions: Vec<f32> = (0..q * b * chunk).map(|i| i as f32).collect();
        let ep = Episode {
            meta: EpisodeMeta::new("t", h, 1, a, 10.0),
            batch: b,
            queries: q,
            actions,
            executed: None,
            scalars: None,
            frames: None,
        };
        let two = first_samples(&ep, 2);
        assert_eq!((two.batch, two.queries, two.actions.len()), (2, 3, q * 2 * chunk));
        for query in 0..q {
            assert_eq!(two.query_batch(query), &ep.query_batch(query)[..2 * chunk]);
        }
        two.validate().unwrap();
    }
}
