"""Sampling cost per Sentinel query of `sentinel.lerobot.MonitoredPolicy`'s draw: B full-horizon
chunks of the test's DiffusionPolicy (tests/lerobot/test_monitored_policy.py: state-only,
down_dims (32, 64), DDIM) in one batched call, then the one copy into a float32 [B, h, |A|]
buffer (what goes into the loaned shared memory), on CPU. No daemon: this is the policy's side
of a query; the daemon's check is in docs/latency.md.

    .venv-lerobot/bin/python tests/lerobot/sampling_cost.py [--reps 30] [--steps 5] [--threads N]

Prints the CPU, torch's thread count, the load average, and per B the percentiles in ms.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from small_policy import make_policy  # noqa: E402


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    args = argparse.ArgumentParser()
    args.add_argument("--reps", type=int, default=30)
    args.add_argument("--steps", type=int, default=5, help="DDIM denoising steps (the test's: 5)")
    args.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args.add_argument("--samples", type=int, nargs="+", default=[8, 16, 32, 64])
    opts = args.parse_args()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    policy = make_policy(steps=opts.steps)
    cfg = policy.config
    h, a = cfg.horizon, cfg.action_feature.shape[0]
    batch = {
        "observation.state": torch.randn(1, cfg.n_obs_steps, cfg.robot_state_feature.shape[0]),
        "observation.environment_state": torch.randn(1, cfg.n_obs_steps, cfg.env_state_feature.shape[0]),
    }
    params = sum(p.numel() for p in policy.parameters())
    print(f"CPU: {cpu_model()} ({os.cpu_count()} logical), torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"policy: DiffusionPolicy {params / 1e6:.2f} M parameters, h={h}, |A|={a}, {opts.steps} DDIM steps, "
          f"{opts.reps} queries per B")
    print(f"{'B':>4} {'p50 ms':>9} {'p90 ms':>9} {'p99 ms':>9} {'ms/sample':>10}")
    with torch.no_grad():
        cond = policy.diffusion._prepare_global_conditioning(batch)
        for b in opts.samples:
            out = np.empty((b, h, a), dtype=np.float32)
            view = torch.from_numpy(out)
            times = []
            for rep in range(opts.reps + 2):
                t0 = time.perf_counter()
                chunks = policy.diffusion.conditional_sample(b, global_cond=cond.expand(b, -1))
                view.copy_(chunks)
                if rep >= 2:  # two warm-up queries
                    times.append((time.perf_counter() - t0) * 1e3)
            p50, p90, p99 = np.percentile(times, [50, 90, 99])
            print(f"{b:>4} {p50:>9.1f} {p90:>9.1f} {p99:>9.1f} {p50 / b:>10.2f}")


if __name__ == "__main__":
    main()
