"""The authors' way of computing STAC's distances (NumPy + scikit-learn), timed per query.

Called by `cargo bench --bench stac` with the very inputs the Rust kernels get (stac_common.py):
    stac_sklearn.py PREV CURR B H K A KEPT GAMMA BW   ->  prints microseconds per query
MMD with sklearn's rbf_kernel, gamma by the median / max-eig rule, KL through sklearn's
tree-based KernelDensity (score_samples), lambda_max by a dense eigendecomposition.
"""
import numpy as np
from sklearn.metrics.pairwise import euclidean_distances, rbf_kernel
from sklearn.neighbors import KernelDensity

from stac_common import bandwidth, kernel_scale, max_eig, needs_max_eig, run


def stac(x, y, gamma_rule, bw_rule):
    z = np.concatenate([x, y])
    lam = max_eig(z) if needs_max_eig(gamma_rule, bw_rule) else None
    gamma = kernel_scale(gamma_rule, x.shape[1], lam, lambda: euclidean_distances(z, z, squared=True))
    mmd = rbf_kernel(x, x, gamma).mean() + rbf_kernel(y, y, gamma).mean() - 2 * rbf_kernel(x, y, gamma).mean()
    bw = bandwidth(bw_rule, lam)
    p = KernelDensity(bandwidth=bw).fit(y)
    q = KernelDensity(bandwidth=bw).fit(x)
    forward = np.mean(p.score_samples(y) - q.score_samples(y))
    reverse = np.mean(q.score_samples(x) - p.score_samples(x))
    return mmd, forward, reverse


def main():
    run(stac, contiguous=False, at_least=5, summary=np.median)


if __name__ == "__main__":
    main()
