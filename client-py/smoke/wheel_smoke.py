"""Smoke test of the installed `sentinel-robot-monitor` wheel (scripts/test-wheel.sh runs it in a fresh
virtualenv): the package imports from site-packages, says its version, computes the offline STAC
of a small batch as a NumPy formula does, and checks queries against a real sentineld
(synchronous and asynchronous). Exits non-zero on the first failure.

    python -I client-py/smoke/wheel_smoke.py --cargo-toml Cargo.toml [--sentineld BIN]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import sentinel


def check(ok: bool, what: str) -> None:
    if not ok:
        sys.exit(f"wheel smoke test FAILED: {what}")
    print(f"ok: {what}")


def numpy_stac(prev: np.ndarray, curr: np.ndarray, k: int, gamma: float, bw: float):
    """Biased MMD^2 (RBF, exp(-gamma d^2)) and the KDE KL divergences, float64, from the formulas."""
    h = prev.shape[1]
    x = prev[:, k:h].reshape(len(prev), -1).astype(np.float64)
    y = curr[:, : h - k].reshape(len(curr), -1).astype(np.float64)

    def d2(a, b):
        return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)

    def lse(m):
        top = m.max(1, keepdims=True)
        return (top + np.log(np.exp(m - top).sum(1, keepdims=True)))[:, 0]

    dxx, dyy, dxy = d2(x, x), d2(y, y), d2(x, y)
    mmd = np.exp(-gamma * dxx).mean() + np.exp(-gamma * dyy).mean() - 2 * np.exp(-gamma * dxy).mean()
    s = 1.0 / (2.0 * bw * bw)
    log_p_y, log_q_y = lse(-s * dyy) - np.log(len(y)), lse(-s * dxy.T) - np.log(len(x))
    log_q_x, log_p_x = lse(-s * dxx) - np.log(len(x)), lse(-s * dxy) - np.log(len(y))
    return mmd, np.mean(log_p_y - log_q_y), np.mean(log_q_x - log_p_x)


def close(got: float, want: float, rtol: float = 1e-4) -> bool:
    return abs(got - want) <= rtol * max(abs(want), 1e-9)


def start_daemon(binary: str, folder: Path) -> tuple[subprocess.Popen, str]:
    prefix = f"sentinel-wheel-smoke/{os.getpid()}-{time.time_ns() % 10**9}"
    config = folder / "sentineld.toml"
    config.write_text(
        f'[service]\nprefix = "{prefix}"\ntick_ms = 20\nliveness_ms = 100\n'
        f'[tasks]\ndir = ""\ncalibration_dir = "{folder / "cal"}"\n[recording]\ndir = "{folder / "rec"}"\n'
    )
    (folder / "cal").mkdir()
    log = open(folder / "sentineld.log", "wb")
    proc = subprocess.Popen([binary, "--config", str(config)], stdout=subprocess.DEVNULL, stderr=log)
    deadline = time.monotonic() + 30
    while True:
        try:
            sentinel.daemon_status(prefix, timeout_s=0.5)
            return proc, prefix
        except sentinel.MonitorUnavailable:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                sys.exit(f"sentineld did not come up:\n{(folder / 'sentineld.log').read_text()}")
            time.sleep(0.05)


def main() -> None:
    args = argparse.ArgumentParser()
    args.add_argument("--cargo-toml", required=True, type=Path)
    args.add_argument("--sentineld", default=os.environ.get("SENTINELD_BIN"))
    opts = args.parse_args()

    where = Path(sentinel.__file__).resolve()
    check("site-packages" in where.parts, f"sentinel is imported from the installed wheel ({where.parent})")
    crate = re.search(r'^version = "([^"]+)"', opts.cargo_toml.read_text(), re.M).group(1)
    check(sentinel.__version__ == crate, f"sentinel.__version__ {sentinel.__version__} is the crate's {crate}")
    check(importlib.metadata.version("sentinel-robot-monitor") == crate, "the distribution sentinel-robot-monitor has it too")

    rng = np.random.default_rng(3)
    prev = rng.normal(0, 1, (32, 8, 2)).astype(np.float32)
    curr = (rng.normal(0, 1.3, (32, 8, 2)) + 0.4).astype(np.float32)
    got = sentinel.stac(prev, curr, 4, mmd_gamma=0.5, kde_bandwidth=1.2)
    want = numpy_stac(prev, curr, 4, 0.5, 1.2)
    check(
        all(close(g, w) for g, w in zip(got[:3], want)),
        f"offline STAC (mmd, kl_fwd, kl_rev) {tuple(round(v, 6) for v in got[:3])} = NumPy's",
    )

    if not opts.sentineld:
        sys.exit("wheel smoke test FAILED: no sentineld binary (--sentineld or SENTINELD_BIN)")
    with tempfile.TemporaryDirectory() as tmp:
        proc, prefix = start_daemon(opts.sentineld, Path(tmp))
        try:
            with sentinel.connect(prefix, timeout_s=10.0) as mon:
                check(mon.status_detail().version == sentinel.__version__, "the daemon's version is the wheel's")
                with mon.episode("smoke", h=8, k=4, batch=32, action_dim=2) as ep:
                    buf = ep.loan()
                    np.copyto(buf, prev)
                    first = ep.check(buf)
                    check(first.query_index == 0 and ep.uncalibrated, "an online check, zero-copy")
                    ep.submit(curr)
                    second = ep.verdict()
                    offline = sentinel.stac(prev, curr, 4)
                    check(
                        second.query_index == 1 and close(second.values["stac_mmd"], offline.mmd, 1e-9),
                        f"an asynchronous check: the daemon's MMD {second.values['stac_mmd']:.6g} = the offline API's",
                    )
                    ep.end(success=None)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=10)
    print(f"wheel smoke test passed: sentinel-robot-monitor {sentinel.__version__}")


if __name__ == "__main__":
    main()
