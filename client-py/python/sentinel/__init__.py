"""Sentinel: a runtime failure monitor for generative robot policies.

Online (a running ``sentineld``)::

    import numpy as np, sentinel

    mon = sentinel.connect(timeout_s=2.0)
    with mon.episode("pusht", description="push the T onto the target") as ep:
        for step in range(50):
            buf = ep.loan()                    # float32 [B, h, A] view onto shared memory
            np.copyto(buf, policy.sample())    # fill in place: nothing else is copied
            v = ep.check(buf)                  # GIL released while the daemon scores it
            if v.alarm:
                break
        ep.end(success=True)

Offline (no daemon): `stac` for one pair of batches, `score_episode` for a recorded episode.
"""

from ._client import DETECTOR_NAMES, Episode, Monitor, Verdict, connect, daemon_status
from ._native import PROTOCOL_VERSION
from ._offline import EpisodeScores, StacDistances, score_episode, stac
from .errors import EpisodeEnded, InvalidInput, MonitorUnavailable, ProtocolMismatch, Rejected, SentinelError

__all__ = [
    "connect",
    "daemon_status",
    "Monitor",
    "Episode",
    "Verdict",
    "stac",
    "score_episode",
    "StacDistances",
    "EpisodeScores",
    "SentinelError",
    "MonitorUnavailable",
    "InvalidInput",
    "ProtocolMismatch",
    "Rejected",
    "EpisodeEnded",
    "DETECTOR_NAMES",
    "PROTOCOL_VERSION",
]
