"""docs/examples/python_ctypes_client.py, the third-party client written from docs/wire.md with
the official iceoryx2 Python bindings and ctypes alone, against a real sentineld: it must run
unchanged, the daemon must record exactly the batches it wrote, and the MMD it prints must be
the NumPy formula's (tests/python/reference.py) on those batches."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "client-py" / "tests"))

import reference  # noqa: E402

iox = pytest.importorskip("iceoryx2", reason="the official iceoryx2 bindings (scripts/python-env.sh installs them)")

from client_helpers import Daemon  # noqa: E402

EXAMPLE = ROOT / "docs" / "examples" / "python_ctypes_client.py"
LINE = re.compile(r"q=\s*(\d+) mmd=(\S+) score=(\S+) alarm=(True|False) compute=\d+us")


def test_the_ctypes_example_runs_against_a_real_daemon(tmp_path):
    daemon = Daemon(tmp_path, "ctypes")
    try:
        queries = 12
        out = subprocess.run(
            [sys.executable, str(EXAMPLE), "--prefix", daemon.prefix, "--queries", str(queries)],
            capture_output=True, text=True, timeout=120,
        )
        assert out.returncode == 0, f"{out.stdout}\n{out.stderr}\n{daemon.log.read_text()}"
        assert "uncalibrated: True" in out.stdout, out.stdout
        rows = [LINE.fullmatch(line) for line in out.stdout.splitlines() if line.startswith("q=")]
        assert len(rows) == queries and all(rows), out.stdout
        printed = np.array([float(r.group(2)) for r in rows])
        assert [int(r.group(1)) for r in rows] == list(range(queries))
        assert all(r.group(4) == "False" for r in rows), "an uncalibrated task raises no alarm"

        (episode,) = daemon.recorded("python_ctypes")
        actions = np.load(episode / "actions.npy")
        assert actions.shape == (queries, 32, 16, 2)
        # The batches the example wrote, regenerated the way it draws them.
        rng = np.random.default_rng(0)
        b, h, k, a = 32, 16, 8, 2
        for q in range(queries):
            want = np.sin(np.arange(h)[None, :, None] * 0.2 + q) + 0.05 * rng.standard_normal((b, h, a))
            np.testing.assert_array_equal(actions[q], want.astype(np.float32), err_msg=f"query {q}")
        # MMD between consecutive queries (k = 8 of h = 16; every dim kept, median gamma).
        mask = np.ones(a, dtype=bool)
        assert printed[0] == 0.0
        for q in range(1, queries):
            x, y = reference.overlap(actions[q - 1], actions[q], k, mask)
            mmd = reference.stac(x, y, "median", "max_eig")[0]
            assert abs(printed[q] - mmd) <= 1e-5 + 1e-4 * abs(mmd), f"query {q}: printed {printed[q]}, NumPy {mmd}"
    finally:
        daemon.stop()
