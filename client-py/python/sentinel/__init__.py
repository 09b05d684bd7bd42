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
                break                          # stop the robot; label only what you know
        ep.end(success=None)

Asynchronous: ``ep.submit(buf)`` returns once the query is published; execute the chunk, then
``ep.verdict()`` (or the next ``submit``) gives its verdict.

Observing (``sentinel.EventStream(prefix)``): the daemon's events, one dict each, polled without
blocking (docs/python-client.md). ``python -m sentinel.view`` shows episodes in Rerun.

Offline (no daemon): `stac` for one pair of batches, `score_episode` for a recorded episode.
"""

from ._client import (
    DETECTOR_NAMES,
    CalibratedTask,
    Episode,
    Monitor,
    RejectedCalibration,
    StatusDetail,
    Verdict,
    connect,
    daemon_status,
    status_detail,
)
from ._native import PROTOCOL_VERSION, EventStream, __version__
from ._offline import EpisodeScores, StacDistances, score_episode, stac
from .errors import (
    EpisodeEnded,
    InvalidInput,
    MonitorUnavailable,
    ProtocolMismatch,
    Rejected,
    SentinelError,
    UncalibratedWarning,
)

__all__ = [
    "__version__",
    "connect",
    "daemon_status",
    "status_detail",
    "EventStream",
    "StatusDetail",
    "CalibratedTask",
    "RejectedCalibration",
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
    "UncalibratedWarning",
    "DETECTOR_NAMES",
    "PROTOCOL_VERSION",
]
