"""Every STAC distance, gamma rule and bandwidth rule, and the baselines, against NumPy
written from the formulas, through `sentinel score --json` on episodes written with numpy."""

import numpy as np
import pytest

import reference as ref
from conftest import score_json, write_episode

RTOL = 1e-4

# (B, h, k, |A|, mask or None): D = (h - k) * |kept| from 2 to 800.
GEOMETRIES = [
    (32, 2, 1, 2, None),  # D = 2
    (256, 16, 8, 2, None),  # D = 16, PushT
    (32, 16, 4, 14, [1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13]),  # D = 144, Close Box
    (256, 16, 4, 7, [1, 2, 3, 4, 5, 6]),  # D = 72, Push Chair
    (256, 16, 8, 100, None),  # D = 800
    (32, 18, 8, 90, list(range(5, 85))),  # D = 800 with a mask
]
RULES = [("median", "max_eig"), ("inverse_dim", "1.0"), ("max_eig", "max_eig"), ("0.05", "0.7")]


def random_episode(rng, q, b, h, a):
    """Queries whose distributions drift, with per-query scale changes, so the distances are
    clearly nonzero; a mixture of two clusters so the kernels see structure."""
    actions = np.empty((q, b, h, a))
    for i in range(q):
        centres = rng.normal(0, 1.0, size=(2, 1, a)) * 0.5 + 0.3 * i
        which = rng.integers(0, 2, size=b)
        actions[i] = centres[which] + rng.normal(0, 0.5 + 0.2 * i, size=(b, h, a))
    return actions.astype(np.float32)


def close(got, want, what):
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    err = np.abs(got - want) / np.maximum(np.abs(want), 1e-12)
    assert np.all(err <= RTOL), f"{what}: max relative error {err.max():.2e}\n got {got}\nwant {want}"


@pytest.mark.parametrize("geometry", GEOMETRIES, ids=lambda g: f"B{g[0]}-D{(g[1] - g[2]) * len(g[4] or range(g[3]))}")
def test_distances_and_rules_match_numpy(tmp_path, geometry):
    b, h, k, a, mask = geometry
    rng = np.random.default_rng(b * 1000 + a)
    q = 3
    actions = random_episode(rng, q, b, h, a)
    executed = actions[:, 0] + rng.normal(0, 0.1, size=(q, h, a)).astype(np.float32)
    ep = write_episode(tmp_path / "ep", actions, k, executed=executed)
    kept = mask if mask is not None else list(range(a))
    mask_flags = ["--mask", ",".join(map(str, mask))] if mask is not None else []
    for gamma_rule, bw_rule in RULES:
        out = score_json(ep, "--mmd-gamma", gamma_rule, "--kde-bandwidth", bw_rule, *mask_flags)
        assert out["queries"] == q
        want = np.zeros((5, q))
        for i in range(1, q):
            x, y = ref.overlap(actions[i - 1], actions[i], k, kept)
            want[:, i] = ref.stac(x, y, gamma_rule, bw_rule)
        what = f"{geometry} {gamma_rule}/{bw_rule}"
        for row, key in enumerate(["mmd", "kl_forward", "kl_reverse"]):
            assert out["distances"][key][0] == 0 and out["scores"][key][0] == 0
            close(out["distances"][key][1:], want[row, 1:], f"{what} {key}")
            close(out["scores"][key], ref.cumulative(out["distances"][key]), f"{what} cumulative {key}")
        close(out["gamma"][1:], want[3, 1:], f"{what} gamma")
        close(out["bandwidth"][1:], want[4, 1:], f"{what} bandwidth")
        assert out["gamma"][0] == 0 and out["bandwidth"][0] == 0

    base = out["baselines"]
    tm = [0.0] + [ref.temporal_min(executed[i - 1], actions[i], k, kept) for i in range(1, q)]
    close(base["temporal_min"]["values"][1:], tm[1:], "temporal_min")
    assert base["temporal_min"]["values"][0] == 0
    ov = [ref.output_variance(actions[i], kept) for i in range(q)]
    close(base["output_variance"]["values"], ov, "output_variance")
    close(base["output_variance"]["scores"], ref.cumulative(ov), "output_variance cumulative")


def test_subsampling_uses_the_reported_rows(tmp_path):
    rng = np.random.default_rng(5)
    b_stored, b, h, k, a, q = 48, 20, 8, 4, 3, 4
    actions = random_episode(rng, q, b_stored, h, a)
    ep = write_episode(tmp_path / "ep", actions, k)
    out = score_json(ep, "--samples", b, "--seed", "11")
    again = score_json(ep, "--samples", b, "--seed", "11")
    other = score_json(ep, "--samples", b, "--seed", "12")
    assert out == again
    assert other["rows"] != out["rows"]
    assert out["samples"] == b
    kept = list(range(a))
    for i in range(1, q):
        prev_rows, curr_rows = out["rows"]["prev"][i], out["rows"]["curr"][i]
        # Without replacement, independently drawn for prev and curr.
        assert len(set(prev_rows)) == b and len(set(curr_rows)) == b
        assert all(0 <= r < b_stored for r in prev_rows + curr_rows)
        x, y = ref.overlap(actions[i - 1][prev_rows], actions[i][curr_rows], k, kept)
        mmd, fwd, rev, g, bw = ref.stac(x, y, "median", "max_eig")
        close([out["distances"]["mmd"][i], out["distances"]["kl_forward"][i], out["distances"]["kl_reverse"][i]],
              [mmd, fwd, rev], f"sub-sampled query {i}")
    assert any(out["rows"]["prev"][i] != out["rows"]["curr"][i - 1] for i in range(1, q))
    ov = [ref.output_variance(actions[i][out["rows"]["curr"][i]], kept) for i in range(q)]
    close(out["baselines"]["output_variance"]["values"], ov, "sub-sampled output_variance")


def test_scalars_are_cumulated_with_clamping(tmp_path):
    rng = np.random.default_rng(2)
    actions = random_episode(rng, 5, 16, 4, 2)
    scalars = np.array([[0.5, -1.0], [1.5, 2.0], [-0.25, 0.5], [0.0, 1.0], [2.0, -3.0]], dtype=np.float32)
    ep = write_episode(tmp_path / "ep", actions, 2, scalars=scalars, scalar_names=["loss", "recon"])
    out = score_json(ep)
    for j, name in enumerate(["loss", "recon"]):
        got = out["baselines"][f"scalar_{name}"]
        close(got["values"], scalars[:, j], name)
        close(got["scores"], ref.cumulative(scalars[:, j].astype(np.float64)), f"{name} cumulative")
