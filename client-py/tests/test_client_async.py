"""The asynchronous check (`submit` / `verdict`) against a real sentineld, the package version,
the detailed status and the uncalibrated reason at begin."""

from __future__ import annotations

import importlib.metadata
import signal
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import sentinel
from client_helpers import ROOT, calibration_file, drifting_batches

B, H, K, A = 24, 8, 4, 3
Q = 6





def same(got: sentinel.Verdict, want: sentinel.Verdict) -> None:
    """Bit-identical verdicts, but for the episode id and the compute time."""
    for field in ("query_index", "alarm", "uncalibrated", "alarm_detectors", "mmd_gamma", "kde_bandwidth"):
        assert getattr(got, field) == getattr(want, field), field
    for field in ("values", "scores", "thresholds"):
        g, w = getattr(got, field), getattr(want, field)
        assert g.keys() == w.keys(), field
        assert all(np.float64(g[n]).tobytes() == np.float64(w[n]).tobytes() for n in g), (field, g, w)
    assert got.alarms == want.alarms


def test_submit_then_verdict_equals_check_bit_for_bit(make_daemon):
    batches = drifting_batches(7, Q, B, H, A)
    executed = batches[:, 0] + 0.01
    d = make_daemon("async", {"asynctask": calibration_file("asynctask", 0.05)})
    with d.connect() as mon:
        with mon.episode("asynctask", h=H, k=K, batch=B, action_dim=A) as ep:
            assert not ep.uncalibrated and ep.uncalibrated_reason is None
            want = [ep.check(batches[i], executed=executed[i]) for i in range(Q)]
        assert any(v.alarm for v in want), "the drift crosses the calibrated threshold"
        with mon.episode("asynctask", h=H, k=K, batch=B, action_dim=A) as ep:
            got = []
            for i in range(Q):
                buf = ep.loan(executed=True)  # zero-copy: filled in shared memory
                np.copyto(buf, batches[i])
                previous = ep.submit(buf, executed=executed[i])
                assert ep.pending and not buf.size, "submitted: the view is invalidated"
                assert (previous is not None) == (i > 0 and i % 2 == 0), i
                if previous is not None:
                    got.append(previous)
                if i % 2 == 0:
                    assert ep.next_query == i
                    got.append(ep.verdict())
                    assert not ep.pending
            got.append(ep.verdict())
        with mon.episode("asynctask", h=H, k=K, batch=B, action_dim=A) as copies:
            copied = []
            for i in range(Q):  # any array, copied once; polled with a wait
                assert copies.submit(batches[i].astype(np.float64), executed=executed[i]) is None
                v = None
                while v is None:
                    v = copies.verdict(timeout_s=0.001)
                copied.append(v)
    assert [v.query_index for v in got] == list(range(Q))
    for g, c, w in zip(got, copied, want):
        same(g, w)
        same(c, w)


def test_async_errors_are_typed_and_the_episode_goes_on(daemon):
    batches = drifting_batches(8, 4, B, H, A)
    with daemon.connect() as mon, mon.episode("asyncerr", h=H, k=K, batch=B, action_dim=A) as ep:
        with pytest.raises(sentinel.InvalidInput, match="submit"):
            ep.verdict()
        with pytest.raises(sentinel.InvalidInput, match="submit"):
            ep.verdict(timeout_s=0)
        with pytest.raises(sentinel.InvalidInput, match="timeout_s"):
            ep.verdict(timeout_s=-1)
        with pytest.raises(sentinel.InvalidInput, match="shape"):
            ep.submit(np.zeros((B, H, A + 1), np.float32))
        with pytest.raises(sentinel.InvalidInput, match="scalars"):
            ep.submit(batches[0], scalars=[1.0])
        assert not ep.pending

        ep.submit(batches[0])
        with pytest.raises(sentinel.InvalidInput, match="verdict"):
            ep.check(batches[1])
        assert ep.verdict().query_index == 0, "the submitted query is still collected"

        # A NaN the daemon refuses (sent zero-copy, so the client cannot see it first).
        buf = ep.loan()
        np.copyto(buf, batches[1])
        buf[0, 0, 0] = np.nan
        ep.submit(buf)
        with pytest.raises(sentinel.InvalidInput, match=r"sample 0.*step 0.*dim 0|non_finite"):
            ep.verdict()
        assert ep.next_query == 1 and not ep.pending
        ep.submit(batches[1])
        assert ep.verdict().query_index == 1

        # The daemon stopped: the wait ends without a verdict and the query stays submitted.
        daemon.proc.send_signal(signal.SIGSTOP)
        try:
            ep.submit(batches[2])
            assert ep.verdict(timeout_s=0.05) is None and ep.pending
        finally:
            daemon.proc.send_signal(signal.SIGCONT)
        assert ep.verdict().query_index == 2
        ep.submit(batches[3])
        ep.end(success=None)  # collects the uncollected verdict first
        with pytest.raises(sentinel.EpisodeEnded):
            ep.verdict()
    assert sentinel.daemon_status(daemon.prefix)["checks_served"] == 5, "queries 0-3 scored, one NaN refused"


def test_a_dead_daemon_is_unavailable_to_a_submitted_query(daemon):
    batches = drifting_batches(9, 2, B, H, A)
    mon = daemon.connect(timeout_s=5.0)
    ep = mon.episode("asyncdead", h=H, k=K, batch=B, action_dim=A)
    ep.submit(batches[0])
    ep.verdict()
    daemon.proc.send_signal(signal.SIGSTOP)  # the next query is surely unanswered when it dies
    ep.submit(batches[1])
    daemon.kill()
    with pytest.raises(sentinel.MonitorUnavailable):
        ep.verdict()
    with pytest.raises(sentinel.MonitorUnavailable):
        ep.submit(batches[1])
        ep.verdict()


def test_version_is_the_crate_version():
    cargo = (ROOT / "Cargo.toml").read_text()
    if sys.version_info >= (3, 11):
        import tomllib

        want = tomllib.loads(cargo)["workspace"]["package"]["version"]
    else:  # pragma: no cover
        want = next(line.split('"')[1] for line in cargo.splitlines() if line.startswith("version ="))
    assert sentinel.__version__ == want
    assert importlib.metadata.version("sentinel-robot-monitor") == want, "the wheel's metadata says the same"


def test_rejected_calibration_warns_with_its_reason_and_status_detail_shows_it(make_daemon):
    good = calibration_file("goodtask", 1.5)
    bad = calibration_file("badtask", -1.0)
    d = make_daemon("uncal", {"goodtask": good, "badtask": bad})
    with d.connect() as mon:
        with pytest.warns(sentinel.UncalibratedWarning, match="negative") as caught:
            ep = mon.episode("badtask", h=H, k=K, batch=B, action_dim=A)
        assert "badtask" in str(caught[0].message)
        assert ep.uncalibrated and "negative" in ep.uncalibrated_reason
        assert not ep.uncalibrated_reason.startswith("uncalibrated")
        ep.end()
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warning without a rejected file
            with mon.episode("nofile", h=H, k=K, batch=B, action_dim=A) as plain:
                assert plain.uncalibrated and plain.uncalibrated_reason is None
            with mon.episode("goodtask", h=H, k=K, batch=B, action_dim=A) as calibrated:
                assert not calibrated.uncalibrated and calibrated.uncalibrated_reason is None

        s = mon.status_detail()
    again = sentinel.status_detail(d.prefix, timeout_s=5.0)  # the same view, module-level
    assert isinstance(s, sentinel.StatusDetail) and again.calibrated == s.calibrated and again.pid == s.pid
    assert s.version == sentinel.__version__ and s.protocol_version == sentinel.PROTOCOL_VERSION
    assert s.prefix == d.prefix and s.pid == d.pid and s.uptime_s > 0
    (cal,) = s.calibrated
    assert cal.task == "goodtask" and cal.quantile == "conformal" and cal.thresholds == {"stac_mmd": 1.5}
    assert Path(cal.file).name == "goodtask.toml"
    (rej,) = s.rejected
    assert rej.task == "badtask" and "negative" in rej.reason and Path(rej.file).name == "badtask.toml"
    assert s.alarms["badtask"]["uncalibrated_episodes"] == 1 and s.alarms["goodtask"]["episodes"] == 1
    assert s.raw["episodes_begun"] == 3


def test_status_detail_without_a_daemon_is_unavailable():
    with pytest.raises(sentinel.MonitorUnavailable):
        sentinel.status_detail("sentinel-pytest/nobody-here", timeout_s=0.2)
