//! The per-query STAC computation over preallocated buffers.

use super::geometry::{ChunkBatch, OverlapGeometry, Side};
use super::kernels::{self, SAFE_EXPONENT};
use super::median::PairMedian;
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
}

/// Largest magnitude accepted: squared distances of such values still fit in float32.
const MAX_MAGNITUDE: f32 = 1e15;

/// Every buffer one STAC evaluation needs, allocated once for a geometry and a maximum
/// batch size, then reused: [`StacWorkspace::distances`] allocates nothing.
#[derive(Debug, Clone)]
pub struct StacWorkspace {
    geometry: OverlapGeometry,
    max_batch: usize,
    /// Packed, centred overlaps: rows `0..b1` prev, `b1..n` curr, `D` floats each.
    z: Vec<f32>,
    mean: Vec<f64>,
    /// `n x n` (row stride n): the squared distances, upper blocks only.
    sq_dist: Vec<f32>,
    /// `D x D` pooled covariance when `D <= n` (the cheaper Lanczos operator).
    cov: Vec<f64>,
    /// The packs in column blocks for the covariance kernel (see `kernels::pack_column_blocks`).
    zc: Vec<f32>,
    norms: Vec<f32>,
    row_min: Vec<f32>,
    col_min: Vec<f32>,
    own: Vec<f64>,
    cross_row: Vec<f64>,
    cross_col: Vec<f64>,
    /// The same packs transposed into panels of `TILE_COLS` samples (see `kernels::panel_index`).
    zt: Vec<f32>,
    median: PairMedian,
    lanczos: LanczosBuffers,
    /// Per row-block column sums of the kernel passes, `ceil(n / SUM_ROWS) x n`: each block sums
    /// its own rows, and blocks are added in block order, so results do not depend on threads.
    block_cols: Vec<f32>,
    /// Per row `(sum exp(-a d), sum exp(-s d))` of the kernel passes.
    row_sums: Vec<[f64; 2]>,
    /// Whether to split a query over the current rayon pool (see [`StacWorkspace::set_parallel`]).
    parallel: bool,
}

/// Rows per task of the squared-distance pass.
const DIST_ROWS: usize = 12;
/// Rows per block of the kernel-sum passes; fixed, so the reduction order is too.
const SUM_ROWS: usize = 16;
/// Pooled samples below which a query runs on the calling thread (the split costs more).
const PARALLEL_MIN_POINTS: usize = 128;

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

impl StacWorkspace {
    /// Buffers for batches of up to `max_batch` samples of `geometry`'s chunks.
    pub fn new(geometry: OverlapGeometry, max_batch: usize) -> Self {
        let d = geometry.dim();
        let n = 2 * max_batch;
        // The Gram operator (dimension n, taken while 2 D > n) or a covariance one (D <= n / 2).
        let lanczos_dim = n.min(2 * d);
        Self {
            z: vec![0.0; n * d],
            mean: vec![0.0; d],
            sq_dist: vec![0.0; n * n],
            cov: vec![0.0; if d <= n { d * d } else { 0 }],
            zc: vec![0.0; if d <= n { d.div_ceil(kernels::COV_COLS) * kernels::COV_COLS * n } else { 0 }],
            norms: vec![0.0; n],
            row_min: vec![0.0; max_batch],
            col_min: vec![0.0; max_batch],
            own: vec![0.0; n],
            cross_row: vec![0.0; max_batch],
            cross_col: vec![0.0; max_batch],
            zt: vec![0.0; n.div_ceil(kernels::TILE_COLS) * kernels::TILE_COLS * d],
            median: PairMedian::new(n),
            lanczos: LanczosBuffers::new(lanczos_dim),
            block_cols: vec![0.0; n.div_ceil(SUM_ROWS) * n],
            row_sums: vec![[0.0; 2]; n],
            parallel: true,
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

    /// Whether this query's work would be split (see [`StacWorkspace::set_parallel`]).
    fn split(&self, n: usize) -> bool {
        self.parallel && n >= PARALLEL_MIN_POINTS && rayon::current_num_threads() > 1
    }

    /// The three distances between all samples of `prev` (its tail) and `curr` (its head).
    pub fn distances(
        &mut self,
        prev: ChunkBatch<'_>,
        curr: ChunkBatch<'_>,
        settings: &StacSettings,
    ) -> Result<StacDistances, StacError> {
        self.compute(prev, Rows::All(prev.batch()), curr, Rows::All(curr.batch()), settings)
    }

    /// The three distances between the chosen samples of each batch (sub-sampling).
    pub fn distances_of_rows(
        &mut self,
        prev: ChunkBatch<'_>,
        prev_rows: &[usize],
        curr: ChunkBatch<'_>,
        curr_rows: &[usize],
        settings: &StacSettings,
    ) -> Result<StacDistances, StacError> {
        for (side, batch, rows) in [(Side::Prev, prev, prev_rows), (Side::Curr, curr, curr_rows)] {
            if let Some(&index) = rows.iter().find(|&&r| r >= batch.batch()) {
                return Err(StacError::RowOutOfRange { side, index, batch: batch.batch() });
            }
        }
        self.compute(prev, Rows::Some(prev_rows), curr, Rows::Some(curr_rows), settings)
    }

    fn compute(
        &mut self,
        prev: ChunkBatch<'_>,
        prev_rows: Rows<'_>,
        curr: ChunkBatch<'_>,
        curr_rows: Rows<'_>,
        settings: &StacSettings,
    ) -> Result<StacDistances, StacError> {
        let expected = self.geometry.chunk_len();
        for (side, batch, rows) in [(Side::Prev, prev, prev_rows), (Side::Curr, curr, curr_rows)] {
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
        }
        let (b1, b2) = (prev_rows.len(), curr_rows.len());
        let d = self.geometry.dim();

        self.pack(prev, prev_rows, curr, curr_rows)?;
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
        if !(gamma.is_finite() && bandwidth > 0.0) {
            // Only when every pooled sample is the same point: then all distances are 0.
            return Ok(StacDistances { mmd: 0.0, kl_forward: 0.0, kl_reverse: 0.0, gamma, bandwidth });
        }
        let (mmd, kl_forward, kl_reverse) =
            self.kernel_sums(b1, b2, gamma as f32, (0.5 / (bandwidth * bandwidth)) as f32);
        Ok(StacDistances { mmd, kl_forward, kl_reverse, gamma, bandwidth })
    }

    /// Packs both overlaps into `z` (`n x D`) and its panel-major transpose `zt`, centred
    /// by their pooled mean, and checks every value.
    fn pack(
        &mut self,
        prev: ChunkBatch<'_>,
        prev_rows: Rows<'_>,
        curr: ChunkBatch<'_>,
        curr_rows: Rows<'_>,
    ) -> Result<(), StacError> {
        let g = &self.geometry;
        let (steps, a, kept) = (g.overlap_steps(), g.action_dim(), g.kept());
        let (kdim, d) = (kept.len(), g.dim());
        let sides = [(Side::Prev, prev, prev_rows, g.exec()), (Side::Curr, curr, curr_rows, 0)];
        // Gather each overlap into its row of z (one copy when every dim is kept), then the
        // pooled mean and the centring in vectorised passes over the rows.
        let mut row = 0;
        let mut ok = true;
        for &(_, batch, rows, first) in &sides {
            for r in 0..rows.len() {
                let chunk = batch.chunk(rows.get(r));
                let dst = &mut self.z[row * d..(row + 1) * d];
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
                row += 1;
            }
        }
        let n = row;
        let mean = &mut self.mean[..d];
        mean.fill(0.0);
        for zi in self.z[..n * d].chunks_exact(d) {
            kernels::accumulate_f64(zi, mean);
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        for zi in self.z[..n * d].chunks_exact_mut(d) {
            kernels::centre(zi, mean);
        }
        // The panel-major transpose, panel by panel: contiguous writes, reads down the rows.
        let panel = kernels::TILE_COLS;
        for p in 0..n.div_ceil(panel) {
            let out = &mut self.zt[p * d * panel..(p + 1) * d * panel];
            let samples = panel.min(n - p * panel);
            for c in 0..d {
                let o = &mut out[c * panel..(c + 1) * panel];
                for (l, v) in o[..samples].iter_mut().enumerate() {
                    *v = self.z[(p * panel + l) * d + c];
                }
                // The last panel's padding samples read as zeros.
                o[samples..].fill(0.0);
            }
        }
        if ok {
            return Ok(());
        }
        for &(side, batch, rows, first) in &sides {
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
        }
        unreachable!("a bad value was seen while packing")
    }

    /// `lambda_max` of the pooled covariance (ddof = 1), through the cheapest of three
    /// operators with the same nonzero spectrum: the `D x D` covariance formed by a packed
    /// kernel (small `D`), the covariance applied as `Z^T (Z v)` straight from the pack
    /// (`D <= n / 2`), and the `n x n` Gram read off the squared distances (larger `D`): on
    /// centred data `G_ij = (|z_i|^2 + |z_j|^2 - d_ij) / 2`. Costs per query, with `S` Lanczos
    /// steps: `n D^2 / 2 + S D^2`, `2 S n D` and `S n^2` multiply-adds.
    fn pooled_lambda_max(&mut self, b1: usize, b2: usize) -> f64 {
        let n = b1 + b2;
        let d = self.geometry.dim();
        let scale = 1.0 / (n as f64 - 1.0).max(1.0);
        if 2 * d > n {
            let op = GramFromDistances { d: &self.sq_dist[..n * n], norms: &self.norms[..n], n, scale };
            return lambda_max(&op, &mut self.lanczos);
        }
        if d * (n / 2 + TYPICAL_LANCZOS_STEPS) >= 2 * TYPICAL_LANCZOS_STEPS * n {
            let op =
                CovarianceOfPack { z: &self.z[..n * d], n, d, scale, zv: std::cell::RefCell::new(&mut self.own[..n]) };
            return lambda_max(&op, &mut self.lanczos);
        }
        {
            let parallel = self.split(n);
            let cov = &mut self.cov[..d * d];
            let zc = &mut self.zc[..d.div_ceil(kernels::COV_COLS) * kernels::COV_COLS * n];
            kernels::pack_column_blocks(&self.z[..n * d], n, d, zc);
            let zc = &*zc;
            for_chunks(parallel, cov, kernels::COV_ROWS * d, |task, rows| {
                kernels::covariance_rows(zc, n, d, task * kernels::COV_ROWS, rows);
            });
            for c1 in 0..d {
                for c2 in c1..d {
                    let v = cov[c1 * d + c2] * scale;
                    cov[c1 * d + c2] = v;
                    cov[c2 * d + c1] = v;
                }
            }
            lambda_max(&DenseOperator { m: cov, n: d }, &mut self.lanczos)
        }
    }

    /// The squared-distance blocks `Dxx`, `Dyy` (upper triangles) and `Dxy` of `sq_dist`, from
    /// register-tiled dot products of the packs and the norm expansion (accurate on centred
    /// data), with the row and column minima of `Dxy`. No library SGEMM: it allocates its
    /// packing buffers per call, and at these shapes its overheads dominate.
    fn squared_distances(&mut self, b1: usize, b2: usize) {
        let n = b1 + b2;
        let d = self.geometry.dim();
        let parallel = self.split(n);
        let (z, zt) = (&self.z[..n * d], &self.zt[..]);
        for i in 0..n {
            self.norms[i] = kernels::dot_f32(&z[i * d..(i + 1) * d], &z[i * d..(i + 1) * d]) as f32;
        }
        let norms = &self.norms[..n];
        let panel_start = |j: usize| j / kernels::TILE_COLS * kernels::TILE_COLS;
        // Each task owns DIST_ROWS rows of the matrix; a row's values do not depend on the split.
        for_chunks(parallel, &mut self.sq_dist[..n * n], DIST_ROWS * n, |task, g| {
            let first = task * DIST_ROWS;
            let last = first + g.len() / n;
            // Sub-ranges that stay on one side of b1.
            let cut = b1.clamp(first, last);
            for (start, end) in [(first, cut), (cut, last)] {
                if start == end {
                    continue;
                }
                let local = |i: usize| (i - first) * n;
                if start < b1 {
                    // Dxy first: its first tile may start left of b1, in Dxx's columns, next.
                    let j0 = panel_start(b1);
                    kernels::sq_dist_block(z, d, start, end - start, zt, j0, n, norms, &mut g[local(start) + j0..], n);
                }
                let block_end = if start < b1 { b1 } else { n };
                // Tiles start on panels, so the first tile may reach left of the diagonal
                // into the lower triangle, which nothing reads.
                let j0 = panel_start(start + 1);
                if start + 1 < block_end {
                    kernels::sq_dist_block(
                        z,
                        d,
                        start,
                        end - start,
                        zt,
                        j0,
                        block_end,
                        norms,
                        &mut g[local(start) + j0..],
                        n,
                    );
                }
                for i in start..end {
                    g[local(i) + i] = 0.0;
                }
            }
        });
        let g = &self.sq_dist[..n * n];
        let col_min = &mut self.col_min[..b2];
        col_min.fill(f32::INFINITY);
        for i in 0..b1 {
            let row = &g[i * n + b1..i * n + n];
            self.row_min[i] = kernels::row_min(row);
            kernels::min_into(col_min, row);
        }
    }

    /// numpy's median of the pooled nonzero squared pairwise distances (each pair once).
    fn median_pooled_distance(&mut self, b1: usize, b2: usize) -> Option<f64> {
        let n = b1 + b2;
        let g = &self.sq_dist;
        // Row i past the diagonal: Dxx then Dxy for a prev row, Dyy for a curr row.
        self.median.median(n, |i| &g[i * n + i + 1..i * n + n])
    }

    /// MMD from kernel `exp(-a d)`, forward and reverse KL from KDE kernel `exp(-s d)`.
    fn kernel_sums(&mut self, b1: usize, b2: usize, a: f32, s: f32) -> (f64, f64, f64) {
        let n = b1 + b2;
        let parallel = self.split(n);
        let g = &self.sq_dist[..n * n];
        // Within both blocks: each row past its diagonal, its column terms into its block's sums.
        let blocks = n.div_ceil(SUM_ROWS);
        for_chunks2(
            parallel,
            &mut self.block_cols[..blocks * n],
            n,
            &mut self.row_sums[..n],
            SUM_ROWS,
            |blk, cols, sums| {
                cols.fill(0.0);
                for (r, out) in sums.iter_mut().enumerate() {
                    let i = blk * SUM_ROWS + r;
                    let end = if i < b1 { b1 } else { n };
                    let row = &g[i * n + i + 1..i * n + end];
                    let (ra, rb) = kernels::dual_exp_row(row, a, s, 0.0, &mut cols[i + 1..end]);
                    *out = [ra, rb];
                }
            },
        );
        let own = &mut self.own[..n];
        let mut within = [b1 as f64, b2 as f64];
        for (i, (o, &[ra, rb])) in own.iter_mut().zip(&self.row_sums[..n]).enumerate() {
            within[usize::from(i >= b1)] += 2.0 * ra;
            *o = 1.0 + rb;
        }
        sum_blocks_into(&self.block_cols[..blocks * n], n, own);

        // Across: prev rows against curr columns, shifted by the row and column minima when
        // some kernel values would underflow.
        let row_min = &self.row_min[..b1];
        let col_min = &self.col_min[..b2];
        let worst_row = row_min.iter().copied().fold(0.0f32, f32::max);
        let worst_col = col_min.iter().copied().fold(0.0f32, f32::max);
        let shifted = !(worst_row * s < SAFE_EXPONENT && worst_col * s < SAFE_EXPONENT);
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
                    let row = &g[i * n + b1..i * n + n];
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
        let mut cross = 0.0f64;
        for (i, &[ra, rb]) in self.row_sums[..b1].iter().enumerate() {
            cross += ra;
            self.cross_row[i] = if shifted { rb.ln() - (s * row_min[i]) as f64 } else { rb.ln() };
        }
        let cross_col = &mut self.cross_col[..b2];
        cross_col.fill(0.0);
        sum_blocks_into(&self.block_cols[..blocks * b2], b2, cross_col);
        for (j, c) in cross_col.iter_mut().enumerate() {
            *c = if shifted { c.ln() - (s * col_min[j]) as f64 } else { c.ln() };
        }
        let (nb1, nb2) = (b1 as f64, b2 as f64);
        let mmd = within[0] / (nb1 * nb1) + within[1] / (nb2 * nb2) - 2.0 * cross / (nb1 * nb2);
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

/// The pooled Gram of the centred packs, `scale * G` with `G_ij = (n_i + n_j - d_ij) / 2`,
/// from the upper triangle of the squared distances (row `i` holds `d_ij` for `j > i`).
struct GramFromDistances<'a> {
    d: &'a [f32],
    norms: &'a [f32],
    n: usize,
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
            let row = &self.d[i * n + i + 1..i * n + n];
            let (dot, rest) = (kernels::dot_f32_f64(row, &v[i + 1..]), &mut out[i + 1..]);
            kernels::axpy_f32_f64(row, v[i], rest);
            out[i] += dot;
        }
        for (i, o) in out.iter_mut().enumerate() {
            *o = 0.5 * self.scale * (self.norms[i] as f64 * sum_v + norms_v - *o);
        }
    }
}
