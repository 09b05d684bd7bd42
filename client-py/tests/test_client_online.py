"""The online API against a real sentineld: full episodes, verdicts against the NumPy
reference of the formulas, zero-copy loans and their invalidation, copies of other arrays."""

from __future__ import annotations


import numpy as np
import pytest

import sentinel
from client_helpers import calibration_file, close, drifting_batches, reference

B, H, K, A = 24, 8, 4, 3


def expected_values(batches, executed, k, mask, gamma_rule="median", bw_rule="max_eig"):
    """Per-query detector values from the NumPy reference: {name: [Q]}."""
    q = len(batches)
    out = {n: np.zeros(q) for n in ("stac_mmd", "stac_kl_forward", "stac_kl_reverse", "temporal_min")}
    out["output_variance"] = np.array([reference.output_variance(batches[i], mask) for i in range(q)])
    gamma, bw = np.zeros(q), np.zeros(q)
    for i in range(1, q):
        x, y = reference.overlap(batches[i - 1], batches[i], k, mask)
        mmd, fwd, rev, gamma[i], bw[i] = reference.stac(x, y, gamma_rule, bw_rule)
        out["stac_mmd"][i], out["stac_kl_forward"][i], out["stac_kl_reverse"][i] = mmd, fwd, rev
        if executed is not None:
            out["temporal_min"][i] = reference.temporal_min(executed[i - 1], batches[i], k, mask)
    return out, gamma, bw


def test_full_episode_verdicts_equal_numpy_and_the_recording_rescored(daemon):
    q = 6
    batches = drifting_batches(1, q, B, H, A)
    executed = batches[:, 0] + 0.01
    entropy = np.linspace(0.5, -0.25, q).astype(np.float32)
    with daemon.connect() as mon:
        with mon.episode("pytest", h=H, k=K, batch=B, action_dim=A, description="stack the cubes",
                         time_limit_s=30.0, rate_hz=10.0, scalars=["entropy"]) as ep:
            assert ep.shape == (B, H, A) and ep.k == K and ep.uncalibrated and ep.task == "pytest"
            verdicts = []
            for i in range(q):
                buf = ep.loan(executed=True)
                assert buf.shape == (B, H, A) and buf.dtype == np.float32 and buf.flags.writeable
                assert buf.flags.c_contiguous and not buf.any(), "a fresh loan is zero-filled"
                np.copyto(buf, batches[i])
                verdicts.append(ep.check(buf, executed=executed[i], scalars={"entropy": float(entropy[i])}))
            ep.end(success=True)
    want, gamma, bw = expected_values(batches, executed, K, list(range(A)))
    want["scalar_entropy"] = entropy.astype(np.float64)
    for i, v in enumerate(verdicts):
        assert v.query_index == i and v.uncalibrated and not v.alarm
        assert set(v.values) == set(want), v.values.keys()
        assert all(t == np.inf for t in v.thresholds.values()) and not any(v.alarms.values())
        assert v.compute_us > 0 and v.vlm_status == 0
        if i > 0:
            close(v.mmd_gamma, gamma[i], f"gamma q{i}")
            close(v.kde_bandwidth, bw[i], f"bandwidth q{i}")
    for name, values in want.items():
        got = np.array([v.values[name] for v in verdicts])
        if name.startswith("stac_") or name == "temporal_min":
            assert got[0] == 0.0, f"{name} is 0 at query 0"
        close(got[1:] if name.startswith("stac_") else got, values[1:] if name.startswith("stac_") else values, name)
        close([v.scores[name] for v in verdicts], reference.cumulative(values), f"{name} cumulative")

    # The daemon recorded the episode; the offline API re-scores it with the same numbers.
    (folder,) = daemon.recorded("pytest")
    offline = sentinel.score_episode(folder)
    assert offline.success is True and offline.queries == q and offline.samples == B
    for name in want:
        np.testing.assert_allclose(offline.values[name], [v.values[name] for v in verdicts], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(offline.scores[name], [v.scores[name] for v in verdicts], rtol=1e-9, atol=1e-12)






def test_calibrated_task_raises_the_alarm_when_the_score_crosses_the_threshold(make_daemon):
    q = 5
    batches = drifting_batches(2, q, B, H, A)
    want, _, _ = expected_values(batches, None, K, list(range(A)))
    eta = reference.cumulative(want["stac_mmd"])
    threshold = float((eta[2] + eta[3]) / 2)  # crossed at query 3
    d = make_daemon("cal", {"caltask": calibration_file("caltask", threshold)})
    with d.connect() as mon, mon.episode("caltask", h=H, k=K, batch=B, action_dim=A) as ep:
        assert not ep.uncalibrated
        verdicts = [ep.check(batches[i]) for i in range(q)]
    for i, v in enumerate(verdicts):
        assert not v.uncalibrated and v.alarm_detectors == ("stac_mmd",)
        assert v.thresholds["stac_mmd"] == pytest.approx(threshold)
        assert v.thresholds["output_variance"] == np.inf
        assert v.alarm == (i >= 3) == v.alarms["stac_mmd"], (i, v.scores["stac_mmd"], threshold)


def test_other_arrays_are_copied_once_and_converted(daemon):
    """float64, Fortran order, reversed strides, nested lists: all scored as their float32 values."""
    q = 4
    batches = drifting_batches(3, q, B, H, A)
    inputs = [
        batches[0].astype(np.float64),
        np.asfortranarray(batches[1]),
        batches[2][::-1][::-1].copy()[:, ::-1][:, ::-1],  # a strided view
        batches[3].tolist(),
    ]
    with daemon.connect() as mon, mon.episode("copies", h=H, k=K, batch=B, action_dim=A) as ep:
        verdicts = [ep.check(x) for x in inputs]
    want, _, _ = expected_values(batches, None, K, list(range(A)))
    close([v.values["stac_mmd"] for v in verdicts][1:], want["stac_mmd"][1:], "mmd of copied inputs")
    close([v.values["output_variance"] for v in verdicts], want["output_variance"], "variance of copied inputs")


def shm_file_of(address: int) -> str:
    """The file mapped at `address` in this process ("" if anonymous)."""
    with open("/proc/self/maps") as f:
        for line in f:
            fields = line.split()
            lo, hi = (int(x, 16) for x in fields[0].split("-"))
            if lo <= address < hi:
                return fields[5] if len(fields) > 5 else ""
    raise AssertionError(f"{address:#x} is not mapped")


def test_loaned_view_cannot_be_used_after_its_loan_ended(daemon):
    with daemon.connect() as mon, mon.episode("views", h=H, k=K, batch=B, action_dim=A) as ep:
        buf = ep.loan()
        assert isinstance(buf.base, sentinel._native.Loan)
        assert shm_file_of(buf.ctypes.data).startswith("/dev/shm/"), "the view lies in shared memory"
        assert shm_file_of(buf.ctypes.data + buf.nbytes - 1) == shm_file_of(buf.ctypes.data)
        buf[:] = 1.0
        ep.check(buf)
        # The old view is now empty and read-only: no read or write reaches the daemon's memory.
        assert buf.shape == (0, H, A) and not buf.flags.writeable
        with pytest.raises(IndexError):
            buf[0, 0, 0]
        with pytest.raises(ValueError):
            np.copyto(buf, np.zeros((B, H, A), np.float32))
        with pytest.raises(ValueError):
            buf[...] = 2.0
        with pytest.raises(sentinel.InvalidInput, match="loan has ended"):
            ep.check(buf)
        # A second loan gives the first one back; its view dies too.
        first = ep.loan()
        second = ep.loan()
        assert first.shape == (0, H, A) and second.shape == (B, H, A)
        with pytest.raises(sentinel.InvalidInput, match="loan has ended"):
            ep.check(first)
        second[:] = 0.5
        v = ep.check(second)
        assert v.query_index == 1
        last = ep.loan()
        ep.end(success=False)
        assert last.shape == (0, H, A), "ending the episode ends its loan"
        with pytest.raises(sentinel.EpisodeEnded):
            ep.check(np.zeros((B, H, A)))


def test_loan_mode_switches_for_the_executed_chunk_keep_the_data(daemon):
    batches = drifting_batches(4, 3, B, H, A)
    with daemon.connect() as mon, mon.episode("modes", h=H, k=K, batch=B, action_dim=A) as ep:
        buf = ep.loan()  # no room for the executed chunk: check copies once into a loan with room
        np.copyto(buf, batches[0])
        ep.check(buf, executed=batches[0, 0])
        buf = ep.loan()  # now with room (as the last check)
        np.copyto(buf, batches[1])
        v1 = ep.check(buf, executed=batches[1, 0])
        buf = ep.loan()
        np.copyto(buf, batches[2])
        v2 = ep.check(buf)  # without: copied into a loan without room
    want, _, _ = expected_values(batches, batches[:, 0], K, list(range(A)))
    close(v1.values["temporal_min"], want["temporal_min"][1], "temporal_min q1")
    close([v1.values["stac_mmd"], v2.values["stac_mmd"]], want["stac_mmd"][1:], "mmd after mode switches")
    assert "temporal_min" in v2.values  # the daemon still reports the slot, from the last chunk


def test_frames_are_accepted_and_recorded(daemon):
    rng = np.random.default_rng(5)
    with daemon.connect() as mon, mon.episode("frames", h=H, k=K, batch=B, action_dim=A) as ep:
        ep.frame(rng.integers(0, 255, size=(12, 16, 3), dtype=np.uint8))
        ep.check(drifting_batches(5, 1, B, H, A)[0])
        wide = rng.integers(0, 255, size=(12, 32, 3), dtype=np.uint8)
        ep.frame(wide[:, ::2], step=7)  # non-contiguous: made contiguous
        ep.check(drifting_batches(6, 1, B, H, A)[0])
        ep.end(success=True)
    (folder,) = daemon.recorded("frames")
    frames = np.load(folder / "frames.npy")
    assert frames.shape[1:] == (12, 16, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames[-1], wide[:, ::2])
    assert np.load(folder / "frame_steps.npy")[-1] == 7


def test_many_threads_share_a_monitor(daemon):
    import threading

    errors = []

    def run(seed):
        try:
            batches = drifting_batches(seed, 5, B, H, A)
            with mon.episode("threads", h=H, k=K, batch=B, action_dim=A) as ep:
                for i in range(5):
                    buf = ep.loan()
                    np.copyto(buf, batches[i])
                    assert ep.check(buf).query_index == i
        except Exception as e:  # surfaced below
            errors.append(e)

    with daemon.connect() as mon:
        threads = [threading.Thread(target=run, args=(s,)) for s in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    assert not errors, errors


def test_the_example_policy_loop_runs(daemon):
    import subprocess
    import sys
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "policy_loop.py"
    out = subprocess.run(
        [sys.executable, str(example), "--prefix", daemon.prefix, "--queries", "6", "--rate-hz", "50",
         "--batch", "32", "--drift-at", "3", "--timeout-s", "10"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("episode ") and "B=32 h=16 k=8 A=2" in lines[0] and "uncalibrated" in lines[0]
    mmd = [float(line.split("mmd ")[1].split()[0]) for line in lines if line.startswith("q")]
    assert len(mmd) == 6 and mmd[0] == 0.0
    assert min(mmd[3:4]) > 10 * max(mmd[1:3]), f"the drift at query 3 stands out: {mmd}"
    assert lines[-1] == "alarm at query never"
    (folder,) = daemon.recorded("pusht")
    assert sentinel.score_episode(folder).queries == 6


def test_the_latency_example_prints_its_table(daemon):
    import subprocess
    import sys
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "latency.py"
    out = subprocess.run([sys.executable, str(example), "--prefix", daemon.prefix, "--queries", "4"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    sync, asynchronous = out.stdout.split("\n\n")
    rows = sync.splitlines()[1:]
    assert [r[:24].strip() for r in rows] == ["zero-copy, back to back", "copied, back to back", "zero-copy, 10 Hz",
                                              "copied, 10 Hz"]
    assert all(float(r.split()[-1]) > 0 for r in rows)
    header, row = asynchronous.strip().splitlines()
    assert header.startswith("asynchronous") and row.startswith("zero-copy, 10 Hz")
    submit_p50, _, ready_p50, _, compute_p50 = (float(x) for x in row[24:].split())
    assert 0 < submit_p50 and 0 < compute_p50 and 0 < ready_p50
