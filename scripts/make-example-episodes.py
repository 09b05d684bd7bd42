#!/usr/bin/env python3
"""Writes synthetic recorded episodes (format sentinel.episode.v1) for the offline tools' demo.

The synthetic policy samples B action chunks per query from a mixture of smooth modes
(trajectories continuing one plan each), so consecutive queries agree where their chunks
overlap. Successful episodes keep their modes. Failed episodes start, at a random onset,
to jump between plans: each query shifts the modes by a random offset that grows with time
and reshuffles the mode weights, the temporal inconsistency STAC detects.

    scripts/make-example-episodes.py --out examples-out/calibration --successes 50 --failures 0
    scripts/make-example-episodes.py --out examples-out/test --successes 30 --failures 30 --seed 2

Needs numpy only. Each episode directory holds episode.json, actions.npy [Q, B, h, A],
executed.npy [Q, h, A] and scalars.npy [Q, 1] (a synthetic "ddpm_loss").
"""

import argparse
import json
import math
import os
import shutil

import numpy as np

# The paper's presets (config/tasks/*.toml), with a time budget per episode.
TASKS = {
    "pusht": dict(h=16, k=8, action_dim=2, rate_hz=10.0, batch=256, time_limit_s=30.0, grippers=[]),
    "close_box": dict(h=16, k=4, action_dim=14, rate_hz=5.0, batch=32, time_limit_s=40.0, grippers=[0, 7]),
    "push_chair": dict(h=16, k=4, action_dim=7, rate_hz=3.0, batch=256, time_limit_s=60.0, grippers=[0]),
}
DESCRIPTIONS = {
    "pusht": "Push the grey T-shaped block so that it covers the green T-shaped target.",
    "close_box": "Close the lid of the box with both arms.",
    "push_chair": "Push the chair under the table.",
}


class Policy:
    """A mixture of smooth per-dim trajectories; `jump` shifts them (a failure's inconsistency)."""

    def __init__(self, rng, task, modes):
        a = task["action_dim"]
        self.task = task
        self.rng = rng
        self.modes = modes
        self.centre = rng.normal(0.0, 0.6, size=(modes, a))
        self.amp = rng.uniform(0.3, 0.8, size=(modes, a))
        self.freq = rng.uniform(0.15, 0.4, size=(modes, a))  # rad per env step
        self.phase = rng.uniform(0, 2 * math.pi, size=(modes, a))
        self.weights = rng.dirichlet(np.full(modes, 4.0))
        self.noise = rng.uniform(0.03, 0.06)
        self.offset = np.zeros((modes, a))

    def mean(self, m, steps):
        t = steps[:, None].astype(np.float64)
        return self.centre[m] + self.offset[m] + self.amp[m] * np.sin(self.freq[m] * t + self.phase[m])

    def sample(self, step, n):
        """n chunks of h actions starting at env step `step`."""
        h, a = self.task["h"], self.task["action_dim"]
        steps = np.arange(step, step + h)
        which = self.rng.choice(self.modes, size=n, p=self.weights)
        means = np.stack([self.mean(m, steps) for m in range(self.modes)])  # [M, h, A]
        # Smooth noise: a small random walk along the chunk plus white noise.
        walk = np.cumsum(self.rng.normal(0, self.noise / 2, size=(n, h, a)), axis=1)
        chunks = means[which] + walk + self.rng.normal(0, self.noise, size=(n, h, a))
        for g in self.task["grippers"]:
            chunks[:, :, g] = (chunks[:, :, g] > 0).astype(np.float64)  # binary gripper command
        return chunks.astype(np.float32)

    def jump(self, scale):
        self.offset += self.rng.normal(0.0, scale, size=self.offset.shape)
        if self.rng.random() < 0.3:
            self.weights = self.rng.dirichlet(np.full(self.modes, 2.0))


def episode(rng, task_name, success, samples):
    task = TASKS[task_name]
    k, rate = task["k"], task["rate_hz"]
    seconds_per_query = k / rate
    max_queries = int(task["time_limit_s"] / seconds_per_query)
    policy = Policy(rng, task, modes=int(rng.integers(2, 4)))
    if success:
        queries = int(rng.integers(max_queries // 2, max_queries + 1))
        onset, severity, kind = None, 0.0, None
    else:
        queries = max_queries  # failures run into the time limit
        onset = int(rng.integers(max_queries // 4, max_queries // 2))
        # Most failures are erratic (the policy hops between plans); some are consistent but
        # make no progress, which only a task-progress monitor (the VLM) could catch.
        kind = "erratic" if rng.random() < 0.8 else "stalled"
        severity = float(rng.lognormal(math.log(0.03), 0.9)) if kind == "erratic" else 0.0
    actions, executed, loss = [], [], []
    for q in range(queries):
        if severity > 0 and q >= onset:
            policy.jump(severity * (1 + (q - onset) / 8))
        step = q * k
        actions.append(policy.sample(step, samples))
        executed.append(policy.sample(step, 1)[0])  # a separate sample, not one of the B
        drift = 0.0 if onset is None or q < onset else 0.5 * severity
        loss.append(abs(rng.normal(0.05 + drift, 0.02)))
    meta = {
        "format": "sentinel.episode.v1",
        "task": task_name,
        "h": task["h"],
        "k": k,
        "action_dim": task["action_dim"],
        "rate_hz": rate,
        "success": bool(success),
        "description": DESCRIPTIONS[task_name],
        "time_limit_s": task["time_limit_s"],
        "scalars": ["ddpm_loss"],
        "aborted": False,
        "generator": {"script": "make-example-episodes.py", "failure_onset_query": onset, "failure_kind": kind},
    }
    return meta, np.stack(actions), np.stack(executed), np.asarray(loss, dtype=np.float32)[:, None]


def write(dir_path, meta, actions, executed, scalars):
    """Writes into a sibling temporary directory, then renames (like Episode::save_atomic)."""
    partial = f"{dir_path}.partial-{os.getpid()}"
    os.makedirs(partial)
    np.save(os.path.join(partial, "actions.npy"), actions)
    np.save(os.path.join(partial, "executed.npy"), executed)
    np.save(os.path.join(partial, "scalars.npy"), scalars)
    with open(os.path.join(partial, "episode.json"), "w") as f:
        json.dump(meta, f, indent=2)
    os.rename(partial, dir_path)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="folder to write the episodes into (replaced)")
    p.add_argument("--task", default="pusht", choices=sorted(TASKS))
    p.add_argument("--successes", type=int, default=50)
    p.add_argument("--failures", type=int, default=0)
    p.add_argument("--samples", type=int, default=None, help="samples per query (default: the task's B)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    samples = args.samples or TASKS[args.task]["batch"]
    if os.path.isdir(args.out):
        shutil.rmtree(args.out)
    os.makedirs(args.out)
    rng = np.random.default_rng(args.seed)
    labels = [True] * args.successes + [False] * args.failures
    for i, success in enumerate(labels):
        name = f"{'success' if success else 'failure'}-{i:03d}"
        write(os.path.join(args.out, name), *episode(rng, args.task, success, samples))
    print(f"wrote {args.successes} successful and {args.failures} failed {args.task} episodes to {args.out}")


if __name__ == "__main__":
    main()
