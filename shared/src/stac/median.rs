//! numpy's median of the pooled nonzero pairwise squared distances, in O(n) and mostly in
//! one vectorised pass: a seeded sample of the pairs brackets the median, one filtering pass
//! counts what lies below the bracket and keeps what lies inside, and a selection inside the
//! bracket finds the exact value. An unlucky bracket falls back to selecting over all pairs,
//! so the result is always exact.

use super::kernels::{WindowCounts, window_filter};

/// Pairs sampled to bracket the median; the bracket then holds about 6% of all pairs.
const SAMPLES: usize = 4096;
/// Consecutive pairs of one row taken at each sampled position (one cache line).
const RUN: usize = 4;
/// Bracket half-width in standard deviations of the sample median's rank.
const BRACKET_SIGMAS: f64 = 4.0;

/// Reusable buffers for [`PairMedian::median`].
#[derive(Debug, Clone)]
pub(crate) struct PairMedian {
    sample: Vec<u32>,
    window: Vec<u32>,
}

impl PairMedian {
    /// Buffers for up to `max_points` pooled samples.
    pub(crate) fn new(max_points: usize) -> Self {
        let pairs = max_points * max_points.saturating_sub(1) / 2;
        // The sample's count varies around SAMPLES (random gaps); twice that is never reached in
        // practice and caps it. 16 spare slots: the vector filters store whole registers (8
        // lanes with AVX2, 16 with AVX-512).
        Self { sample: Vec::with_capacity(2 * SAMPLES), window: vec![0; pairs + 16] }
    }

    /// The median over every pair `i < j` of `n` points of the nonzero squared distances,
    /// where `row(i)` holds the distances from point `i` to points `i + 1..n`. `None` when
    /// every distance is zero.
    ///
    /// Some of the pairs may come presorted: `filter_row(i)` is the part of `row(i)` still to
    /// scan (all of it when nothing is presorted), and `presorted` holds the bits of the other
    /// pairs' nonzero distances in ascending order, `presorted_zeros` the number of their zeros.
    /// The result is the same exact order statistic however the pairs are split.
    pub(crate) fn median<'a, 'b>(
        &mut self,
        n: usize,
        row: impl Fn(usize) -> &'a [f32],
        filter_row: impl Fn(usize) -> &'b [f32],
        presorted: &[u32],
        presorted_zeros: usize,
    ) -> Option<f64> {
        let pairs = n * n.saturating_sub(1) / 2;
        let part = Presorted { filter_row, values: presorted, zeros: presorted_zeros };
        if pairs > 4 * SAMPLES
            && let Some((lo, hi)) = self.bracket(n, &row)
        {
            let counts = self.filter(n, &part, lo, hi);
            let nonzero = pairs - counts.zeros;
            if nonzero == 0 {
                return None;
            }
            let (r1, r2) = ((nonzero - 1) / 2, nonzero / 2);
            if counts.below <= r1 && r2 < counts.below + counts.inside {
                return Some(select_pair(&mut self.window[..counts.inside], r1 - counts.below, r2 - counts.below));
            }
        }
        let counts = self.filter(n, &part, 1, u32::MAX);
        if counts.inside == 0 {
            return None;
        }
        let (r1, r2) = ((counts.inside - 1) / 2, counts.inside / 2);
        Some(select_pair(&mut self.window[..counts.inside], r1, r2))
    }

    /// Bit patterns `lo..=hi` that contain the median with high probability, from a sample of
    /// about `SAMPLES` pairs taken in ascending order, `RUN` neighbours of one row at a time at
    /// seeded random gaps (mean `RUN * pairs / SAMPLES`): a stratified sample, as good as a
    /// uniform one for the bracket, that reads a quarter of the cache lines in address order
    /// (the matrix is out of cache by now, and a random read over it costs a miss each).
    fn bracket<'a>(&mut self, n: usize, row: &impl Fn(usize) -> &'a [f32]) -> Option<(u32, u32)> {
        self.sample.clear();
        let pairs = n * (n - 1) / 2;
        let step = RUN * pairs / SAMPLES;
        if step == 0 {
            return None;
        }
        let mut state: u64 = 0x2545_F491_4F6C_DD1D;
        let mut gap = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            // Uniform on 1..2 step (mean step), by a multiply-shift of the high bits.
            1 + (((state >> 32) * (2 * step as u64 - 1)) >> 32) as usize
        };
        let (mut i, mut row_start, mut row_len) = (0, 0, n - 1);
        let mut pos = gap() - 1;
        while pos < pairs && self.sample.len() + RUN <= self.sample.capacity() {
            while pos >= row_start + row_len {
                row_start += row_len;
                row_len -= 1;
                i += 1;
            }
            let r = row(i);
            for &x in &r[pos - row_start..(pos - row_start + RUN).min(row_len)] {
                let v = x.to_bits();
                if v != 0 {
                    self.sample.push(v);
                }
            }
            pos += RUN - 1 + gap();
        }
        let m = self.sample.len();
        if m < SAMPLES / 2 {
            return None;
        }
        let half_width = BRACKET_SIGMAS * (0.25 / m as f64).sqrt();
        let r_lo = ((0.5 - half_width) * m as f64).floor().max(0.0) as usize;
        let r_hi = (((0.5 + half_width) * m as f64).ceil() as usize).min(m - 1);
        let (_, lo, right) = self.sample.select_nth_unstable(r_lo);
        let lo = *lo;
        let (_, hi, _) = right.select_nth_unstable(r_hi - r_lo - 1);
        Some((lo, *hi))
    }

    /// Counts zeros and nonzero values below `lo` over all pairs, and gathers those in
    /// `lo..=hi` (`lo >= 1`) into the window: the presorted ones by two binary searches.
    fn filter<'b, F: Fn(usize) -> &'b [f32]>(
        &mut self,
        n: usize,
        part: &Presorted<'_, F>,
        lo: u32,
        hi: u32,
    ) -> WindowCounts {
        let first = part.values.partition_point(|&v| v < lo);
        let end = part.values.partition_point(|&v| v <= hi);
        let inside = end.max(first) - first;
        self.window[..inside].copy_from_slice(&part.values[first..first + inside]);
        let mut counts = WindowCounts { zeros: part.zeros, below: first, inside };
        for i in 0..n {
            window_filter((part.filter_row)(i), lo, hi, &mut self.window, &mut counts);
        }
        counts
    }
}

/// The split of the pairs given to [`PairMedian::median`].
struct Presorted<'v, F> {
    filter_row: F,
    values: &'v [u32],
    zeros: usize,
}

/// Sorts non-negative float bit patterns (sign bit clear) ascending by a least-significant-digit
/// radix sort: one counting pass for three digits of 11, 10 and 10 bits, then three scatter
/// passes through `scratch` (at least as long as `values`). Allocates nothing.
pub(crate) fn radix_sort_bits(values: &mut [u32], scratch: &mut [u32]) {
    const DIGITS: [(u32, usize); 3] = [(0, 11), (11, 10), (21, 10)];
    let scratch = &mut scratch[..values.len()];
    let mut counts = [[0usize; 1 << 11]; 3];
    for &v in values.iter() {
        for (c, &(shift, bits)) in counts.iter_mut().zip(&DIGITS) {
            c[((v >> shift) as usize) & ((1 << bits) - 1)] += 1;
        }
    }
    let (mut src, mut dst) = (values, scratch);
    for (c, &(shift, bits)) in counts.iter_mut().zip(&DIGITS) {
        let mut total = 0;
        for slot in c[..1 << bits].iter_mut() {
            let n = *slot;
            *slot = total;
            total += n;
        }
        for &v in src.iter() {
            let slot = &mut c[((v >> shift) as usize) & ((1 << bits) - 1)];
            dst[*slot] = v;
            *slot += 1;
        }
        std::mem::swap(&mut src, &mut dst);
    }
    // Three passes leave the sorted values in `scratch`: copy them back.
    dst.copy_from_slice(src);
}

/// numpy's median from the order statistics at ranks `r1 <= r2` (equal for an odd count).
fn select_pair(values: &mut [u32], r1: usize, r2: usize) -> f64 {
    let (left, upper, _) = values.select_nth_unstable(r2);
    let upper = f32::from_bits(*upper) as f64;
    if r1 == r2 {
        return upper;
    }
    let lower = f32::from_bits(*left.iter().max().expect("r1 < r2 leaves a left part")) as f64;
    0.5 * (lower + upper)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn median_by_sorting(v: &[f32]) -> Option<f64> {
        let mut nz: Vec<f64> = v.iter().filter(|&&x| x > 0.0).map(|&x| x as f64).collect();
        if nz.is_empty() {
            return None;
        }
        nz.sort_by(f64::total_cmp);
        let m = nz.len();
        Some(if m % 2 == 1 { nz[m / 2] } else { 0.5 * (nz[m / 2 - 1] + nz[m / 2]) })
    }

    /// Upper-triangle rows of an n x n "distance" matrix with some zeros and ties.
    fn rows(n: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut s = seed;
        (0..n)
            .map(|i| {
                (i + 1..n)
                    .map(|_| {
                        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                        let u = (s >> 40) as u32;
                        if u.is_multiple_of(17) { 0.0 } else { (u % 5000) as f32 * 0.25 }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn matches_sorting_small_and_large() {
        for (n, seed) in [(2usize, 1u64), (3, 2), (40, 3), (200, 4), (512, 5), (513, 6)] {
            let r = rows(n, seed);
            let flat: Vec<f32> = r.iter().flatten().copied().collect();
            let mut pm = PairMedian::new(n);
            let want = median_by_sorting(&flat);
            assert_eq!(pm.median(n, |i| &r[i], |i| &r[i], &[], 0), want, "n = {n}");
            // The first half of the rows presorted, the rest scanned: the same order statistic.
            let half = n / 2;
            let mut sorted: Vec<u32> = r[..half].iter().flatten().filter(|&&v| v > 0.0).map(|v| v.to_bits()).collect();
            let zeros = r[..half].iter().flatten().filter(|&&v| v == 0.0).count();
            sorted.sort_unstable();
            let scan = |i: usize| if i < half { &r[i][..0] } else { &r[i][..] };
            assert_eq!(pm.median(n, |i| &r[i], scan, &sorted, zeros), want, "n = {n}, presorted");
        }
    }

    #[test]
    fn radix_sort_sorts() {
        for (len, seed) in [(0usize, 1u64), (1, 2), (37, 3), (5000, 4)] {
            let mut s = seed;
            let mut v: Vec<u32> = (0..len)
                .map(|_| {
                    s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    // Non-negative floats, ties included.
                    f32::from_bits(((s >> 33) as u32) & 0x7f7f_ffff).to_bits() & !0xff
                })
                .collect();
            let mut want = v.clone();
            want.sort_unstable();
            let mut scratch = vec![0u32; len];
            radix_sort_bits(&mut v, &mut scratch);
            assert_eq!(v, want, "len {len}");
        }
    }

    #[test]
    fn all_zero_has_no_median() {
        let r: Vec<Vec<f32>> = (0..300).map(|i| vec![0.0; 299 - i]).collect();
        let mut pm = PairMedian::new(300);
        assert_eq!(pm.median(300, |i| &r[i], |i| &r[i], &[], 0), None);
    }

    #[test]
    fn scalar_and_vector_filters_agree() {
        let v: Vec<f32> = (0..1003).map(|i| ((i * 37) % 101) as f32).collect();
        // A window inside the values, the fallback's whole range, and one above every value.
        for (lo, hi) in [(10.0f32.to_bits(), 60.0f32.to_bits()), (1, u32::MAX), (200.0f32.to_bits(), u32::MAX)] {
            // Room for the 16-lane stores of the AVX-512 filter (and the 8-lane ones of AVX2),
            // so the machine's vector path is the one tested; counts carried in from an
            // earlier pass are added to.
            let (mut a, mut b) = (vec![0u32; 1022], vec![0u32; 1022]);
            let start = WindowCounts { zeros: 1, below: 2, inside: 3 };
            let (mut ca, mut cb) = (start, start);
            window_filter(&v, lo, hi, &mut a, &mut ca);
            super::super::kernels::window_filter_scalar_for_tests(&v, lo, hi, &mut b, &mut cb);
            assert_eq!((ca.zeros, ca.below, ca.inside), (cb.zeros, cb.below, cb.inside));
            assert_eq!(a[..ca.inside], b[..cb.inside]);
        }
    }
}
