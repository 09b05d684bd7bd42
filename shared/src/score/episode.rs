//! Scoring a recorded episode query by query ([`EpisodeScorer`]), one episode after another
//! or many in parallel ([`score_many`]): each query's values by the one per-query rule
//! ([`QueryValues`]), cumulated ([`CumulativeScores`]) into per-detector series.

use std::collections::BTreeMap;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{CumulativeScores, Detector, PreviousExecuted, QueryValues};
use crate::episode::Episode;
use crate::stac::{ChunkBatch, GeometryError, OverlapGeometry, StacDistances, StacError, StacSettings, StacWorkspace};

/// How an episode is scored.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ScoreOptions {
    /// STAC kernel rules.
    pub settings: StacSettings,
    /// Kept action dims (`None`: all).
    pub mask: Option<Vec<usize>>,
    /// Compare `samples` of the stored samples per query, drawn without replacement,
    /// independently for prev and curr (`None`, or the stored count: all of them).
    pub samples: Option<usize>,
    /// Seed of the sub-sampling (ChaCha8, re-seeded per episode).
    pub seed: u64,
}

/// The per-query values and cumulative scores of one episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeScores {
    /// Number of queries `Q`.
    pub queries: usize,
    /// Samples per query compared.
    pub samples: usize,
    /// MMD kernel scale per query (0 at query 0).
    pub gamma: Vec<f64>,
    /// KDE bandwidth per query (0 at query 0).
    pub bandwidth: Vec<f64>,
    /// Raw per-query value of each detector (STAC distances unclamped).
    pub values: BTreeMap<Detector, Vec<f64>>,
    /// Cumulative score of each detector after each query.
    pub scores: BTreeMap<Detector, Vec<f64>>,
    /// When sub-sampled: the stored sample indices compared at each query, `(prev, curr)`
    /// (`prev` empty at query 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rows: Option<Vec<(Vec<usize>, Vec<usize>)>>,
}

impl EpisodeScores {
    /// The terminal (= largest) cumulative score of a detector.
    pub fn terminal(&self, detector: &Detector) -> Option<f64> {
        self.scores.get(detector).and_then(|s| s.last().copied())
    }
}

/// Why an episode could not be scored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScoreError {
    /// The mask does not fit the episode's actions.
    #[error("episode.json (h, k, action_dim) with the mask: {0}")]
    Geometry(#[from] GeometryError),
    /// More samples requested than stored.
    #[error(
        "actions.npy stores {stored} samples per query, fewer than the {requested} to compare (--samples / task batch)"
    )]
    Samples { requested: usize, stored: usize },
    /// More scalars than verdict slots (the format allows at most [`crate::wire::MAX_SCALARS`]).
    #[error("episode.json names {count} scalars, at most {max} can be scored", max = crate::wire::MAX_SCALARS)]
    TooManyScalars { count: usize },
    /// STAC rejected a query's batches.
    #[error("actions.npy, query {query}: {source}")]
    Stac {
        query: usize,
        #[source]
        source: StacError,
    },
}

/// Scores episodes one after another, reusing its STAC workspace and buffers while the
/// geometry and batch size stay the same.
#[derive(Debug, Default)]
pub struct EpisodeScorer {
    /// STAC workspaces of the last episode's geometry and batch size, one per thread that
    /// computed its queries.
    workspaces: Vec<StacWorkspace>,
    /// Whether each query is computed on one thread (see [`EpisodeScorer::set_serial`]).
    serial: bool,
    perm_prev: Vec<usize>,
    perm_curr: Vec<usize>,
    gathered: Vec<f32>,
}

/// Runs `score` over `items` on rayon's current pool (the global one, sized by
/// `RAYON_NUM_THREADS`, unless called inside a pool's `install`), with one [`EpisodeScorer`]
/// per worker task, and returns the results in input order. `progress(done)` is called after
/// each item, from whichever thread finished it, with the number finished so far. With at
/// least as many items as threads each episode runs on one thread (the episodes keep the pool
/// busy); otherwise each episode's queries are shared out over the pool too (see
/// [`EpisodeScorer::set_serial`]). Results do not depend on the number of threads.
pub fn score_many<T: Sync, R: Send>(
    items: &[T],
    score: impl Fn(&mut EpisodeScorer, &T) -> R + Sync + Send,
    progress: impl Fn(usize) + Sync + Send,
) -> Vec<R> {
    use rayon::prelude::*;
    let serial = items.len() >= rayon::current_num_threads();
    let done = std::sync::atomic::AtomicUsize::new(0);
    items
        .par_iter()
        .map_init(
            || {
                let mut scorer = EpisodeScorer::new();
                scorer.set_serial(serial);
                scorer
            },
            |scorer, item| {
                let r = score(scorer, item);
                progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
                r
            },
        )
        .collect()
}

/// [`score_many`] over loaded episodes with one set of options.
pub fn score_episodes(
    episodes: &[Episode],
    options: &ScoreOptions,
    progress: impl Fn(usize) + Sync + Send,
) -> Vec<Result<EpisodeScores, ScoreError>> {
    score_many(episodes, |scorer, episode| scorer.score(episode, options), progress)
}

/// Draws `b` of `perm.len()` indices without replacement: a partial Fisher-Yates shuffle of a
/// buffer that stays a permutation, so nothing is allocated per draw.
fn draw(rng: &mut ChaCha8Rng, perm: &mut [usize], b: usize) {
    let n = perm.len();
    for i in 0..b {
        let j = rng.random_range(i..n);
        perm.swap(i, j);
    }
}

impl EpisodeScorer {
    /// A scorer with no buffers yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Computes every query on the calling thread (`true`) rather than on the current rayon
    /// pool (the default: with at least as many queries as threads, whole queries are shared
    /// out, a few consecutive ones per task; with fewer, each query is split). The scores are
    /// bit-identical either way.
    pub fn set_serial(&mut self, serial: bool) {
        self.serial = serial;
    }

    /// The STAC distances of queries `1..Q` (entry `q - 1` for query `q`), of the samples
    /// `rows[q]` when sub-sampling. On a pool of several threads with at least as many queries
    /// as threads, each query is computed whole on one thread, consecutive queries in tasks
    /// of a few, so a query never waits for another thread: splitting one query of a small
    /// shape over the pool joins threads a dozen times per query, and each join waits for a
    /// worker to wake (at pusht, about 500 waits per episode, which cost more wall time than
    /// the second core saved). The first failing query's error is returned.
    fn all_distances(
        &mut self,
        episode: &Episode,
        geometry: &OverlapGeometry,
        b: usize,
        rows: Option<&[(Vec<usize>, Vec<usize>)]>,
        settings: &StacSettings,
    ) -> Result<Vec<StacDistances>, ScoreError> {
        use rayon::prelude::*;
        let stored = episode.batch;
        let pairs = episode.queries.saturating_sub(1);
        let threads = if self.serial { 1 } else { rayon::current_num_threads() };
        let mut spare = std::mem::take(&mut self.workspaces);
        spare.retain(|w| w.geometry() == geometry && w.max_batch() == b);
        let batch =
            |q: usize| ChunkBatch::new(episode.query_batch(q), stored, geometry).expect("episode shape checked");
        let one = |ws: &mut StacWorkspace, q: usize| {
            match rows {
                Some(rows) => ws.distances_of_rows(batch(q - 1), &rows[q].0, batch(q), &rows[q].1, settings),
                None => ws.distances(batch(q - 1), batch(q), settings),
            }
            .map_err(|source| ScoreError::Stac { query: q, source })
        };
        if threads == 1 || pairs < threads {
            let mut ws = spare.pop().unwrap_or_else(|| StacWorkspace::new(geometry.clone(), b));
            ws.set_parallel(threads > 1);
            let out = (1..=pairs).map(|q| one(&mut ws, q)).collect();
            spare.push(ws);
            self.workspaces = spare;
            return out;
        }
        // About four tasks per thread: a thread that loses its core to another process takes
        // fewer of them.
        let per_task = pairs.div_ceil(4 * threads);
        let starts: Vec<usize> = (1..=pairs).step_by(per_task).collect();
        let spare = std::sync::Mutex::new(spare);
        let parts: Vec<Vec<Result<StacDistances, ScoreError>>> = starts
            .par_iter()
            .map(|&first| {
                let taken = spare.lock().expect("no panics while held").pop();
                let mut ws = taken.unwrap_or_else(|| StacWorkspace::new(geometry.clone(), b));
                ws.set_parallel(false);
                let part = (first..(first + per_task).min(pairs + 1)).map(|q| one(&mut ws, q)).collect();
                spare.lock().expect("no panics while held").push(ws);
                part
            })
            .collect();
        self.workspaces = spare.into_inner().expect("no panics while held");
        parts.into_iter().flatten().collect()
    }

    /// Scores every query of `episode`.
    pub fn score(&mut self, episode: &Episode, options: &ScoreOptions) -> Result<EpisodeScores, ScoreError> {
        let meta = &episode.meta;
        let geometry = OverlapGeometry::new(meta.h, meta.k, meta.action_dim, options.mask.as_deref())?;
        if meta.scalars.len() > crate::wire::MAX_SCALARS {
            return Err(ScoreError::TooManyScalars { count: meta.scalars.len() });
        }
        let stored = episode.batch;
        let b = options.samples.unwrap_or(stored);
        if b > stored || b == 0 {
            return Err(ScoreError::Samples { requested: b, stored });
        }
        let subsample = b < stored;
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
        self.perm_prev.clear();
        self.perm_prev.extend(0..stored);
        self.perm_curr.clear();
        self.perm_curr.extend(0..stored);
        let chunk = geometry.chunk_len();

        let q_count = episode.queries;
        // The sub-sampling draws first, in query order (each draw continues the seeded stream),
        // so the queries' distances can then be computed in any order.
        let rows: Option<Vec<(Vec<usize>, Vec<usize>)>> = subsample.then(|| {
            (0..q_count)
                .map(|q| {
                    let prev = if q > 0 {
                        draw(&mut rng, &mut self.perm_prev, b);
                        self.perm_prev[..b].to_vec()
                    } else {
                        Vec::new()
                    };
                    draw(&mut rng, &mut self.perm_curr, b);
                    (prev, self.perm_curr[..b].to_vec())
                })
                .collect()
        });
        let distances = self.all_distances(episode, &geometry, b, rows.as_deref(), &options.settings)?;

        // The slots [`QueryValues`] computes for this episode, each with its detector.
        let mut detectors = vec![Detector::StacMmd, Detector::StacKlForward, Detector::StacKlReverse];
        if episode.executed.is_some() {
            detectors.push(Detector::TemporalMin);
        }
        detectors.push(Detector::OutputVariance);
        detectors.extend(meta.scalars.iter().map(|s| Detector::Scalar(s.clone())));
        let slots: Vec<usize> = detectors.iter().map(|d| d.slot(&meta.scalars).expect("the episode's own")).collect();
        let mut values: Vec<Vec<f64>> = detectors.iter().map(|_| Vec::with_capacity(q_count)).collect();
        let mut scores: Vec<Vec<f64>> = detectors.iter().map(|_| Vec::with_capacity(q_count)).collect();
        let mut cumulative = CumulativeScores::new();
        let mut gamma = Vec::with_capacity(q_count);
        let mut bandwidth = Vec::with_capacity(q_count);

        for q in 0..q_count {
            let curr_all = ChunkBatch::new(episode.query_batch(q), stored, &geometry).expect("episode shape checked");
            // The baselines see the same current samples as STAC.
            let curr = match &rows {
                Some(rows) => {
                    self.gathered.clear();
                    for &r in &rows[q].1 {
                        self.gathered.extend_from_slice(curr_all.chunk(r));
                    }
                    ChunkBatch::new(&self.gathered, b, &geometry).expect("gathered b chunks")
                }
                None => curr_all,
            };
            let previous_executed = match q.checked_sub(1).and_then(|p| episode.executed_chunk(p)) {
                Some(chunk) => PreviousExecuted::Chunk(chunk),
                None if episode.executed.is_some() => PreviousExecuted::NoneYet, // query 0
                None => PreviousExecuted::NotSent,
            };
            let scalars = (0..meta.scalars.len()).map(|s| episode.scalar(q, s).map_or(0.0, f64::from));
            let d = q.checked_sub(1).map(|p| &distances[p]);
            let query = QueryValues::compute(&geometry, curr, d, previous_executed, scalars);
            debug_assert_eq!(query.mask, slots.iter().fold(0, |m, s| m | (1 << s)), "query {q}'s slots");
            cumulative.add(&query);
            gamma.push(query.gamma);
            bandwidth.push(query.bandwidth);
            for ((&slot, v), c) in slots.iter().zip(values.iter_mut()).zip(scores.iter_mut()) {
                v.push(query.values[slot]);
                c.push(cumulative.value(slot));
            }
        }
        debug_assert_eq!(chunk, episode.chunk_len());

        let value_map = detectors.iter().cloned().zip(values).collect();
        let score_map = detectors.into_iter().zip(scores).collect();
        Ok(EpisodeScores { queries: q_count, samples: b, gamma, bandwidth, values: value_map, scores: score_map, rows })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::EpisodeMeta;

    fn episode(q: usize, b: usize) -> Episode {
        let meta = EpisodeMeta::new("t", 4, 2, 2, 10.0);
        let actions = (0..q * b * 8).map(|i| ((i * 7919) % 101) as f32 / 10.0).collect();
        Episode { meta, batch: b, queries: q, actions, executed: None, scalars: None, frames: None }
    }

    #[test]
    fn scores_start_at_zero_and_accumulate() {
        let ep = episode(5, 6);
        let s = EpisodeScorer::new().score(&ep, &ScoreOptions::default()).unwrap();
        assert_eq!(s.queries, 5);
        for det in Detector::STAC {
            let (v, c) = (&s.values[&det], &s.scores[&det]);
            assert_eq!((v[0], c[0]), (0.0, 0.0));
            assert!(c.windows(2).all(|w| w[1] >= w[0]));
            let sum: f64 = v.iter().map(|x| x.max(0.0)).sum();
            assert!((c[4] - sum).abs() < 1e-12);
        }
        assert!(!s.scores.contains_key(&Detector::TemporalMin));
        assert!(s.rows.is_none());
        let mut ep = ep;
        ep.executed = Some(vec![0.5; 5 * 8]);
        let s = EpisodeScorer::new().score(&ep, &ScoreOptions::default()).unwrap();
        let tm = &s.values[&Detector::TemporalMin];
        assert_eq!(tm[0], 0.0);
        assert!(tm[1..].iter().all(|&v| v > 0.0));
    }

    #[test]
    fn many_episodes_score_in_input_order_whatever_the_threads() {
        // Different episodes (so an order mix-up shows), B = 80: 160 pooled samples, enough for
        // the queries themselves to be split when there are fewer episodes than threads.
        let eps: Vec<Episode> = (0..5)
            .map(|i| {
                let mut e = episode(4, 80);
                e.actions.iter_mut().enumerate().for_each(|(j, v)| *v += (i * j % 13) as f32 * 0.01);
                e
            })
            .collect();
        let opts = ScoreOptions::default();
        let one: Vec<_> = eps.iter().map(|e| EpisodeScorer::new().score(e, &opts).unwrap()).collect();
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let calls = std::sync::atomic::AtomicUsize::new(0);
            for items in [&eps[..], &eps[..2]] {
                calls.store(0, std::sync::atomic::Ordering::Relaxed);
                let got = pool.install(|| {
                    score_episodes(items, &opts, |_| {
                        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    })
                });
                assert_eq!(calls.load(std::sync::atomic::Ordering::Relaxed), items.len());
                for (g, w) in got.into_iter().zip(&one) {
                    // Bit-identical: same reduction order on any number of threads.
                    assert_eq!(g.unwrap(), *w, "{threads} threads");
                }
            }
        }
    }

    #[test]
    fn one_episode_shared_out_by_queries_scores_the_same_bits_and_names_the_first_bad_query() {
        // One episode, more queries than threads: whole queries per task, each on its own
        // workspace; with sub-sampling (the draws made in query order first) and without.
        let ep = episode(9, 40);
        for opts in [ScoreOptions::default(), ScoreOptions { samples: Some(30), seed: 5, ..Default::default() }] {
            let mut serial = EpisodeScorer::new();
            serial.set_serial(true);
            let want = serial.score(&ep, &opts).unwrap();
            for threads in [1, 2, 3, 8] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let mut scorer = EpisodeScorer::new();
                // Twice: the second time on the workspaces kept from the first.
                for _ in 0..2 {
                    assert_eq!(pool.install(|| scorer.score(&ep, &opts)).unwrap(), want, "{threads} threads");
                }
            }
        }
        // Bad values in batches 4 and 7: query 4 (the first with batch 4 in it) is named, on
        // any number of threads.
        let mut bad = ep.clone();
        let per_query = 40 * 8;
        bad.actions[4 * per_query + 3] = f32::NAN;
        bad.actions[7 * per_query + 3] = f32::NAN;
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let err = pool.install(|| EpisodeScorer::new().score(&bad, &ScoreOptions::default())).unwrap_err();
            assert!(matches!(err, ScoreError::Stac { query: 4, .. }), "{threads} threads: {err}");
        }
    }

    #[test]
    fn subsampling_is_seeded_and_without_replacement() {
        let ep = episode(4, 10);
        let opts = ScoreOptions { samples: Some(6), seed: 3, ..Default::default() };
        let mut scorer = EpisodeScorer::new();
        let a = scorer.score(&ep, &opts).unwrap();
        let b = scorer.score(&ep, &opts).unwrap();
        assert_eq!(a, b);
        let rows = a.rows.as_ref().unwrap();
        for (q, (prev, curr)) in rows.iter().enumerate() {
            assert_eq!(prev.len(), if q == 0 { 0 } else { 6 });
            let mut c = curr.clone();
            c.sort_unstable();
            c.dedup();
            assert_eq!(c.len(), 6);
        }
        let other = scorer.score(&ep, &ScoreOptions { seed: 4, ..opts.clone() }).unwrap();
        assert_ne!(other.rows, a.rows);
        let err = scorer.score(&ep, &ScoreOptions { samples: Some(11), ..opts }).unwrap_err();
        assert!(matches!(err, ScoreError::Samples { requested: 11, stored: 10 }));
    }

    #[test]
    fn more_scalars_than_verdict_slots_are_refused() {
        let mut ep = episode(2, 4);
        ep.meta.scalars = (0..9).map(|i| format!("s{i}")).collect();
        ep.scalars = Some(vec![0.0; 2 * 9]);
        let err = EpisodeScorer::new().score(&ep, &ScoreOptions::default()).unwrap_err();
        assert!(matches!(err, ScoreError::TooManyScalars { count: 9 }), "{err}");
    }
}
