//! The per-query STAC computation over preallocated buffers.

use super::geometry::{ChunkBatch, OverlapGeometry, Side};
use super::kernels::{self, SAFE_EXPONENT};
use super::median::{PairMedian, radix_sort_bits};
use super::settings::{BandwidthRule, GammaRule, StacSettings};
use super::spectral::{LanczosBuffers, SymmetricOperator, lambda_max};

/// The three STAC distances of one pair of consecutive queries, with the kernel scales used.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct StacDistances {
    /// Biased MMD^2 (V-statistic, diagonals included, no square root).
    pub mmd: f64,
    /// `mean_{y in curr} [log p(y) - log q(y)]`.
    pub kl_forward: f64,
    /// `mean_{x in prev} [log q(x) - log p(x)]`.
    pub kl_reverse: f64,
    /// The MMD kernel scale used.
    pub gamma: f64,
    /// The KDE bandwidth used.
    pub bandwidth: f64,
}

/// Why a pair of batches could not be compared.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StacError {
    /// More samples than the workspace was sized for.
    #[error("{side} batch has {got} samples, more than this workspace's maximum of {max}")]
    TooManySamples { side: Side, got: usize, max: usize },
    /// A batch with no samples.
    #[error("{side} batch has no samples")]
    Empty { side: Side },
    /// Chunks of another shape than the workspace's geometry.
    #[error("{side} batch has chunks of {got} floats, expected h x |A| = {expected}")]
    ChunkLen { side: Side, got: usize, expected: usize },
    /// A sub-sampling index outside the batch.
    #[error("{side} batch: sample index {index} is out of range for {batch} samples")]
    RowOutOfRange { side: Side, index: usize, batch: usize },
    /// NaN, infinity, or a magnitude whose square overflows float32.
    #[error(
        "{side} batch: value {value} at sample {sample}, step {step}, dim {dim} is not finite or exceeds 1e15 in magnitude"
    )]
    NonFinite { side: Side, sample: usize, step: usize, dim: usize, value: f32 },
    /// [`StacWorkspace::distances_from_prepared`] with no batch prepared by
    /// [`StacWorkspace::prepare_next`] since the last query was scored.
    #[error("no previous batch is prepared: call prepare_next with it first")]
    NotPrepared,
}

/// Largest magnitude accepted: squared distances of such values still fit in float32.
const MAX_MAGNITUDE: f32 = 1e15;

/// Every buffer one STAC evaluation needs, allocated once for a geometry and a maximum
/// batch size, then reused: [`StacWorkspace::distances`] allocates nothing.
///
/// A query's work is split in two. What depends on the previous batch alone (its tail packed
/// and centred on its own mean, the tail-tail squared distances `Dxx`, their nonzero values
/// sorted for the median, the tail's self-kernel sums when neither kernel scale depends on the
/// data) is the *prepared tail*; the rest needs the current batch. [`StacWorkspace::distances`]
/// does both in turn; a caller with idle time between queries (the daemon, after answering
/// query `t`) calls [`StacWorkspace::prepare_next`] with batch `t` then, and
/// [`StacWorkspace::distances_from_prepared`] with batch `t + 1` when it comes. Both run the
/// same code in the same order, so the distances are bit-identical.
#[derive(Debug, Clone)]
pub struct StacWorkspace {
    geometry: OverlapGeometry,
    max_batch: usize,
    /// Row stride of `sq_dist`: `2 * max_batch`, so the tail's rows stay put whatever `b2` is.
    ld: usize,
    /// The gathered overlaps as they are: rows `0..b1` prev, `b1..n` curr, `D` floats each.
    raw: Vec<f32>,
    /// Prev rows centred on prev's mean, then curr rows centred on curr's mean.
    z: Vec<f32>,
    /// Curr rows centred on prev's mean (the rows of `Dxy`'s columns).
    z_cross: Vec<f32>,
    /// The pooled pack centred on the pooled mean, for the covariance operators (`D <= n`).
    z_pooled: Vec<f32>,
    /// Per-side sums and means, the pooled mean, and each side's mean minus the pooled one.
    sum_prev: Vec<f64>,
    sum_curr: Vec<f64>,
    mean_prev: Vec<f64>,
    mean_curr: Vec<f64>,
    mean: Vec<f64>,
    shift_prev: Vec<f64>,
    shift_curr: Vec<f64>,
    /// `n x ld`: the squared distances, upper blocks only.
    sq_dist: Vec<f32>,
    /// `D x D` pooled covariance when `D <= n` (the cheaper Lanczos operator).
    cov: Vec<f64>,
    /// The tail's scatter about its own mean, `sum (x - m_prev)(x - m_prev)^T` (upper
    /// triangle), when `tail.scatter` says so.
    scatter_prev: Vec<f64>,
    /// The packs in column blocks for the covariance kernel (see `kernels::pack_column_blocks`).
    zc: Vec<f32>,
    /// Squared norms of the rows of `z` (each centred on its side's mean).
    norms: Vec<f32>,
    /// Squared norms of the rows of `z_cross`.
    norms_cross: Vec<f32>,
    /// Squared norms about the pooled mean (the Gram operator).
    norms_pooled: Vec<f32>,
    row_min: Vec<f32>,
    col_min: Vec<f32>,
    /// `1 + sum_j 2^(s d_ij)` over each point's own side (its own-KDE sum; `s` the KDE base-2 scale).
    own: Vec<f64>,
    /// Scratch of `n` floats for the covariance operator.
    zv: Vec<f64>,
    cross_row: Vec<f64>,
    cross_col: Vec<f64>,
    /// Panel-major transposes (see `kernels::panel_index`) of the prev rows of `z`, of
    /// `z_cross` and of the curr rows of `z`, each over its own sample indices.
    zt_prev: Vec<f32>,
    zt_cross: Vec<f32>,
    zt_curr: Vec<f32>,
    /// The bits of the tail's nonzero `Dxx` values, ascending (a prepared tail, median rule),
    /// and the radix sort's scratch.
    dxx_sorted: Vec<u32>,
    sort_scratch: Vec<u32>,
    median: PairMedian,
    lanczos: LanczosBuffers,
    /// Per row-block column sums of the kernel passes: each block sums its own rows, and blocks
    /// are added in block order, so results do not depend on threads.
    block_cols: Vec<f32>,
    /// Per row `(sum 2^(a d), sum 2^(s d))` of the kernel passes.
    row_sums: Vec<[f64; 2]>,
    /// What the prev rows of the buffers hold, if anything.
    tail: Option<Tail>,
    /// Whether `tail` was set by [`StacWorkspace::prepare_next`].
    prepared: bool,
    /// Whether [`StacWorkspace::prepare_next`] sorts `Dxx` for the median rule.
    presort_median: bool,
    /// Whether to split a query over the current rayon pool (see [`StacWorkspace::set_parallel`]).
    parallel: bool,
    /// See [`StacWorkspace::set_min_parallel_work`].
    min_parallel_work: usize,
}

/// The previous batch as the buffers hold it.
#[derive(Debug, Clone, Copy)]
struct Tail {
    /// Its samples.
    b1: usize,
    /// The base-2 `(a, s)` kernel scales `own[..b1]` and `within` were summed at, if they were.
    scales: Option<(f32, f32)>,
    /// `b1 + 2 sum_{i<j} 2^(a d_ij)` over the tail.
    within: f64,
    /// Whether `scatter_prev` holds the tail's scatter.
    scatter: bool,
    /// How many of the tail's pairs are in `dxx_sorted` (nonzero), if they were sorted.
    sorted: Option<usize>,
}

/// Rows per task of the squared-distance pass.
const DIST_ROWS: usize = 12;
/// Rows per block of the kernel-sum passes; fixed, so the reduction order is too.
const SUM_ROWS: usize = 16;
/// Pooled samples below which a query runs on the calling thread (the split costs more).
const PARALLEL_MIN_POINTS: usize = 128;
/// Default [`StacWorkspace::set_min_parallel_work`]: `n^2 D` (pooled samples squared times the
/// dimension) below which a query runs on the calling thread even in a pool of several. Measured
/// (docs/latency.md, "Two cores at 10 Hz"): below it a second thread saves little or nothing even
/// back to back (pusht, n^2 D = 4.2 M; push_chair, 18.9 M) and at 10 Hz its wake-ups cost more
/// than that; from B = 256, D = 128 (33.6 M) up it saves 10 to 25% back to back.
pub const DEFAULT_MIN_PARALLEL_WORK: usize = 1 << 25;

/// Whether a query of `pooled` samples (both batches) of dimension `dim` is split over a pool of
/// several threads under `min_parallel_work` ([`StacWorkspace::set_min_parallel_work`]).
pub fn splits_over_threads(pooled: usize, dim: usize, min_parallel_work: usize) -> bool {
    pooled >= PARALLEL_MIN_POINTS && pooled.saturating_mul(pooled).saturating_mul(dim) >= min_parallel_work
}

/// Runs `f(index, chunk)` over `data.chunks_mut(size)`, on the current rayon pool if `parallel`.
fn for_chunks<T: Send>(parallel: bool, data: &mut [T], size: usize, f: impl Fn(usize, &mut [T]) + Sync + Send) {
    use rayon::prelude::*;
    if parallel {
        data.par_chunks_mut(size).enumerate().for_each(|(i, c)| f(i, c));
    } else {
        data.chunks_mut(size).enumerate().for_each(|(i, c)| f(i, c));
    }
}

/// [`for_chunks`] over two buffers chunked side by side.
#[allow(clippy::type_complexity)]
fn for_chunks2<A: Send, B: Send>(
    parallel: bool,
    a: &mut [A],
    size_a: usize,
    b: &mut [B],
    size_b: usize,
    f: impl Fn(usize, &mut [A], &mut [B]) + Sync + Send,
) {
    use rayon::prelude::*;
    if parallel {
        a.par_chunks_mut(size_a).zip(b.par_chunks_mut(size_b)).enumerate().for_each(|(i, (x, y))| f(i, x, y));
    } else {
        a.chunks_mut(size_a).zip(b.chunks_mut(size_b)).enumerate().for_each(|(i, (x, y))| f(i, x, y));
    }
}

#[derive(Clone, Copy)]
enum Rows<'r> {
    All(usize),
    Some(&'r [usize]),
}

impl Rows<'_> {
    fn len(&self) -> usize {
        match self {
            Rows::All(n) => *n,
            Rows::Some(r) => r.len(),
        }
    }
    fn get(&self, i: usize) -> usize {
        match self {
            Rows::All(_) => i,
            Rows::Some(r) => r[i],
        }
    }
}

/// The kernel scales `(gamma, bandwidth)` when neither depends on the data.
fn fixed_scales(settings: &StacSettings, d: usize) -> Option<(f64, f64)> {
    let gamma = match settings.mmd_gamma {
        GammaRule::InverseDim => 1.0 / d as f64,
        GammaRule::Fixed(v) => v,
        GammaRule::Median | GammaRule::MaxEig => return None,
    };
    match settings.kde_bandwidth {
        BandwidthRule::Fixed(bw) => Some((gamma, bw)),
        BandwidthRule::MaxEig => None,
    }
}

/// The base-2 scales `(a, s)` of the kernels `exp(-gamma d) = 2^(a d)` (MMD) and
/// `exp(-d / (2 bw^2)) = 2^(s d)` (KDE) (see `kernels::log2_scale`), if the scales are usable.
fn kernel_scales(gamma: f64, bandwidth: f64) -> Option<(f32, f32)> {
    (gamma.is_finite() && bandwidth > 0.0)
        .then(|| (kernels::log2_scale(gamma), kernels::log2_scale(0.5 / (bandwidth * bandwidth))))
}

/// Which operator [`StacWorkspace::pooled_lambda_max`] takes `lambda_max` of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LambdaOperator {
    /// The `n x n` Gram read off the squared distances (`2 D > n`).
    Gram,
    /// The covariance applied as `Z^T (Z v)` from the pooled pack.
    OfPack,
    /// The `D x D` covariance, formed.
    Dense,
}

/// The cheapest `lambda_max` operator for `n` pooled samples of dimension `d` (costs per query,
/// with `S` Lanczos steps: `S n^2` for the Gram, `2 S n D` for the pack, `n D^2 / 2 + S D^2`
/// for the formed covariance).
fn lambda_operator(d: usize, n: usize) -> LambdaOperator {
    if 2 * d > n {
        LambdaOperator::Gram
    } else if d * (n / 2 + TYPICAL_LANCZOS_STEPS) >= 2 * TYPICAL_LANCZOS_STEPS * n {
        LambdaOperator::OfPack
    } else {
        LambdaOperator::Dense
    }
}

/// The upper block triangle of `Z^T Z` (`d x d`, see `kernels::covariance_rows`) of the `m`
/// row-major rows `z` into `out`, through the column-block pack `zc`.
fn scatter_into(parallel: bool, z: &[f32], m: usize, d: usize, zc: &mut [f32], out: &mut [f64]) {
    let zc = &mut zc[..d.div_ceil(kernels::COV_COLS) * kernels::COV_COLS * m];
    kernels::pack_column_blocks(&z[..m * d], m, d, zc);
    let zc = &*zc;
    for_chunks(parallel, &mut out[..d * d], kernels::COV_ROWS * d, |task, rows| {
        kernels::covariance_rows(zc, m, d, task * kernels::COV_ROWS, rows);
    });
}

/// Coordinates per block of the panel transpose in [`centre_rows`] when a panel is too big
/// for L1: a block of the destination (`TRANSPOSE_COORDS x TILE_COLS` floats) stays there.
const TRANSPOSE_COORDS: usize = 16;
/// Largest `D` whose panel (`D x TILE_COLS` floats, 32 KiB) [`centre_rows`] writes row by row.
const FUSED_TRANSPOSE_MAX_D: usize = 256;

/// `dst = src - mean` row by row (in float64, rounded once), each row's squared norm, and the
/// centred rows again in panel-major order (see `kernels::panel_index`; the last panel's
/// padding samples zero). Up to [`FUSED_TRANSPOSE_MAX_D`] in one pass: each row is written down
/// its panel column while it is in L1 (the panel stays there too). Above it a row's stores
/// would land on `D` cache lines of a panel that no longer fits L1 (a tenth of a query at
/// D = 800), so a panel's rows are centred first, then transposed in blocks of
/// [`TRANSPOSE_COORDS`] coordinates, each block's stores within L1.
fn centre_rows(src: &[f32], mean: &[f64], d: usize, dst: &mut [f32], norms: &mut [f32], panels: &mut [f32]) {
    let panel = kernels::TILE_COLS;
    let m = norms.len();
    let (src, dst) = (&src[..m * d], &mut dst[..m * d]);
    let fused = d <= FUSED_TRANSPOSE_MAX_D;
    for (p, out) in panels.chunks_exact_mut(d * panel).take(m.div_ceil(panel)).enumerate() {
        let first = p * panel;
        let samples = panel.min(m - first);
        if samples < panel {
            for o in out.chunks_exact_mut(panel) {
                o[samples..].fill(0.0);
            }
        }
        let rows = src[first * d..(first + samples) * d].chunks_exact(d);
        let targets = &mut dst[first * d..(first + samples) * d];
        for (l, ((s, t), norm)) in
            rows.zip(targets.chunks_exact_mut(d)).zip(&mut norms[first..first + samples]).enumerate()
        {
            t.copy_from_slice(s);
            kernels::centre(t, mean);
            *norm = kernels::dot_f32(t, t) as f32;
            if fused {
                for (o, &v) in out.chunks_exact_mut(panel).zip(t.iter()) {
                    o[l] = v;
                }
            }
        }
        if !fused {
            for c0 in (0..d).step_by(TRANSPOSE_COORDS) {
                let block = &mut out[c0 * panel..(c0 + TRANSPOSE_COORDS).min(d) * panel];
                for (l, row) in targets.chunks_exact(d).enumerate() {
                    for (o, &v) in block.chunks_exact_mut(panel).zip(&row[c0..]) {
                        o[l] = v;
                    }
                }
            }
        }
    }
}

impl StacWorkspace {
    /// Buffers for batches of up to `max_batch` samples of `geometry`'s chunks.
    pub fn new(geometry: OverlapGeometry, max_batch: usize) -> Self {
        let d = geometry.dim();
        let n = 2 * max_batch;
        // The Gram operator (dimension n, taken while 2 D > n) or a covariance one (D <= n / 2).
        let lanczos_dim = n.min(2 * d);
        let panels = max_batch.div_ceil(kernels::TILE_COLS) * kernels::TILE_COLS * d;
        let side_blocks = max_batch.div_ceil(SUM_ROWS) * max_batch;
        Self {
            ld: n,
            raw: vec![0.0; n * d],
            z: vec![0.0; n * d],
            z_cross: vec![0.0; max_batch * d],
            z_pooled: vec![0.0; if d <= n { n * d } else { 0 }],
            sum_prev: vec![0.0; d],
            sum_curr: vec![0.0; d],
            mean_prev: vec![0.0; d],
            mean_curr: vec![0.0; d],
            mean: vec![0.0; d],
            shift_prev: vec![0.0; d],
            shift_curr: vec![0.0; d],
            sq_dist: vec![0.0; n * n],
            cov: vec![0.0; if d <= n { d * d } else { 0 }],
            scatter_prev: vec![0.0; if d <= n { d * d } else { 0 }],
            zc: vec![0.0; if d <= n { d.div_ceil(kernels::COV_COLS) * kernels::COV_COLS * n } else { 0 }],
            norms: vec![0.0; n],
            norms_cross: vec![0.0; max_batch],
            norms_pooled: vec![0.0; n],
            row_min: vec![0.0; max_batch],
            col_min: vec![0.0; max_batch],
            own: vec![0.0; n],
            zv: vec![0.0; n],
            cross_row: vec![0.0; max_batch],
            cross_col: vec![0.0; max_batch],
            zt_prev: vec![0.0; panels],
            zt_cross: vec![0.0; panels],
            zt_curr: vec![0.0; panels],
            dxx_sorted: vec![0; max_batch * max_batch.saturating_sub(1) / 2],
            sort_scratch: vec![0; max_batch * max_batch.saturating_sub(1) / 2],
            median: PairMedian::new(n),
            lanczos: LanczosBuffers::new(lanczos_dim),
            block_cols: vec![0.0; side_blocks],
            row_sums: vec![[0.0; 2]; n],
            tail: None,
            prepared: false,
            presort_median: true,
            parallel: true,
            min_parallel_work: DEFAULT_MIN_PARALLEL_WORK,
            geometry,
            max_batch,
        }
    }

    /// The geometry this workspace was built for.
    pub fn geometry(&self) -> &OverlapGeometry {
        &self.geometry
    }

    /// The largest batch it accepts.
    pub fn max_batch(&self) -> usize {
        self.max_batch
    }

    /// Whether a query's work is split over the current rayon pool (default: yes). The global
    /// pool serves calls made outside any pool (`RAYON_NUM_THREADS` sets its size); the daemon
    /// calls from inside its own pool's `install`, or turns this off for one thread, so no pool
    /// is touched. Results are bit-identical either way and for any number of threads: the work
    /// is cut into fixed blocks whose partial sums are added in block order.
    pub fn set_parallel(&mut self, parallel: bool) {
        self.parallel = parallel;
    }

    /// The least work (`n^2 D`, `n` the pooled samples) a query must have for
    /// [`StacWorkspace::set_parallel`] to split it ([`DEFAULT_MIN_PARALLEL_WORK`]; 0 splits
    /// every query of at least 128 pooled samples). The bits are the same either way.
    pub fn set_min_parallel_work(&mut self, work: usize) {
        self.min_parallel_work = work;
    }

    /// Whether this query's work would be split (see [`StacWorkspace::set_parallel`]).
    fn split(&self, n: usize) -> bool {
        self.parallel
            && splits_over_threads(n, self.geometry.dim(), self.min_parallel_work)
            && rayon::current_num_threads() > 1
    }

    /// The three distances between all samples of `prev` (its tail) and `curr` (its head).
    /// Replaces any prepared tail (see [`StacWorkspace::prepare_next`]).
    pub fn distances(
        &mut self,
        prev: ChunkBatch<'_>,
        curr: ChunkBatch<'_>,
        settings: &StacSettings,
    ) -> Result<StacDistances, StacError> {
        self.prepared = false;
        self.check(Side::Prev, prev, Rows::All(prev.batch()))?;
        self.check(Side::Curr, curr, Rows::All(curr.batch()))?;
        self.load_tail(prev, Rows::All(prev.batch()), settings, false)?;
        self.score(curr, Rows::All(curr.batch()), settings)
    }

    /// The three distances between the chosen samples of each batch (sub-sampling).
    /// Replaces any prepared tail (see [`StacWorkspace::prepare_next`]).
    pub fn distances_of_rows(
        &mut self,
        prev: ChunkBatch<'_>,
        prev_rows: &[usize],
        curr: ChunkBatch<'_>,
        curr_rows: &[usize],
        settings: &StacSettings,
    ) -> Result<StacDistances, StacError> {
        self.prepared = false;
        for (side, batch, rows) in [(Side::Prev, prev, prev_rows), (Side::Curr, curr, curr_rows)] {
            if let Some(&index) = rows.iter().find(|&&r| r >= batch.batch()) {
                return Err(StacError::RowOutOfRange { side, index, batch: batch.batch() });
            }
        }
        self.check(Side::Prev, prev, Rows::Some(prev_rows))?;
        self.check(Side::Curr, curr, Rows::Some(curr_rows))?;
        self.load_tail(prev, Rows::Some(prev_rows), settings, false)?;
        self.score(curr, Rows::Some(curr_rows), settings)
    }

    /// Does now, with `batch` (all its samples) as the previous batch of the next query, the
    /// work that needs no other batch: packs its tail, forms `Dxx`, sorts its nonzero values
    /// when `settings` take the median rule, forms its scatter about its own mean when they
    /// take `max_eig` at a dimension where the covariance is formed, and sums its self-kernels
    /// when neither kernel scale depends on the data. Call it when the verdict of `batch`'s own
    /// query is out, then [`StacWorkspace::distances_from_prepared`] with the next batch: the
    /// distances are bit-identical to `distances(batch, next, settings)`. Allocates nothing.
    pub fn prepare_next(&mut self, batch: ChunkBatch<'_>, settings: &StacSettings) -> Result<(), StacError> {
        self.prepared = false;
        self.check(Side::Prev, batch, Rows::All(batch.batch()))?;
        let sort = self.presort_median && matches!(settings.mmd_gamma, GammaRule::Median);
        self.load_tail(batch, Rows::All(batch.batch()), settings, sort)?;
        self.prepared = true;
        Ok(())
    }

    /// Whether [`StacWorkspace::prepare_next`] radix-sorts the tail's `Dxx` values for the
    /// median rule (default: yes). Sorting moves the tail's share of the median's counting off
    /// the critical path but costs more than it saves there (a few hundred microseconds of idle
    /// time per query at B = 256): turn it off where total CPU matters more than the critical
    /// path (many policies on one daemon). The distances are the same bits either way (the
    /// median is an exact order statistic).
    pub fn set_presort_median(&mut self, presort: bool) {
        self.presort_median = presort;
    }

    /// Whether a batch is prepared (see [`StacWorkspace::prepare_next`]).
    pub fn is_prepared(&self) -> bool {
        self.prepared
    }

    /// The three distances between the batch last given to [`StacWorkspace::prepare_next`] and
    /// `curr`, computing only the terms that need `curr` (`Dxy`, `Dyy`, the kernel scales when
    /// they depend on the data, the sums). Settings other than the ones it was prepared with
    /// are fine (what depends on them is recomputed).
    ///
    /// The preparation is used up (also on error): the next query's previous batch is `curr`,
    /// which wants its own [`StacWorkspace::prepare_next`]; until then [`StacWorkspace::is_prepared`]
    /// is false and this returns `NotPrepared`, so a stale tail is never scored against (a
    /// caller that did not prepare falls back to [`StacWorkspace::distances`]).
    pub fn distances_from_prepared(
        &mut self,
        curr: ChunkBatch<'_>,
        settings: &StacSettings,
    ) -> Result<StacDistances, StacError> {
        if !std::mem::replace(&mut self.prepared, false) {
            return Err(StacError::NotPrepared);
        }
        self.check(Side::Curr, curr, Rows::All(curr.batch()))?;
        self.score(curr, Rows::All(curr.batch()), settings)
    }

    /// The shape checks of one side.
    fn check(&self, side: Side, batch: ChunkBatch<'_>, rows: Rows<'_>) -> Result<(), StacError> {
        let expected = self.geometry.chunk_len();
        let got = batch.data().len() / batch.batch();
        if got != expected {
            return Err(StacError::ChunkLen { side, got, expected });
        }
        if rows.len() == 0 {
            return Err(StacError::Empty { side });
        }
        if rows.len() > self.max_batch {
            return Err(StacError::TooManySamples { side, got: rows.len(), max: self.max_batch });
        }
        Ok(())
    }

    /// Gathers one side's overlaps into `raw` from row `row0` on, checking every value.
    fn gather(&mut self, side: Side, batch: ChunkBatch<'_>, rows: Rows<'_>, row0: usize) -> Result<(), StacError> {
        let g = &self.geometry;
        let (steps, a, kept) = (g.overlap_steps(), g.action_dim(), g.kept());
        let (kdim, d) = (kept.len(), g.dim());
        let first = if side == Side::Prev { g.exec() } else { 0 };
        let mut ok = true;
        for r in 0..rows.len() {
            let chunk = batch.chunk(rows.get(r));
            let dst = &mut self.raw[(row0 + r) * d..(row0 + r + 1) * d];
            if kdim == a {
                dst.copy_from_slice(&chunk[first * a..(first + steps) * a]);
            } else {
                for t in 0..steps {
                    let src = &chunk[(first + t) * a..(first + t + 1) * a];
                    for (o, &c) in dst[t * kdim..(t + 1) * kdim].iter_mut().zip(kept) {
                        *o = src[c];
                    }
                }
            }
            ok &= kernels::all_within(dst, MAX_MAGNITUDE);
        }
        if ok {
            return Ok(());
        }
        for r in 0..rows.len() {
            let sample = rows.get(r);
            let chunk = batch.chunk(sample);
            for t in 0..steps {
                for &c in kept {
                    let value = chunk[(first + t) * a + c];
                    if value.is_nan() || value.abs() > MAX_MAGNITUDE {
                        return Err(StacError::NonFinite { side, sample, step: first + t, dim: c, value });
                    }
                }
            }
        }
        unreachable!("a bad value was seen while gathering")
    }

    /// Everything that depends on the previous batch alone: its pack centred on its mean, its
    /// panels, `Dxx`, optionally its sorted nonzero `Dxx` values, and its self-kernel sums
    /// when `settings` fix both scales.
    fn load_tail(
        &mut self,
        prev: ChunkBatch<'_>,
        rows: Rows<'_>,
        settings: &StacSettings,
        sort: bool,
    ) -> Result<(), StacError> {
        self.tail = None;
        let b1 = rows.len();
        let (d, ld) = (self.geometry.dim(), self.ld);
        self.gather(Side::Prev, prev, rows, 0)?;
        let sum = &mut self.sum_prev[..d];
        sum.fill(0.0);
        for zi in self.raw[..b1 * d].chunks_exact(d) {
            kernels::accumulate_f64(zi, sum);
        }
        for (m, &s) in self.mean_prev.iter_mut().zip(sum.iter()) {
            *m = s / b1 as f64;
        }
        centre_rows(&self.raw[..b1 * d], &self.mean_prev, d, &mut self.z, &mut self.norms[..b1], &mut self.zt_prev);

        // Dxx's upper triangle, DIST_ROWS rows per task. Tiles start on panels, so a row's
        // first tile may reach left of the diagonal into the lower triangle, which nothing reads.
        let parallel = self.split(2 * b1);
        let (z, zt, norms) = (&self.z[..b1 * d], &self.zt_prev[..], &self.norms[..b1]);
        let panel_start = |j: usize| j / kernels::TILE_COLS * kernels::TILE_COLS;
        for_chunks(parallel, &mut self.sq_dist[..b1 * ld], DIST_ROWS * ld, |task, g| {
            let first = task * DIST_ROWS;
            let count = g.len() / ld;
            let j0 = panel_start(first + 1);
            if first + 1 < b1 {
                kernels::sq_dist_block(z, d, first, count, norms, zt, j0, b1, norms, &mut g[j0..], ld);
            }
            for r in 0..count {
                g[r * ld + first + r] = 0.0;
            }
        });

        let sorted = sort.then(|| {
            let g = &self.sq_dist;
            let mut count = 0;
            for i in 0..b1 {
                for &v in &g[i * ld + i + 1..i * ld + b1] {
                    self.dxx_sorted[count] = v.to_bits();
                    count += usize::from(v != 0.0);
                }
            }
            radix_sort_bits(&mut self.dxx_sorted[..count], &mut self.sort_scratch);
            count
        });
        self.tail = Some(Tail { b1, scales: None, within: 0.0, scatter: false, sorted });
        // The dense covariance operator (chosen as if the next batch has as many samples)
        // starts from the tail's own scatter.
        if settings.needs_max_eig() && lambda_operator(d, 2 * b1) == LambdaOperator::Dense {
            self.tail_scatter();
        }
        if let Some((a, s)) = fixed_scales(settings, d).and_then(|(g, bw)| kernel_scales(g, bw)) {
            self.tail_sums(a, s);
        }
        Ok(())
    }

    /// The tail's self-kernel sums at scales `(a, s)`, remembered in `tail`.
    fn tail_sums(&mut self, a: f32, s: f32) {
        let b1 = self.tail.expect("a tail is loaded").b1;
        let within = self.side_sums(0, b1, a, s);
        let tail = self.tail.as_mut().expect("a tail is loaded");
        tail.scales = Some((a, s));
        tail.within = within;
    }

    /// The tail's scatter about its own mean into `scatter_prev`, remembered in `tail`.
    fn tail_scatter(&mut self) {
        let b1 = self.tail.expect("a tail is loaded").b1;
        let d = self.geometry.dim();
        let parallel = self.split(2 * b1);
        scatter_into(parallel, &self.z[..b1 * d], b1, d, &mut self.zc, &mut self.scatter_prev);
        self.tail.as_mut().expect("a tail is loaded").scatter = true;
    }

    /// Scores `curr` against the loaded tail.
    fn score(
        &mut self,
        curr: ChunkBatch<'_>,
        rows: Rows<'_>,
        settings: &StacSettings,
    ) -> Result<StacDistances, StacError> {
        let b1 = self.tail.expect("a tail is loaded").b1;
        let b2 = rows.len();
        let n = b1 + b2;
        let d = self.geometry.dim();

        self.gather(Side::Curr, curr, rows, b1)?;
        let sum = &mut self.sum_curr[..d];
        sum.fill(0.0);
        for zi in self.raw[b1 * d..n * d].chunks_exact(d) {
            kernels::accumulate_f64(zi, sum);
        }
        let sums = self.sum_prev.iter().zip(&self.sum_curr);
        for ((mc, m), (&sp, &sc)) in self.mean_curr.iter_mut().zip(self.mean.iter_mut()).zip(sums) {
            *mc = sc / b2 as f64;
            *m = (sp + sc) / n as f64;
        }
        let raw_curr = &self.raw[b1 * d..n * d];
        let (z_curr, norms_curr) = (&mut self.z[b1 * d..n * d], &mut self.norms[b1..n]);
        centre_rows(raw_curr, &self.mean_curr, d, z_curr, norms_curr, &mut self.zt_curr);
        centre_rows(raw_curr, &self.mean_prev, d, &mut self.z_cross, &mut self.norms_cross[..b2], &mut self.zt_cross);
        self.squared_distances(b1, b2);
        let lambda = if settings.needs_max_eig() { self.pooled_lambda_max(b1, b2) } else { f64::NAN };

        let gamma = match settings.mmd_gamma {
            GammaRule::InverseDim => 1.0 / d as f64,
            GammaRule::Fixed(v) => v,
            GammaRule::MaxEig => 1.0 / lambda,
            GammaRule::Median => match self.median_pooled_distance(b1, b2) {
                Some(m) => 1.0 / (2.0 * m),
                None => f64::INFINITY,
            },
        };
        let bandwidth = match settings.kde_bandwidth {
            BandwidthRule::Fixed(v) => v,
            BandwidthRule::MaxEig => lambda.sqrt(),
        };
        let Some((a, s)) = kernel_scales(gamma, bandwidth) else {
            // Only when every pooled sample is the same point: then all distances are 0.
            return Ok(StacDistances { mmd: 0.0, kl_forward: 0.0, kl_reverse: 0.0, gamma, bandwidth });
        };
        let (mmd, kl_forward, kl_reverse) = self.kernel_sums(b1, b2, a, s);
        Ok(StacDistances { mmd, kl_forward, kl_reverse, gamma, bandwidth })
    }

    /// `lambda_max` of the pooled covariance (ddof = 1), through the cheapest of three
    /// operators with the same nonzero spectrum: the `D x D` covariance formed by a packed
    /// kernel (small `D`), the covariance applied as `Z^T (Z v)` straight from the pooled pack
    /// (`D <= n / 2`), and the `n x n` Gram read off the squared distances (larger `D`): on
    /// data centred on the pooled mean `G_ij = (|z_i|^2 + |z_j|^2 - d_ij) / 2`. Costs per
    /// query, with `S` Lanczos steps: `n D^2 / 2 + S D^2`, `2 S n D` and `S n^2` multiply-adds
    /// (see [`lambda_operator`]); the formed covariance's tail half, `b1 D^2 / 2`, is done with
    /// the tail (in [`StacWorkspace::prepare_next`] when there is one).
    fn pooled_lambda_max(&mut self, b1: usize, b2: usize) -> f64 {
        let n = b1 + b2;
        let (d, ld) = (self.geometry.dim(), self.ld);
        let scale = 1.0 / (n as f64 - 1.0).max(1.0);
        for (side, shift) in [(&self.mean_prev, &mut self.shift_prev), (&self.mean_curr, &mut self.shift_curr)] {
            for ((s, &m), &pooled) in shift.iter_mut().zip(side.iter()).zip(&self.mean) {
                *s = m - pooled;
            }
        }
        match lambda_operator(d, n) {
            LambdaOperator::Gram => {
                // Each side's norms about the pooled mean, from its rows centred on its own mean.
                for (i, (norm, zi)) in self.norms_pooled[..n].iter_mut().zip(self.z.chunks_exact(d)).enumerate() {
                    let shift = if i < b1 { &self.shift_prev[..d] } else { &self.shift_curr[..d] };
                    *norm = kernels::shifted_sq_norm(zi, shift) as f32;
                }
                let op = GramFromDistances { d: &self.sq_dist, norms: &self.norms_pooled[..n], n, ld, scale };
                lambda_max(&op, &mut self.lanczos)
            }
            LambdaOperator::OfPack => {
                let zp = &mut self.z_pooled[..n * d];
                zp.copy_from_slice(&self.raw[..n * d]);
                for zi in zp.chunks_exact_mut(d) {
                    kernels::centre(zi, &self.mean);
                }
                let op = CovarianceOfPack {
                    z: &self.z_pooled[..n * d],
                    n,
                    d,
                    scale,
                    zv: std::cell::RefCell::new(&mut self.zv[..n]),
                };
                lambda_max(&op, &mut self.lanczos)
            }
            LambdaOperator::Dense => {
                // Scatter about the pooled mean = each side's scatter about its own mean plus
                // `b (m_side - m)(m_side - m)^T`; the tail's own was formed with the tail.
                if !self.tail.expect("a tail is loaded").scatter {
                    self.tail_scatter();
                }
                let parallel = self.split(n);
                scatter_into(parallel, &self.z[b1 * d..n * d], b2, d, &mut self.zc, &mut self.cov);
                let cov = &mut self.cov[..d * d];
                let (sp, dp, dc) = (&self.scatter_prev[..d * d], &self.shift_prev[..d], &self.shift_curr[..d]);
                let (w1, w2) = (b1 as f64, b2 as f64);
                for c1 in 0..d {
                    for c2 in c1..d {
                        let k = c1 * d + c2;
                        let v = (sp[k] + cov[k] + w1 * dp[c1] * dp[c2] + w2 * dc[c1] * dc[c2]) * scale;
                        cov[k] = v;
                        cov[c2 * d + c1] = v;
                    }
                }
                lambda_max(&DenseOperator { m: cov, n: d }, &mut self.lanczos)
            }
        }
    }

    /// The blocks that need the current batch: `Dxy` (prev rows centred on prev's mean against
    /// curr centred on the same mean) and `Dyy`'s upper triangle (curr centred on its own
    /// mean), from register-tiled dot products and the norm expansion (accurate on centred
    /// data), with the row and column minima of `Dxy`. No library SGEMM: it allocates its
    /// packing buffers per call, and at these shapes its overheads dominate.
    fn squared_distances(&mut self, b1: usize, b2: usize) {
        let n = b1 + b2;
        let (d, ld) = (self.geometry.dim(), self.ld);
        let parallel = self.split(n);
        let (z, zt_cross, zt_curr) = (&self.z[..n * d], &self.zt_cross[..], &self.zt_curr[..]);
        let (norms, norms_cross) = (&self.norms[..n], &self.norms_cross[..b2]);
        let (z_curr, norms_curr) = (&z[b1 * d..], &norms[b1..]);
        let panel_start = |j: usize| j / kernels::TILE_COLS * kernels::TILE_COLS;
        // Each task owns DIST_ROWS rows of the matrix; a row's values do not depend on the split.
        for_chunks(parallel, &mut self.sq_dist[..n * ld], DIST_ROWS * ld, |task, g| {
            let first = task * DIST_ROWS;
            let last = first + g.len() / ld;
            let cut = b1.clamp(first, last);
            if first < cut {
                // Dxy: prev rows against every curr sample, into columns b1..n.
                kernels::sq_dist_block(z, d, first, cut - first, norms, zt_cross, 0, b2, norms_cross, &mut g[b1..], ld);
            }
            if cut < last {
                // Dyy past the diagonal, in curr's own indices; tiles start on panels, so a
                // row's first tile may reach into the lower triangle, which nothing reads.
                let (i0, rows) = (cut - b1, last - cut);
                let j0 = panel_start(i0 + 1);
                let local = (cut - first) * ld + b1 + j0;
                if i0 + 1 < b2 {
                    kernels::sq_dist_block(
                        z_curr,
                        d,
                        i0,
                        rows,
                        norms_curr,
                        zt_curr,
                        j0,
                        b2,
                        norms_curr,
                        &mut g[local..],
                        ld,
                    );
                }
                for r in 0..rows {
                    g[(cut - first + r) * ld + cut + r] = 0.0;
                }
            }
        });
        let g = &self.sq_dist[..n * ld];
        let col_min = &mut self.col_min[..b2];
        col_min.fill(f32::INFINITY);
        for i in 0..b1 {
            let row = &g[i * ld + b1..i * ld + n];
            self.row_min[i] = kernels::row_min_and_into(row, col_min);
        }
    }

    /// numpy's median of the pooled nonzero squared pairwise distances (each pair once), the
    /// tail's own pairs from their sorted values when it was prepared.
    fn median_pooled_distance(&mut self, b1: usize, b2: usize) -> Option<f64> {
        let (n, ld) = (b1 + b2, self.ld);
        let g = &self.sq_dist;
        // Row i past the diagonal: Dxx then Dxy for a prev row, Dyy for a curr row.
        let row = |i: usize| &g[i * ld + i + 1..i * ld + n];
        match self.tail.and_then(|t| t.sorted) {
            Some(count) => {
                let zeros = b1 * (b1 - 1) / 2 - count;
                let scan = |i: usize| if i < b1 { &g[i * ld + b1..i * ld + n] } else { row(i) };
                self.median.median(n, row, scan, &self.dxx_sorted[..count], zeros)
            }
            None => self.median.median(n, row, row, &[], 0),
        }
    }

    /// `b + 2 sum_{i<j} 2^(a d_ij)` over the points `r0..r1` of one side (returned), and each
    /// point's `own = 1 + sum_{j != i} 2^(s d_ij)` over the side, in blocks of `SUM_ROWS` rows
    /// from `r0`: each block sums its rows past the diagonal and their column terms, the blocks'
    /// column sums are added in block order.
    fn side_sums(&mut self, r0: usize, r1: usize, a: f32, s: f32) -> f64 {
        let (m, ld) = (r1 - r0, self.ld);
        let parallel = self.split(2 * m);
        let g = &self.sq_dist;
        let blocks = m.div_ceil(SUM_ROWS);
        for_chunks2(
            parallel,
            &mut self.block_cols[..blocks * m],
            m,
            &mut self.row_sums[r0..r1],
            SUM_ROWS,
            |blk, cols, sums| {
                cols.fill(0.0);
                for (r, out) in sums.iter_mut().enumerate() {
                    let li = blk * SUM_ROWS + r;
                    let i = r0 + li;
                    let row = &g[i * ld + i + 1..i * ld + r1];
                    let (ra, rb) = kernels::dual_exp_row(row, a, s, 0.0, &mut cols[li + 1..m]);
                    *out = [ra, rb];
                }
            },
        );
        let mut within = m as f64;
        for (o, &[ra, rb]) in self.own[r0..r1].iter_mut().zip(&self.row_sums[r0..r1]) {
            within += 2.0 * ra;
            *o = 1.0 + rb;
        }
        sum_blocks_into(&self.block_cols[..blocks * m], m, &mut self.own[r0..r1]);
        within
    }

    /// MMD from kernel `2^(a d)`, forward and reverse KL from KDE kernel `2^(s d)` (base-2 scales,
    /// see `kernels::log2_scale`).
    fn kernel_sums(&mut self, b1: usize, b2: usize, a: f32, s: f32) -> (f64, f64, f64) {
        let (n, ld) = (b1 + b2, self.ld);
        let tail = self.tail.expect("a tail is loaded");
        if tail.scales != Some((a, s)) {
            self.tail_sums(a, s);
        }
        let within_prev = self.tail.expect("a tail is loaded").within;
        let within_curr = self.side_sums(b1, n, a, s);

        // Across: prev rows against curr columns, shifted by the row and column minima when
        // some kernel values would underflow.
        let parallel = self.split(n);
        let g = &self.sq_dist[..n * ld];
        let row_min = &self.row_min[..b1];
        let col_min = &self.col_min[..b2];
        let worst_row = row_min.iter().copied().fold(0.0f32, f32::max);
        let worst_col = col_min.iter().copied().fold(0.0f32, f32::max);
        let shifted = !(worst_row * -s < SAFE_EXPONENT && worst_col * -s < SAFE_EXPONENT);
        let blocks = b1.div_ceil(SUM_ROWS);
        for_chunks2(
            parallel,
            &mut self.block_cols[..blocks * b2],
            b2,
            &mut self.row_sums[..b1],
            SUM_ROWS,
            |blk, cols, sums| {
                cols.fill(0.0);
                for (r, out) in sums.iter_mut().enumerate() {
                    let i = blk * SUM_ROWS + r;
                    let row = &g[i * ld + b1..i * ld + n];
                    if shifted {
                        let (ra, rb) = kernels::dual_exp_row_no_cols(row, a, s, row_min[i]);
                        kernels::shifted_exp_into_cols(row, s, col_min, cols);
                        *out = [ra, rb];
                    } else {
                        let (ra, rb) = kernels::dual_exp_row(row, a, s, 0.0, cols);
                        *out = [ra, rb];
                    }
                }
            },
        );
        // The shifts undone at the scale the kernel sums were taken at.
        let s_nat = kernels::natural_scale(s);
        let mut cross = 0.0f64;
        for (i, &[ra, rb]) in self.row_sums[..b1].iter().enumerate() {
            cross += ra;
            self.cross_row[i] = if shifted { rb.ln() - s_nat * row_min[i] as f64 } else { rb.ln() };
        }
        let cross_col = &mut self.cross_col[..b2];
        cross_col.fill(0.0);
        sum_blocks_into(&self.block_cols[..blocks * b2], b2, cross_col);
        for (j, c) in cross_col.iter_mut().enumerate() {
            *c = if shifted { c.ln() - s_nat * col_min[j] as f64 } else { c.ln() };
        }
        let (nb1, nb2) = (b1 as f64, b2 as f64);
        let mmd = within_prev / (nb1 * nb1) + within_curr / (nb2 * nb2) - 2.0 * cross / (nb1 * nb2);
        let (ln1, ln2) = (nb1.ln(), nb2.ln());
        // log p(y) = ln own_y - ln b2, log q(y) = cross_col - ln b1 (the KDE constants cancel).
        let own = &self.own[..n];
        let forward = (0..b2).map(|j| (own[b1 + j].ln() - ln2) - (self.cross_col[j] - ln1)).sum::<f64>() / nb2;
        let reverse = (0..b1).map(|i| (own[i].ln() - ln1) - (self.cross_row[i] - ln2)).sum::<f64>() / nb1;
        (mmd, forward, reverse)
    }
}

/// `out[j] += sum_b blocks[b * w + j]`, the blocks added in order, in float64.
fn sum_blocks_into(blocks: &[f32], w: usize, out: &mut [f64]) {
    for block in blocks.chunks_exact(w) {
        for (o, &v) in out[..w].iter_mut().zip(block) {
            *o += v as f64;
        }
    }
}

/// Lanczos steps assumed when choosing the cheapest `lambda_max` operator.
const TYPICAL_LANCZOS_STEPS: usize = 32;

/// The pooled covariance `scale * Z^T Z` applied as `Z^T (Z v)` from the row-major pack, with
/// `zv` (`n` floats) as scratch.
struct CovarianceOfPack<'a> {
    z: &'a [f32],
    n: usize,
    d: usize,
    scale: f64,
    zv: std::cell::RefCell<&'a mut [f64]>,
}

impl SymmetricOperator for CovarianceOfPack<'_> {
    fn dim(&self) -> usize {
        self.d
    }
    fn apply(&self, v: &[f64], out: &mut [f64]) {
        let (n, d) = (self.n, self.d);
        let mut zv = self.zv.borrow_mut();
        for (i, u) in zv[..n].iter_mut().enumerate() {
            *u = self.scale * kernels::dot_f32_f64(&self.z[i * d..(i + 1) * d], &v[..d]);
        }
        let out = &mut out[..d];
        out.fill(0.0);
        for (i, &u) in zv[..n].iter().enumerate() {
            kernels::axpy_f32_f64(&self.z[i * d..(i + 1) * d], u, out);
        }
    }
}

/// A dense row-major float64 symmetric matrix.
struct DenseOperator<'a> {
    m: &'a [f64],
    n: usize,
}

impl SymmetricOperator for DenseOperator<'_> {
    fn dim(&self) -> usize {
        self.n
    }
    fn apply(&self, v: &[f64], out: &mut [f64]) {
        kernels::matvec_f64(self.m, self.n, v, out);
    }
}

/// The pooled Gram of the packs centred on the pooled mean, `scale * G` with
/// `G_ij = (n_i + n_j - d_ij) / 2`, from the upper triangle of the squared distances (row `i`,
/// at `i * ld`, holds `d_ij` for `j > i`).
struct GramFromDistances<'a> {
    d: &'a [f32],
    norms: &'a [f32],
    n: usize,
    ld: usize,
    scale: f64,
}

impl SymmetricOperator for GramFromDistances<'_> {
    fn dim(&self) -> usize {
        self.n
    }
    fn apply(&self, v: &[f64], out: &mut [f64]) {
        let n = self.n;
        let (v, out) = (&v[..n], &mut out[..n]);
        let sum_v: f64 = v.iter().sum();
        let norms_v: f64 = self.norms.iter().zip(v).map(|(&a, &b)| a as f64 * b).sum();
        // D v from the upper triangle: row i contributes a dot to out_i and an axpy to out_j.
        out.fill(0.0);
        for i in 0..n {
            let row = &self.d[i * self.ld + i + 1..i * self.ld + n];
            let (dot, rest) = (kernels::dot_f32_f64(row, &v[i + 1..]), &mut out[i + 1..]);
            kernels::axpy_f32_f64(row, v[i], rest);
            out[i] += dot;
        }
        for (i, o) in out.iter_mut().enumerate() {
            *o = 0.5 * self.scale * (self.norms[i] as f64 * sum_v + norms_v - *o);
        }
    }
}
