"""Sentinel's episodes in Rerun (https://rerun.io), through the Python ``rerun-sdk``.

Install the extra (``pip install 'sentinel-robot-monitor[view]'``), then::

    python -m sentinel.view EPISODE_DIR... --rrd OUT.rrd          # recorded episodes to a file
    python -m sentinel.view EPISODE_DIR --connect 127.0.0.1:9876   # to a running viewer
    python -m sentinel.view --live --prefix sentinel --connect     # follow <prefix>/events

``sentinel view ...`` (the CLI) runs the same. The entity layout is in docs/observe.md
("Rerun"). `log_episode` and `follow` are the library entry points; both log into a
``rerun.RecordingStream`` the caller made.
"""

from __future__ import annotations

INSTALL_HINT = "pip install 'sentinel-robot-monitor[view]'"


class RerunMissing(ImportError):
    """rerun-sdk is not importable in this interpreter."""


def require_rerun():
    """The `rerun` module, or `RerunMissing` saying how to install it."""
    try:
        import rerun
    except ImportError as e:
        raise RerunMissing(
            f"sentinel.view needs the Rerun SDK (rerun-sdk), which is not importable here ({e}): {INSTALL_HINT}"
        ) from e
    return rerun


from .episode import EpisodeData, load_episode, log_episode  # noqa: E402
from .live import follow  # noqa: E402

__all__ = ["INSTALL_HINT", "RerunMissing", "require_rerun", "EpisodeData", "load_episode", "log_episode", "follow"]
