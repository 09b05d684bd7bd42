"""`sentinel view` (the Python viewer `sentinel.view` on rerun-sdk) against episodes a real
sentineld recorded: the .rrd it writes is read back with rerun-sdk's dataframe API and its
entity paths, row counts and values are checked against the episode (its queries and frames,
the daemon's own verdicts, the calibration file's threshold, vlm.json). The live mode follows a
real daemon's event stream while a client runs an episode: one row per check."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "client-py" / "tests"))

rr = pytest.importorskip("rerun", reason="rerun-sdk, the `view` extra (scripts/python-env.sh installs it)")
import rerun.dataframe as rdf  # noqa: E402

from client_helpers import Daemon, calibration_file, drifting_batches  # noqa: E402
from conftest import sentinel_bin  # noqa: E402

H, K, B = 8, 4, 16
THRESHOLD = 0.7  # the drifting batches cross it mid-episode (the MMD sums to ~1.1 over 10 queries)


def record(daemon: Daemon, task: str, q: int, a: int, frames: bool, executed: bool):
    """Runs one episode of `task` through `daemon` (a drifting batch per query, so the MMD grows
    and crosses THRESHOLD); returns (recorded folder, the daemon's verdicts)."""
    batches = drifting_batches(seed=len(task) * 7 + a, q=q, b=B, h=H, a=a)
    verdicts = []
    rng = np.random.default_rng(a)
    with daemon.connect() as mon, mon.episode(task, h=H, k=K, batch=B, action_dim=a, rate_hz=10.0) as ep:
        for i in range(q):
            if frames:
                for step in range(i * K, (i + 1) * K):
                    ep.frame(rng.integers(0, 256, size=(12, 16, 3), dtype=np.uint8), step=step)
            chunk = batches[i, 0] + 0.01 if executed else None
            verdicts.append(ep.check(batches[i], executed=chunk))
        ep.end(success=False)
    return daemon.recorded(task)[0], verdicts


def view(*args, env_extra=None, check=True):
    env = dict(os.environ, SENTINEL_PYTHON=sys.executable, **(env_extra or {}))
    proc = subprocess.run([sentinel_bin(), "view", *map(str, args)], capture_output=True, text=True, timeout=300,
                          env=env)
    if check:
        assert proc.returncode == 0, f"sentinel view {args} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc


def entities(recording) -> set:
    return {c.entity_path for c in recording.schema().component_columns()}


def column(recording, index: str, entity: str, component: str):
    """The non-null rows of `entity`'s `component` on timeline `index`: (index values, values)."""
    table = recording.view(index=index, contents={entity: [component]}).select().read_all()
    names = [n for n in table.column_names if n.startswith(entity) and n.endswith(component)]
    assert names, f"no column {entity}:{component} in {table.column_names}"
    idx = table.column(index).to_pylist()
    vals = table.column(names[0]).to_pylist()
    rows = [(i, v) for i, v in zip(idx, vals) if v is not None]
    return [r[0] for r in rows], [r[1] for r in rows]


def scalar_series(recording, entity: str):
    qs, vals = column(recording, "query", entity, "Scalars:scalars")
    return np.asarray(qs), np.asarray([v[0] for v in vals])


def test_an_episode_with_frames_reads_back(tmp_path):
    task = "viewframes"
    daemon = Daemon(tmp_path / "d", "view-frames", {task: calibration_file(task, THRESHOLD)})
    try:
        folder, verdicts = record(daemon, task, q=10, a=2, frames=True, executed=True)
    finally:
        daemon.stop()
    # The VLM answers a daemon with a VLM monitor records (docs/episode-format.md, vlm.json).
    vlm = {"format": "sentinel.vlm.v1", "task": task, "status": {},
           "queries": [{"index": 0, "step": 12, "time_s": 1.2, "video_steps": [0, 12], "state": "failure",
                        "counts_as_failure": True,
                        "answers": [{"variant": "video_qa", "text": "the block is stuck", "assessment": "failure"}]}]}
    (folder / "vlm.json").write_text(json.dumps(vlm))
    out = tmp_path / "frames.rrd"
    view(folder, "--rrd", out, "--calibration", daemon.cal)
    recording = rdf.load_recording(out)
    root = f"/{folder.name}"
    frames = np.load(folder / "frames.npy")
    steps = np.load(folder / "frame_steps.npy")
    q = len(verdicts)
    assert frames.shape[0] == q * K and np.array_equal(steps, np.arange(q * K))

    found = entities(recording)
    for e in ["info", "scores/stac_mmd", "thresholds/stac_mmd", "alarms/stac_mmd", "samples", "executed", "camera",
              "vlm", "events"]:
        assert f"{root}/{e}" in found, f"{root}/{e} not in {sorted(found)}"

    # Scores: one row per query, equal to the daemon's own cumulative scores.
    qs, mmd = scalar_series(recording, f"{root}/scores/stac_mmd")
    assert list(qs) == list(range(q))
    np.testing.assert_allclose(mmd, [v.scores["stac_mmd"] for v in verdicts], rtol=1e-4, atol=1e-9)
    _, thr = scalar_series(recording, f"{root}/thresholds/stac_mmd")
    assert np.all(thr == THRESHOLD) and len(thr) == q
    # The alarm marker: one row, at the first query the daemon raised the alarm.
    assert any(v.alarm for v in verdicts), [v.scores["stac_mmd"] for v in verdicts]
    first = next(i for i, v in enumerate(verdicts) if v.alarm)
    aq, aval = scalar_series(recording, f"{root}/alarms/stac_mmd")
    assert list(aq) == [first] and aval[0] > THRESHOLD

    # The B sampled chunks: one LineStrips2D row per query with B strips of h points, the batch sent.
    actions = np.load(folder / "actions.npy")
    sq, strips = column(recording, "query", f"{root}/samples", "LineStrips2D:strips")
    assert sq == list(range(q)) and all(len(s) == B for s in strips)
    np.testing.assert_allclose(np.asarray(strips[3][5]), actions[3, 5], rtol=0, atol=0)
    eq, ex = column(recording, "query", f"{root}/executed", "LineStrips2D:strips")
    assert eq == list(range(q)) and all(len(s) == 1 for s in ex)
    np.testing.assert_allclose(np.asarray(ex[2][0]), np.load(folder / "executed.npy")[2], rtol=0, atol=0)

    # Camera frames: one row per frame on the episode clock (step / rate_hz), pixels as recorded.
    ft, imgs = column(recording, "time", f"{root}/camera", "Image:buffer")
    assert len(ft) == frames.shape[0]
    got = [t.total_seconds() if hasattr(t, "total_seconds") else t / 1e9 for t in ft]
    np.testing.assert_allclose(got, steps / 10.0, atol=1e-6)
    assert bytes(imgs[7][0]) == frames[7].tobytes()  # each cell is a batch of one
    # The VLM answer as text at its query.
    vq, texts = column(recording, "query", f"{root}/vlm", "TextLog:text")
    assert vq == [12 // K] and "the block is stuck" in texts[0][0]


def test_an_episode_without_frames_reads_back(tmp_path):
    task = "viewplain"
    daemon = Daemon(tmp_path / "d", "view-plain")
    try:
        folder, verdicts = record(daemon, task, q=7, a=4, frames=False, executed=False)
    finally:
        daemon.stop()
    assert not (folder / "frames.npy").exists()
    out = tmp_path / "plain.rrd"
    view(folder, "--rrd", out)
    recording = rdf.load_recording(out)
    root = f"/{folder.name}"
    found = entities(recording)
    assert not any(e.startswith(f"{root}/camera") or e.startswith(f"{root}/thresholds") for e in found), found
    assert not any(e.startswith(f"{root}/executed") for e in found), found
    # |A| = 4: one plot per action dim of the B chunks against the env step.
    actions = np.load(folder / "actions.npy")
    for d in range(4):
        sq, strips = column(recording, "query", f"{root}/samples/dim_{d}", "LineStrips2D:strips")
        assert sq == list(range(7)) and all(len(s) == B for s in strips)
        pts = np.asarray(strips[4][2])
        np.testing.assert_allclose(pts[:, 0], 4 * K + np.arange(H))
        np.testing.assert_allclose(pts[:, 1], actions[4, 2, :, d])
    for name in ("stac_mmd", "stac_kl_forward", "stac_kl_reverse"):
        qs, s = scalar_series(recording, f"{root}/scores/{name}")
        assert list(qs) == list(range(7))
        np.testing.assert_allclose(s, [v.scores[name] for v in verdicts], rtol=1e-4, atol=1e-9)


def test_a_bad_episode_and_missing_rerun_are_clear_errors(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "episode.json").write_text("{")
    proc = view(bad, "--rrd", tmp_path / "x.rrd", check=False)
    assert proc.returncode == 1 and "episode.json" in proc.stderr, proc.stderr
    assert not (tmp_path / "x.rrd").exists()
    # Live with no daemon on the prefix: an error naming the service, and no file.
    proc = view("--live", "--prefix", "sentinel-pytest/view-nobody", "--rrd", tmp_path / "x.rrd", "--duration", "1",
                check=False)
    assert proc.returncode == 1 and "sentinel-pytest/view-nobody/events" in proc.stderr, proc.stderr
    assert not (tmp_path / "x.rrd").exists()
    # A rerun that cannot be imported (a package shadowing it first on PYTHONPATH): the viewer
    # says what to install. (The CLI's own check, before it starts the viewer, runs in the wheel
    # smoke test, whose fresh venv has no rerun-sdk.)
    shadow = tmp_path / "shadow" / "rerun"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('rerun is shadowed by this test')\n")
    proc = view(tmp_path, "--rrd", tmp_path / "x.rrd", env_extra={"PYTHONPATH": str(shadow.parent)}, check=False)
    assert proc.returncode == 3, proc.stderr
    assert "pip install 'sentinel-robot-monitor[view]'" in proc.stderr and "shadowed" in proc.stderr, proc.stderr


def test_live_mode_follows_the_event_stream(tmp_path):
    task = "viewlive"
    daemon = Daemon(tmp_path / "d", "view-live", {task: calibration_file(task, THRESHOLD)})
    out = tmp_path / "live.rrd"
    viewer = subprocess.Popen(
        [sys.executable, "-m", "sentinel.view", "--live", "--prefix", daemon.prefix, "--rrd", str(out),
         "--episodes", "1", "--duration", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = viewer.stderr.readline()
        assert "following" in line, line + viewer.stderr.read()
        _, verdicts = record(daemon, task, q=9, a=2, frames=False, executed=False)
        _, err = viewer.communicate(timeout=60)
        assert viewer.returncode == 0, err
        assert "1 episodes ended; 0 events lost" in err, err
    finally:
        if viewer.poll() is None:
            viewer.kill()
            viewer.wait()
        daemon.stop()
    recording = rdf.load_recording(out)
    roots = {e.split("/")[1] for e in entities(recording)}
    eps = [r for r in roots if r.startswith(f"{task}-")]
    assert len(eps) == 1, roots
    root = f"/{eps[0]}"
    qs, s = scalar_series(recording, f"{root}/scores/stac_mmd")
    assert list(qs) == list(range(len(verdicts)))
    np.testing.assert_allclose(s, [v.scores["stac_mmd"] for v in verdicts], rtol=1e-12)
    _, t = scalar_series(recording, f"{root}/thresholds/stac_mmd")
    assert np.all(t == THRESHOLD) and len(t) == len(verdicts)
    assert any(v.alarm for v in verdicts), [v.scores["stac_mmd"] for v in verdicts]
    first = next(i for i, v in enumerate(verdicts) if v.alarm)
    aq, _ = scalar_series(recording, f"{root}/alarms/stac_mmd")
    assert list(aq) == [first]
    cq, _ = scalar_series(recording, f"{root}/compute_us")
    assert len(cq) == len(verdicts)
    _, texts = column(recording, "query", f"{root}/events", "TextLog:text")
    assert any(t[0].startswith("ALARM at query") for t in texts), texts
