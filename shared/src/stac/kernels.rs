//! The vectorised inner loops of STAC: squared distances from Gram entries, kernel sums
//! with a branch-free `exp`. Each is compiled for AVX-512 and AVX2+FMA besides the baseline
//! and picked at run time (`multiversion`), so stable Rust gets the wide registers.

use multiversion::multiversion;

/// Lanes summed side by side: wide enough for the compiler to keep one register per lane group.
const LANES: usize = 16;

/// `2^y` for `y <= 0`, about 1 ulp (relative error under 1.5e-7), branch-free so loops over
/// it vectorise. The kernels take `exp(-s d)` as `2^(y)` with `y = (-s log2 e) d`: the scale is
/// rounded to float32 once and the product once, as `exp(-s d)` rounds `s` and `-s d`, and the
/// reduction `y = n + f` (`n` an integer, `|f| <= 1/2`) is exact, so no extended-precision
/// `ln 2` is needed: a multiply, four adds, a degree-6 polynomial (six FMAs) and the exponent
/// bits, against twelve multiplies and FMAs for the `exp(x)` of Cephes. Arguments below -125 give
/// `2^-125` (2.4e-38) instead of less: callers keep every sum's largest term above
/// `2^-SAFE_EXPONENT`, so such terms change no sum by more than a few 1e-12. `mul_add` becomes
/// one FMA in the clones built for FMA-capable CPUs.
#[inline(always)]
pub(crate) fn exp2_neg(y: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let yc = y.max(-125.0);
    let t = yc + ROUND;
    let n = t - ROUND;
    // Exact: n is y rounded to an integer, so y - n lies on y's grid.
    let f = yc - n;
    // Near-minimax for 2^f on [-1/2, 1/2] (relative error 1e-7 in float32 Horner).
    let p = 1.535_336_2e-4f32
        .mul_add(f, 1.339_887_5e-3)
        .mul_add(f, 9.618_437e-3)
        .mul_add(f, 5.550_332_4e-2)
        .mul_add(f, 2.402_264_8e-1)
        .mul_add(f, std::f32::consts::LN_2)
        .mul_add(f, 1.0);
    // t's low mantissa bits hold the integer n in [-125, 0] (integer ops vectorise, a float
    // to int cast would not); n + 127 is the biased exponent of 2^n, kept normal.
    let biased = t.to_bits().wrapping_add(127u32.wrapping_sub(ROUND.to_bits()));
    p * f32::from_bits(biased << 23)
}

/// The base-2 exponent scale `-s log2 e` of the kernel `exp(-s d)`: the kernels sum `2^(c d)`.
pub(crate) fn log2_scale(s: f64) -> f32 {
    (-s * std::f64::consts::LOG2_E) as f32
}

/// The natural-log scale a base-2 scale `c` stands for (`exp(-s d) = 2^(c d)` with `s` this).
pub(crate) fn natural_scale(c: f32) -> f64 {
    -(c as f64) * std::f64::consts::LN_2
}

/// Base-2 exponents below `-SAFE_EXPONENT` (`2^-86`, about `e^-60`) are where float32 sums of
/// [`exp2_neg`] stop being trustworthy; log-sum-exp then shifts by the row or column minimum.
pub(crate) const SAFE_EXPONENT: f32 = 86.0;

/// The minimum of a row `d`, and elementwise `cols[j] = min(cols[j], d[j])`: a row's and the
/// running column minima in one pass.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn row_min_and_into(d: &[f32], cols: &mut [f32]) -> f32 {
    let mut mins = [f32::INFINITY; LANES];
    let mut dc = d.chunks_exact(LANES);
    let mut cc = cols[..d.len()].chunks_exact_mut(LANES);
    for (dch, cch) in (&mut dc).zip(&mut cc) {
        for l in 0..LANES {
            mins[l] = mins[l].min(dch[l]);
            cch[l] = cch[l].min(dch[l]);
        }
    }
    let mut m = mins.iter().copied().fold(f32::INFINITY, f32::min);
    for (c, &v) in cc.into_remainder().iter_mut().zip(dc.remainder()) {
        m = m.min(v);
        *c = c.min(v);
    }
    m
}

/// For one row of squared distances: returns `(sum_j 2^(a d[j]), sum_j 2^(b (d[j] - shift)))`
/// and adds `2^(b (d[j] - shift))` to `cols[j]`. `a` is the MMD kernel's base-2 scale, `b` the
/// KDE one (both negative, see [`log2_scale`]).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn dual_exp_row(d: &[f32], a: f32, b: f32, shift: f32, cols: &mut [f32]) -> (f64, f64) {
    // One register of lanes per sum: wider arrays make the compiler spill the exp's temporaries.
    if multiversion::target::target_cfg_f!(target_feature = "avx512f") {
        dual_exp_row_lanes::<16, true>(d, a, b, shift, cols)
    } else {
        dual_exp_row_lanes::<8, true>(d, a, b, shift, cols)
    }
}

/// [`dual_exp_row`] without the column sums.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn dual_exp_row_no_cols(d: &[f32], a: f32, b: f32, shift: f32) -> (f64, f64) {
    if multiversion::target::target_cfg_f!(target_feature = "avx512f") {
        dual_exp_row_lanes::<16, false>(d, a, b, shift, &mut [])
    } else {
        dual_exp_row_lanes::<8, false>(d, a, b, shift, &mut [])
    }
}

/// `sum_l v[l]` in float64 by halves (lanes `l` and `l + L/2` first): a tree of `log2 L`
/// vector adds instead of `L` dependent scalar ones, run once per row.
#[inline(always)]
fn lane_sum<const L: usize>(v: &[f32; L]) -> f64 {
    let mut w = [0.0f64; L];
    for l in 0..L / 2 {
        w[l] = v[l] as f64 + v[l + L / 2] as f64;
    }
    let mut half = L / 2;
    while half > 1 {
        half /= 2;
        for l in 0..half {
            w[l] += w[l + half];
        }
    }
    w[0]
}

/// One vector of [`dual_exp_row`]: both kernels of `L` distances into the lane sums and
/// the KDE one into `cols`. The first `skip` lanes were summed already (the ragged end's
/// overlap): they take an infinite distance, whose kernel value 2^-125 is negligible like every
/// underflowing term, and add nothing to their column. `skip` is 0 but for a row's last vector,
/// where the compiler's copy of this body for a constant 0 has no selects.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn dual_exp_body<const L: usize>(
    d: &[f32],
    cols: &mut [f32],
    skip: usize,
    a: f32,
    b: f32,
    bs: f32,
    sa: &mut [f32; L],
    sb: &mut [f32; L],
) {
    let (d, cols) = (&d[..L], &mut cols[..L]);
    for l in 0..L {
        let x = if l < skip { f32::INFINITY } else { d[l] };
        let ea = exp2_neg(a * x);
        let eb = exp2_neg(b.mul_add(x, bs));
        sa[l] += ea;
        sb[l] += eb;
        cols[l] += if l < skip { 0.0 } else { eb };
    }
}

#[inline(always)]
fn dual_exp_row_lanes<const L: usize, const COLS: bool>(
    d: &[f32],
    a: f32,
    b: f32,
    shift: f32,
    cols: &mut [f32],
) -> (f64, f64) {
    let mut sa = [0.0f32; L];
    let mut sb = [0.0f32; L];
    let bs = -b * shift;
    if !COLS {
        let mut dc = d.chunks_exact(L);
        for dch in &mut dc {
            for l in 0..L {
                sa[l] += exp2_neg(a * dch[l]);
                sb[l] += exp2_neg(b.mul_add(dch[l], bs));
            }
        }
        for &v in dc.remainder() {
            sa[0] += exp2_neg(a * v);
            sb[0] += exp2_neg(b.mul_add(v, bs));
        }
        return (lane_sum(&sa), lane_sum(&sb));
    }
    let cols = &mut cols[..d.len()];
    let mut dc = d.chunks_exact(L);
    let mut cc = cols.chunks_exact_mut(L);
    for (dch, cch) in (&mut dc).zip(&mut cc) {
        dual_exp_body::<L>(dch, cch, 0, a, b, bs, &mut sa, &mut sb);
    }
    let rest = dc.remainder().len();
    if rest > 0 {
        let len = d.len();
        if len >= L {
            // The ragged end as the row's last L values, the first L - rest already summed:
            // one more vector body, no copies.
            dual_exp_body::<L>(&d[len - L..], &mut cols[len - L..], L - rest, a, b, bs, &mut sa, &mut sb);
        } else {
            // A row shorter than a vector, padded with infinite distances.
            let (mut dpad, mut cpad) = ([f32::INFINITY; L], [0.0f32; L]);
            dpad[..len].copy_from_slice(d);
            cpad[..len].copy_from_slice(cols);
            dual_exp_body::<L>(&dpad, &mut cpad, 0, a, b, bs, &mut sa, &mut sb);
            cols.copy_from_slice(&cpad[..len]);
        }
    }
    (lane_sum(&sa), lane_sum(&sb))
}

/// Adds `2^(b (d[j] - shifts[j]))` to `cols[j]` (`b` a base-2 scale): the column half of a
/// stabilised log-sum-exp.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn shifted_exp_into_cols(d: &[f32], b: f32, shifts: &[f32], cols: &mut [f32]) {
    let n = d.len();
    for ((c, &dv), &s) in cols[..n].iter_mut().zip(d).zip(&shifts[..n]) {
        *c += exp2_neg(b * (dv - s));
    }
}

/// Whether every value is within `limit` in magnitude (NaN is not).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn all_within(v: &[f32], limit: f32) -> bool {
    let mut bad = [0u32; LANES];
    let mut chunks = v.chunks_exact(LANES);
    for ch in &mut chunks {
        for l in 0..LANES {
            // `ok` is false for NaN too.
            let ok = ch[l].abs() <= limit;
            bad[l] |= u32::from(!ok);
        }
    }
    bad.iter().all(|&b| b == 0) && chunks.remainder().iter().all(|x| x.abs() <= limit)
}

/// `acc[c] += v[c]` in float64.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn accumulate_f64(v: &[f32], acc: &mut [f64]) {
    for (a, &x) in acc[..v.len()].iter_mut().zip(v) {
        *a += x as f64;
    }
}

/// `v[c] = (v[c] - mean[c])`, the difference taken in float64 and rounded once.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn centre(v: &mut [f32], mean: &[f64]) {
    for (x, &m) in v.iter_mut().zip(mean) {
        *x = (*x as f64 - m) as f32;
    }
}

/// `out = m v` for a row-major `n x n` float64 matrix.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn matvec_f64(m: &[f64], n: usize, v: &[f64], out: &mut [f64]) {
    for (i, o) in out[..n].iter_mut().enumerate() {
        *o = m[i * n..(i + 1) * n].iter().zip(&v[..n]).map(|(a, b)| a * b).sum();
    }
}

/// `sum_i a[i] b[i]` of float32 vectors, accumulated in float64 lanes.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn dot_f32(a: &[f32], b: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let mut ac = a.chunks_exact(8);
    let mut bc = b[..a.len()].chunks_exact(8);
    for (x, y) in (&mut ac).zip(&mut bc) {
        for l in 0..8 {
            acc[l] += x[l] as f64 * y[l] as f64;
        }
    }
    let tail: f64 = ac.remainder().iter().zip(bc.remainder()).map(|(&x, &y)| x as f64 * y as f64).sum();
    acc.iter().sum::<f64>() + tail
}

/// `sum_i (a[i] + off[i])^2` in float64: the squared norm of a row centred on one mean,
/// measured from another (`off` = first mean - second mean).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn shifted_sq_norm(a: &[f32], off: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let mut ac = a.chunks_exact(8);
    let mut oc = off[..a.len()].chunks_exact(8);
    for (x, o) in (&mut ac).zip(&mut oc) {
        for l in 0..8 {
            let v = x[l] as f64 + o[l];
            acc[l] += v * v;
        }
    }
    let tail: f64 = ac.remainder().iter().zip(oc.remainder()).map(|(&x, &o)| (x as f64 + o) * (x as f64 + o)).sum();
    acc.iter().sum::<f64>() + tail
}

/// `sum_i a[i] v[i]` of a float32 and a float64 vector.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn dot_f32_f64(a: &[f32], v: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let mut ac = a.chunks_exact(8);
    let mut vc = v[..a.len()].chunks_exact(8);
    for (x, y) in (&mut ac).zip(&mut vc) {
        for l in 0..8 {
            acc[l] += x[l] as f64 * y[l];
        }
    }
    let tail: f64 = ac.remainder().iter().zip(vc.remainder()).map(|(&x, &y)| x as f64 * y).sum();
    acc.iter().sum::<f64>() + tail
}

/// `out[i] += a[i] * s`.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn axpy_f32_f64(a: &[f32], s: f64, out: &mut [f64]) {
    for (o, &x) in out[..a.len()].iter_mut().zip(a) {
        *o += x as f64 * s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_over_its_range() {
        let mut worst = 0.0f64;
        let mut y = 0.0f32;
        while y > -125.0 {
            let got = exp2_neg(y) as f64;
            let want = (y as f64).exp2();
            worst = worst.max(((got - want) / want).abs());
            y -= 0.001_7;
        }
        assert!(worst < 1.5e-7, "worst relative error {worst}");
        assert!(exp2_neg(-200.0) < 3e-38);
        assert!(exp2_neg(f32::NEG_INFINITY) < 3e-38);
        assert_eq!(exp2_neg(0.0), 1.0);
        assert_eq!(exp2_neg(-3.0), 0.125);
        // Through the scales: exp(-s d) = 2^(log2_scale(s) d).
        let (s, d) = (0.37f64, 5.5f32);
        let got = exp2_neg(log2_scale(s) * d) as f64;
        assert!((got / (-s * d as f64).exp() - 1.0).abs() < 5e-7, "{got}");
        assert!((natural_scale(log2_scale(s)) / s - 1.0).abs() < 1e-7);
    }

    #[test]
    fn dual_exp_row_matches_scalar() {
        let d: Vec<f32> = (0..37).map(|i| i as f32 * 0.37).collect();
        let mut cols = vec![1.0f32; 37];
        let (sa, sb) = dual_exp_row(&d, log2_scale(0.5), log2_scale(0.25), 1.0, &mut cols);
        let wa: f64 = d.iter().map(|&v| (-0.5 * v as f64).exp()).sum();
        let wb: f64 = d.iter().map(|&v| (-0.25 * (v as f64 - 1.0)).exp()).sum();
        assert!((sa - wa).abs() < 1e-5 * wa);
        assert!((sb - wb).abs() < 1e-5 * wb);
        assert!((cols[3] as f64 - 1.0 - (-0.25 * (d[3] as f64 - 1.0)).exp()).abs() < 1e-6);
    }

    #[test]
    fn dual_exp_row_ragged_ends_count_every_value_once() {
        // Rows shorter than a vector (padded), whole vectors, and ragged ends (the overlapped
        // last vector): every row sum and every column gets each value exactly once.
        for len in [1usize, 5, 8, 15, 16, 17, 24, 31, 33, 37, 64, 70] {
            let d: Vec<f32> = (0..len).map(|i| (i as f32 * 0.61) % 7.0).collect();
            let mut cols: Vec<f32> = (0..len).map(|j| 0.5 + j as f32).collect();
            let (sa, sb) = dual_exp_row(&d, log2_scale(0.3), log2_scale(0.7), 0.0, &mut cols);
            let wa: f64 = d.iter().map(|&v| (-0.3 * v as f64).exp()).sum();
            let wb: f64 = d.iter().map(|&v| (-0.7 * v as f64).exp()).sum();
            assert!((sa - wa).abs() < 1e-6 * wa, "len {len}: {sa} vs {wa}");
            assert!((sb - wb).abs() < 1e-6 * wb, "len {len}: {sb} vs {wb}");
            for (j, &c) in cols.iter().enumerate() {
                let want = 0.5 + j as f64 + (-0.7 * d[j] as f64).exp();
                assert!((c as f64 - want).abs() < 1e-6 * want, "len {len}, column {j}: {c} vs {want}");
            }
            let (na, nb) = dual_exp_row_no_cols(&d, log2_scale(0.3), log2_scale(0.7), 0.0);
            assert!((na - wa).abs() < 1e-6 * wa && (nb - wb).abs() < 1e-6 * wb, "len {len}, no columns");
        }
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
/// `1 <= lo`: zero is never inside the window.
pub(crate) fn window_filter(values: &[f32], lo: u32, hi: u32, out: &mut [u32], counts: &mut WindowCounts) {
    debug_assert!(lo >= 1);
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // Where a compressing store to memory is slow (AMD Zen 4 microcodes
            // `vpcompressd m512{k}`), compress in a register and store all 16 lanes, which needs
            // 16 spare slots in `out`; elsewhere the compressing store is the faster of the two
            // (it writes only the kept lanes, so fewer stores split a cache line).
            let via_register = compress_store_is_slow() && out.len() >= counts.inside + values.len() + 16;
            // SAFETY: the CPU supports AVX-512F (checked above); `out` has room for every value
            // this pass can keep (callers size it so), and 16 spare slots when `via_register`.
            unsafe { window_filter_avx512(values, lo, hi, out, counts, via_register) };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("popcnt")
            && out.len() >= counts.inside + values.len() + 8
        {
            // SAFETY: the CPU supports AVX2 and POPCNT (checked above) and `out` has 8 spare slots past
            // every value this pass can write (each 8-lane store writes all 8 lanes).
            unsafe { window_filter_avx2(values, lo, hi, out, counts) };
            return;
        }
    }
    window_filter_scalar(values, lo, hi, out, counts);
}

/// For each 8-bit lane mask, the lane indices of its set bits in order (then zeros): the
/// permutation that packs the selected lanes to the front of an AVX2 register.
#[cfg(target_arch = "x86_64")]
static COMPRESS_LUT: [[u32; 8]; 256] = {
    let mut lut = [[0u32; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut l, mut k) = (0, 0);
        while l < 8 {
            if m & (1 << l) != 0 {
                lut[m][k] = l as u32;
                k += 1;
            }
            l += 1;
        }
        m += 1;
    }
    lut
};

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
unsafe fn window_filter_avx2(values: &[f32], lo: u32, hi: u32, out: &mut [u32], counts: &mut WindowCounts) {
    use std::arch::x86_64::*;
    // The bits of non-negative floats compare as signed integers (the sign bit is clear), and
    // so do `lo` and `hi` once capped at i32::MAX (above every float's bits but NaN's).
    let cap = |x: u32| x.min(i32::MAX as u32) as i32;
    let (vlo, vhi, zero) = (_mm256_set1_epi32(cap(lo)), _mm256_set1_epi32(cap(hi)), _mm256_setzero_si256());
    // Per-lane counts of zeros and of values below `lo` (zeros included: `lo >= 1`), kept in
    // vector registers (a true comparison is -1, subtracted), added up once at the end.
    let (mut zeros, mut below) = (zero, zero);
    let mut inside = counts.inside;
    let mut chunks = values.chunks_exact(8);
    for ch in &mut chunks {
        // SAFETY: `ch` holds 8 floats; the caller checked that `out` has room for 8 lanes
        // at `inside` (at most one past every value seen so far).
        unsafe {
            let v = _mm256_loadu_si256(ch.as_ptr().cast());
            let lt = _mm256_cmpgt_epi32(vlo, v);
            let gt = _mm256_cmpgt_epi32(v, vhi);
            zeros = _mm256_sub_epi32(zeros, _mm256_cmpeq_epi32(v, zero));
            below = _mm256_sub_epi32(below, lt);
            let keep = !(_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_or_si256(lt, gt))) as u32) & 0xff;
            let perm = _mm256_loadu_si256(COMPRESS_LUT[keep as usize].as_ptr().cast());
            _mm256_storeu_si256(out.as_mut_ptr().add(inside).cast(), _mm256_permutevar8x32_epi32(v, perm));
            inside += keep.count_ones() as usize;
        }
    }
    let lanes = |acc: __m256i| {
        let mut l = [0u32; 8];
        // SAFETY: `l` holds 8 lanes.
        unsafe { _mm256_storeu_si256(l.as_mut_ptr().cast(), acc) };
        l.iter().map(|&c| c as usize).sum::<usize>()
    };
    let (z, b) = (lanes(zeros), lanes(below));
    counts.zeros += z;
    counts.below += b - z;
    counts.inside = inside;
    window_filter_scalar(chunks.remainder(), lo, hi, out, counts);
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

/// Whether this CPU's compressing store to memory is slow: AMD's (Zen 4 runs
/// `vpcompressd m512{k}` as microcode, far slower than the register form and a store; Intel's
/// Ice Lake runs it at about the register form's rate). Read once.
#[cfg(target_arch = "x86_64")]
fn compress_store_is_slow() -> bool {
    static AMD: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AMD.get_or_init(|| {
        let id = std::arch::x86_64::__cpuid(0);
        // The vendor string "AuthenticAMD" in EBX, EDX, ECX.
        (id.ebx, id.edx, id.ecx) == (0x6874_7541, 0x6974_6e65, 0x444d_4163)
    })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn window_filter_avx512(
    values: &[f32],
    lo: u32,
    hi: u32,
    out: &mut [u32],
    counts: &mut WindowCounts,
    via_register: bool,
) {
    use std::arch::x86_64::*;
    let (vlo, vhi, zero) = (_mm512_set1_epi32(lo as i32), _mm512_set1_epi32(hi as i32), _mm512_setzero_si512());
    // One vector of the pass: the lanes of `live` are values, the others are not counted.
    macro_rules! pass {
        ($v:expr, $live:expr) => {{
            let (v, live): (__m512i, __mmask16) = ($v, $live);
            let z = _mm512_mask_cmpeq_epu32_mask(live, v, zero);
            let b = _mm512_mask_cmplt_epu32_mask(live, v, vlo) & !z;
            let w = _mm512_mask_cmpge_epu32_mask(live, v, vlo) & _mm512_cmple_epu32_mask(v, vhi);
            if via_register {
                // SAFETY: the caller checked that `out` has 16 lanes of room at `inside` (at
                // most one past every value seen so far).
                unsafe {
                    _mm512_storeu_si512(out.as_mut_ptr().add(counts.inside).cast(), _mm512_maskz_compress_epi32(w, v))
                };
            } else {
                // SAFETY: `out` has room for every value kept, so the store of the kept lanes
                // at `inside` stays in bounds.
                unsafe { _mm512_mask_compressstoreu_epi32(out.as_mut_ptr().add(counts.inside).cast(), w, v) };
            }
            counts.zeros += z.count_ones() as usize;
            counts.below += b.count_ones() as usize;
            counts.inside += w.count_ones() as usize;
        }};
    }
    let mut chunks = values.chunks_exact(16);
    for ch in &mut chunks {
        // SAFETY: `ch` holds 16 floats.
        pass!(unsafe { _mm512_loadu_si512(ch.as_ptr().cast()) }, u16::MAX);
    }
    let rest = chunks.remainder();
    if !rest.is_empty() {
        // The ragged end by a masked load (lanes past the end are not read), not value by value.
        let live = (1u16 << rest.len()) - 1;
        // SAFETY: only the `rest.len()` lanes of `live` are read, all inside `rest`.
        pass!(unsafe { _mm512_maskz_loadu_epi32(live, rest.as_ptr().cast()) }, live);
    }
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

/// Columns per register tile of [`sq_dist_tile`] (two AVX-512 registers per row), and the
/// width of the column panels of the transposed pack.
pub(crate) const TILE_COLS: usize = 32;

/// Index of sample `j`, coordinate `c`, in the panel-major transposed pack: samples come in
/// panels of `TILE_COLS`, each panel `D x TILE_COLS` contiguous, so a tile streams through
/// memory in order whatever `D` is.
#[inline(always)]
pub(crate) fn panel_index(d: usize, c: usize, j: usize) -> usize {
    (j / TILE_COLS) * d * TILE_COLS + c * TILE_COLS + j % TILE_COLS
}

/// One register tile: rows `i0..i0 + R` of the packed `z` (row-major, `d` floats a row) against
/// the `W` samples `j0 + off..j0 + off + W` of panel `j0 / TILE_COLS` (`off + W <= TILE_COLS`);
/// writes `max(n_i + m_j - 2 <z_i, w_j>, 0)` to `out[r * out_stride + off + c]`, `n` the row
/// norms (indexed like the rows of `z`), `m` the column norms (indexed like the panel samples).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn sq_dist_tile<const R: usize, const W: usize>(
    z: &[f32],
    d: usize,
    i0: usize,
    row_norms: &[f32],
    panels: &[f32],
    j0: usize,
    off: usize,
    col_norms: &[f32],
    out: &mut [f32],
    out_stride: usize,
) {
    let panel = &panels[j0 * d..(j0 + TILE_COLS) * d];
    let rows = &z[i0 * d..(i0 + R) * d];
    let mut acc = [[0.0f32; W]; R];
    for c in 0..d {
        let col = &panel[c * TILE_COLS + off..c * TILE_COLS + off + W];
        for (r, a) in acc.iter_mut().enumerate() {
            let x = rows[r * d + c];
            for l in 0..W {
                a[l] = x.mul_add(col[l], a[l]);
            }
        }
    }
    let nj = &col_norms[j0 + off..j0 + off + W];
    for (r, a) in acc.iter().enumerate() {
        let ni = row_norms[i0 + r];
        let o = &mut out[r * out_stride + off..r * out_stride + off + W];
        for l in 0..W {
            o[l] = (-2.0f32).mul_add(a[l], ni + nj[l]).max(0.0);
        }
    }
}

/// Squared distances of the rows `i0..i0 + rows` of `z` (squared norms `row_norms`, indexed
/// like the rows) to the samples `j0..j1` of the panel-major pack (see [`panel_index`]; squared
/// norms `col_norms`, indexed like the samples), through the norm expansion on centred data
/// (accurate there) with register tiles, written to `out` (row stride `out_stride`, sample `j`
/// at column `j - j0`). `j0` must start a panel; the ragged end is done sample by sample.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn sq_dist_block(
    z: &[f32],
    d: usize,
    i0: usize,
    rows: usize,
    row_norms: &[f32],
    panels: &[f32],
    j0: usize,
    j1: usize,
    col_norms: &[f32],
    out: &mut [f32],
    out_stride: usize,
) {
    debug_assert_eq!(j0 % TILE_COLS, 0);
    let full = (j1 - j0) / TILE_COLS * TILE_COLS;
    let mut i = 0;
    // Register tiles: 4 rows x 32 samples (8 zmm accumulators) with AVX-512; with AVX2's 16
    // registers, 2 x 32 (8 accumulators, 4 column registers and a broadcast: no spills; a
    // 6 x 16 tile, the classic SGEMM shape, measured 10-25% slower here at D = 800).
    macro_rules! tiles {
        ($r:literal, $w:literal) => {
            while i + $r <= rows {
                for j in (0..full).step_by(TILE_COLS) {
                    for off in (0..TILE_COLS).step_by($w) {
                        let o = &mut out[i * out_stride + j..];
                        sq_dist_tile::<$r, $w>(z, d, i0 + i, row_norms, panels, j0 + j, off, col_norms, o, out_stride);
                    }
                }
                i += $r;
            }
        };
    }
    if multiversion::target::target_cfg_f!(target_feature = "avx512f") {
        tiles!(4, 32);
    } else {
        tiles!(2, 32);
    }
    while i < rows {
        for j in (0..full).step_by(TILE_COLS) {
            let o = &mut out[i * out_stride + j..];
            sq_dist_tile::<1, 32>(z, d, i0 + i, row_norms, panels, j0 + j, 0, col_norms, o, out_stride);
        }
        i += 1;
    }
    for r in 0..rows {
        let zi = &z[(i0 + r) * d..(i0 + r + 1) * d];
        for j in j0 + full..j1 {
            let dot: f32 = (0..d).map(|c| zi[c] * panels[panel_index(d, c, j)]).sum();
            out[r * out_stride + j - j0] = (row_norms[i0 + r] + col_norms[j] - 2.0 * dot).max(0.0);
        }
    }
}

/// Rows and columns of one register tile of [`covariance_rows`]; the row count divides the
/// column count so a tile's rows lie in one column block of the pack.
pub(crate) const COV_ROWS: usize = 4;
/// Coordinates per column block of [`pack_column_blocks`].
pub(crate) const COV_COLS: usize = 16;
/// Samples summed in float32 before a tile is added to its float64 totals.
const COV_CHUNK: usize = 64;

/// Repacks the row-major `z` (`n x d`) into column blocks for [`covariance_rows`]: block `b`
/// holds coordinates `b * COV_COLS..` of every sample, `COV_COLS` floats per sample (zeros past
/// `d`), so a tile streams through two contiguous blocks. `out` holds
/// `d.div_ceil(COV_COLS) * n * COV_COLS` floats.
pub(crate) fn pack_column_blocks(z: &[f32], n: usize, d: usize, out: &mut [f32]) {
    for b in 0..d.div_ceil(COV_COLS) {
        let (c0, w) = (b * COV_COLS, COV_COLS.min(d - b * COV_COLS));
        let block = &mut out[b * n * COV_COLS..(b + 1) * n * COV_COLS];
        for (s, dst) in block.chunks_exact_mut(COV_COLS).enumerate() {
            dst[..w].copy_from_slice(&z[s * d + c0..s * d + c0 + w]);
            dst[w..].fill(0.0);
        }
    }
}

/// The upper block triangle of `Z^T Z` (`d x d`, float64, row-major) from the column-block pack
/// of [`pack_column_blocks`], as a packed GEMM: register tiles of `COV_ROWS x COV_COLS` entries,
/// each sample adding `COV_ROWS` broadcast coordinates times `COV_COLS` contiguous ones, summed
/// in float32 over `COV_CHUNK` samples, then in float64. Every entry on or above the diagonal is
/// written (some below it too; callers mirror the upper triangle). One entry's sum never depends
/// on how the tiles are shared out.
///
/// This call computes the `COV_ROWS` rows from `c1` on (a multiple of `COV_ROWS`) into `rows`
/// (`d` floats per row, as many rows as it holds), so callers can share rows out.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn covariance_rows(blocks: &[f32], n: usize, d: usize, c1: usize, rows: &mut [f64]) {
    debug_assert_eq!(c1 % COV_ROWS, 0);
    let nb = d.div_ceil(COV_COLS);
    let count = (rows.len() / d).min(COV_ROWS);
    let a = &blocks[c1 / COV_COLS * n * COV_COLS..(c1 / COV_COLS + 1) * n * COV_COLS];
    let off = c1 % COV_COLS;
    for b2 in c1 / COV_COLS..nb {
        let c2 = b2 * COV_COLS;
        let cols = COV_COLS.min(d - c2);
        let bb = &blocks[b2 * n * COV_COLS..(b2 + 1) * n * COV_COLS];
        let tile = cov_tile(a, off, bb, n);
        for (r, t) in tile.iter().enumerate().take(count) {
            rows[r * d + c2..r * d + c2 + cols].copy_from_slice(&t[..cols]);
        }
    }
}

#[inline(always)]
fn cov_tile(a: &[f32], off: usize, b: &[f32], n: usize) -> [[f64; COV_COLS]; COV_ROWS] {
    let mut total = [[0.0f64; COV_COLS]; COV_ROWS];
    let mut j = 0;
    while j < n {
        let end = (j + COV_CHUNK).min(n);
        let mut acc = [[0.0f32; COV_COLS]; COV_ROWS];
        let (ac, bc) = (&a[j * COV_COLS..end * COV_COLS], &b[j * COV_COLS..end * COV_COLS]);
        for (ar, br) in ac.chunks_exact(COV_COLS).zip(bc.chunks_exact(COV_COLS)) {
            let x = &ar[off..off + COV_ROWS];
            for r in 0..COV_ROWS {
                for l in 0..COV_COLS {
                    acc[r][l] = x[r].mul_add(br[l], acc[r][l]);
                }
            }
        }
        for (t, a) in total.iter_mut().zip(&acc) {
            for l in 0..COV_COLS {
                t[l] += a[l] as f64;
            }
        }
        j = end;
    }
    total
}
