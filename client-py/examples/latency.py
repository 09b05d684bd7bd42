"""Prints the round-trip time of checks from Python: zero-copy loans against copied arrays,
back to back and at 10 Hz, with the daemon's own compute time for comparison; then the
asynchronous check at 10 Hz: how long `submit` takes to return (loan and fill not counted),
and how long after the submit the verdict is in hand (`verdict()` called at once).

    sentineld &
    python client-py/examples/latency.py --queries 200
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import sentinel


def run(mon: sentinel.Monitor, task: str, queries: int, period_s: float, zero_copy: bool) -> tuple:
    rng = np.random.default_rng(0)
    rtt, compute = [], []
    with mon.episode(task) as ep:
        b, h, a = ep.shape
        samples = rng.normal(size=(queries, b, h, a)).astype(np.float32)
        next_tick = time.monotonic()
        for q in range(queries):
            start = time.perf_counter()
            if zero_copy:
                buf = ep.loan()
                np.copyto(buf, samples[q])  # the policy's write, into shared memory
                v = ep.check(buf)
            else:
                v = ep.check(samples[q])  # one copy inside check
            rtt.append((time.perf_counter() - start) * 1e6)
            compute.append(v.compute_us)
            if period_s > 0:
                next_tick += period_s
                time.sleep(max(0.0, next_tick - time.monotonic()))
    return np.array(rtt[1:]), np.array(compute[1:])  # query 0 computes no distance


def run_async(mon: sentinel.Monitor, task: str, queries: int, period_s: float) -> tuple:
    rng = np.random.default_rng(0)
    submit, ready, compute = [], [], []
    with mon.episode(task) as ep:
        b, h, a = ep.shape
        samples = rng.normal(size=(queries, b, h, a)).astype(np.float32)
        next_tick = time.monotonic()
        for q in range(queries):
            buf = ep.loan()
            np.copyto(buf, samples[q])
            start = time.perf_counter()
            ep.submit(buf)
            submitted = time.perf_counter()
            v = ep.verdict()
            done = time.perf_counter()
            submit.append((submitted - start) * 1e6)
            ready.append((done - start) * 1e6)
            compute.append(v.compute_us)
            if period_s > 0:
                next_tick += period_s
                time.sleep(max(0.0, next_tick - time.monotonic()))
    return np.array(submit[1:]), np.array(ready[1:]), np.array(compute[1:])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--prefix", default="sentinel")
    p.add_argument("--task", default="pusht")
    p.add_argument("--queries", type=int, default=200)
    args = p.parse_args()
    with sentinel.connect(prefix=args.prefix, timeout_s=5.0) as mon:
        print(f"{'mode':<24} {'rtt p50':>9} {'rtt p99':>9} {'compute p50':>12}  (microseconds)")
        for label, period, zero_copy in [
            ("zero-copy, back to back", 0.0, True),
            ("copied, back to back", 0.0, False),
            ("zero-copy, 10 Hz", 0.1, True),
            ("copied, 10 Hz", 0.1, False),
        ]:
            queries = args.queries if period == 0 else min(args.queries, 50)
            rtt, compute = run(mon, args.task, queries, period, zero_copy)
            print(f"{label:<24} {np.percentile(rtt, 50):9.1f} {np.percentile(rtt, 99):9.1f} "
                  f"{np.percentile(compute, 50):12.1f}")
        print(f"\n{'asynchronous':<24} {'submit p50':>10} {'submit p99':>10} {'verdict p50':>11} {'verdict p99':>11} "
              f"{'compute p50':>12}  (microseconds; verdict: in hand, after the submit)")
        submit, ready, compute = run_async(mon, args.task, min(args.queries, 50), 0.1)
        print(f"{'zero-copy, 10 Hz':<24} {np.percentile(submit, 50):10.1f} {np.percentile(submit, 99):10.1f} "
              f"{np.percentile(ready, 50):11.1f} {np.percentile(ready, 99):11.1f} {np.percentile(compute, 50):12.1f}")


if __name__ == "__main__":
    main()
