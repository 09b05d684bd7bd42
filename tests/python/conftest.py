"""Shared helpers: find the `sentinel` binary, write episodes with numpy, run the CLI."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def sentinel_bin():
    """SENTINEL_BIN, else the newer of target/release and target/debug."""
    env = os.environ.get("SENTINEL_BIN")
    if env:
        return env
    candidates = [ROOT / "target" / p / "sentinel" for p in ("release", "debug")]
    found = [c for c in candidates if c.exists()]
    if not found:
        pytest.fail("no sentinel binary: build it (cargo build -p sentinel-cli) or set SENTINEL_BIN")
    return str(max(found, key=lambda c: c.stat().st_mtime))


def run(*args, check=True):
    """Runs `sentinel ARGS`; returns the CompletedProcess (text)."""
    proc = subprocess.run([sentinel_bin(), *map(str, args)], capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"sentinel {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


def score_json(episode, *flags):
    return json.loads(run("score", episode, "--json", *flags).stdout)


def write_episode(path, actions, k, rate_hz=10.0, success=True, executed=None, scalars=None,
                  scalar_names=None, task="synthetic", **extra):
    """Writes an episode directory the way a Python user would: np.save and json.dump."""
    path = Path(path)
    path.mkdir(parents=True)
    actions = np.asarray(actions)
    q, b, h, a = actions.shape
    np.save(path / "actions.npy", actions.astype(np.float32))
    if executed is not None:
        np.save(path / "executed.npy", np.asarray(executed, dtype=np.float32))
    if scalars is not None:
        np.save(path / "scalars.npy", np.asarray(scalars, dtype=np.float32))
    meta = {"format": "sentinel.episode.v1", "task": task, "h": h, "k": k, "action_dim": a,
            "rate_hz": rate_hz, "success": success}
    if scalar_names is not None:
        meta["scalars"] = scalar_names
    meta.update(extra)
    (path / "episode.json").write_text(json.dumps(meta))
    return path
