"""STAC's distances in ten lines of vectorised NumPy float32, timed per query: the
alternative the issue compares against (one GEMM for the squared distances, logsumexp for the
KDE), beside the authors' scikit-learn way (stac_sklearn.py). Same arguments:
    stac_numpy.py PREV CURR B H K A KEPT GAMMA BW   ->  prints min microseconds per query
    stac_numpy.py --floor                            ->  prints "SGEMM_GFLOPS EXP_PER_S"
(the machine's single-thread float32 GEMM rate, 1024^3, and float32 exp rate over 1e7 values;
run with OPENBLAS_NUM_THREADS=1).
"""
import sys
import time

import numpy as np
from scipy.special import logsumexp


def overlap(path, b, h, k, a, kept, head):
    x = np.fromfile(path, dtype=np.float32).reshape(b, h, a)
    x = x[:, : h - k] if head else x[:, k:]
    return np.ascontiguousarray(x[:, :, kept].reshape(b, -1))


def stac(x, y, gamma_rule, bw_rule):
    b1, z = len(x), np.concatenate([x, y])
    z = z - z.mean(axis=0)
    n2 = np.einsum("ij,ij->i", z, z)
    d = np.maximum(n2[:, None] + n2[None, :] - 2.0 * (z @ z.T), 0.0)
    lam = None
    if "max_eig" in (gamma_rule, bw_rule):
        lam = float(np.linalg.eigvalsh(np.cov(z.T, ddof=1)).max())
    if gamma_rule == "median":
        u = d[np.triu_indices_from(d, 1)]
        gamma = 1.0 / (2.0 * np.median(u[u > 0]))
    elif gamma_rule == "inverse_dim":
        gamma = 1.0 / x.shape[1]
    elif gamma_rule == "max_eig":
        gamma = 1.0 / lam
    else:
        gamma = float(gamma_rule)
    dxx, dyy, dxy = d[:b1, :b1], d[b1:, b1:], d[:b1, b1:]
    g = np.float32(gamma)
    mmd = np.exp(-g * dxx).mean() + np.exp(-g * dyy).mean() - 2 * np.exp(-g * dxy).mean()
    bw = np.sqrt(lam) if bw_rule == "max_eig" else float(bw_rule)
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


def timed(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def main():
    if sys.argv[1:2] == ["--floor"]:
        floor()
        return
    prev, curr, b, h, k, a, kept, gamma_rule, bw_rule = sys.argv[1:10]
    b, h, k, a = int(b), int(h), int(k), int(a)
    kept = [int(v) for v in kept.split(",")]
    x = overlap(prev, b, h, k, a, kept, head=False)
    y = overlap(curr, b, h, k, a, kept, head=True)
    stac(x, y, gamma_rule, bw_rule)  # warm-up
    times = []
    start = time.perf_counter()
    while len(times) < 9 or (time.perf_counter() - start < 2.0 and len(times) < 200):
        times.append(timed(lambda: stac(x, y, gamma_rule, bw_rule)))
    print(f"{min(times) * 1e6:.1f}")


if __name__ == "__main__":
    main()
