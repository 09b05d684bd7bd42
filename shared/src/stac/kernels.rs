//! The vectorised inner loops of STAC: squared distances from Gram entries, kernel sums
//! with a branch-free `exp`. Each is compiled for AVX-512 and AVX2+FMA besides the baseline
//! and picked at run time (`multiversion`), so stable Rust gets the wide registers.

use multiversion::multiversion;

/// Lanes summed side by side: wide enough for the compiler to keep one register per lane group.
const LANES: usize = 16;

/// `exp(x)` for `x <= 0`, about 1 ulp, branch-free so loops over it vectorise. Arguments
/// below -87 give `exp(-87)` (1.6e-38) instead of less: callers keep every sum's largest term
/// above `exp(-SAFE_EXPONENT)`, so such terms change no sum by more than a few 1e-10.
/// `mul_add` becomes one FMA in the clones built for FMA-capable CPUs.
#[inline(always)]
pub(crate) fn exp_neg(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let xc = x.max(-87.0);
    let t = xc.mul_add(LOG2E, ROUND);
    let n = t - ROUND;
    let r = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, xc));
    let p = 1.987_569_1e-4f32
        .mul_add(r, 1.398_199_9e-3)
        .mul_add(r, 8.333_452e-3)
        .mul_add(r, 4.166_579_6e-2)
        .mul_add(r, 1.666_666_5e-1)
        .mul_add(r, 0.5);
    let e = (p * r).mul_add(r, r) + 1.0;
    // t's low mantissa bits hold the integer n in [-126, 0] (integer ops vectorise, a float
    // to int cast would not); n + 127 keeps the exponent field normal.
    let ni = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let scale = f32::from_bits((ni.wrapping_add(127) as u32) << 23);
    e * scale
}

/// Exponents below `-SAFE_EXPONENT` are where float32 sums of `exp` stop being trustworthy
/// (see [`exp_neg`]); log-sum-exp then shifts by the row or column minimum.
pub(crate) const SAFE_EXPONENT: f32 = 60.0;

/// Turns one row of Gram entries into squared distances in place:
/// `d[j] = max(ni + nj[j] - 2 g[j], 0)`. Returns the row's minimum.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn gram_row_to_sq_dist(g: &mut [f32], ni: f32, nj: &[f32]) -> f32 {
    let nj = &nj[..g.len()];
    let mut mins = [f32::INFINITY; LANES];
    let mut gc = g.chunks_exact_mut(LANES);
    let mut nc = nj.chunks_exact(LANES);
    for (gch, nch) in (&mut gc).zip(&mut nc) {
        for l in 0..LANES {
            let d = (ni + nch[l] - 2.0 * gch[l]).max(0.0);
            gch[l] = d;
            mins[l] = mins[l].min(d);
        }
    }
    let mut m = mins.iter().copied().fold(f32::INFINITY, f32::min);
    for (gv, &nv) in gc.into_remainder().iter_mut().zip(nc.remainder()) {
        let d = (ni + nv - 2.0 * *gv).max(0.0);
        *gv = d;
        m = m.min(d);
    }
    m
}

/// Elementwise `cols[j] = min(cols[j], d[j])`.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn min_into(cols: &mut [f32], d: &[f32]) {
    for (c, &v) in cols.iter_mut().zip(d) {
        *c = c.min(v);
    }
}

/// For one row of squared distances: returns `(sum_j exp(-a d[j]), sum_j exp(-b (d[j] - shift)))`
/// and adds `exp(-b (d[j] - shift))` to `cols[j]`. `a` is the MMD scale, `b` the KDE one.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn dual_exp_row(d: &[f32], a: f32, b: f32, shift: f32, cols: &mut [f32]) -> (f64, f64) {
    let cols = &mut cols[..d.len()];
    let mut sa = [0.0f32; LANES];
    let mut sb = [0.0f32; LANES];
    let mut body = |dch: &[f32], cch: &mut [f32]| {
        for l in 0..LANES {
            let ea = exp_neg(-a * dch[l]);
            let eb = exp_neg(-b * (dch[l] - shift));
            sa[l] += ea;
            sb[l] += eb;
            cch[l] += eb;
        }
    };
    let mut dc = d.chunks_exact(LANES);
    let mut cc = cols.chunks_exact_mut(LANES);
    for (dch, cch) in (&mut dc).zip(&mut cc) {
        body(dch, cch);
    }
    // The ragged tail runs through the same vector body, padded with infinite distances:
    // their kernel values are exp(-87), negligible like every underflowing term.
    let (dt, ct) = (dc.remainder(), cc.into_remainder());
    if !dt.is_empty() {
        let mut dpad = [f32::INFINITY; LANES];
        let mut cpad = [0.0f32; LANES];
        dpad[..dt.len()].copy_from_slice(dt);
        cpad[..dt.len()].copy_from_slice(ct);
        body(&dpad, &mut cpad);
        ct.copy_from_slice(&cpad[..dt.len()]);
    }
    (sa.iter().map(|&v| v as f64).sum(), sb.iter().map(|&v| v as f64).sum())
}

/// Adds `exp(-b (d[j] - shifts[j]))` to `cols[j]`: the column half of a stabilised log-sum-exp.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn shifted_exp_into_cols(d: &[f32], b: f32, shifts: &[f32], cols: &mut [f32]) {
    let n = d.len();
    for ((c, &dv), &s) in cols[..n].iter_mut().zip(d).zip(&shifts[..n]) {
        *c += exp_neg(-b * (dv - s));
    }
}

/// `out[i] += sum_j m[i, j] v[j]` for a row-major `n x n` float32 matrix and float64 vectors.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn matvec_f32_f64(m: &[f32], stride: usize, rows: usize, cols: usize, v: &[f64], out: &mut [f64]) {
    let v = &v[..cols];
    for (i, o) in out[..rows].iter_mut().enumerate() {
        let row = &m[i * stride..i * stride + cols];
        let mut acc = [0.0f64; 8];
        let mut rc = row.chunks_exact(8);
        let mut vc = v.chunks_exact(8);
        for (r, x) in (&mut rc).zip(&mut vc) {
            for l in 0..8 {
                acc[l] += r[l] as f64 * x[l];
            }
        }
        let mut s: f64 = acc.iter().sum();
        for (&r, &x) in rc.remainder().iter().zip(vc.remainder()) {
            s += r as f64 * x;
        }
        *o += s;
    }
}

/// `out[j] += sum_i m[i, j] v[i]`: the transposed product, row by row (axpy form).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn matvec_t_f32_f64_acc(m: &[f32], stride: usize, rows: usize, cols: usize, v: &[f64], out: &mut [f64]) {
    let out = &mut out[..cols];
    for (i, &vi) in v[..rows].iter().enumerate() {
        let row = &m[i * stride..i * stride + cols];
        for (o, &r) in out.iter_mut().zip(row) {
            *o += r as f64 * vi;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_over_its_range() {
        let mut worst = 0.0f64;
        let mut x = 0.0f32;
        while x > -87.0 {
            let got = exp_neg(x) as f64;
            let want = (x as f64).exp();
            worst = worst.max(((got - want) / want).abs());
            x -= 0.001_7;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert!(exp_neg(-100.0) < 2e-38);
        assert!(exp_neg(f32::NEG_INFINITY) < 2e-38);
        assert_eq!(exp_neg(0.0), 1.0);
    }

    #[test]
    fn dual_exp_row_matches_scalar() {
        let d: Vec<f32> = (0..37).map(|i| i as f32 * 0.37).collect();
        let mut cols = vec![1.0f32; 37];
        let (sa, sb) = dual_exp_row(&d, 0.5, 0.25, 1.0, &mut cols);
        let wa: f64 = d.iter().map(|&v| (-0.5 * v as f64).exp()).sum();
        let wb: f64 = d.iter().map(|&v| (-0.25 * (v as f64 - 1.0)).exp()).sum();
        assert!((sa - wa).abs() < 1e-5 * wa);
        assert!((sb - wb).abs() < 1e-5 * wb);
        assert!((cols[3] as f64 - 1.0 - (-0.25 * (d[3] as f64 - 1.0)).exp()).abs() < 1e-6);
    }
}

/// Counts of one pass of [`window_filter`].
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct WindowCounts {
    /// Values equal to zero.
    pub zeros: usize,
    /// Nonzero values below the window.
    pub below: usize,
    /// Values written to the output (inside the window).
    pub inside: usize,
}

/// Over non-negative floats as bits: counts zeros and nonzero values below `lo`, and appends
/// the values in `lo..=hi` to `out` from `counts.inside` on (`out` must have room for all).
pub(crate) fn window_filter(values: &[f32], lo: u32, hi: u32, out: &mut [u32], counts: &mut WindowCounts) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F (checked above).
        unsafe { window_filter_avx512(values, lo, hi, out, counts) };
        return;
    }
    window_filter_scalar(values, lo, hi, out, counts);
}

fn window_filter_scalar(values: &[f32], lo: u32, hi: u32, out: &mut [u32], counts: &mut WindowCounts) {
    for &v in values {
        let b = v.to_bits();
        counts.zeros += (b == 0) as usize;
        counts.below += (b != 0 && b < lo) as usize;
        out[counts.inside] = b;
        counts.inside += (b >= lo && b <= hi) as usize;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn window_filter_avx512(values: &[f32], lo: u32, hi: u32, out: &mut [u32], counts: &mut WindowCounts) {
    use std::arch::x86_64::*;
    let (vlo, vhi, zero) = (_mm512_set1_epi32(lo as i32), _mm512_set1_epi32(hi as i32), _mm512_setzero_si512());
    let mut chunks = values.chunks_exact(16);
    for ch in &mut chunks {
        // SAFETY: `ch` holds 16 floats; `out` has room for every value (callers size it so),
        // so the compressed store of at most 16 lanes at `inside` stays in bounds.
        unsafe {
            let v = _mm512_loadu_si512(ch.as_ptr().cast());
            let z = _mm512_cmpeq_epu32_mask(v, zero);
            let b = _mm512_cmplt_epu32_mask(v, vlo) & !z;
            let w = _mm512_cmpge_epu32_mask(v, vlo) & _mm512_cmple_epu32_mask(v, vhi);
            _mm512_mask_compressstoreu_epi32(out.as_mut_ptr().add(counts.inside).cast(), w, v);
            counts.zeros += z.count_ones() as usize;
            counts.below += b.count_ones() as usize;
            counts.inside += w.count_ones() as usize;
        }
    }
    window_filter_scalar(chunks.remainder(), lo, hi, out, counts);
}

#[cfg(test)]
pub(crate) fn window_filter_scalar_for_tests(
    values: &[f32],
    lo: u32,
    hi: u32,
    out: &mut [u32],
    counts: &mut WindowCounts,
) {
    window_filter_scalar(values, lo, hi, out, counts);
}

/// Columns per register tile of [`sq_dist_tile`]: two AVX-512 registers per row.
pub(crate) const TILE_COLS: usize = 32;

/// One register tile: rows `i0..i0 + R` of the packed `z` (`n x d`, row-major) against the
/// columns `j0..j0 + TILE_COLS` of its transpose `zt` (`d x stride`); writes
/// `max(n_i + n_j - 2 <z_i, z_j>, 0)` to `out[r * out_stride + c]`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn sq_dist_tile<const R: usize>(
    z: &[f32],
    d: usize,
    i0: usize,
    zt: &[f32],
    stride: usize,
    j0: usize,
    norms: &[f32],
    out: &mut [f32],
    out_stride: usize,
) {
    let mut acc = [[0.0f32; TILE_COLS]; R];
    for c in 0..d {
        let col = &zt[c * stride + j0..c * stride + j0 + TILE_COLS];
        for (r, a) in acc.iter_mut().enumerate() {
            let x = z[(i0 + r) * d + c];
            for l in 0..TILE_COLS {
                a[l] += x * col[l];
            }
        }
    }
    let nj = &norms[j0..j0 + TILE_COLS];
    for (r, a) in acc.iter().enumerate() {
        let ni = norms[i0 + r];
        let o = &mut out[r * out_stride..r * out_stride + TILE_COLS];
        for l in 0..TILE_COLS {
            o[l] = (ni + nj[l] - 2.0 * a[l]).max(0.0);
        }
    }
}

/// Squared distances of the rows `i0..i0 + rows` of `z` to the columns `j0..j1` of `zt`,
/// through the norm expansion on centred data (accurate there) with register tiles, written
/// to `out` (row stride `out_stride`, column `j` at `j - j0`). `j1 - j0` must be a multiple of
/// `TILE_COLS` or the rest is done column by column.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn sq_dist_block(
    z: &[f32],
    d: usize,
    i0: usize,
    rows: usize,
    zt: &[f32],
    stride: usize,
    j0: usize,
    j1: usize,
    norms: &[f32],
    out: &mut [f32],
    out_stride: usize,
) {
    let full = (j1 - j0) / TILE_COLS * TILE_COLS;
    let mut i = 0;
    while i + 4 <= rows {
        for j in (0..full).step_by(TILE_COLS) {
            sq_dist_tile::<4>(z, d, i0 + i, zt, stride, j0 + j, norms, &mut out[i * out_stride + j..], out_stride);
        }
        i += 4;
    }
    while i < rows {
        for j in (0..full).step_by(TILE_COLS) {
            sq_dist_tile::<1>(z, d, i0 + i, zt, stride, j0 + j, norms, &mut out[i * out_stride + j..], out_stride);
        }
        i += 1;
    }
    for r in 0..rows {
        let zi = &z[(i0 + r) * d..(i0 + r + 1) * d];
        for j in j0 + full..j1 {
            let dot: f32 = (0..d).map(|c| zi[c] * zt[c * stride + j]).sum();
            out[r * out_stride + j - j0] = (norms[i0 + r] + norms[j] - 2.0 * dot).max(0.0);
        }
    }
}

/// The minimum of a row.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn row_min(d: &[f32]) -> f32 {
    let mut mins = [f32::INFINITY; LANES];
    let mut chunks = d.chunks_exact(LANES);
    for ch in &mut chunks {
        for l in 0..LANES {
            mins[l] = mins[l].min(ch[l]);
        }
    }
    chunks.remainder().iter().copied().fold(mins.iter().copied().fold(f32::INFINITY, f32::min), f32::min)
}
