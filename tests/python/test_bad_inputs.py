"""Bad input gives an error naming the file and the field; in a batch, the other episodes are
still processed and the failures are listed."""

import json
import re
import zlib

import numpy as np
import pytest

from conftest import run, write_episode


def good(path, q=4, b=8, h=4, k=2, a=3, **kw):
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(q, b, h, a)).astype(np.float32)
    executed = rng.normal(size=(q, h, a)).astype(np.float32)
    return write_episode(path, actions, k, executed=executed, **kw)


def edit_json(ep, **changes):
    meta = json.loads((ep / "episode.json").read_text())
    for key, value in changes.items():
        if value is ...:
            meta.pop(key)
        else:
            meta[key] = value
    (ep / "episode.json").write_text(json.dumps(meta))


def corrupt_actions_nan(ep):
    a = np.load(ep / "actions.npy")
    a[2, 5, 1, 0] = np.nan
    np.save(ep / "actions.npy", a)


def corrupt_executed_inf(ep):
    e = np.load(ep / "executed.npy")
    e[1, 3, 2] = np.inf
    np.save(ep / "executed.npy", e)


def truncate(ep):
    data = (ep / "actions.npy").read_bytes()
    (ep / "actions.npy").write_bytes(data[: len(data) - 40])


CASES = {
    "actions float64": (lambda ep: np.save(ep / "actions.npy", np.zeros((4, 8, 4, 3))), ["actions.npy", "dtype", "<f8"]),
    "actions wrong |A|": (lambda ep: np.save(ep / "actions.npy", np.zeros((4, 8, 4, 2), np.float32)),
                          ["actions.npy", "shape", "action_dim = 3"]),
    "actions 3 axes": (lambda ep: np.save(ep / "actions.npy", np.zeros((4, 8, 12), np.float32)), ["actions.npy", "shape", "axes"]),
    "actions NaN": (corrupt_actions_nan, ["actions.npy", "NaN", "query 2, sample 5, step 1, dim 0"]),
    "actions empty file": (lambda ep: (ep / "actions.npy").write_bytes(b""), ["actions.npy", "empty"]),
    "actions truncated": (truncate, ["actions.npy", "truncated"]),
    "actions not npy": (lambda ep: (ep / "actions.npy").write_text("hello"), ["actions.npy", "npy"]),
    "actions missing": (lambda ep: (ep / "actions.npy").unlink(), ["actions.npy", "missing"]),
    "no queries": (lambda ep: np.save(ep / "actions.npy", np.zeros((0, 8, 4, 3), np.float32)), ["actions.npy", "Q = 0"]),
    "executed Inf": (corrupt_executed_inf, ["executed.npy", "inf", "query 1, step 3, dim 2"]),
    "executed wrong Q": (lambda ep: np.save(ep / "executed.npy", np.zeros((3, 4, 3), np.float32)), ["executed.npy", "shape"]),
    "k >= h": (lambda ep: edit_json(ep, k=4), ["episode.json", "`k`", "smaller than h"]),
    "k = 0": (lambda ep: edit_json(ep, k=0), ["episode.json", "`k`"]),
    "h as string": (lambda ep: edit_json(ep, h="4"), ["episode.json", "`h`", "integer"]),
    "missing action_dim": (lambda ep: edit_json(ep, action_dim=...), ["episode.json", "`action_dim`", "missing"]),
    "negative rate": (lambda ep: edit_json(ep, rate_hz=-5), ["episode.json", "`rate_hz`"]),
    "success as string": (lambda ep: edit_json(ep, success="yes"), ["episode.json", "`success`"]),
    "unknown format": (lambda ep: edit_json(ep, format="sentinel.episode.v2"), ["episode.json", "`format`", "sentinel.episode.v2"]),
    "malformed JSON": (lambda ep: (ep / "episode.json").write_text('{"format": "sentinel.episode.v1", "h": 4,'),
                       ["episode.json", "malformed JSON"]),
    "JSON not an object": (lambda ep: (ep / "episode.json").write_text("[1, 2]"), ["episode.json", "object"]),
    "episode.json missing": (lambda ep: (ep / "episode.json").unlink(), ["episode.json", "missing"]),
    "scalars named, file missing": (lambda ep: edit_json(ep, scalars=["loss"]), ["scalars.npy", "missing"]),
    "scalars wrong columns": (lambda ep: (edit_json(ep, scalars=["loss"]),
                                          np.save(ep / "scalars.npy", np.zeros((4, 2), np.float32))),
                              ["scalars.npy", "shape", "names 1"]),
    "frames without steps": (lambda ep: np.save(ep / "frames.npy", np.zeros((2, 4, 4, 3), np.uint8)),
                             ["frame_steps.npy", "missing"]),
    "frames as float": (lambda ep: (np.save(ep / "frames.npy", np.zeros((2, 4, 4, 3), np.float32)),
                                    np.save(ep / "frame_steps.npy", np.array([0, 2]))),
                        ["frames.npy", "dtype", "uint8"]),
    "frames not RGB": (lambda ep: (np.save(ep / "frames.npy", np.zeros((2, 4, 4), np.uint8)),
                                   np.save(ep / "frame_steps.npy", np.array([0, 2]))),
                       ["frames.npy", "shape"]),
    "frame steps int32": (lambda ep: (np.save(ep / "frames.npy", np.zeros((2, 4, 4, 3), np.uint8)),
                                      np.save(ep / "frame_steps.npy", np.array([0, 2], np.int32))),
                          ["frame_steps.npy", "dtype", "int64"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_episode_names_file_and_field(tmp_path, case):
    corrupt, needles = CASES[case]
    ep = good(tmp_path / "ep")
    corrupt(ep)
    res = run("score", ep, check=False)
    assert res.returncode != 0, f"{case}: accepted\n{res.stdout}"
    for needle in needles:
        assert needle in res.stderr, f"{case}: {needle!r} not in error:\n{res.stderr}"
    assert "panicked" not in res.stderr


def test_bad_mask_and_samples_are_reported(tmp_path):
    ep = good(tmp_path / "ep")
    res = run("score", ep, "--mask", "0,3", check=False)
    assert res.returncode != 0 and "mask" in res.stderr and "out of range" in res.stderr
    res = run("score", ep, "--samples", "9", check=False)
    assert res.returncode != 0 and "stores 8 samples" in res.stderr
    res = run("score", ep, "--task", "pusht", check=False)
    assert res.returncode != 0 and "pusht" in res.stderr
    res = run("score", ep, "--mmd-gamma", "mean", check=False)
    assert res.returncode != 0 and "mmd_gamma" in res.stderr


def test_bad_task_file_names_the_key(tmp_path):
    ep = good(tmp_path / "ep")
    cfg = tmp_path / "task.toml"
    cfg.write_text('name = "t"\nh = 4\nk = 2\naction_dim = 3\nrate_hz = 10.0\nbatch = 8\nbatchsize = 3\n')
    res = run("score", ep, "--config", cfg, check=False)
    assert res.returncode != 0 and "batchsize" in res.stderr and "task.toml" in res.stderr
    cfg.write_text('name = "t"\nh = 4\nk = 2\naction_dim = 3\nrate_hz = 10.0\nbatch = 8\n[stac]\nalarm = ["mmd"]\n')
    res = run("score", ep, "--config", cfg, check=False)
    assert res.returncode != 0 and "stac.alarm" in res.stderr
    cfg.write_text('name = "t"\nh = 4\nk = 2\naction_dim = 3\nrate_hz = 10.0\nbatch = 8\n[stac]\nmask = [1, 2]\n')
    assert json.loads(run("score", ep, "--config", cfg, "--json").stdout)["queries"] == 4


def test_batch_keeps_going_and_lists_failures(tmp_path):
    root = tmp_path / "eps"
    for i in range(3):
        good(root / f"good-{i}")
    bad1 = good(root / "bad-k")
    edit_json(bad1, k=9)
    bad2 = good(root / "nested" / "bad-nan")
    corrupt_actions_nan(bad2)
    (root / "partial.partial-123").mkdir()  # an episode being written: skipped
    out = tmp_path / "cal.toml"
    # delta 0.5: 3 episodes are enough for the conformal rank (2).
    res = run("calibrate", root, tmp_path / "nope", "--delta", "0.5", "--out", out, check=False)
    assert res.returncode == 0, res.stderr
    assert "on 3 successful" in res.stdout
    assert "3 input(s) could not be processed" in res.stderr
    for needle in ["bad-k", "`k`", "bad-nan", "actions.npy", "nope", "does not exist"]:
        assert needle in res.stderr, needle
    assert "partial" not in res.stderr
    # --strict turns any failure into a non-zero exit; nothing processable is always one.
    assert run("calibrate", root, "--delta", "0.5", "--out", out, "--strict", check=False).returncode != 0
    res = run("calibrate", bad1, bad2, "--out", tmp_path / "x.toml", check=False)
    assert res.returncode != 0 and "no successful episode" in res.stderr
    # evaluate lists failures in its JSON too.
    js = tmp_path / "eval.json"
    assert run("evaluate", "--calibration", out, root, "--json", js).returncode == 0
    ev = json.loads(js.read_text())
    assert ev["episodes"] == 3 and len(ev["failed"]) == 2
    assert any("bad-nan" in f["path"] and "actions.npy" in f["error"] for f in ev["failed"])


def seal(body):
    """A calibration file's text: `body` and its `[end]` table (docs/offline-tools.md)."""
    body = body if body.endswith("\n") else body + "\n"
    body += "\n"
    return body + f'[end]\ncrc32 = "{zlib.crc32(body.encode()):08x}"\n'


def test_bad_calibration_file_names_the_key(tmp_path):
    ep = good(tmp_path / "ep")
    out = tmp_path / "cal.toml"
    run("calibrate", ep, "--delta", "0.5", "--out", out)  # 1 episode: conformal rank 1 at delta 0.5
    text = out.read_text()
    assert text.startswith('format = "sentinel.calibration.v2"') and "\n[end]\ncrc32 = " in text
    body = text[: text.index("[end]\n")].rstrip("\n")
    assert seal(body) == text, "the seal is zlib.crc32 of everything before [end]"
    assert run("evaluate", "--calibration", out, ep).returncode == 0
    # Values: refused with the key named (sealed, so the checksum passes).
    for edit, needle in [
        (("delta = 0.5", "delta = 5.0"), "`delta`"),
        (("[thresholds]", "[thresholds]\nstac_mdd = 1.0"), "stac_mdd"),
        (("stac_mmd = ", "stac_mmd = -"), "negative"),
    ]:
        out.write_text(seal(body.replace(*edit)))
        res = run("evaluate", "--calibration", out, ep, check=False)
        assert res.returncode != 0 and needle in res.stderr and "cal.toml" in res.stderr, (needle, res.stderr)
    out.write_text(seal(re.sub(r"stac_mmd = .*", "stac_mmd = inf", body)))
    res = run("evaluate", "--calibration", out, ep, check=False)
    assert res.returncode != 0 and "not finite" in res.stderr, res.stderr
    out.write_text(seal(re.sub(r"\nstac_mmd = .*", "", body)))
    res = run("evaluate", "--calibration", out, ep, check=False)
    assert res.returncode != 0 and "`thresholds.stac_mmd`: missing" in res.stderr, res.stderr
    # Edited without re-sealing, cut at every line boundary, or of the old format: refused.
    out.write_text(text.replace("delta = 0.5", "delta = 0.25"))
    res = run("evaluate", "--calibration", out, ep, check=False)
    assert res.returncode != 0 and "crc32" in res.stderr and "sentinel calibrate" in res.stderr, res.stderr
    lines = text.splitlines(keepends=True)
    for n in range(len(lines)):
        out.write_text("".join(lines[:n]))
        res = run("evaluate", "--calibration", out, ep, check=False)
        assert res.returncode != 0 and "cal.toml" in res.stderr, (n, res.stderr)
    out.write_text(body.replace("calibration.v2", "calibration.v1") + "\n")
    res = run("evaluate", "--calibration", out, ep, check=False)
    assert res.returncode != 0 and "re-run `sentinel calibrate`" in res.stderr, res.stderr


def test_any_numpy_layout_reads_the_same(tmp_path):
    """Fortran-order and big-endian arrays, and frames, load to the same episode."""
    ep = good(tmp_path / "c")
    want = run("score", ep, "--json").stdout
    actions = np.load(ep / "actions.npy")
    executed = np.load(ep / "executed.npy")
    fortran = good(tmp_path / "f")
    np.save(fortran / "actions.npy", np.asfortranarray(actions))
    np.save(fortran / "executed.npy", np.asfortranarray(executed))
    header = (fortran / "actions.npy").read_bytes()[:128]
    assert b"'fortran_order': True" in header
    big = good(tmp_path / "b")
    np.save(big / "actions.npy", actions.astype(">f4"))
    np.save(big / "executed.npy", executed.astype(">f4"))
    np.save(big / "frames.npy", np.full((3, 8, 6, 3), 7, np.uint8))
    np.save(big / "frame_steps.npy", np.array([0, 2, 4], np.int64))
    for other in (fortran, big):
        got = json.loads(run("score", other, "--json").stdout)
        expected = json.loads(want)
        got.pop("episode"), expected.pop("episode")
        assert got == expected, other
