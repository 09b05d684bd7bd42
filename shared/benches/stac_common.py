"""What the two Python STAC timings share (stac_numpy.py, stac_sklearn.py): their arguments,
the query's two overlapping windows read from the files `cargo bench --bench stac` writes, the
kernel-scale rules and the timing loop.
    SCRIPT PREV CURR B H K A KEPT GAMMA BW
PREV and CURR are raw float32 [B, H, A] batches; the windows are PREV's last H - K steps and
CURR's first H - K, the action dimensions KEPT (comma-separated), flattened per sample. GAMMA
is median | inverse_dim | max_eig | a number; BW is max_eig | a number.
"""
import sys
import time

import numpy as np


def overlap(path, b, h, k, a, kept, head, contiguous):
    """One batch's window, [B, (H - K) * len(KEPT)]: the first H - K steps when `head`, else
    the last; copied into C order when `contiguous`."""
    x = np.fromfile(path, dtype=np.float32).reshape(b, h, a)
    x = x[:, : h - k] if head else x[:, k:]
    x = x[:, :, kept].reshape(b, -1)
    return np.ascontiguousarray(x) if contiguous else x


def query(argv, contiguous):
    """(x, y, gamma_rule, bw_rule) of the command line `argv` (without the script name)."""
    prev, curr, b, h, k, a, kept, gamma_rule, bw_rule = argv[:9]
    b, h, k, a = int(b), int(h), int(k), int(a)
    kept = [int(v) for v in kept.split(",")]
    x = overlap(prev, b, h, k, a, kept, head=False, contiguous=contiguous)
    y = overlap(curr, b, h, k, a, kept, head=True, contiguous=contiguous)
    return x, y, gamma_rule, bw_rule


def max_eig(z):
    """Largest eigenvalue of the sample covariance of the rows of `z`."""
    return float(np.linalg.eigvalsh(np.cov(z.T, ddof=1)).max())


def needs_max_eig(gamma_rule, bw_rule):
    """Whether either rule uses the covariance's largest eigenvalue."""
    return "max_eig" in (gamma_rule, bw_rule)


def kernel_scale(gamma_rule, dim, lam, squared_distances):
    """The MMD kernel's gamma: `median` takes 1 / (2 median) of the positive pairwise squared
    distances (`squared_distances()`, the full matrix, is called only for it)."""
    if gamma_rule == "median":
        d = squared_distances()
        u = d[np.triu_indices_from(d, 1)]
        return 1.0 / (2.0 * np.median(u[u > 0]))
    if gamma_rule == "inverse_dim":
        return 1.0 / dim
    if gamma_rule == "max_eig":
        return 1.0 / lam
    return float(gamma_rule)


def bandwidth(bw_rule, lam):
    """The KDE bandwidth: sqrt(lambda_max) or the number given."""
    return np.sqrt(lam) if bw_rule == "max_eig" else float(bw_rule)


def timed(f):
    """Seconds one call of `f` takes."""
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def times(f, at_least):
    """After one warm-up call, `at_least` timed calls of `f`, more while under 2 s (200 at most)."""
    f()
    out = []
    start = time.perf_counter()
    while len(out) < at_least or (time.perf_counter() - start < 2.0 and len(out) < 200):
        out.append(timed(f))
    return out


def run(stac, contiguous, at_least, summary):
    """Times `stac(x, y, gamma_rule, bw_rule)` on the command line's query and prints
    `summary(seconds)` in microseconds, one decimal."""
    x, y, gamma_rule, bw_rule = query(sys.argv[1:], contiguous)
    print(f"{summary(times(lambda: stac(x, y, gamma_rule, bw_rule), at_least)) * 1e6:.1f}")
