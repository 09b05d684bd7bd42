"""STAC and its baselines in NumPy, written straight from method-facts.md (float64).

Independent of the Rust code: full squared-distance matrices, np.median, np.linalg.eigvalsh of
np.cov(ddof=1), and a hand-written log-sum-exp for the KDE log densities.
"""

import numpy as np


def overlap(prev, curr, k, mask):
    """prev[:, k:h, mask] and curr[:, 0:h-k, mask], each flattened per sample."""
    h = prev.shape[1]
    x = prev[:, k:h, :][:, :, mask].reshape(prev.shape[0], -1).astype(np.float64)
    y = curr[:, 0:h - k, :][:, :, mask].reshape(curr.shape[0], -1).astype(np.float64)
    return x, y


def sq_dists(a, b):
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d, 0.0)


def logsumexp_rows(m):
    top = m.max(axis=1, keepdims=True)
    return (top + np.log(np.exp(m - top).sum(axis=1, keepdims=True)))[:, 0]


def lambda_max(z):
    return np.linalg.eigvalsh(np.cov(z.T, ddof=1).reshape(z.shape[1], z.shape[1])).max()


def gamma_of(rule, x, y):
    z = np.vstack([x, y])
    if rule == "inverse_dim":
        return 1.0 / x.shape[1]
    if rule == "median":
        d = sq_dists(z, z)
        upper = d[np.triu_indices(len(z), 1)]
        return 1.0 / (2.0 * np.median(upper[upper > 0]))
    if rule == "max_eig":
        return 1.0 / lambda_max(z)
    return float(rule)


def bandwidth_of(rule, x, y):
    if rule == "max_eig":
        return np.sqrt(lambda_max(np.vstack([x, y])))
    return float(rule)


def stac(x, y, gamma_rule, bw_rule):
    """(mmd, kl_forward, kl_reverse, gamma, bandwidth) for prev overlap x and curr overlap y."""
    dxx, dyy, dxy = sq_dists(x, x), sq_dists(y, y), sq_dists(x, y)
    g = gamma_of(gamma_rule, x, y)
    mmd = np.exp(-g * dxx).mean() + np.exp(-g * dyy).mean() - 2.0 * np.exp(-g * dxy).mean()
    bw = bandwidth_of(bw_rule, x, y)
    s = 1.0 / (2.0 * bw * bw)
    n1, n2 = len(x), len(y)
    # p: KDE fitted on curr (y); q: KDE fitted on prev (x); the Gaussian constants cancel.
    log_p_y = logsumexp_rows(-s * dyy) - np.log(n2)
    log_q_y = logsumexp_rows(-s * dxy.T) - np.log(n1)
    log_q_x = logsumexp_rows(-s * dxx) - np.log(n1)
    log_p_x = logsumexp_rows(-s * dxy) - np.log(n2)
    forward = np.mean(log_p_y - log_q_y)
    reverse = np.mean(log_q_x - log_p_x)
    return mmd, forward, reverse, g, bw


def temporal_min(prev_executed, curr, k, mask):
    h = curr.shape[1]
    x = prev_executed[k:h][:, mask].reshape(-1).astype(np.float64)
    y = curr[:, 0:h - k, :][:, :, mask].reshape(curr.shape[0], -1).astype(np.float64)
    return ((y - x[None, :]) ** 2).mean(axis=1).min()


def output_variance(curr, mask):
    return curr[:, :, mask].astype(np.float64).var(axis=0, ddof=0).mean()


def cumulative(values):
    return np.cumsum(np.maximum(values, 0.0))
