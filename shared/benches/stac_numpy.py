"""STAC's distances in ten lines of vectorised NumPy float32, timed per query: the
alternative the issue compares against (one GEMM for the squared distances, logsumexp for the
KDE), beside the authors' scikit-learn way (stac_sklearn.py). Same arguments (stac_common.py):
    stac_numpy.py PREV CURR B H K A KEPT GAMMA BW   ->  prints min microseconds per query
    stac_numpy.py --floor                            ->  prints "SGEMM_GFLOPS EXP_PER_S"
(the machine's single-thread float32 GEMM rate, 1024^3, and float32 exp rate over 1e7 values;
run with OPENBLAS_NUM_THREADS=1).
"""
import sys

import numpy as np
from scipy.special import logsumexp

from stac_common import bandwidth, kernel_scale, max_eig, needs_max_eig, run, timed


def stac(x, y, gamma_rule, bw_rule):
    b1, z = len(x), np.concatenate([x, y])
    z = z - z.mean(axis=0)
    n2 = np.einsum("ij,ij->i", z, z)
    d = np.maximum(n2[:, None] + n2[None, :] - 2.0 * (z @ z.T), 0.0)
    lam = max_eig(z) if needs_max_eig(gamma_rule, bw_rule) else None
    gamma = kernel_scale(gamma_rule, x.shape[1], lam, lambda: d)
    dxx, dyy, dxy = d[:b1, :b1], d[b1:, b1:], d[:b1, b1:]
    g = np.float32(gamma)
    mmd = np.exp(-g * dxx).mean() + np.exp(-g * dyy).mean() - 2 * np.exp(-g * dxy).mean()
    bw = bandwidth(bw_rule, lam)
    s = np.float32(0.5 / bw**2)
    lp_y, lq_y = logsumexp(-s * dyy, axis=1), logsumexp(-s * dxy, axis=0)
    lq_x, lp_x = logsumexp(-s * dxx, axis=1), logsumexp(-s * dxy, axis=1)
    ln1, ln2 = np.log(len(x)), np.log(len(y))
    forward = np.mean((lp_y - ln2) - (lq_y - ln1))
    reverse = np.mean((lq_x - ln1) - (lp_x - ln2))
    return mmd, forward, reverse


def floor():
    a = np.random.default_rng(0).random((1024, 1024), dtype=np.float32)
    best = min(timed(lambda: a @ a) for _ in range(7))
    x = -10.0 * np.random.default_rng(1).random(10**7, dtype=np.float32)
    best_exp = min(timed(lambda: np.exp(x)) for _ in range(5))
    print(f"{2 * 1024**3 / best / 1e9:.2f} {1e7 / best_exp:.4g}")


def main():
    if sys.argv[1:2] == ["--floor"]:
        floor()
        return
    run(stac, contiguous=True, at_least=9, summary=min)


if __name__ == "__main__":
    main()
