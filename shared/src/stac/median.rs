//! The median of non-negative floats by O(n) selection.

/// The median (numpy's: the mean of the two middle values for an even count) of
/// non-negative floats given as their IEEE bit patterns, which order like the floats.
/// Reorders `bits`; `None` when empty.
pub(crate) fn median_of_nonnegative(bits: &mut [u32]) -> Option<f64> {
    let n = bits.len();
    if n == 0 {
        return None;
    }
    let mid = n / 2;
    let (left, upper, _) = bits.select_nth_unstable(mid);
    let upper = f32::from_bits(*upper) as f64;
    if n % 2 == 1 {
        return Some(upper);
    }
    let lower = f32::from_bits(*left.iter().max().expect("even count has a left half")) as f64;
    Some(0.5 * (lower + upper))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_sorted_definition() {
        let vals = [3.0f32, 0.5, 9.0, 1.0, 7.5, 2.0];
        let mut bits: Vec<u32> = vals.iter().map(|v| v.to_bits()).collect();
        assert_eq!(median_of_nonnegative(&mut bits), Some(2.5));
        let mut bits: Vec<u32> = vals[..5].iter().map(|v| v.to_bits()).collect();
        assert_eq!(median_of_nonnegative(&mut bits), Some(3.0));
        assert_eq!(median_of_nonnegative(&mut []), None);
    }
}
