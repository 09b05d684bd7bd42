//! The vectorised inner loops of STAC: squared distances from Gram entries, kernel sums
//! with a branch-free `exp`. Each is compiled for AVX-512 and AVX2+FMA besides the baseline
//! and picked at run time (`multiversion`), so stable Rust gets the wide registers.

use multiversion::multiversion;

/// Lanes summed side by side: wide enough for the compiler to keep one register per lane group.
const LANES: usize = 16;

/// `exp(x)` for `x <= 0`, about 1 ulp, branch-free so loops over it vectorise.
/// Arguments below -87 (results under the smallest normal float) give 0.
#[inline(always)]
pub(crate) fn exp_neg(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let xc = x.max(-87.0);
    let n = (xc * LOG2E + ROUND) - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 5.000_000_1e-1;
    let e = p * r * r + r + 1.0;
    // n is an integer in [-126, 0] here, so the exponent field stays normal.
    let scale = f32::from_bits((((n as i32) + 127) as u32) << 23);
    if x < -87.0 { 0.0 } else { e * scale }
}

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
    let mut dc = d.chunks_exact(LANES);
    let mut cc = cols.chunks_exact_mut(LANES);
    for (dch, cch) in (&mut dc).zip(&mut cc) {
        for l in 0..LANES {
            let ea = exp_neg(-a * dch[l]);
            let eb = exp_neg(-b * (dch[l] - shift));
            sa[l] += ea;
            sb[l] += eb;
            cch[l] += eb;
        }
    }
    let mut ta: f64 = sa.iter().map(|&v| v as f64).sum();
    let mut tb: f64 = sb.iter().map(|&v| v as f64).sum();
    for (&dv, cv) in dc.remainder().iter().zip(cc.into_remainder()) {
        let ea = exp_neg(-a * dv);
        let eb = exp_neg(-b * (dv - shift));
        ta += ea as f64;
        tb += eb as f64;
        *cv += eb;
    }
    (ta, tb)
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
        assert_eq!(exp_neg(-100.0), 0.0);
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
