"""Retry-safe checks against a real daemon: a stalled daemon is retried within the timeout,
and after a timeout the episode goes on with the same query index."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

import sentinel
from client_helpers import drifting_batches

B, H, K, A = 16, 8, 4, 2


def test_a_stall_within_the_timeout_is_retried_and_after_a_timeout_the_episode_goes_on(daemon):
    mon = daemon.connect(timeout_s=1.0)
    batches = drifting_batches(13, 4, B, H, A)
    with mon.episode("retry", h=H, k=K, batch=B, action_dim=A) as ep:
        assert ep.check(batches[0]).query_index == 0
        # The daemon stalls 0.7 s: past the client's resend at half the timeout, within it.
        os.kill(daemon.pid, signal.SIGSTOP)
        wake = threading.Timer(0.7, os.kill, (daemon.pid, signal.SIGCONT))
        wake.start()
        try:
            assert ep.check(batches[1]).query_index == 1
        finally:
            wake.join()
            os.kill(daemon.pid, signal.SIGCONT)
        # The daemon stalls past the timeout: MonitorUnavailable, and the query is not lost.
        os.kill(daemon.pid, signal.SIGSTOP)
        try:
            buf = ep.loan()
            np.copyto(buf, batches[2])
            with pytest.raises(sentinel.MonitorUnavailable, match="no answer to the check"):
                ep.check(buf)
            assert ep.next_query == 2
        finally:
            os.kill(daemon.pid, signal.SIGCONT)
        assert ep.check(batches[2]).query_index == 2
        assert ep.check(batches[3]).query_index == 3
    mon.close()
    log = daemon.log.read_text()
    # The resend reached the daemon: answered from the kept verdict, or dropped as abandoned.
    assert "check resent: answered with the verdict first sent" in log or "check abandoned by its client" in log
