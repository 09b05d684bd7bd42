//! The top eigenvalue of a symmetric positive semi-definite operator by Lanczos iteration
//! with full re-orthogonalisation: a few matrix-vector products instead of a dense
//! eigendecomposition per query.

/// A symmetric linear operator applied to float64 vectors.
pub(crate) trait SymmetricOperator {
    /// Its dimension.
    fn dim(&self) -> usize;
    /// `out = A v`.
    fn apply(&self, v: &[f64], out: &mut [f64]);
}

/// Most Lanczos steps taken; the top Ritz value of well-separated spectra settles far sooner.
pub(crate) const MAX_STEPS: usize = 64;

/// Reusable buffers for [`lambda_max`], sized once for the largest operator.
#[derive(Debug, Clone)]
pub(crate) struct LanczosBuffers {
    basis: Vec<f64>,
    w: Vec<f64>,
    alpha: [f64; MAX_STEPS],
    beta: [f64; MAX_STEPS],
}

impl LanczosBuffers {
    pub(crate) fn new(max_dim: usize) -> Self {
        let steps = max_dim.min(MAX_STEPS);
        Self {
            basis: vec![0.0; (steps + 1) * max_dim],
            w: vec![0.0; max_dim],
            alpha: [0.0; MAX_STEPS],
            beta: [0.0; MAX_STEPS],
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The largest eigenvalue of `op` (0 for the zero operator).
pub(crate) fn lambda_max(op: &impl SymmetricOperator, buf: &mut LanczosBuffers) -> f64 {
    let n = op.dim();
    let steps = n.min(MAX_STEPS);
    // A fixed pseudo-random start: the all-ones vector is in the null space of a centred Gram.
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    let q0 = &mut buf.basis[..n];
    for v in q0.iter_mut() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        *v = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
    }
    let norm = dot(q0, q0).sqrt();
    q0.iter_mut().for_each(|v| *v /= norm);

    let mut theta = 0.0f64;
    for j in 0..steps {
        let (done, rest) = buf.basis.split_at_mut((j + 1) * n);
        let qj = &done[j * n..];
        let w = &mut buf.w[..n];
        op.apply(qj, w);
        let a = dot(qj, w);
        buf.alpha[j] = a;
        // Full re-orthogonalisation against every basis vector (twice is enough, once usually is).
        for _ in 0..2 {
            for i in 0..=j {
                let qi = &done[i * n..(i + 1) * n];
                let c = dot(qi, w);
                w.iter_mut().zip(qi).for_each(|(x, q)| *x -= c * q);
            }
        }
        let b = dot(w, w).sqrt();
        let previous = theta;
        theta = tridiagonal_max_eigenvalue(&buf.alpha[..=j], &buf.beta[..j]);
        let settled = j > 0 && (theta - previous).abs() <= 1e-12 * theta.abs();
        if settled || b <= 1e-10 * theta.abs().max(f64::MIN_POSITIVE) || j + 1 == steps {
            break;
        }
        buf.beta[j] = b;
        let next = &mut rest[..n];
        next.iter_mut().zip(w.iter()).for_each(|(q, x)| *q = x / b);
    }
    theta.max(0.0)
}

/// The largest eigenvalue of the symmetric tridiagonal matrix with diagonal `alpha` and
/// off-diagonal `beta`, by bisection on the Sturm sequence.
fn tridiagonal_max_eigenvalue(alpha: &[f64], beta: &[f64]) -> f64 {
    let m = alpha.len();
    let radius = |i: usize| {
        let left = if i > 0 { beta[i - 1].abs() } else { 0.0 };
        let right = if i + 1 < m { beta[i].abs() } else { 0.0 };
        left + right
    };
    let mut lo = (0..m).map(|i| alpha[i] - radius(i)).fold(f64::INFINITY, f64::min);
    let mut hi = (0..m).map(|i| alpha[i] + radius(i)).fold(f64::NEG_INFINITY, f64::max);
    let tiny = f64::EPSILON * (hi.abs() + lo.abs()).max(f64::MIN_POSITIVE);
    // Number of eigenvalues strictly below x.
    let below = |x: f64| {
        let mut count = 0;
        let mut d = alpha[0] - x;
        if d < 0.0 {
            count += 1;
        }
        for i in 1..m {
            let dd = if d == 0.0 { tiny } else { d };
            d = alpha[i] - x - beta[i - 1] * beta[i - 1] / dd;
            if d < 0.0 {
                count += 1;
            }
        }
        count
    };
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if below(mid) == m {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Dense {
        n: usize,
        m: Vec<f64>,
    }
    impl SymmetricOperator for Dense {
        fn dim(&self) -> usize {
            self.n
        }
        fn apply(&self, v: &[f64], out: &mut [f64]) {
            for (i, o) in out[..self.n].iter_mut().enumerate() {
                *o = (0..self.n).map(|j| self.m[i * self.n + j] * v[j]).sum();
            }
        }
    }

    #[test]
    fn finds_the_top_of_a_known_spectrum() {
        // diag(1..=n) rotated by a Householder reflection: eigenvalues 1..=n.
        let n = 40;
        let u: Vec<f64> = (0..n).map(|i| ((i * 7 % 11) as f64 - 5.0) / 10.0).collect();
        let uu = dot(&u, &u);
        let mut m = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                let mut acc = 0.0;
                for k in 0..n {
                    let hik = if i == k { 1.0 } else { 0.0 } - 2.0 * u[i] * u[k] / uu;
                    let hjk = if j == k { 1.0 } else { 0.0 } - 2.0 * u[j] * u[k] / uu;
                    acc += hik * (k + 1) as f64 * hjk;
                }
                m[i * n + j] = acc;
            }
        }
        let mut buf = LanczosBuffers::new(n);
        let l = lambda_max(&Dense { n, m }, &mut buf);
        assert!((l - n as f64).abs() < 1e-9, "{l}");
    }

    #[test]
    fn agrees_with_nalgebras_dense_eigendecomposition() {
        // Sample covariances Z^T Z / (n - 1) of seeded data (the max_eig rule's matrix), with a
        // clustered and a spread spectrum: Lanczos' top eigenvalue against nalgebra's
        // SymmetricEigen (an independent, allocating dense solver).
        use rand::{RngExt, SeedableRng};
        for (seed, n, d, spread) in [(1u64, 64, 12, 1.0), (2, 40, 30, 5.0), (3, 200, 72, 0.2)] {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let scale: Vec<f64> = (0..d).map(|j| 1.0 + spread * j as f64 / d as f64).collect();
            let z = nalgebra::DMatrix::<f64>::from_fn(n, d, |_, j| (rng.random::<f64>() - 0.5) * scale[j]);
            let cov = z.transpose() * &z / (n as f64 - 1.0);
            let want = nalgebra::SymmetricEigen::new(cov.clone()).eigenvalues.max();
            let dense = Dense { n: d, m: (0..d * d).map(|i| cov[(i / d, i % d)]).collect() };
            let got = lambda_max(&dense, &mut LanczosBuffers::new(d));
            assert!((got - want).abs() <= 1e-9 * want, "seed {seed}: Lanczos {got}, nalgebra {want}");
        }
    }

    #[test]
    fn tridiagonal_bisection() {
        // [[2, 1], [1, 2]] has eigenvalues 1 and 3.
        assert!((tridiagonal_max_eigenvalue(&[2.0, 2.0], &[1.0]) - 3.0).abs() < 1e-12);
        assert!((tridiagonal_max_eigenvalue(&[5.0], &[]) - 5.0).abs() < 1e-12);
    }
}
