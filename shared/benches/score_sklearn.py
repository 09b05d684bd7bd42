"""`sentinel score EPISODE --task TASK` computed the authors' way (NumPy + scikit-learn, the
per-query method of stac_sklearn.py), and the two timed against each other as whole processes.

    score_sklearn.py EPISODE --task pusht
        scores the episode in this process: per-query MMD, forward and reverse KL, then the
        terminal cumulative scores (each adds max(d, 0) per query), as `sentinel score` does
    score_sklearn.py EPISODE --task pusht --compare target/release/sentinel [--runs 7]
        runs `sentinel score EPISODE --task TASK` and this script (without --compare) as
        separate processes, taking turns, `--runs` times each, and prints each one's wall time
        (start of the process to its exit: interpreter or binary start-up, imports, loading and
        scoring; min and median) and the ratio of the medians; then checks that the terminal
        cumulative scores of both agree (1e-3 relative, the KDE trees' tolerance is 0)

Settings from config/tasks/TASK.toml (mask, gamma and bandwidth rules); all stored samples are
compared (an episode whose stored B differs from the task's batch is refused, as
`sentinel score --task` refuses it when it stores fewer).
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


def task_settings(task):
    """(h, k, action_dim, batch, kept dims or None, gamma rule, bandwidth rule) of a preset."""
    import tomllib

    with open(os.path.join(ROOT, "config", "tasks", f"{task}.toml"), "rb") as f:
        t = tomllib.load(f)
    stac = t.get("stac", {})
    return (
        t["h"],
        t["k"],
        t["action_dim"],
        t["batch"],
        stac.get("mask"),
        str(stac.get("mmd_gamma", "median")),
        str(stac.get("kde_bandwidth", "max_eig")),
    )


def score(episode, task):
    """Per-query (mmd, kl_forward, kl_reverse) of `episode` under `task`'s settings, query 0
    included (zeros, no previous batch), and the terminal cumulative scores."""
    import numpy as np

    sys.path.insert(0, HERE)
    from stac_sklearn import stac

    h, k, a, batch, kept, gamma_rule, bw_rule = task_settings(task)
    actions = np.load(os.path.join(episode, "actions.npy"))
    q, b, eh, ea = actions.shape
    if (eh, ea) != (h, a) or b != batch:
        sys.exit(f"{episode}: actions [Q, B, h, A] = {actions.shape}, task {task} wants B = {batch}, h = {h}, A = {a}")
    kept = list(range(a)) if kept is None else kept
    rows = [(0.0, 0.0, 0.0)]
    # float32 windows, as stac_sklearn.py gets them in the kernel bench.
    for t in range(1, q):
        x = actions[t - 1][:, k:][:, :, kept].reshape(b, -1)
        y = actions[t][:, : h - k][:, :, kept].reshape(b, -1)
        rows.append(tuple(float(v) for v in stac(x, y, gamma_rule, bw_rule)))
    terminal = [sum(max(r[i], 0.0) for r in rows) for i in range(3)]
    return rows, terminal


def wall(cmd):
    """Seconds from starting `cmd` to its exit (stdout discarded)."""
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def compare(args):
    ours = [args.compare, "score", args.episode, "--task", args.task]
    theirs = [sys.executable, os.path.abspath(__file__), args.episode, "--task", args.task]
    times = {"sentinel score": [], "NumPy + scikit-learn": []}
    wall(ours)  # one untimed run each: the files in the page cache, the binaries loaded once
    wall(theirs)
    for _ in range(args.runs):
        times["sentinel score"].append(wall(ours))
        times["NumPy + scikit-learn"].append(wall(theirs))
    for name, ts in times.items():
        print(f"{name:<22} min {min(ts) * 1e3:8.1f} ms   median {statistics.median(ts) * 1e3:8.1f} ms   ({len(ts)} runs)")
    ratio = statistics.median(times["NumPy + scikit-learn"]) / statistics.median(times["sentinel score"])
    print(f"whole process, medians: sentinel score is {ratio:.0f}x faster")

    got = json.loads(subprocess.run(ours + ["--json"], check=True, capture_output=True, text=True).stdout)
    _, want = score(args.episode, args.task)
    for key, w in zip(["mmd", "kl_forward", "kl_reverse"], want):
        g = got["scores"][key][-1]
        ok = abs(g - w) <= 1e-3 * max(abs(w), 1e-12)
        print(f"terminal {key:<10} sentinel {g:.6f}  sklearn {w:.6f}  {'agree' if ok else 'DIFFER'}")
        if not ok:
            sys.exit(1)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("episode")
    p.add_argument("--task", required=True, choices=["pusht", "close_box", "push_chair"])
    p.add_argument("--compare", metavar="SENTINEL", help="time against this `sentinel` binary")
    p.add_argument("--runs", type=int, default=7)
    args = p.parse_args()
    if args.compare:
        compare(args)
        return
    rows, terminal = score(args.episode, args.task)
    for t, (mmd, kf, kr) in enumerate(rows):
        print(f"{t:4d} {mmd:12.6f} {kf:12.6f} {kr:12.6f}")
    print("terminal", " ".join(f"{v:.6f}" for v in terminal))


if __name__ == "__main__":
    main()
