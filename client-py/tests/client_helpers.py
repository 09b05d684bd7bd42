"""Helpers of the Python client's tests: a real `sentineld` per test (unique service prefix,
temp config, recording and calibration folders), and the NumPy reference of the formulas
(tests/python/reference.py, written independently of the Rust code)."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Optional

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "python"))

import reference  # noqa: E402  (the NumPy reference of method-facts.md)
import sentinel  # noqa: E402

__all__ = ["reference", "Daemon", "unique_prefix", "close", "drifting_batches", "write_episode", "calibration_file"]

_COUNTER = itertools.count()
RTOL = 1e-4


def unique_prefix(name: str) -> str:
    """A service prefix no other test (or test run) uses."""
    return f"sentinel-pytest/{name}-{os.getpid()}-{next(_COUNTER)}-{time.time_ns() % 10**9}"


def sentineld_bin() -> str:
    """SENTINELD_BIN, else the newer of target/debug and target/release."""
    env = os.environ.get("SENTINELD_BIN")
    if env:
        return env
    found = [p for p in (ROOT / "target" / d / "sentineld" for d in ("debug", "release")) if p.exists()]
    if not found:
        pytest.fail("no sentineld binary: build it (cargo build -p sentineld) or set SENTINELD_BIN")
    return str(max(found, key=lambda p: p.stat().st_mtime))


class Daemon:
    """A running `sentineld` with its own prefix and folders under `dir`."""

    def __init__(self, dir: Path, name: str, calibrations: Optional[dict] = None) -> None:
        self.dir = dir
        self.prefix = unique_prefix(name)
        self.cal = dir / "cal"
        self.rec = dir / "rec"
        self.cal.mkdir(parents=True, exist_ok=True)
        for task, text in (calibrations or {}).items():
            (self.cal / f"{task}.toml").write_text(text)
        self.config = dir / "sentineld.toml"
        self.config.write_text(
            f'[service]\nprefix = "{self.prefix}"\ntick_ms = 20\nliveness_ms = 100\n'
            f'[tasks]\ndir = ""\ncalibration_dir = "{self.cal}"\nreload_poll_s = 0.2\n'
            f'[recording]\ndir = "{self.rec}"\n[log]\nfilter = "sentineld=debug"\n'
        )
        self.log = dir / "sentineld.log"
        self.proc: Optional[subprocess.Popen] = None
        self.start()

    def start(self) -> None:
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                [sentineld_bin(), "--config", str(self.config)], stdout=subprocess.DEVNULL, stderr=log
            )
        deadline = time.monotonic() + 30
        while True:
            try:
                sentinel.daemon_status(self.prefix, timeout_s=0.5)
                return
            except sentinel.MonitorUnavailable:
                if self.proc.poll() is not None:
                    raise AssertionError(f"sentineld exited ({self.proc.returncode}):\n{self.log.read_text()}")
                if time.monotonic() > deadline:
                    raise AssertionError(f"sentineld did not come up:\n{self.log.read_text()}")
                time.sleep(0.05)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def kill(self) -> None:
        """SIGKILL: the daemon dies without cleaning up."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def connect(self, timeout_s: float = 10.0) -> sentinel.Monitor:
        return sentinel.connect(prefix=self.prefix, timeout_s=timeout_s)

    def recorded(self, task: str, count: int = 1, timeout_s: float = 20.0) -> list:
        """The complete recorded episode folders of `task`, once there are `count`."""
        deadline = time.monotonic() + timeout_s
        while True:
            folder = self.rec / task
            done = sorted(p for p in folder.iterdir() if p.is_dir() and ".partial-" not in p.name) if folder.exists() else []
            if len(done) >= count:
                return done
            assert time.monotonic() < deadline, f"no recording of {task} in {self.rec}:\n{self.log.read_text()}"
            time.sleep(0.05)


def calibration_file(task: str, threshold: float) -> str:
    """A sealed calibration file of `task`: alarm on stac_mmd above `threshold` (docs/offline-tools.md:
    the body, then the `[end]` table with the body's CRC-32)."""
    body = (
        f'format = "sentinel.calibration.v2"\ntask = "{task}"\ndelta = 0.05\nquantile = "conformal"\n'
        f'episodes = 50\n[stac]\nmmd_gamma = "median"\nkde_bandwidth = "max_eig"\nalarm = ["stac_mmd"]\n'
        f"[thresholds]\nstac_mmd = {threshold}\n\n"
    )
    return body + f'[end]\ncrc32 = "{zlib.crc32(body.encode()):08x}"\n'


def close(got, want, what: str, rtol: float = RTOL) -> None:
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    err = np.abs(got - want) / np.maximum(np.abs(want), 1e-9)
    assert np.all(err <= rtol), f"{what}: max relative error {err.max():.2e}\n got {got}\nwant {want}"


def drifting_batches(seed: int, q: int, b: int, h: int, a: int) -> np.ndarray:
    """[q, b, h, a] float32: two clusters whose centres and spread drift query by query, so every
    distance is clearly nonzero."""
    rng = np.random.default_rng(seed)
    out = np.empty((q, b, h, a))
    for i in range(q):
        centres = rng.normal(0, 1.0, size=(2, 1, a)) * 0.5 + 0.3 * i
        which = rng.integers(0, 2, size=b)
        out[i] = centres[which] + rng.normal(0, 0.5 + 0.2 * i, size=(b, h, a))
    return out.astype(np.float32)


def write_episode(path: Path, actions, k: int, executed=None, scalars=None, scalar_names=None, task="offline"):
    """An episode folder written the way a Python user would: np.save and json.dump."""
    path.mkdir(parents=True)
    q, b, h, a = actions.shape
    np.save(path / "actions.npy", np.asarray(actions, dtype=np.float32))
    meta = {"format": "sentinel.episode.v1", "task": task, "h": h, "k": k, "action_dim": a, "rate_hz": 10.0,
            "success": True}
    if executed is not None:
        np.save(path / "executed.npy", np.asarray(executed, dtype=np.float32))
    if scalars is not None:
        np.save(path / "scalars.npy", np.asarray(scalars, dtype=np.float32))
        meta["scalars"] = list(scalar_names)
    (path / "episode.json").write_text(json.dumps(meta))
    return path
