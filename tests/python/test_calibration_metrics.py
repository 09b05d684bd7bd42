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


def numpy_band(trajectories, delta, floor_fraction=0.1):
    """The band of docs/offline-tools.md in NumPy: fit on even positions, conformal width on odd."""
    fit, cal = trajectories[0::2], trajectories[1::2]
    longest = max(len(t) for t in fit)
    held = np.array([[t[min(q, len(t) - 1)] for q in range(longest)] for t in fit])
    mean, std = held.mean(axis=0), held.std(axis=0)
    scale = np.maximum(std, floor_fraction * std.max())

    def at(arr, q):
        return arr[min(q, len(arr) - 1)]

    excursions = np.sort([max((t[q] - at(mean, q)) / at(scale, q) for q in range(len(t))) for t in cal])
    width = excursions[conformal_rank(len(cal), delta) - 1]
    return mean, scale, width


def test_band_threshold_auroc_and_detection_time_percentiles_match_numpy(tmp_path, episodes):
    from sklearn.metrics import roc_auc_score

    root, cal, test, scores = episodes
    delta = 0.2
    out = tmp_path / "band.toml"
    res = run("calibrate", root / "cal", "--delta", delta, "--threshold", "band", "--out", out)
    assert "band" in res.stdout
    file = tomllib.loads(out.read_text())
    assert file["threshold"] == "band" and sorted(file["bands"]) == sorted(file["thresholds"])
    for det, band in file["bands"].items():
        trajectories = [np.array(terminal(scores[str(p)], det)) for p in sorted(cal)]
        mean, scale, width = numpy_band(trajectories, delta)
        np.testing.assert_allclose(band["mean"], mean, rtol=1e-12, atol=1e-15, err_msg=det)
        np.testing.assert_allclose(band["scale"], scale, rtol=1e-12, atol=1e-15, err_msg=det)
        assert band["width"] == pytest.approx(width, rel=1e-12), det
        assert (band["fit_episodes"], band["calibration_episodes"]) == (12, 12)

    js = tmp_path / "eval.json"
    run("evaluate", "--calibration", out, root / "test", "--json", js)
    ev = json.loads(js.read_text())
    assert ev["threshold"] == "band"
    for det, band in file["bands"].items():
        mean, scale, width = (np.array(band["mean"]), np.array(band["scale"]), band["width"])
        labels, finals, times = [], [], []
        running = {i: [] for i in range(3)}
        longest = max(len(terminal(scores[str(p)], det)) - 1 for p in test) * K / RATE
        for p in test:
            s = np.array(terminal(scores[str(p)], det))
            success = json.loads((p / "episode.json").read_text())["success"]
            limit = mean[np.minimum(np.arange(len(s)), len(mean) - 1)] + width * scale[np.minimum(np.arange(len(s)), len(mean) - 1)]
            alarm = s > limit
            got = ev["per_episode"][[str(e["path"]) for e in ev["per_episode"]].index(str(p))]["first_alarm_s"][det]
            want = int(np.argmax(alarm)) * K / RATE if alarm.any() else None
            assert got == (pytest.approx(want) if want is not None else None), (det, p)
            if alarm.any() and not success:
                times.append(want)
            labels.append(0 if success else 1)
            finals.append(s[-1])
            for i, f in enumerate((0.25, 0.5, 0.75)):
                q = max([q for q in range(len(s)) if q * K / RATE <= f * longest] or [0])
                running[i].append(s[q])
        d = ev["detectors"][det]
        assert d["auroc"] == pytest.approx(roc_auc_score(labels, finals), abs=1e-12), det
        for i in range(3):
            assert d["auroc_running"][i]["auroc"] == pytest.approx(roc_auc_score(labels, running[i]), abs=1e-12)
        if times:
            assert d["detection_time_median_s"] == pytest.approx(np.percentile(times, 50))
            assert d["detection_time_p90_s"] == pytest.approx(np.percentile(times, 90))
        else:
            assert d["detection_time_median_s"] is None
