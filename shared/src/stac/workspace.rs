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

/// Up to this overlap dimension, squared distances are summed directly (exact, and cheaper
/// than GEMM plus the norm expansion at this size); above it they come from SGEMM.
const DIRECT_MAX_DIM: usize = 96;

/// Every buffer one STAC evaluation needs, allocated once for a geometry and a maximum
/// batch size, then reused: [`StacWorkspace::distances`] allocates nothing.
#[derive(Debug, Clone)]
pub struct StacWorkspace {
    geometry: OverlapGeometry,
    max_batch: usize,
    /// Packed, centred overlaps: rows `0..b1` prev, `b1..n` curr, `D` floats each.
    z: Vec<f32>,
    mean: Vec<f64>,
    /// `n x n` (row stride n): Gram blocks, then squared distances, upper blocks only.
    gram: Vec<f32>,
    /// `D x D` pooled covariance when `D <= n` (the cheaper Lanczos operator).
    cov: Vec<f32>,
    norms: Vec<f32>,
    row_min: Vec<f32>,
    col_min: Vec<f32>,
    col_acc: Vec<f32>,
    spare_acc: Vec<f32>,
    own: Vec<f64>,
    cross_row: Vec<f64>,
    cross_col: Vec<f64>,
    /// Transposed pack `D x n` for the direct distance kernel (small `D` only).
    zt: Vec<f32>,
    median: PairMedian,
    lanczos: LanczosBuffers,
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
        let lanczos_dim = d.min(n);
        Self {
            z: vec![0.0; n * d],
            mean: vec![0.0; d],
            gram: vec![0.0; n * n],
            cov: vec![0.0; if d <= n { d * d } else { 0 }],
            norms: vec![0.0; n],
            row_min: vec![0.0; max_batch],
            col_min: vec![0.0; max_batch],
            col_acc: vec![0.0; n],
            spare_acc: vec![0.0; max_batch],
            own: vec![0.0; n],
            cross_row: vec![0.0; max_batch],
            cross_col: vec![0.0; max_batch],
            zt: vec![0.0; if d <= DIRECT_MAX_DIM { n * d } else { 0 }],
            median: PairMedian::new(n),
            lanczos: LanczosBuffers::new(lanczos_dim),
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

        let direct = d <= DIRECT_MAX_DIM && d <= b1 + b2;
        self.pack(prev, prev_rows, curr, curr_rows, direct)?;
        if !direct {
            self.gram_blocks(b1, b2);
        }
        let lambda = if settings.needs_max_eig() { self.pooled_lambda_max(b1, b2) } else { f64::NAN };
        if direct {
            self.direct_squared_distances(b1, b2);
        } else {
            self.squared_distances(b1, b2);
        }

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

    /// Packs both overlaps into `z`, centred by their pooled mean, and checks every value.
    /// With `transposed`, also writes the `D x n` transpose for the direct kernel.
    fn pack(
        &mut self,
        prev: ChunkBatch<'_>,
        prev_rows: Rows<'_>,
        curr: ChunkBatch<'_>,
        curr_rows: Rows<'_>,
        transposed: bool,
    ) -> Result<(), StacError> {
        let g = &self.geometry;
        let (steps, a, kept) = (g.overlap_steps(), g.action_dim(), g.kept());
        let (kdim, d) = (kept.len(), g.dim());
        let sides = [(Side::Prev, prev, prev_rows, g.exec()), (Side::Curr, curr, curr_rows, 0)];
        let mean = &mut self.mean[..d];
        mean.fill(0.0);
        for &(_, batch, rows, first) in &sides {
            for r in 0..rows.len() {
                let chunk = batch.chunk(rows.get(r));
                for t in 0..steps {
                    let src = &chunk[(first + t) * a..(first + t + 1) * a];
                    let dst = &mut mean[t * kdim..(t + 1) * kdim];
                    for (m, &c) in dst.iter_mut().zip(kept) {
                        *m += src[c] as f64;
                    }
                }
            }
        }
        let n = (prev_rows.len() + curr_rows.len()) as f64;
        mean.iter_mut().for_each(|m| *m /= n);
        let mut row = 0;
        let mut ok = true;
        for &(_, batch, rows, first) in &sides {
            for r in 0..rows.len() {
                let chunk = batch.chunk(rows.get(r));
                let dst = &mut self.z[row * d..(row + 1) * d];
                for t in 0..steps {
                    let src = &chunk[(first + t) * a..(first + t + 1) * a];
                    let out = &mut dst[t * kdim..(t + 1) * kdim];
                    let m = &mean[t * kdim..(t + 1) * kdim];
                    for ((o, &c), &mu) in out.iter_mut().zip(kept).zip(m) {
                        let v = src[c];
                        ok &= v.abs() <= MAX_MAGNITUDE;
                        *o = (v as f64 - mu) as f32;
                    }
                }
                if transposed {
                    let n = prev_rows.len() + curr_rows.len();
                    for (c, &v) in dst.iter().enumerate() {
                        self.zt[c * n + row] = v;
                    }
                }
                row += 1;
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

    /// `Gxx`, `Gxy`, `Gyy` into the upper blocks of `gram`, one SGEMM each, and the norms.
    fn gram_blocks(&mut self, b1: usize, b2: usize) {
        let n = b1 + b2;
        let d = self.geometry.dim();
        let (zx, zy) = self.z[..n * d].split_at(b1 * d);
        let g = &mut self.gram[..n * n];
        let d_i = d as isize;
        let n_i = n as isize;
        // SAFETY: every pointer/stride pair stays inside its slice: zx is b1 x d, zy is b2 x d
        // (row stride d); each output block of g (row stride n) lies within its n x n extent.
        unsafe {
            matrixmultiply::sgemm(
                b1,
                d,
                b1,
                1.0,
                zx.as_ptr(),
                d_i,
                1,
                zx.as_ptr(),
                1,
                d_i,
                0.0,
                g.as_mut_ptr(),
                n_i,
                1,
            );
            matrixmultiply::sgemm(
                b1,
                d,
                b2,
                1.0,
                zx.as_ptr(),
                d_i,
                1,
                zy.as_ptr(),
                1,
                d_i,
                0.0,
                g.as_mut_ptr().add(b1),
                n_i,
                1,
            );
            matrixmultiply::sgemm(
                b2,
                d,
                b2,
                1.0,
                zy.as_ptr(),
                d_i,
                1,
                zy.as_ptr(),
                1,
                d_i,
                0.0,
                g.as_mut_ptr().add(b1 * n + b1),
                n_i,
                1,
            );
        }
        for i in 0..n {
            self.norms[i] = g[i * n + i];
        }
    }

    /// `lambda_max` of the pooled covariance (ddof = 1), through whichever of the `D x D`
    /// covariance and the `n x n` Gram is smaller (they share their nonzero spectrum).
    fn pooled_lambda_max(&mut self, b1: usize, b2: usize) -> f64 {
        let n = b1 + b2;
        let d = self.geometry.dim();
        let scale = 1.0 / (n as f64 - 1.0).max(1.0);
        if d <= n {
            let z = &self.z[..n * d];
            let cov = &mut self.cov[..d * d];
            let d_i = d as isize;
            // SAFETY: z is n x d (row stride d), read transposed; cov is d x d.
            unsafe {
                matrixmultiply::sgemm(
                    d,
                    n,
                    d,
                    scale as f32,
                    z.as_ptr(),
                    1,
                    d_i,
                    z.as_ptr(),
                    d_i,
                    1,
                    0.0,
                    cov.as_mut_ptr(),
                    d_i,
                    1,
                );
            }
            lambda_max(&DenseOperator { m: cov, n: d }, &mut self.lanczos)
        } else {
            let op = GramOperator { g: &self.gram[..n * n], n, b1, scale };
            lambda_max(&op, &mut self.lanczos)
        }
    }

    /// Gram blocks to squared distances in place; row minima of `Dxy` and column minima.
    fn squared_distances(&mut self, b1: usize, b2: usize) {
        let n = b1 + b2;
        let g = &mut self.gram;
        let norms = &self.norms[..n];
        for i in 0..n {
            let end = if i < b1 { b1 } else { n };
            kernels::gram_row_to_sq_dist(&mut g[i * n + i + 1..i * n + end], norms[i], &norms[i + 1..end]);
            g[i * n + i] = 0.0;
        }
        let col_min = &mut self.col_min[..b2];
        col_min.fill(f32::INFINITY);
        for i in 0..b1 {
            let row = &mut g[i * n + b1..i * n + n];
            self.row_min[i] = kernels::gram_row_to_sq_dist(row, norms[i], &norms[b1..n]);
            kernels::min_into(col_min, row);
        }
    }

    /// The same matrices as [`Self::squared_distances`] from register-tiled dot products
    /// of the packs (no SGEMM: at small `D` its overheads dominate). Tiles that start left
    /// of the diagonal spill into the unused lower triangle; the diagonal is reset to 0.
    fn direct_squared_distances(&mut self, b1: usize, b2: usize) {
        let n = b1 + b2;
        let d = self.geometry.dim();
        let (z, zt) = (&self.z[..n * d], &self.zt[..n * d]);
        for i in 0..n {
            self.norms[i] = z[i * d..(i + 1) * d].iter().map(|v| v * v).sum();
        }
        let g = &mut self.gram[..n * n];
        const ROWS: usize = 4;
        const TILE: usize = kernels::TILE_COLS;
        for (start, end) in [(0, b1), (b1, n)] {
            let mut i = start;
            while i < end {
                let rows = ROWS.min(end - i);
                // Start on a tile boundary of the block so only its last tile is ragged.
                let j0 = start + (i + 1 - start) / TILE * TILE;
                if i + 1 < end {
                    kernels::sq_dist_block(z, d, i, rows, zt, n, j0, end, &self.norms, &mut g[i * n + j0..], n);
                }
                i += rows;
            }
        }
        kernels::sq_dist_block(z, d, 0, b1, zt, n, b1, n, &self.norms, &mut g[b1..], n);
        for i in 0..n {
            g[i * n + i] = 0.0;
        }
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
        let g = &self.gram;
        // Row i past the diagonal: Dxx then Dxy for a prev row, Dyy for a curr row.
        self.median.median(n, |i| &g[i * n + i + 1..i * n + n])
    }

    /// MMD from kernel `exp(-a d)`, forward and reverse KL from KDE kernel `exp(-s d)`.
    fn kernel_sums(&mut self, b1: usize, b2: usize, a: f32, s: f32) -> (f64, f64, f64) {
        let n = b1 + b2;
        let g = &self.gram;
        let own = &mut self.own[..n];
        own.fill(1.0);
        let cols = &mut self.col_acc[..n];
        cols.fill(0.0);
        let mut within = [b1 as f64, b2 as f64];
        for i in 0..n {
            let (end, block) = if i < b1 { (b1, 0) } else { (n, 1) };
            let row = &g[i * n + i + 1..i * n + end];
            let (ra, rb) = kernels::dual_exp_row(row, a, s, 0.0, &mut cols[i + 1..end]);
            within[block] += 2.0 * ra;
            own[i] += rb;
        }
        own.iter_mut().zip(cols.iter()).for_each(|(o, &c)| *o += c as f64);

        let cross_cols = &mut self.col_acc[..b2];
        cross_cols.fill(0.0);
        let row_min = &self.row_min[..b1];
        let col_min = &self.col_min[..b2];
        let worst_row = row_min.iter().copied().fold(0.0f32, f32::max);
        let worst_col = col_min.iter().copied().fold(0.0f32, f32::max);
        let mut cross = 0.0f64;
        if worst_row * s < SAFE_EXPONENT && worst_col * s < SAFE_EXPONENT {
            for i in 0..b1 {
                let row = &g[i * n + b1..i * n + n];
                let (ra, rb) = kernels::dual_exp_row(row, a, s, 0.0, cross_cols);
                cross += ra;
                self.cross_row[i] = rb.ln();
            }
            for (out, &c) in self.cross_col[..b2].iter_mut().zip(cross_cols.iter()) {
                *out = (c as f64).ln();
            }
        } else {
            let spare = &mut self.spare_acc[..b2];
            for i in 0..b1 {
                let row = &g[i * n + b1..i * n + n];
                let (ra, rb) = kernels::dual_exp_row(row, a, s, row_min[i], spare);
                cross += ra;
                self.cross_row[i] = rb.ln() - (s * row_min[i]) as f64;
                kernels::shifted_exp_into_cols(row, s, col_min, cross_cols);
            }
            for j in 0..b2 {
                self.cross_col[j] = (cross_cols[j] as f64).ln() - (s * col_min[j]) as f64;
            }
        }
        let (nb1, nb2) = (b1 as f64, b2 as f64);
        let mmd = within[0] / (nb1 * nb1) + within[1] / (nb2 * nb2) - 2.0 * cross / (nb1 * nb2);
        let (ln1, ln2) = (nb1.ln(), nb2.ln());
        // log p(y) = ln own_y - ln b2, log q(y) = cross_col - ln b1 (the KDE constants cancel).
        let forward = (0..b2).map(|j| (own[b1 + j].ln() - ln2) - (self.cross_col[j] - ln1)).sum::<f64>() / nb2;
        let reverse = (0..b1).map(|i| (own[i].ln() - ln1) - (self.cross_row[i] - ln2)).sum::<f64>() / nb1;
        (mmd, forward, reverse)
    }
}

/// A dense row-major float32 symmetric matrix.
struct DenseOperator<'a> {
    m: &'a [f32],
    n: usize,
}

impl SymmetricOperator for DenseOperator<'_> {
    fn dim(&self) -> usize {
        self.n
    }
    fn apply(&self, v: &[f64], out: &mut [f64]) {
        out[..self.n].fill(0.0);
        kernels::matvec_f32_f64(self.m, self.n, self.n, self.n, v, out);
    }
}

/// The pooled Gram `[[Gxx, Gxy], [Gxy^T, Gyy]] * scale` from its upper blocks.
struct GramOperator<'a> {
    g: &'a [f32],
    n: usize,
    b1: usize,
    scale: f64,
}

impl SymmetricOperator for GramOperator<'_> {
    fn dim(&self) -> usize {
        self.n
    }
    fn apply(&self, v: &[f64], out: &mut [f64]) {
        let (n, b1) = (self.n, self.b1);
        let b2 = n - b1;
        out[..n].fill(0.0);
        let (vx, vy) = v[..n].split_at(b1);
        let (ox, oy) = out[..n].split_at_mut(b1);
        kernels::matvec_f32_f64(self.g, n, b1, b1, vx, ox);
        kernels::matvec_f32_f64(&self.g[b1..], n, b1, b2, vy, ox);
        kernels::matvec_f32_f64(&self.g[b1 * n + b1..], n, b2, b2, vy, oy);
        kernels::matvec_t_f32_f64_acc(&self.g[b1..], n, b1, b2, vx, oy);
        out[..n].iter_mut().for_each(|o| *o *= self.scale);
    }
}
