"""`sentinel calibrate` and `sentinel evaluate` against NumPy: thresholds from the terminal
scores (np.quantile linear for the reference rule, the conformal rank by exact rational
arithmetic), and TP/FP/TN/FN, rates and detection times recomputed from per-query scores."""

import json
import math
import tomllib
import zlib
from fractions import Fraction

import numpy as np
import pytest

from conftest import run, score_json, write_episode

H, K, A, B, RATE = 6, 2, 2, 24, 5.0
DETECTORS = {"stac_mmd": "mmd", "stac_kl_forward": "kl_forward", "stac_kl_reverse": "kl_reverse"}


def make_episode(rng, path, success, queries):
    """Successes: a stationary policy. Failures: modes that start to jump at a random query."""
    centres = rng.normal(0, 1, size=(2, A))
    onset = int(rng.integers(1, queries)) if not success else queries
    actions = np.empty((queries, B, H, A))
    executed = np.empty((queries, H, A))
    for q in range(queries):
        if q >= onset:
            centres = centres + rng.normal(0, rng.uniform(0.1, 0.6), size=centres.shape)
        which = rng.integers(0, 2, size=B + 1)
        chunks = centres[which][:, None, :] + rng.normal(0, 0.3, size=(B + 1, H, A))
        actions[q], executed[q] = chunks[:B], chunks[B]
    return write_episode(path, actions, K, rate_hz=RATE, success=success, executed=executed)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    root = tmp_path_factory.mktemp("episodes")
    rng = np.random.default_rng(123)
    cal = [make_episode(rng, root / "cal" / f"s{i:02d}", True, int(rng.integers(4, 9))) for i in range(24)]
    # A failed episode in the calibration folder must be ignored by calibrate.
    make_episode(rng, root / "cal" / "f00", False, 6)
    test = [make_episode(rng, root / "test" / f"s{i:02d}", True, int(rng.integers(4, 9))) for i in range(12)]
    test += [make_episode(rng, root / "test" / f"f{i:02d}", False, int(rng.integers(4, 9))) for i in range(12)]
    scores = {str(p): score_json(p) for p in cal + test}
    return root, cal, test, scores


def terminal(score, det):
    out = score["scores"][DETECTORS[det]] if det in DETECTORS else score["baselines"][det]["scores"]
    return out


def conformal_rank(m, delta):
    return math.ceil((m + 1) * (1 - Fraction(str(delta))))


@pytest.mark.parametrize("rule,delta", [("conformal", 0.05), ("conformal", 0.2), ("reference", 0.05), ("reference", 0.15)])
def test_thresholds_and_metrics_match_numpy(tmp_path, episodes, rule, delta):
    root, cal, test, scores = episodes
    out = tmp_path / "cal.toml"
    res = run("calibrate", root / "cal", "--delta", delta, "--quantile", rule, "--out", out)
    file = tomllib.loads(out.read_text())
    assert file["format"] == "sentinel.calibration.v2" and file["end"]["crc32"]
    assert file["episodes"] == len(cal) and file["quantile"] == rule and file["delta"] == delta
    assert f"{len(cal)} successful" in res.stdout
    dets = ["stac_mmd", "stac_kl_forward", "stac_kl_reverse", "temporal_min", "output_variance"]
    assert sorted(file["thresholds"]) == sorted(dets)
    thresholds = {}
    for det in dets:
        term = np.array([terminal(scores[str(p)], det)[-1] for p in cal])
        if rule == "reference":
            want = np.quantile(term, 1 - delta)
        else:
            rank = conformal_rank(len(term), delta)
            want = np.sort(term)[rank - 1] if rank <= len(term) else math.inf
        assert file["thresholds"][det] == pytest.approx(want, rel=1e-12), det
        thresholds[det] = file["thresholds"][det]

    js = tmp_path / "eval.json"
    run("evaluate", "--calibration", out, root / "test", "--json", js)
    ev = json.loads(js.read_text())
    assert ev["episodes"] == len(test)
    for det in dets:
        thr = thresholds[det]
        tp = fp = tn = fn = 0
        times = []
        for p in test:
            s = np.array(terminal(scores[str(p)], det))
            alarm = s > thr if rule == "conformal" else s >= thr
            success = json.loads((p / "episode.json").read_text())["success"]
            if alarm.any():
                first = int(np.argmax(alarm))
                if success:
                    fp += 1
                else:
                    tp += 1
                    times.append(first * K / RATE)
            elif success:
                tn += 1
            else:
                fn += 1
        got = ev["detectors"][det]
        assert (got["tp"], got["fp"], got["tn"], got["fn"]) == (tp, fp, tn, fn), det
        tpr, tnr = tp / (tp + fn), tn / (tn + fp)
        assert got["tpr"] == pytest.approx(tpr) and got["tnr"] == pytest.approx(tnr)
        assert got["accuracy"] == pytest.approx((tp + tn) / len(test))
        assert got["balanced_accuracy"] == pytest.approx((tpr + tnr) / 2)
        if times:
            assert got["detection_time_s"] == pytest.approx(np.mean(times))
        else:
            assert got["detection_time_s"] is None


def test_too_few_episodes_write_no_calibration(tmp_path, episodes):
    root, cal, _, _ = episodes
    out = tmp_path / "cal.toml"
    # 10 episodes at delta = 0.05: rank ceil(11 * 0.95) = 11 > 10, the threshold would be +inf
    # (a calibration that can never alarm): nothing is written, the exit is an error.
    res = run("calibrate", *cal[:10], "--delta", "0.05", "--out", out, check=False)
    assert res.returncode != 0
    assert "+inf" in res.stderr and "too few" in res.stderr and "nothing written" in res.stderr, res.stderr
    assert "stac_mmd" in res.stdout  # the table is still shown
    assert not out.exists() and list(tmp_path.iterdir()) == []
    # An infinite threshold written by hand (and sealed) is refused by evaluate too.
    good = tmp_path / "good.toml"
    run("calibrate", root / "cal", "--out", good)
    text = good.read_text()
    body = text[: text.index("[end]\n")]
    body = "\n".join("stac_mmd = inf" if l.startswith("stac_mmd = ") else l for l in body.split("\n"))
    good.write_text(body + f'[end]\ncrc32 = "{zlib.crc32(body.encode()):08x}"\n')
    res = run("evaluate", "--calibration", good, root / "test", check=False)
    assert res.returncode != 0 and "thresholds.stac_mmd" in res.stderr and "not finite" in res.stderr, res.stderr


def test_empty_classes_give_null_rates(tmp_path, episodes):
    root, cal, _, _ = episodes
    out = tmp_path / "cal.toml"
    run("calibrate", root / "cal", "--out", out)
    js = tmp_path / "eval.json"
    run("evaluate", "--calibration", out, *cal[:5], "--json", js)  # successes only
    mmd = json.loads(js.read_text())["detectors"]["stac_mmd"]
    assert mmd["tpr"] is None and mmd["balanced_accuracy"] is None and mmd["detection_time_s"] is None
    assert mmd["tnr"] is not None and mmd["tp"] + mmd["fn"] == 0


def test_plots_are_written(tmp_path, episodes):
    root, _, _, _ = episodes
    out = tmp_path / "cal.toml"
    run("calibrate", root / "cal", "--out", out)
    run("evaluate", "--calibration", out, root / "test", "--plots", tmp_path / "svg")
    svg = (tmp_path / "svg" / "stac_mmd.svg").read_text()
    assert svg.startswith("<svg") and "polyline" in svg
    run("evaluate", "--calibration", out, root / "test", "--plots", tmp_path / "png", "--plot-format", "png")
    assert (tmp_path / "png" / "stac_kl_reverse.png").read_bytes()[:4] == b"\x89PNG"
