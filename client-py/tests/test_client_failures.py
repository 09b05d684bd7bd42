"""Bad input, a missing or killed daemon, the GIL during waits, and resources over many episodes."""

from __future__ import annotations

import gc
import os
import threading
import time

import numpy as np
import pytest

import sentinel
from client_helpers import drifting_batches, unique_prefix

B, H, K, A = 16, 8, 4, 2


@pytest.fixture
def episode(daemon):
    mon = daemon.connect()
    ep = mon.episode("bad", h=H, k=K, batch=B, action_dim=A, scalars=["loss"])
    yield ep
    ep.end()
    mon.close()


def good():
    return drifting_batches(9, 1, B, H, A)[0]


@pytest.mark.parametrize(
    "batch, match",
    [
        (np.zeros((B, H)), r"shape \(16, 8\), expected \[B, h, A\] = \(16, 8, 2\)"),
        (np.zeros((B + 1, H, A)), r"expected \[B, h, A\] = \(16, 8, 2\)"),
        (np.zeros((B, H, A, 1)), r"expected \[B, h, A\]"),
        (np.zeros((B, H, A), dtype=np.complex64), "real numbers convertible to float32, got dtype complex64"),
        (np.zeros((B, H, A), dtype=bool), "got dtype bool"),
        (np.full((B, H, A), "x"), "got dtype <U1"),
        (np.full((B, H, A), None), "got dtype object"),
    ],
    ids=["2d", "batch", "4d", "complex", "bool", "str", "object"],
)
def test_wrong_shape_or_dtype_is_refused_before_sending(episode, batch, match):
    with pytest.raises(sentinel.InvalidInput, match=match):
        episode.check(batch, scalars=[0.0])
    assert episode.next_query == 0
    assert episode.check(good(), scalars=[0.0]).query_index == 0, "the episode stays usable"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e20], ids=["nan", "inf", "-inf", "huge"])
@pytest.mark.parametrize("zero_copy", [True, False], ids=["loaned", "copied"])
def test_non_finite_values_are_refused_naming_where(episode, bad, zero_copy):
    batch = good().astype(np.float64)
    batch[3, 2, 1] = bad
    if zero_copy:
        buf = episode.loan()
        np.copyto(buf, batch, casting="unsafe")
        batch = buf
    with pytest.raises(sentinel.InvalidInput, match=r"sample 3.*step 2.*dim 1|non_finite"):
        episode.check(batch, scalars=[0.0])
    assert episode.check(good(), scalars=[0.0]).query_index == 0


def test_non_finite_scalar_or_executed_is_refused(episode):
    with pytest.raises(sentinel.InvalidInput, match="scalar 0"):
        episode.check(good(), scalars=[np.nan])
    exec_chunk = np.zeros((H, A))
    exec_chunk[1, 1] = np.inf
    with pytest.raises(sentinel.InvalidInput, match="executed chunk step 1, dim 1"):
        episode.check(good(), executed=exec_chunk, scalars=[0.0])


def test_wrong_executed_and_scalars_are_refused(episode):
    with pytest.raises(sentinel.InvalidInput, match=r"executed has shape \(8, 3\), expected \[h, A\] = \(8, 2\)"):
        episode.check(good(), executed=np.zeros((H, A + 1)), scalars=[0.0])
    with pytest.raises(sentinel.InvalidInput, match="begun with scalars"):
        episode.check(good())
    with pytest.raises(sentinel.InvalidInput, match="got 2 scalars, expected 1"):
        episode.check(good(), scalars=[0.0, 1.0])
    with pytest.raises(sentinel.InvalidInput, match=r"missing \['loss'\], unknown \['los'\]"):
        episode.check(good(), scalars={"los": 1.0})
    with pytest.raises(sentinel.InvalidInput, match="dtype complex"):
        episode.check(good(), scalars=[1j])
    assert episode.check(good(), scalars={"loss": 0.5}).values["scalar_loss"] == 0.5


def test_wrong_frames_are_refused(episode):
    with pytest.raises(sentinel.InvalidInput, match="uint8 .* got dtype float64"):
        episode.frame(np.zeros((4, 4, 3)))
    with pytest.raises(sentinel.InvalidInput, match=r"got shape \(4, 4\)"):
        episode.frame(np.zeros((4, 4), np.uint8))
    with pytest.raises(sentinel.InvalidInput, match=r"got shape \(4, 4, 4\)"):
        episode.frame(np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(sentinel.InvalidInput, match=r"got shape \(0, 4, 3\)"):
        episode.frame(np.zeros((0, 4, 3), np.uint8))


def test_bad_episode_arguments_are_refused(daemon):
    with daemon.connect() as mon:
        with pytest.raises(sentinel.InvalidInput) as refused:
            mon.episode("unknown-task")
        assert str(refused.value) == (
            "task 'unknown-task' has no built-in preset (the presets: pusht, close_box, push_chair); "
            "pass h, k, batch, action_dim"
        )
        # A mistyped preset: the presets listed, the closest one suggested.
        with pytest.raises(sentinel.InvalidInput) as refused:
            mon.episode("push_t", batch=8)
        assert str(refused.value) == (
            "task 'push_t' has no built-in preset (the presets: pusht, close_box, push_chair; "
            "did you mean 'pusht'?); pass h, k, action_dim"
        )
        with pytest.raises(sentinel.InvalidInput, match="0 < k < h"):
            mon.episode("t", h=4, k=4, batch=8, action_dim=2)
        with pytest.raises(sentinel.InvalidInput, match="batch is 100000, the daemon accepts at most 1024"):
            mon.episode("t", h=4, k=2, batch=100000, action_dim=2)
        with pytest.raises(sentinel.InvalidInput, match="sequence of names"):
            mon.episode("t", h=4, k=2, batch=8, action_dim=2, scalars="entropy")
        with pytest.raises(sentinel.InvalidInput, match="time_limit_s must be a finite number"):
            mon.episode("t", h=4, k=2, batch=8, action_dim=2, time_limit_s=float("nan"))
        with mon.episode("pusht") as ep:  # the preset's shape
            assert ep.shape == (256, 16, 2) and ep.k == 8


def test_connect_without_a_daemon_is_unavailable_within_the_timeout():
    start = time.monotonic()
    with pytest.raises(sentinel.MonitorUnavailable, match="no sentineld serves prefix"):
        sentinel.connect(prefix=unique_prefix("nobody"), timeout_s=0.5)
    assert time.monotonic() - start < 3.0
    with pytest.raises(sentinel.InvalidInput, match="timeout_s"):
        sentinel.connect(prefix=unique_prefix("nobody"), timeout_s=0)


def test_the_gil_is_released_while_waiting_for_the_daemon():
    ticks = [0]
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ticks[0] += 1
            time.sleep(0.001)

    t = threading.Thread(target=spin)
    t.start()
    try:
        with pytest.raises(sentinel.MonitorUnavailable):
            sentinel.connect(prefix=unique_prefix("gil"), timeout_s=1.0)
    finally:
        stop.set()
        t.join()
    assert ticks[0] > 100, f"the other thread ran only {ticks[0]} times during a 1 s wait"


@pytest.mark.parametrize("loaned", [True, False], ids=["loaned", "copied"])
def test_daemon_killed_mid_episode_gives_unavailable_within_the_timeout(daemon, loaned):
    mon = daemon.connect(timeout_s=1.5)
    batches = drifting_batches(11, 3, B, H, A)
    ep = mon.episode("killed", h=H, k=K, batch=B, action_dim=A)
    ep.check(batches[0])
    daemon.kill()
    start = time.monotonic()
    with pytest.raises(sentinel.MonitorUnavailable):
        if loaned:
            buf = ep.loan()
            np.copyto(buf, batches[1])
            ep.check(buf)
        else:
            ep.check(batches[1])
    assert time.monotonic() - start < 1.5 + 1.0, "no hang past the timeout"
    start = time.monotonic()
    with pytest.raises(sentinel.SentinelError):
        ep.end(success=False)
    with pytest.raises(sentinel.MonitorUnavailable):
        mon.ensure_alive()
    mon.close()
    del ep
    gc.collect()
    assert time.monotonic() - start < 2 * 1.5 + 1.0


def test_a_restarted_daemon_needs_a_new_connection(daemon):
    mon = daemon.connect(timeout_s=1.0)
    ep = mon.episode("restart", h=H, k=K, batch=B, action_dim=A)
    ep.check(good())
    daemon.kill()
    daemon.start()
    with pytest.raises(sentinel.MonitorUnavailable):
        ep.check(good())
    mon.close()
    with daemon.connect() as again, again.episode("restart", h=H, k=K, batch=B, action_dim=A) as ep2:
        assert ep2.check(good()).query_index == 0


def _resources(pid):
    """(shared-memory files mapped, open fds, RSS kB) of a process."""
    with open(f"/proc/{pid}/maps") as f:
        shm = {line.split()[-1] for line in f if "/dev/shm/" in line}
    fds = len(os.listdir(f"/proc/{pid}/fd"))
    with open(f"/proc/{pid}/status") as f:
        rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return len(shm), fds, rss


def test_many_episodes_in_a_row_leak_no_shared_memory_fds_or_memory(daemon):
    batches = drifting_batches(12, 3, B, H, A)
    rgb = np.zeros((8, 8, 3), np.uint8)
    mon = daemon.connect()

    def episodes(n):
        for i in range(n):
            with mon.episode("leak", h=H, k=K, batch=B, action_dim=A) as ep:
                ep.frame(rgb)
                for q in range(3):
                    buf = ep.loan(executed=q % 2 == 0)
                    np.copyto(buf, batches[q])
                    ep.check(buf, executed=batches[q, 0] if q % 2 == 0 else None)
                ep.loan()  # a loan given back unsent at the end
                ep.end(success=i % 2 == 0)
        gc.collect()

    episodes(20)  # warm-up: pools, publishers, recordings folders
    # The recorder writes behind the episodes (its files stay open until an episode's recording
    # is complete): measure once every recording so far is complete, however loaded the machine.
    daemon.recorded("leak", 20, timeout_s=120)
    me0, d0 = _resources(os.getpid()), _resources(daemon.pid)
    episodes(200)
    daemon.recorded("leak", 220, timeout_s=120)
    me1, d1 = _resources(os.getpid()), _resources(daemon.pid)
    assert me1[0] == me0[0] and d1[0] == d0[0], f"shared-memory mappings: client {me0[0]}->{me1[0]}, daemon {d0[0]}->{d1[0]}"
    assert me1[1] <= me0[1] + 1 and d1[1] <= d0[1] + 1, f"fds: client {me0[1]}->{me1[1]}, daemon {d0[1]}->{d1[1]}"
    assert me1[2] - me0[2] < 16 * 1024, f"client RSS grew {me1[2] - me0[2]} kB over 200 episodes"
    assert d1[2] - d0[2] < 16 * 1024, f"daemon RSS grew {d1[2] - d0[2]} kB over 200 episodes"
    status = sentinel.daemon_status(daemon.prefix)
    assert status["open_episodes"] == 0 and status["episodes_begun"] == 220
    mon.close()


def test_too_many_loans_on_one_connection_fail_clearly_within_the_timeout(daemon):
    with daemon.connect(timeout_s=0.5) as mon:
        eps = [mon.episode("loans", h=H, k=K, batch=B, action_dim=A) for _ in range(3)]
        held = [eps[0].loan(), eps[1].loan()]
        start = time.monotonic()
        with pytest.raises(sentinel.SentinelError, match="allows 2 at once.*one sentinel.connect\\(\\) per thread"):
            eps[2].loan()
        assert time.monotonic() - start < 0.5 + 1.0
        np.copyto(held[0], good())
        eps[0].check(held[0])  # frees one
        assert eps[2].loan().shape == (B, H, A)
        for ep in eps:
            ep.end()
