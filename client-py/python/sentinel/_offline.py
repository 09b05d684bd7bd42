"""The offline API: STAC of one pair of batches and the scores of a recorded episode, computed
by the same Rust code the daemon runs."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Union

import numpy as np

from . import _native
from .errors import InvalidInput

__all__ = ["stac", "score_episode", "StacDistances", "EpisodeScores"]

Rule = Union[str, float]


class StacDistances(NamedTuple):
    """The three STAC distances of a pair of consecutive queries and the kernel scales used."""

    mmd: float
    """Biased MMD^2 (RBF kernel, diagonals included)."""
    kl_forward: float
    """``mean_{y in curr} [log p(y) - log q(y)]`` with KDEs p on curr and q on prev."""
    kl_reverse: float
    """``mean_{x in prev} [log q(x) - log p(x)]``."""
    gamma: float
    """The MMD kernel scale used."""
    bandwidth: float
    """The KDE bandwidth used."""


@dataclass(frozen=True)
class EpisodeScores:
    """Per-query detector values and cumulative scores of one recorded episode, keyed by
    detector name. Query 0 has STAC values (and gamma, bandwidth) 0."""

    task: str
    success: Optional[bool]
    queries: int
    samples: int
    gamma: np.ndarray
    bandwidth: np.ndarray
    values: Dict[str, np.ndarray]
    scores: Dict[str, np.ndarray]


def _batch(x: Any, what: str) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise InvalidInput(f"{what} must hold real numbers convertible to float32, got dtype {a.dtype}")
    if a.ndim != 3 or 0 in a.shape:
        raise InvalidInput(f"{what} must be a non-empty [B, h, A] array, got shape {a.shape}")
    # One copy when the array is not already C-contiguous float32.
    return np.ascontiguousarray(a, dtype=np.float32)


def _mask(mask: Optional[Sequence[int]]) -> Optional[List[int]]:
    if mask is None:
        return None
    m = [int(i) for i in mask]
    if any(i < 0 for i in m):
        raise InvalidInput(f"mask must list kept action dims >= 0, got {m}")
    return m


def stac(
    prev: Any,
    curr: Any,
    k: int,
    *,
    mmd_gamma: Rule = "median",
    kde_bandwidth: Rule = "max_eig",
    mask: Optional[Sequence[int]] = None,
) -> StacDistances:
    """STAC distances between the batches of two consecutive queries.

    `prev`, `curr`: ``[B, h, A]`` action-chunk samples (B may differ; converted to C-contiguous
    float32, one copy if they are not already). `k`: executed steps; the overlap compared is
    ``prev[:, k:h]`` against ``curr[:, :h-k]``. `mmd_gamma`: ``"median"``, ``"inverse_dim"``,
    ``"max_eig"`` or a number; `kde_bandwidth`: ``"max_eig"`` or a number; `mask`: kept action
    dims (None: all).
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise InvalidInput(f"k must be an integer, got {k!r}")
    if k < 0:
        raise InvalidInput(f"k must satisfy 0 < k < h, got k={k}")
    d = _native.stac(_batch(prev, "prev"), _batch(curr, "curr"), int(k), mmd_gamma, kde_bandwidth, _mask(mask))
    return StacDistances(d["mmd"], d["kl_forward"], d["kl_reverse"], d["gamma"], d["bandwidth"])


def score_episode(
    path: Union[str, "os.PathLike[str]"],
    *,
    mmd_gamma: Rule = "median",
    kde_bandwidth: Rule = "max_eig",
    mask: Optional[Sequence[int]] = None,
    samples: Optional[int] = None,
    seed: int = 0,
) -> EpisodeScores:
    """Scores a recorded episode folder (format ``sentinel.episode.v1``) query by query.

    `samples`: compare only this many of the stored samples per query, drawn without
    replacement with `seed` (None: all). Raises `InvalidInput` naming the bad file or field.
    """
    if samples is not None and (isinstance(samples, bool) or int(samples) <= 0):
        raise InvalidInput(f"samples must be a positive integer or None, got {samples!r}")
    d = _native.score_episode(
        os.fspath(path), mmd_gamma, kde_bandwidth, _mask(mask), None if samples is None else int(samples), int(seed)
    )
    return EpisodeScores(
        task=d["task"],
        success=d["success"],
        queries=d["queries"],
        samples=d["samples"],
        gamma=d["gamma"],
        bandwidth=d["bandwidth"],
        values=dict(d["values"]),
        scores=dict(d["scores"]),
    )
