"""A policy loop feeding sentineld at 10 Hz.

A diffusion-policy-style sampler draws B action chunks [h, A] per query (PyTorch when it is
installed, NumPy otherwise), writes them straight into the check request loaned from shared
memory, executes the first k steps of sample 0, and stops when Sentinel raises the alarm.
With --drift-at Q the samples split into two modes from query Q on: the temporal
inconsistency STAC flags.

    sentineld &                                   # or: cargo run -p sentineld
    python client-py/examples/policy_loop.py --queries 40 --drift-at 20
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import sentinel

try:
    import torch
except ImportError:  # numpy only
    torch = None


class ChunkSampler:
    """Stands in for a generative policy: a smooth trajectory plus sampling noise."""

    def __init__(self, batch: int, h: int, action_dim: int, seed: int, drift_at: int | None) -> None:
        self.batch, self.h, self.action_dim, self.drift_at = batch, h, action_dim, drift_at
        if torch is not None:
            self.gen = torch.Generator().manual_seed(seed)
        else:
            self.rng = np.random.default_rng(seed)

    def sample(self, query: int):
        """[B, h, A] float32 samples of the chunk starting at `query` (a torch tensor or ndarray)."""
        t = (np.arange(self.h)[None, :, None] + query * self.h / 2) * 0.2
        base = np.sin(t + np.arange(self.action_dim)[None, None, :]).astype(np.float32)
        mode = np.zeros((self.batch, 1, 1), np.float32)
        if self.drift_at is not None and query >= self.drift_at:
            mode[1::2] = 2.0
        if torch is not None:
            noise = torch.randn(self.batch, self.h, self.action_dim, generator=self.gen) * 0.05
            return torch.from_numpy(base + mode) + noise
        return base + mode + self.rng.normal(0, 0.05, (self.batch, self.h, self.action_dim)).astype(np.float32)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--prefix", default="sentinel", help="sentineld's service prefix")
    p.add_argument("--task", default="pusht", help="task name (presets: pusht, close_box, push_chair)")
    p.add_argument("--queries", type=int, default=50)
    p.add_argument("--rate-hz", type=float, default=10.0, help="queries per second")
    p.add_argument("--batch", type=int, default=None, help="samples per query (default: the preset's)")
    p.add_argument("--drift-at", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout-s", type=float, default=2.0)
    args = p.parse_args()

    with sentinel.connect(prefix=args.prefix, timeout_s=args.timeout_s) as mon:
        with mon.episode(args.task, batch=args.batch, description="push the T-shaped block onto the target",
                         time_limit_s=args.queries / args.rate_hz + 5.0) as ep:
            b, h, a = ep.shape
            sampler = ChunkSampler(b, h, a, args.seed, args.drift_at)
            print(f"episode {ep.id:#x}: B={b} h={h} k={ep.k} A={a}, "
                  f"{'torch' if torch is not None else 'numpy'} sampler, "
                  f"{'uncalibrated (scores only)' if ep.uncalibrated else 'calibrated'}")
            period = 1.0 / args.rate_hz
            next_tick = time.monotonic()
            alarm_at = None
            for q in range(args.queries):
                buf = ep.loan()                          # float32 [B, h, A] in shared memory
                samples = sampler.sample(q)
                if torch is not None:
                    torch.from_numpy(buf).copy_(samples)  # written in place, no other copy
                    executed = samples[0].numpy()
                else:
                    np.copyto(buf, samples)
                    executed = samples[0]
                v = ep.check(buf, executed=executed)      # GIL released while the daemon scores
                print(f"q{q:3d} mmd {v.values['stac_mmd']:.4f} eta {v.scores['stac_mmd']:8.4f} "
                      f"(threshold {v.thresholds['stac_mmd']:.4g}) compute {v.compute_us:7.1f} us"
                      f"{'  ALARM' if v.alarm else ''}")
                if v.alarm:
                    alarm_at = q
                    break
                # ... execute executed[:k] on the robot here ...
                next_tick += period
                time.sleep(max(0.0, next_tick - time.monotonic()))
            ep.end(success=alarm_at is None)
            print("alarm at query", alarm_at if alarm_at is not None else "never")


if __name__ == "__main__":
    main()
