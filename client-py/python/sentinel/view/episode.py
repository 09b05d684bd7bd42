"""A recorded episode (docs/episode-format.md) logged to Rerun on the episode's clock.

The recording holds what the policy sent (the B sampled chunks of every query, the executed
chunk, scalars, camera frames) and the VLM's answers (``vlm.json``), not the daemon's verdicts:
the scores are computed again here by the code the daemon runs (`sentinel.score_episode`,
with the task preset's STAC settings, or the calibration file's), and the thresholds and
alarms come from a calibration file when one is given (``--calibration``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np

from .. import _native
from .._offline import score_episode
from ..errors import InvalidInput

PathLike = Union[str, "os.PathLike[str]"]

#: Colours (RGB) of the plots: the detectors' scores, the threshold lines, the sampled chunks
#: (translucent, so where the B samples agree shows darker) and the executed chunk.
SCORE_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194),
                 (127, 127, 127), (188, 189, 34), (23, 190, 207)]
SAMPLE_COLOUR = (70, 130, 180, 60)
EXECUTED_COLOUR = (214, 39, 40, 255)


@dataclass
class EpisodeData:
    """One recorded episode with its scores, thresholds (when calibrated) and alarms."""

    name: str
    path: Path
    meta: Dict[str, Any]
    actions: np.ndarray  # [Q, B, h, A] float32
    executed: Optional[np.ndarray]  # [Q, h, A] float32
    frames: Optional[np.ndarray]  # [F, H, W, 3] uint8
    frame_steps: Optional[np.ndarray]  # [F] int64
    vlm: Optional[Dict[str, Any]]
    scores: Dict[str, np.ndarray]  # detector -> [Q] cumulative
    thresholds: Dict[str, np.ndarray] = field(default_factory=dict)  # detector -> [Q]
    alarm_detectors: List[str] = field(default_factory=list)
    strict: bool = True  # alarm on score > threshold (conformal), else >=

    @property
    def queries(self) -> int:
        return int(self.actions.shape[0])

    @property
    def k(self) -> int:
        return int(self.meta["k"])

    @property
    def rate_hz(self) -> float:
        return float(self.meta["rate_hz"])

    def query_time_s(self, q: int) -> float:
        """Query q happens at env step q * k, at q * k / rate_hz seconds (docs/episode-format.md)."""
        return q * self.k / self.rate_hz

    def crossed(self, detector: str) -> np.ndarray:
        """[Q] bool: the detector's cumulative score is over its threshold at each query."""
        s, t = self.scores[detector], self.thresholds[detector]
        return s > t if self.strict else s >= t

    def first_alarm(self, detector: str) -> Optional[int]:
        """The first query whose score crosses the detector's threshold, if any."""
        hits = np.flatnonzero(self.crossed(detector))
        return int(hits[0]) if hits.size else None

    def alarm_query(self) -> Optional[int]:
        """The first query at which any alarm detector crosses its threshold (the combined
        alarm of STAC, the OR of the alarm detectors), if any."""
        firsts = [self.first_alarm(d) for d in self.alarm_detectors if d in self.thresholds]
        firsts = [q for q in firsts if q is not None]
        return min(firsts) if firsts else None


def _calibration_path(calibration: PathLike, task: str) -> Path:
    """A calibration file, or in a folder (a daemon's `calibration_dir`) the task's `<task>.toml`."""
    p = Path(calibration)
    if p.is_dir():
        p = p / f"{task}.toml"
    if not p.is_file():
        raise InvalidInput(f"{p}: no calibration file")
    return p


def load_episode(path: PathLike, calibration: Optional[PathLike] = None) -> EpisodeData:
    """Reads a recorded episode folder and scores it. `calibration`: a calibration file (or a
    folder holding `<task>.toml`) giving the thresholds, the alarm detectors and the STAC
    settings; without one the task preset's settings score it and there are no thresholds.
    Raises `InvalidInput` naming the bad file or field."""
    path = Path(path)
    meta_file = path / "episode.json"
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, ValueError) as e:
        raise InvalidInput(f"{meta_file}: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != "sentinel.episode.v1":
        raise InvalidInput(f"{meta_file}: field `format`: expected \"sentinel.episode.v1\"")
    task = str(meta.get("task", ""))
    settings: Dict[str, Any] = {}
    preset = _native.task_preset(task)
    alarm: List[str] = list(preset["alarm"]) if preset else ["stac_mmd"]
    if preset:
        settings = {"mmd_gamma": preset["mmd_gamma"], "kde_bandwidth": preset["kde_bandwidth"], "mask": preset["mask"]}
    cal = None
    actions = np.load(path / "actions.npy", mmap_mode="r")
    queries = int(actions.shape[0])
    if calibration is not None:
        cal = _native.calibration(os.fspath(_calibration_path(calibration, task)), queries)
        if cal["task"] != task:
            raise InvalidInput(f"the calibration is of task {cal['task']!r}, the episode {path} of {task!r}")
        settings = {"mmd_gamma": cal["mmd_gamma"], "kde_bandwidth": cal["kde_bandwidth"], "mask": cal["mask"]}
        alarm = list(cal["alarm"])
    if queries == 0:
        scores: Dict[str, np.ndarray] = {}
    else:
        scored = score_episode(path, **settings)
        scores = {name: np.asarray(v, dtype=np.float64) for name, v in scored.scores.items()}
    thresholds = {}
    if cal is not None:
        thresholds = {n: np.asarray(t, dtype=np.float64) for n, t in cal["thresholds"].items() if n in scores}

    def optional(name: str) -> Optional[np.ndarray]:
        f = path / name
        return np.load(f) if f.exists() else None

    vlm = None
    if (path / "vlm.json").exists():
        try:
            vlm = json.loads((path / "vlm.json").read_text())
        except ValueError as e:
            raise InvalidInput(f"{path / 'vlm.json'}: {e}") from e
    return EpisodeData(
        name=path.name,
        path=path,
        meta=meta,
        actions=np.asarray(actions),
        executed=optional("executed.npy"),
        frames=optional("frames.npy"),
        frame_steps=optional("frame_steps.npy"),
        vlm=vlm,
        scores=scores,
        thresholds=thresholds,
        alarm_detectors=alarm,
        strict=True if cal is None else bool(cal["strict"]),
    )


def _chunk_entities(rr: Any, root: str, chunks: np.ndarray, first_step: int, colour: Any, radius: float) -> List[tuple]:
    """(entity, archetype) pairs for chunks `[N, h, A]`: one line strip per chunk in action space
    when |A| = 2 or 3; otherwise one plot per action dim of the chunks against the env step."""
    n, h, a = chunks.shape
    if a == 2:
        return [(root, rr.LineStrips2D(chunks, colors=colour, radii=radius))]
    if a == 3:
        return [(root, rr.LineStrips3D(chunks, colors=colour, radii=radius))]
    steps = np.arange(first_step, first_step + h, dtype=np.float32)
    out = []
    for d in range(a):
        strips = np.stack([np.broadcast_to(steps, (n, h)), chunks[:, :, d]], axis=-1)
        out.append((f"{root}/dim_{d}", rr.LineStrips2D(strips, colors=colour, radii=radius)))
    return out


def log_episode(
    rec: Any,
    episode: EpisodeData,
    root: Optional[str] = None,
    jpeg_quality: Optional[int] = None,
    frame_stride: int = 1,
) -> str:
    """Logs `episode` into the recording stream `rec` under `root` (default: the folder's name)
    on the timelines ``query`` (the query index) and ``time`` (episode seconds). Returns the
    root. `jpeg_quality`: store camera frames JPEG-compressed (None: raw RGB); `frame_stride`:
    log every n-th frame only (the first included)."""
    from . import require_rerun

    rr = require_rerun()
    root = root or episode.name
    meta = episode.meta
    success = meta.get("success")
    label = "success" if success is True else "failure" if success is False else "no label"
    info = (
        f"# {episode.name}\n\ntask `{meta.get('task')}`, {label}"
        f"{', aborted' if meta.get('aborted') else ''}; Q = {episode.queries} queries of "
        f"B = {episode.actions.shape[1]} chunks, h = {meta['h']}, k = {meta['k']}, |A| = {meta['action_dim']}, "
        f"{meta['rate_hz']} Hz\n\n{meta.get('description', '')}\n\n```json\n{json.dumps(meta, indent=1)}\n```\n"
    )
    rec.log(f"{root}/info", rr.TextDocument(info, media_type="text/markdown"), static=True)
    names = sorted(episode.scores)
    for i, name in enumerate(names):
        colour = SCORE_COLOURS[i % len(SCORE_COLOURS)]
        rec.log(f"{root}/scores/{name}", rr.SeriesLines(colors=colour, names=name, widths=2.0), static=True)
        if name in episode.thresholds:
            rec.log(f"{root}/thresholds/{name}", rr.SeriesLines(colors=colour, names=f"{name} threshold", widths=1.0),
                    static=True)
            rec.log(f"{root}/alarms/{name}", rr.SeriesPoints(colors=(214, 39, 40), names=f"{name} alarm",
                                                            markers="cross", marker_sizes=8.0), static=True)
    if episode.queries:
        q_idx = np.arange(episode.queries)
        times = rr.TimeColumn("time", duration=q_idx * (episode.k / episode.rate_hz))
        qcol = rr.TimeColumn("query", sequence=q_idx)
        for name in names:
            rec.send_columns(f"{root}/scores/{name}", indexes=[qcol, times],
                             columns=rr.Scalars.columns(scalars=episode.scores[name]))
            if name in episode.thresholds:
                rec.send_columns(f"{root}/thresholds/{name}", indexes=[qcol, times],
                                 columns=rr.Scalars.columns(scalars=episode.thresholds[name]))

    def at_query(q: int, time_s: Optional[float] = None) -> None:
        rec.set_time("query", sequence=int(q))
        rec.set_time("time", duration=episode.query_time_s(q) if time_s is None else float(time_s))

    for name in names:
        if name not in episode.thresholds:
            continue
        q = episode.first_alarm(name)
        if q is not None:
            at_query(q)
            s, t = episode.scores[name][q], episode.thresholds[name][q]
            rec.log(f"{root}/alarms/{name}", rr.Scalars(s))
            rec.log(f"{root}/events", rr.TextLog(f"{name} crossed its threshold: {s:.6g} > {t:.6g} at query {q}",
                                                 level="WARN"))
    q = episode.alarm_query()
    if q is not None:
        at_query(q)
        rec.log(f"{root}/events", rr.TextLog(f"ALARM at query {q} ({episode.query_time_s(q):.2f} s)", level="ERROR"))

    k = episode.k
    for q in range(episode.queries):
        at_query(q)
        for entity, arch in _chunk_entities(rr, f"{root}/samples", episode.actions[q], q * k, SAMPLE_COLOUR, 0.002):
            rec.log(entity, arch)
        if episode.executed is not None:
            chunk = episode.executed[q][None]
            for entity, arch in _chunk_entities(rr, f"{root}/executed", chunk, q * k, EXECUTED_COLOUR, 0.006):
                rec.log(entity, arch)

    if episode.frames is not None and episode.frame_steps is not None:
        for image, step in zip(episode.frames[::frame_stride], episode.frame_steps[::frame_stride]):
            rec.set_time("query", sequence=int(step) // k)
            rec.set_time("time", duration=int(step) / episode.rate_hz)
            img = rr.Image(image, color_model="RGB")
            rec.log(f"{root}/camera", img.compress(jpeg_quality=jpeg_quality) if jpeg_quality else img)

    for query in (episode.vlm or {}).get("queries", []):
        step = int(query.get("step", 0))
        rec.set_time("query", sequence=step // k)
        rec.set_time("time", duration=float(query.get("time_s", step / episode.rate_hz)))
        texts = [a.get("text") or f"(no answer: {a.get('error')})" for a in query.get("answers", [])]
        state = query.get("state", "?")
        level = "WARN" if query.get("counts_as_failure") else "INFO"
        rec.log(f"{root}/vlm", rr.TextLog(f"VLM {state} at {query.get('time_s')} s:\n" + "\n---\n".join(texts),
                                          level=level))
    return root
