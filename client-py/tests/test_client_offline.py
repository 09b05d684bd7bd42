"""The offline API (`sentinel.stac`, `sentinel.score_episode`) against the NumPy reference."""

from __future__ import annotations

import numpy as np
import pytest

import sentinel
from client_helpers import close, drifting_batches, reference, write_episode

# (B1, B2, h, k, A, mask)
GEOMETRIES = [
    (32, 32, 4, 2, 2, None),
    (24, 40, 16, 8, 2, None),  # different batch sizes
    (32, 32, 16, 4, 7, [1, 2, 3, 4, 5, 6]),
    (16, 16, 10, 3, 30, list(range(2, 28))),  # D = 182: the GEMM path
]
RULES = [("median", "max_eig"), ("inverse_dim", 1.0), ("max_eig", "max_eig"), (0.05, 0.7)]


@pytest.mark.parametrize("geometry", GEOMETRIES, ids=lambda g: f"B{g[0]}x{g[1]}-h{g[2]}k{g[3]}A{g[4]}")
@pytest.mark.parametrize("rules", RULES, ids=lambda r: f"{r[0]}-{r[1]}")
def test_stac_matches_numpy(geometry, rules):
    b1, b2, h, k, a, mask = geometry
    rng = np.random.default_rng(b1 + b2 + a)
    prev = drifting_batches(int(rng.integers(1 << 30)), 1, b1, h, a)[0]
    curr = drifting_batches(int(rng.integers(1 << 30)), 1, b2, h, a)[0] + 0.3
    kept = mask if mask is not None else list(range(a))
    got = sentinel.stac(prev, curr, k, mmd_gamma=rules[0], kde_bandwidth=rules[1], mask=mask)
    x, y = reference.overlap(prev, curr, k, kept)
    want = reference.stac(x, y, str(rules[0]), str(rules[1]))
    close(list(got), list(want), f"{geometry} {rules}")


def test_stac_converts_other_arrays():
    prev, curr = drifting_batches(1, 2, 16, 8, 3)
    want = sentinel.stac(prev, curr, 4)
    assert sentinel.stac(prev.astype(np.float64), np.asfortranarray(curr), 4) == want
    assert sentinel.stac(prev.tolist(), curr[:, :, ::-1][:, :, ::-1], 4) == want


@pytest.mark.parametrize(
    "prev, curr, k, kwargs, match",
    [
        (np.zeros((4, 8)), np.zeros((4, 8, 2)), 4, {}, r"prev must be a non-empty \[B, h, A\] array, got shape \(4, 8\)"),
        (np.zeros((4, 8, 2)), np.zeros((4, 6, 2)), 4, {}, r"share \(h, A\)"),
        (np.zeros((4, 8, 2)), np.zeros((0, 8, 2)), 4, {}, "non-empty"),
        (np.zeros((4, 8, 2)), np.zeros((4, 8, 2)), 8, {}, "k"),
        (np.zeros((4, 8, 2)), np.zeros((4, 8, 2)), 0, {}, "k"),
        (np.zeros((4, 8, 2)), np.zeros((4, 8, 2)), 4, {"mask": [5]}, "5"),
        (np.zeros((4, 8, 2)), np.zeros((4, 8, 2)), 4, {"mmd_gamma": "mean"}, "mmd_gamma"),
        (np.zeros((4, 8, 2)), np.zeros((4, 8, 2)), 4, {"kde_bandwidth": -1.0}, "kde_bandwidth"),
        (np.zeros((4, 8, 2), complex), np.zeros((4, 8, 2)), 4, {}, "dtype complex128"),
        (np.full((4, 8, 2), np.nan), np.zeros((4, 8, 2)), 4, {}, "previous batch: value NaN at sample 0, step 4, dim 0"),
    ],
    ids=["ndim", "h", "empty", "k=h", "k=0", "mask", "gamma", "bandwidth", "complex", "nan"],
)
def test_stac_bad_input(prev, curr, k, kwargs, match):
    with pytest.raises(sentinel.InvalidInput, match=match):
        sentinel.stac(prev, curr, k, **kwargs)


def test_score_episode_matches_numpy(tmp_path):
    q, b, h, k, a = 5, 24, 8, 4, 3
    actions = drifting_batches(7, q, b, h, a)
    executed = actions[:, 0] + 0.05
    loss = np.linspace(1.0, -1.0, q)[:, None].astype(np.float32)
    ep = write_episode(tmp_path / "ep", actions, k, executed=executed, scalars=loss, scalar_names=["loss"])
    for mask in (None, [0, 2]):
        kept = mask if mask is not None else list(range(a))
        s = sentinel.score_episode(ep, mmd_gamma="median", kde_bandwidth="max_eig", mask=mask)
        assert s.queries == q and s.samples == b and s.task == "offline" and s.success is True
        assert set(s.values) == {"stac_mmd", "stac_kl_forward", "stac_kl_reverse", "temporal_min", "output_variance",
                                 "scalar_loss"}
        want = np.zeros((5, q))
        tmin = np.zeros(q)
        for i in range(1, q):
            x, y = reference.overlap(actions[i - 1], actions[i], k, kept)
            want[:, i] = reference.stac(x, y, "median", "max_eig")
            tmin[i] = reference.temporal_min(executed[i - 1], actions[i], k, kept)
        for row, name in enumerate(["stac_mmd", "stac_kl_forward", "stac_kl_reverse"]):
            assert s.values[name][0] == 0.0
            close(s.values[name][1:], want[row, 1:], name)
            close(s.scores[name], reference.cumulative(want[row]), f"{name} cumulative")
        close(s.gamma[1:], want[3, 1:], "gamma")
        close(s.bandwidth[1:], want[4, 1:], "bandwidth")
        close(s.values["temporal_min"], tmin, "temporal_min")
        var = [reference.output_variance(actions[i], kept) for i in range(q)]
        close(s.values["output_variance"], var, "output_variance")
        np.testing.assert_array_equal(s.values["scalar_loss"], loss[:, 0].astype(np.float64))
        close(s.scores["scalar_loss"], reference.cumulative(loss[:, 0]), "scalar cumulative")
        assert isinstance(s.values["stac_mmd"], np.ndarray) and s.values["stac_mmd"].dtype == np.float64


def test_score_episode_subsamples_reproducibly(tmp_path):
    actions = drifting_batches(8, 4, 32, 8, 2)
    ep = write_episode(tmp_path / "ep", actions, 4)
    a = sentinel.score_episode(ep, samples=16, seed=3)
    b = sentinel.score_episode(ep, samples=16, seed=3)
    c = sentinel.score_episode(ep, samples=16, seed=4)
    assert a.samples == 16
    np.testing.assert_array_equal(a.values["stac_mmd"], b.values["stac_mmd"])
    assert not np.array_equal(a.values["stac_mmd"], c.values["stac_mmd"])


def test_score_episode_bad_input_names_the_file(tmp_path):
    with pytest.raises(sentinel.InvalidInput, match=r"missing: no such folder; an episode is a folder holding episode\.json"):
        sentinel.score_episode(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(sentinel.InvalidInput, match=r"empty/episode\.json"):
        sentinel.score_episode(tmp_path / "empty")
    ep = write_episode(tmp_path / "ep", drifting_batches(8, 3, 8, 8, 2), 4)
    (ep / "episode.json").write_text('{"format": "sentinel.episode.v1", "task": "t", "h": 8, "k": 8, '
                                     '"action_dim": 2, "rate_hz": 10.0}')
    with pytest.raises(sentinel.InvalidInput, match="episode.json: field `k`"):
        sentinel.score_episode(ep)
    ep2 = write_episode(tmp_path / "ep2", drifting_batches(8, 3, 8, 8, 2), 4)
    with pytest.raises(sentinel.InvalidInput, match="more samples|fewer than"):
        sentinel.score_episode(ep2, samples=100)
    with pytest.raises(sentinel.InvalidInput, match="samples must be a positive integer"):
        sentinel.score_episode(ep2, samples=0)
