"""Smoke test of the installed `sentinel-robot-monitor` wheel (scripts/test-wheel.sh runs it in a fresh
virtualenv whose PATH has only that venv's bin and /usr/bin:/bin: no cargo, no target/): the
package imports from site-packages, says its version, computes the offline STAC of a small
batch as a NumPy formula does; the wheel's own programs are on PATH and say the package version
(`sentineld --version`, `sentinel --version`); the wheel's `sentineld` starts with nothing but
its built-in default from an empty folder (`--prefix` only); the README's snippet and a
synchronous and an asynchronous check run against the wheel's `sentineld`, which records them;
and the wheel's `sentinel calibrate` calibrates on those recordings; `sentinel view`, without
the `view` extra, says what to install. Exits non-zero on the first
failure.

    python -I client-py/smoke/wheel_smoke.py --cargo-toml Cargo.toml [--sentineld BIN]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import re
import shutil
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


def unique_prefix(name: str) -> str:
    return f"sentinel-wheel-smoke/{name}-{os.getpid()}-{time.time_ns() % 10**9}"


def wait_up(proc: subprocess.Popen, prefix: str, log: Path) -> None:
    deadline = time.monotonic() + 30
    while True:
        try:
            sentinel.daemon_status(prefix, timeout_s=0.5)
            return
        except sentinel.MonitorUnavailable:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                sys.exit(f"wheel smoke test FAILED: sentineld did not come up:\n{log.read_text()}")
            time.sleep(0.05)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)


def start_daemon(binary: str, folder: Path) -> tuple[subprocess.Popen, str]:
    """The daemon with a config file: its own prefix, recording into folder/rec."""
    prefix = unique_prefix("rec")
    config = folder / "sentineld.toml"
    config.write_text(
        f'[service]\nprefix = "{prefix}"\ntick_ms = 20\nliveness_ms = 100\n'
        f'[tasks]\ndir = ""\ncalibration_dir = "{folder / "cal"}"\n[recording]\ndir = "{folder / "rec"}"\n'
    )
    (folder / "cal").mkdir()
    log = folder / "sentineld.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([binary, "--config", str(config)], stdout=subprocess.DEVNULL, stderr=out)
    wait_up(proc, prefix, log)
    return proc, prefix


def run(cmd: list, **kw) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if done.returncode != 0:
        sys.exit(f"wheel smoke test FAILED: {' '.join(map(str, cmd))} exited {done.returncode}:\n{done.stdout}{done.stderr}")
    return done.stdout


def readme_snippet(prefix: str, seed: int) -> None:
    """The README's Python snippet ("From Python"), with a synthetic policy and the smoke's prefix."""

    class Policy:
        rng = np.random.default_rng(seed)

        def sample(self, obs):
            return self.rng.normal(0.0, 0.1, size=(256, 16, 2)) + obs  # the pusht preset's B x h x A

    policy, obs = Policy(), 0.0

    def task_succeeded() -> bool:
        return True

    mon = sentinel.connect(prefix, timeout_s=10.0)
    with mon.episode(task="pusht", description="push the block to the goal", time_limit_s=30.0) as ep:
        if ep.uncalibrated:
            pass  # the README prints a note here
        alarmed = False
        for step in range(0, 48, 8):
            buf = ep.loan()  # float32 [B, h, A] view onto shared memory
            np.copyto(buf, policy.sample(obs))  # or torch.from_numpy(buf).copy_(t)
            v = ep.check(buf)
            if v.alarm:
                alarmed = True  # hand over to a human / a safe stop
                break
            obs += 0.01
        ep.end(success=None if alarmed else task_succeeded())
    mon.close()


def main() -> None:
    args = argparse.ArgumentParser()
    args.add_argument("--cargo-toml", required=True, type=Path)
    args.add_argument("--sentineld", default=None,
                      help="daemon to test against (default: the wheel's own sentineld, on PATH)")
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

    # The wheel's programs: installed by pip into the venv's bin, which is on PATH.
    bin_dir = Path(sys.prefix) / "bin"
    check(shutil.which("cargo") is None, "no cargo on PATH")
    programs = {}
    for name in ("sentineld", "sentinel"):
        found = shutil.which(name)
        check(found is not None and Path(found).parent == bin_dir, f"`{name}` is the wheel's, on PATH ({found})")
        programs[name] = found
        out = run([found, "--version"]).strip()
        check(out == f"{name} {sentinel.__version__}", f"`{name} --version` prints {out!r}")
    sentineld = opts.sentineld or programs["sentineld"]

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # Nothing but the built-in default: an empty working folder, no config file, --prefix.
        bare = tmp / "bare"
        bare.mkdir()
        prefix = unique_prefix("bare")
        log = tmp / "bare.log"
        with open(log, "wb") as out:
            proc = subprocess.Popen([sentineld, "--prefix", prefix], cwd=bare, stdout=subprocess.DEVNULL, stderr=out)
        try:
            wait_up(proc, prefix, log)
            status = run([programs["sentinel"], "status", "--prefix", prefix])
            check(sentinel.__version__ in status, "the wheel's sentineld starts from its built-in default; `sentinel status` reads it")
            readme_snippet(prefix, seed=0)
            check(True, "the README's snippet runs against the built-in-default daemon")
        finally:
            stop(proc)

        proc, prefix = start_daemon(sentineld, tmp)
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
            runs = 4
            for seed in range(runs):
                readme_snippet(prefix, seed=seed + 1)
            check(True, f"the README's snippet, {runs} successful episodes recorded by the wheel's daemon")
        finally:
            stop(proc)
        rec = tmp / "rec" / "pusht"
        episodes = sorted(p for p in rec.iterdir() if p.is_dir() and ".partial-" not in p.name) if rec.exists() else []
        check(len(episodes) == runs, f"{len(episodes)} recorded pusht episodes")
        # delta 0.25: the conformal rank ceil((M+1)(1-delta)) = 4 of M = 4 is finite.
        out = run([programs["sentinel"], "calibrate", *map(str, episodes), "--task", "pusht", "--delta", "0.25",
                   "--out", str(tmp / "cal" / "pusht.toml")])
        text = (tmp / "cal" / "pusht.toml").read_text() if (tmp / "cal" / "pusht.toml").exists() else ""
        check(f"on {runs} successful episodes" in out and 'task = "pusht"' in text,
              "the wheel's `sentinel calibrate` calibrates on the recordings")
        # A PNG plot rasterises its text: the wheel's CLI finds the system fonts (fontconfig
        # loaded at run time, freetype compiled in).
        plots = tmp / "plots"
        run([programs["sentinel"], "evaluate", "--calibration", str(tmp / "cal" / "pusht.toml"), *map(str, episodes),
             "--plots", str(plots), "--plot-format", "png"])
        pngs = sorted(plots.glob("*.png"))
        check(bool(pngs) and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs),
              f"the wheel's `sentinel evaluate --plots` draws {len(pngs)} PNG plots")
        # `sentinel view` runs the venv's Python (beside the wheel's `sentinel`), which has
        # `sentinel.view` but not the `view` extra here: a clear error naming the install.
        done = subprocess.run([programs["sentinel"], "view", str(episodes[0]), "--rrd", str(tmp / "x.rrd")],
                              capture_output=True, text=True, timeout=60)
        check(done.returncode != 0 and "pip install 'sentinel-robot-monitor[view]'" in done.stderr
              and "beside the sentinel executable" in done.stderr and not (tmp / "x.rrd").exists(),
              f"the wheel's `sentinel view` without rerun-sdk says what to install ({done.stderr.strip()})")
    print(f"wheel smoke test passed: sentinel-robot-monitor {sentinel.__version__}")


if __name__ == "__main__":
    main()
