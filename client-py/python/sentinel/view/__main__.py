"""``python -m sentinel.view`` (and ``sentinel view``): recorded episodes, or the live event
stream of a daemon, into Rerun. Exit status 0 when done, 1 on a bad episode or no daemon, 2 on
bad arguments, 3 when rerun-sdk is not installed."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import List, Optional

from . import INSTALL_HINT, RerunMissing, require_rerun


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sentinel view",
        description="Show recorded Sentinel episodes (or a running daemon's events, --live) in Rerun: "
        "cumulative scores against thresholds, alarms, camera frames, the sampled and executed chunks, "
        f"VLM answers. Needs rerun-sdk: {INSTALL_HINT}.",
    )
    p.add_argument("episodes", nargs="*", type=Path, metavar="EPISODE_DIR",
                   help="recorded episode folders (docs/episode-format.md); each becomes a subtree named after it")
    out = p.add_argument_group("where to (exactly one)")
    out.add_argument("--rrd", type=Path, metavar="OUT.rrd", help="write a Rerun file")
    out.add_argument("--connect", nargs="?", const="127.0.0.1:9876", metavar="ADDR",
                     help="stream to a running viewer (host:port of its gRPC server, or a rerun+http:// URL; "
                     "default 127.0.0.1:9876)")
    out.add_argument("--spawn", action="store_true", help="start a local viewer and stream to it")
    p.add_argument("--calibration", type=Path, metavar="FILE_OR_DIR",
                   help="calibration file (or a folder of <task>.toml): thresholds, alarms and STAC settings")
    p.add_argument("--jpeg-quality", type=int, metavar="Q",
                   help="store camera frames JPEG-compressed at this quality (1-100; default: raw RGB)")
    p.add_argument("--frame-stride", type=int, default=1, metavar="N",
                   help="log every N-th camera frame only (default 1: all)")
    live = p.add_argument_group("live mode")
    live.add_argument("--live", action="store_true", help="follow <prefix>/events instead of reading episodes")
    live.add_argument("--prefix", default="sentinel", help="the daemon's service prefix (default sentinel)")
    live.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    live.add_argument("--episodes", dest="max_episodes", type=int, metavar="N", help="stop after N episodes ended")
    return p


def grpc_url(addr: str) -> str:
    """A viewer address as the gRPC URL rerun-sdk connects to."""
    return addr if "://" in addr else f"rerun+http://{addr}/proxy"


def main(argv: Optional[List[str]] = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    sinks = sum([args.rrd is not None, args.connect is not None, args.spawn])
    if sinks != 1:
        p.error("give exactly one of --rrd OUT.rrd, --connect [ADDR], --spawn")
    if args.live and args.episodes:
        p.error("--live follows a daemon: give no EPISODE_DIR with it")
    if not args.live and not args.episodes:
        p.error("give EPISODE_DIR... (or --live)")
    if not args.live and (args.duration is not None or args.max_episodes is not None):
        p.error("--duration and --episodes are for --live")
    if args.jpeg_quality is not None and not 1 <= args.jpeg_quality <= 100:
        p.error(f"--jpeg-quality must be 1 to 100, got {args.jpeg_quality}")
    if args.frame_stride < 1:
        p.error(f"--frame-stride must be >= 1, got {args.frame_stride}")
    try:
        rr = require_rerun()
    except RerunMissing as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    from ..errors import InvalidInput, MonitorUnavailable
    from .episode import load_episode, log_episode
    from .live import follow

    try:
        # Read every episode before opening the sink, so a bad folder leaves no half-written file.
        loaded = [load_episode(d, args.calibration) for d in args.episodes]
    except (InvalidInput, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    stream = None
    if args.live:
        from .._native import EventStream

        try:  # before the sink: no daemon leaves no file
            stream = EventStream(args.prefix)
        except MonitorUnavailable as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    name = f"live {args.prefix}" if args.live else ", ".join(e.name for e in loaded)
    rec = rr.RecordingStream("sentinel")
    rec.send_recording_name(name)
    if args.rrd is not None:
        args.rrd.parent.mkdir(parents=True, exist_ok=True)
        rec.save(args.rrd)
    elif args.connect is not None:
        rec.connect_grpc(grpc_url(args.connect))
    else:
        rec.spawn()
    started = time.monotonic()
    if args.live:
        stats = follow(rec, args.prefix, duration_s=args.duration, episodes=args.max_episodes, stream=stream,
                       ready=lambda: print(f"sentinel view: following {args.prefix}/events", file=sys.stderr,
                                           flush=True))
        counts = ", ".join(f"{n} {k}" for k, n in sorted(stats.events.items())) or "no events"
        what = f"{counts}; {stats.episodes_ended} episodes ended; {stats.lost} events lost"
    else:
        for ep in loaded:
            log_episode(rec, ep, jpeg_quality=args.jpeg_quality, frame_stride=args.frame_stride)
        what = f"{len(loaded)} episodes, {sum(e.queries for e in loaded)} queries"
    rec.flush()
    rec.disconnect()
    where = args.rrd if args.rrd is not None else grpc_url(args.connect) if args.connect else "the spawned viewer"
    print(f"sentinel view: {what} to {where} in {time.monotonic() - started:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
