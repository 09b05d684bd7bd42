"""The authors' way of computing STAC's distances (NumPy + scikit-learn), timed per query.

Called by `cargo bench --bench stac` with the very inputs the Rust kernels get:
    stac_sklearn.py PREV CURR B H K A KEPT GAMMA BW   ->  prints microseconds per query
MMD with sklearn's rbf_kernel, gamma by the median / max-eig rule, KL through sklearn's
tree-based KernelDensity (score_samples), lambda_max by a dense eigendecomposition.
"""
import sys
import time

import numpy as np
from sklearn.metrics.pairwise import euclidean_distances, rbf_kernel
from sklearn.neighbors import KernelDensity


def overlap(path, b, h, k, a, kept, head):
    x = np.fromfile(path, dtype=np.float32).reshape(b, h, a)
    x = x[:, : h - k] if head else x[:, k:]
    return x[:, :, kept].reshape(b, -1)


def stac(x, y, gamma_rule, bw_rule):
    z = np.concatenate([x, y])
    lam = None
    if "max_eig" in (gamma_rule, bw_rule):
        lam = np.linalg.eigvalsh(np.cov(z.T, ddof=1)).max()
    if gamma_rule == "median":
        d = euclidean_distances(z, z, squared=True)
        d = d[np.triu_indices_from(d, 1)]
        gamma = 1.0 / (2.0 * np.median(d[d > 0]))
    elif gamma_rule == "inverse_dim":
        gamma = 1.0 / x.shape[1]
    elif gamma_rule == "max_eig":
        gamma = 1.0 / lam
    else:
        gamma = float(gamma_rule)
    mmd = rbf_kernel(x, x, gamma).mean() + rbf_kernel(y, y, gamma).mean() - 2 * rbf_kernel(x, y, gamma).mean()
    bw = np.sqrt(lam) if bw_rule == "max_eig" else float(bw_rule)
    p = KernelDensity(bandwidth=bw).fit(y)
    q = KernelDensity(bandwidth=bw).fit(x)
    forward = np.mean(p.score_samples(y) - q.score_samples(y))
    reverse = np.mean(q.score_samples(x) - p.score_samples(x))
    return mmd, forward, reverse


def main():
    prev, curr, b, h, k, a, kept, gamma_rule, bw_rule = sys.argv[1:10]
    b, h, k, a = int(b), int(h), int(k), int(a)
    kept = [int(v) for v in kept.split(",")]
    x = overlap(prev, b, h, k, a, kept, head=False)
    y = overlap(curr, b, h, k, a, kept, head=True)
    stac(x, y, gamma_rule, bw_rule)  # warm-up
    times = []
    start = time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - start < 2.0 and len(times) < 200):
        t = time.perf_counter()
        stac(x, y, gamma_rule, bw_rule)
        times.append(time.perf_counter() - t)
    print(f"{np.median(times) * 1e6:.1f}")


if __name__ == "__main__":
    main()
