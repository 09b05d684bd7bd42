"""Live mode: the daemon's event stream (`<prefix>/events`, docs/wire.md) followed into Rerun,
one subtree per episode (``<task>-<episode id in hex>``) with its scores, thresholds, alarm
markers, VLM answers and end, on the timelines ``query``, ``time`` (seconds since the
episode's BEGIN, by the daemon's clock) and ``wall`` (the daemon's Unix time)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional

from .._native import DETECTOR_NAMES, SCALAR_BASE, EventStream
from .episode import SCORE_COLOURS


@dataclass
class _Open:
    root: str
    begin_ns: int
    scalar_names: List[str] = field(default_factory=list)
    crossed: int = 0
    alarmed: bool = False
    styled: set = field(default_factory=set)

    def detector(self, slot: int) -> str:
        if slot < SCALAR_BASE:
            return DETECTOR_NAMES[slot]
        i = slot - SCALAR_BASE
        return f"scalar_{self.scalar_names[i]}" if i < len(self.scalar_names) else f"slot_{slot}"


@dataclass
class FollowStats:
    """What `follow` saw: events by kind, episodes ended, events lost (sequence gaps)."""

    events: Dict[str, int] = field(default_factory=dict)
    episodes_ended: int = 0
    lost: int = 0


def follow(
    rec: Any,
    prefix: str = "sentinel",
    *,
    duration_s: Optional[float] = None,
    episodes: Optional[int] = None,
    poll_s: float = 0.01,
    ready: Optional[Callable[[], None]] = None,
    stream: Optional[EventStream] = None,
) -> FollowStats:
    """Follows `<prefix>/events` into the recording stream `rec` until `duration_s` has passed,
    `episodes` episodes have ended, or Ctrl-C. `ready` is called once subscribed (the daemon
    hands a new subscriber its recent history, so an episode begun just before is still seen).
    `stream`: an `EventStream` already open on `prefix` (default: one opened here)."""
    from . import require_rerun

    rr = require_rerun()
    stream = stream if stream is not None else EventStream(prefix)
    if ready is not None:
        ready()
    stats = FollowStats()
    open_: Dict[int, _Open] = {}
    deadline = None if duration_s is None else time.monotonic() + duration_s

    def episode_of(e: Dict[str, Any]) -> _Open:
        ep = open_.get(e["episode_id"])
        if ep is None:  # its BEGIN is older than the history this subscriber was handed
            ep = _Open(root=f"{e['task'] or 'episode'}-{e['episode_id']:x}", begin_ns=e["unix_ns"])
            open_[e["episode_id"]] = ep
        return ep

    def at(ep: _Open, e: Dict[str, Any], query: Optional[int]) -> None:
        if query is not None:
            rec.set_time("query", sequence=int(query))
        rec.set_time("time", duration=(e["unix_ns"] - ep.begin_ns) * 1e-9)
        rec.set_time("wall", timestamp=e["unix_ns"] * 1e-9)

    def handle(e: Dict[str, Any]) -> None:
        kind = e["kind"]
        stats.events[kind] = stats.events.get(kind, 0) + 1
        if kind == "reload":
            rec.reset_time()
            rec.set_time("wall", timestamp=e["unix_ns"] * 1e-9)
            why = f": {e['text']}" if e["text"] else ""
            rec.log("daemon/reloads", rr.TextLog(f"calibrations reloaded ({e['calibrated_tasks']} tasks calibrated, "
                                                 f"{e['rejected_files']} files rejected){why}"))
            return
        if kind == "begin":
            ep = _Open(root=f"{e['task']}-{e['episode_id']:x}", begin_ns=e["unix_ns"],
                       scalar_names=[s for s in e["text"].split(",") if s])
            open_[e["episode_id"]] = ep
            rec.reset_time()
            at(ep, e, 0)
            rec.log(f"{ep.root}/info", rr.TextDocument(
                f"# {ep.root}\n\ntask `{e['task']}`, B = {e['batch']}, h = {e['horizon']}, k = {e['exec_horizon']}, "
                f"|A| = {e['action_dim']}, scalars: {', '.join(ep.scalar_names) or 'none'}\n",
                media_type="text/markdown"), static=True)
            return
        ep = episode_of(e)
        if kind == "check":
            q = e["query_index"]
            at(ep, e, q)
            if e["error"]:
                rec.log(f"{ep.root}/events", rr.TextLog(f"check {q} refused (error {e['error']}): {e['text']}",
                                                        level="ERROR"))
                return
            for slot in range(len(e["scores"])):
                if not e["detector_mask"] >> slot & 1:
                    continue
                name = ep.detector(slot)
                if name not in ep.styled:
                    colour = SCORE_COLOURS[slot % len(SCORE_COLOURS)]
                    rec.log(f"{ep.root}/scores/{name}", rr.SeriesLines(colors=colour, names=name, widths=2.0),
                            static=True)
                    rec.log(f"{ep.root}/thresholds/{name}", rr.SeriesLines(colors=colour, names=f"{name} threshold",
                                                                           widths=1.0), static=True)
                    rec.log(f"{ep.root}/alarms/{name}", rr.SeriesPoints(colors=(214, 39, 40), names=f"{name} alarm",
                                                                        markers="cross", marker_sizes=8.0), static=True)
                    ep.styled.add(name)
                rec.log(f"{ep.root}/scores/{name}", rr.Scalars(e["scores"][slot]))
                if math.isfinite(e["thresholds"][slot]):
                    rec.log(f"{ep.root}/thresholds/{name}", rr.Scalars(e["thresholds"][slot]))
                if e["alarm_mask"] >> slot & 1 and not ep.crossed >> slot & 1:
                    ep.crossed |= 1 << slot
                    rec.log(f"{ep.root}/alarms/{name}", rr.Scalars(e["scores"][slot]))
                    rec.log(f"{ep.root}/events", rr.TextLog(
                        f"{name} crossed its threshold: {e['scores'][slot]:.6g} > {e['thresholds'][slot]:.6g} "
                        f"at query {q}", level="WARN"))
            rec.log(f"{ep.root}/compute_us", rr.Scalars(e["compute_us"]))
            if e["alarm"] and not ep.alarmed:
                ep.alarmed = True
                rec.log(f"{ep.root}/events", rr.TextLog(f"ALARM at query {q}", level="ERROR"))
        elif kind == "vlm_answer":
            at(ep, e, e["query_index"])
            level = "WARN" if e["flags"] & 8 else "INFO"
            rec.log(f"{ep.root}/vlm", rr.TextLog(f"VLM answer:\n{e['text']}", level=level))
        elif kind == "end":
            at(ep, e, None)
            label = {True: "success", False: "failure", None: "no label"}[e["success"]]
            how = f"aborted: {e['text']}" if e["aborted"] else e["text"]
            rec.log(f"{ep.root}/events", rr.TextLog(f"END after {e['query_index']} queries, {label} ({how})",
                                                    level="INFO"))
            open_.pop(e["episode_id"], None)
            stats.episodes_ended += 1

    try:
        while True:
            for e in stream.drain():
                handle(e)
                if episodes is not None and stats.episodes_ended >= episodes:
                    return stats
            if deadline is not None and time.monotonic() >= deadline:
                return stats
            time.sleep(poll_s)
    except KeyboardInterrupt:
        print("sentinel.view: interrupted", file=sys.stderr)
        return stats
    finally:
        stats.lost = stream.lost
