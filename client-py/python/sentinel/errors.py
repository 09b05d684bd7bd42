"""The exceptions of the `sentinel` package. Every error it raises is a `SentinelError`."""

from __future__ import annotations

__all__ = [
    "SentinelError",
    "MonitorUnavailable",
    "InvalidInput",
    "ProtocolMismatch",
    "Rejected",
    "EpisodeEnded",
    "UncalibratedWarning",
]


class SentinelError(Exception):
    """Base class of every error raised by `sentinel`."""


class MonitorUnavailable(SentinelError, ConnectionError):
    """No `sentineld` serves the prefix, it died or restarted, or it did not answer within the
    timeout. Connect again (and begin a new episode) once it is back."""


class InvalidInput(SentinelError, ValueError):
    """The arguments are wrong: shape, dtype, NaN or infinite values, limits. The message says
    what was expected. Nothing was scored."""


class ProtocolMismatch(SentinelError):
    """The daemon speaks another protocol version than this client."""


class Rejected(SentinelError):
    """The daemon refused a request for another reason (e.g. capacity); `code` is the wire
    error code name (``"capacity"``, ``"out_of_order"``, ...)."""

    def __init__(self, message: str, code: str = "") -> None:
        super().__init__(message)
        self.code = code


class EpisodeEnded(SentinelError):
    """The episode was already ended (by this client, or aborted by the daemon)."""


class UncalibratedWarning(UserWarning):
    """An episode was begun on a task whose calibration file the daemon rejected (incomplete,
    invalid): it runs uncalibrated, scores only and never raises an alarm. The message (and
    `Episode.uncalibrated_reason`) says why; fix the file and the daemon reloads it."""
