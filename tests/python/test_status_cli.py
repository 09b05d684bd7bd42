"""`sentinel status` against a real sentineld: the summary and `--json` report what this test
did (one episode, three checks), and a prefix nobody serves is a clear error."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from conftest import run

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "client-py" / "tests"))

from client_helpers import Daemon, drifting_batches  # noqa: E402


def test_status_reports_the_daemon_and_what_its_clients_did(tmp_path):
    d = Daemon(tmp_path, "status-cli")
    try:
        b, h, k, a = 16, 8, 4, 2
        batches = drifting_batches(3, 3, b, h, a)
        with d.connect() as mon, mon.episode("statustask", h=h, k=k, batch=b, action_dim=a) as ep:
            for q in range(3):
                ep.check(np.ascontiguousarray(batches[q]))
        doc = json.loads(run("status", "--prefix", d.prefix, "--json").stdout)
        assert (doc["prefix"], doc["pid"]) == (d.prefix, d.pid)
        assert (doc["episodes_begun"], doc["checks_served"], doc["open_episodes"]) == (1, 3, 0)
        assert doc["alarms"]["statustask"]["uncalibrated_episodes"] == 1
        text = run("status", "--prefix", d.prefix).stdout
        assert f"prefix {d.prefix}, pid {d.pid}" in text, text
        assert "checks served    3" in text and "(no task is calibrated)" in text, text
    finally:
        d.stop()


def test_status_of_a_prefix_nobody_serves_is_a_clear_error():
    proc = run("status", "--prefix", "sentinel-pytest/nobody-here", "--timeout-ms", "300", check=False)
    assert proc.returncode != 0
    assert "nobody-here" in proc.stderr and "error:" in proc.stderr, proc.stderr
