#!/usr/bin/env python3
"""Python counterpart of `sentinel-bench`: the same checks driven through the Python client.

Modes (the Rust harness calls the first three; see docs/latency.md):

  latency_python.py --probe
      prints "ok" if the Python client (package `sentinel`) imports, else a one-line skip note.
  latency_python.py --in-process JOBS.json --out OUT.json
      the authors' way (NumPy + scikit-learn, the method of shared/benches/stac_sklearn.py)
      and vectorised NumPy float32 (shared/benches/stac_numpy.py), timed per query on the same
      pairs of the harness's batch pools, interleaved; writes
      {"sklearn": {"<config>": [microseconds, ...]}, "numpy": {"<config>": [...]}}.
  latency_python.py --client PLAN.json
      one client process of a harness case (the plan format of bench/src/plan.rs): warm-up,
      prints READY, waits for a line on stdin, runs the paced checks, writes the samples JSON.
  latency_python.py --prefix PREFIX [--config pusht] [--queries 300] [--rate-hz 10]
      standalone: checks against an already running sentineld and prints percentiles.

The Python client API used (docs/python-client.md): sentinel.connect(prefix=..., timeout_s=...),
mon.episode(task, h=, k=, batch=, action_dim=, rate_hz=) as a context manager, ep.loan() ->
writable float32 [B, h, A] view onto shared memory, ep.check(buf) -> Verdict with compute_us.
"""
import argparse
import contextlib
import json
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POOL_LEN = 8
CHECK_AT = 0.0

# Shapes of the configs (bench/src/configs.rs) for the standalone mode.
CONFIGS = {
    "pusht": dict(batch=256, horizon=16, exec=8, action_dim=2),
    "close_box": dict(batch=32, horizon=16, exec=4, action_dim=14),
    "push_chair": dict(batch=256, horizon=16, exec=4, action_dim=7),
    "vla_stress": dict(batch=64, horizon=50, exec=25, action_dim=32),
}


def probe():
    try:
        import sentinel  # noqa: F401
    except Exception as e:  # ImportError, or a broken build
        print(f"skip: the Python client (package `sentinel`) is not importable here: {e!r}")
        return 0
    missing = [n for n in ("connect", "Monitor", "Episode", "Verdict") if not hasattr(sentinel, n)]
    if missing:
        print(f"skip: package `sentinel` lacks {', '.join(missing)} (a different client version)")
        return 0
    print("ok")
    return 0


def in_process(jobs_path, out_path):
    try:
        import numpy as np
        sys.path.insert(0, os.path.join(REPO, "shared", "benches"))
        from stac_sklearn import stac  # the authors' method, reused as is
        from stac_numpy import stac as stac_numpy  # ten lines of vectorised NumPy float32
    except Exception as e:
        with open(out_path, "w") as f:
            json.dump({"skip": f"NumPy / scikit-learn not importable: {e!r}"}, f)
        return 0
    with open(jobs_path) as f:
        jobs = json.load(f)
    out = {"sklearn": {}, "numpy": {}}
    for job in jobs:
        b, h, k, a = job["batch"], job["horizon"], job["exec"], job["action_dim"]
        kept = job["kept"]
        pool = np.fromfile(job["pool"], dtype=np.float32).reshape(POOL_LEN, b, h, a)
        times, times_numpy = [], []
        budget_end = float("inf")
        first = 0 if job["warmup"] else 1
        for q in range(first, job["queries"] + 1):
            if q == 1:
                budget_end = time.perf_counter() + job["budget_s"]  # counted from after the warm-up
            if q > 1 and time.perf_counter() > budget_end:
                break  # slow configs stop at the time budget (at least one measured query)
            prev, curr = pool[q % POOL_LEN], pool[(q + 1) % POOL_LEN]
            t = time.perf_counter_ns()
            # What a user computes per query: overlaps of the two batches, then the distances.
            x = prev[:, k:][:, :, kept].reshape(b, -1)
            y = curr[:, : h - k][:, :, kept].reshape(b, -1)
            stac(x, y, job["gamma"], job["bw"])
            took = (time.perf_counter_ns() - t) / 1e3
            t = time.perf_counter_ns()
            x = np.ascontiguousarray(prev[:, k:][:, :, kept].reshape(b, -1))
            y = np.ascontiguousarray(curr[:, : h - k][:, :, kept].reshape(b, -1))
            stac_numpy(x, y, str(job["gamma"]), str(job["bw"]))
            took_numpy = (time.perf_counter_ns() - t) / 1e3
            if q > 0:  # the first one is the warm-up
                times.append(took)
                times_numpy.append(took_numpy)
        out["sklearn"][job["name"]] = times
        out["numpy"][job["name"]] = times_numpy
    with open(out_path, "w") as f:
        json.dump(out, f)
    return 0


def open_episodes(stack, mon, cfg, episodes, rate_hz):
    eps = []
    for _ in range(episodes):
        ep = mon.episode(
            cfg["name"],
            h=cfg["horizon"],
            k=cfg["exec"],
            batch=cfg["batch"],
            action_dim=cfg["action_dim"],
            rate_hz=rate_hz,
        )
        eps.append(stack.enter_context(ep))
    return eps


def check_once(ep, batch, samples, asynchronous=False):
    import numpy as np

    buf = ep.loan()
    np.copyto(buf, batch)
    t = time.perf_counter_ns()
    if asynchronous:
        previous = ep.submit(buf)
        assert previous is None, "every verdict is collected before the next submit"
        submitted = (time.perf_counter_ns() - t) / 1e3
        v = ep.verdict()
    else:
        v = ep.check(buf)
    rtt = (time.perf_counter_ns() - t) / 1e3
    if samples is not None:
        samples["rtt_us"].append(rtt)
        samples["compute_us"].append(v.compute_us)
        if asynchronous:
            samples["submit_us"].append(submitted)


def client(plan_path):
    import numpy as np
    import sentinel

    with open(plan_path) as f:
        plan = json.load(f)
    cfg = plan["config"]
    b, h, a = cfg["batch"], cfg["horizon"], cfg["action_dim"]
    pool = np.fromfile(plan["pool"], dtype=np.float32).reshape(POOL_LEN, b, h, a)
    episodes, warmup, queries = plan["episodes"], plan["warmup"], plan["queries"]
    rate = plan.get("rate_hz")
    samples = {"rtt_us": [], "compute_us": [], "floor_us": [], "in_process_us": [], "submit_us": []}
    asynchronous = bool(plan.get("asynchronous", False))
    mon = sentinel.connect(prefix=plan["prefix"], timeout_s=plan["timeout_s"])
    with contextlib.ExitStack() as stack:
        eps = open_episodes(stack, mon, cfg, episodes, rate)
        for q in range(warmup):
            for e, ep in enumerate(eps):
                check_once(ep, pool[(q + e) % POOL_LEN], None, asynchronous)
        print("READY", flush=True)
        sys.stdin.readline()
        start = time.perf_counter()
        period = 1.0 / rate if rate else 0.0
        slot = period / episodes
        for r in range(queries):
            q = warmup + r
            for e, ep in enumerate(eps):
                if rate:
                    due = start + r * period + slot * (e + plan["phase"] + CHECK_AT)
                    delay = due - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                check_once(ep, pool[(q + e) % POOL_LEN], samples, asynchronous)
        # Written before the episodes end (leaving the block), like the Rust client.
        with open(plan["out"], "w") as f:
            json.dump(samples, f)
        print("DONE", flush=True)
    return 0


def standalone(args):
    import numpy as np
    import sentinel

    shape = CONFIGS[args.config]
    cfg = dict(name=args.config, **shape)
    rng = np.random.default_rng(0)
    pool = rng.standard_normal((POOL_LEN, cfg["batch"], cfg["horizon"], cfg["action_dim"]), dtype=np.float32)
    samples = {"rtt_us": [], "compute_us": []}
    mon = sentinel.connect(prefix=args.prefix, timeout_s=5.0)
    with contextlib.ExitStack() as stack:
        (ep,) = open_episodes(stack, mon, cfg, 1, args.rate_hz)
        check_once(ep, pool[0], None)
        start = time.perf_counter()
        for q in range(args.queries):
            if args.rate_hz:
                delay = start + q / args.rate_hz - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            check_once(ep, pool[(q + 1) % POOL_LEN], samples)
    for key, values in samples.items():
        v = np.sort(np.asarray(values))
        pct = {p: v[max(int(np.ceil(p * len(v))) - 1, 0)] for p in (0.5, 0.99, 0.999)}
        print(f"{key}: p50 {pct[0.5]:.1f}  p99 {pct[0.99]:.1f}  p99.9 {pct[0.999]:.1f}  max {v[-1]:.1f}  (n={len(v)})")
    return 0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--probe", action="store_true")
    p.add_argument("--in-process", metavar="JOBS")
    p.add_argument("--out")
    p.add_argument("--client", metavar="PLAN")
    p.add_argument("--prefix")
    p.add_argument("--config", default="pusht", choices=sorted(CONFIGS))
    p.add_argument("--queries", type=int, default=300)
    p.add_argument("--rate-hz", type=float, default=10.0)
    args = p.parse_args()
    if args.probe:
        return probe()
    if args.in_process:
        if not args.out:
            p.error("--in-process needs --out")
        return in_process(args.in_process, args.out)
    if args.client:
        return client(args.client)
    if not args.prefix:
        p.error("give --prefix of a running sentineld (or one of --probe, --in-process, --client)")
    try:
        import sentinel  # noqa: F401
    except ImportError as e:
        print(f"skip: the Python client (package `sentinel`) is not installed: {e}")
        return 0
    return standalone(args)


if __name__ == "__main__":
    sys.exit(main())
