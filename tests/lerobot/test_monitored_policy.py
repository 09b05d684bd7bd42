"""`sentinel.lerobot.MonitoredPolicy` with a real LeRobot DiffusionPolicy against a real sentineld.

The policy is built from its config on CPU (state-only inputs, random weights, nothing
downloaded, small U-Net, few DDIM steps). Runs in `.venv-lerobot` (scripts/test-lerobot.sh):
the main venv has no torch. Each test starts its own daemon with a unique service prefix
(client-py/tests/client_helpers.py) and compares the daemon's STAC values with the NumPy
reference (tests/python/reference.py) computed on `last_samples`.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "client-py" / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from client_helpers import Daemon, calibration_file, close, reference  # noqa: E402

import sentinel  # noqa: E402
from sentinel.lerobot import AlarmRaised, MonitoredPolicy  # noqa: E402

torch = pytest.importorskip("torch")
from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel, DiffusionPolicy  # noqa: E402
from small_policy import A, H, K, N_OBS, STEPS, make_policy, observation  # noqa: E402

B = 16


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path, "lerobot")
    yield d
    d.stop()


class Spy:
    """Counts the sampler's calls and the U-Net's forwards (with their batch sizes), and watches
    every check: the batch sent is the loaned array itself and `last_samples` is a view of it."""

    def __init__(self, monkeypatch, policy: DiffusionPolicy, mp: MonitoredPolicy) -> None:
        self.samples_calls, self.unet_batches, self.checks = 0, [], []
        spy = self
        original_sample = DiffusionModel.conditional_sample

        def conditional_sample(model, batch_size, *args, **kwargs):
            spy.samples_calls += 1
            return original_sample(model, batch_size, *args, **kwargs)

        monkeypatch.setattr(DiffusionModel, "conditional_sample", conditional_sample)
        policy.diffusion.unet.register_forward_hook(lambda mod, args, out: spy.unet_batches.append(args[0].shape[0]))

        original_loan, original_check = sentinel.Episode.loan, sentinel.Episode.check
        loans = []

        def loan(ep, *args, **kwargs):
            buf = original_loan(ep, *args, **kwargs)
            loans.append(buf)
            return buf

        def check(ep, batch, *args, **kwargs):
            # Before the check invalidates the loaned view: it is the batch, and last_samples
            # is the same memory (the view handed out, not a copy).
            assert batch is loans[-1], "the check sends the loaned array (no copy)"
            ls = mp.last_samples
            assert ls is not None and np.shares_memory(ls, batch), "last_samples is a view of the loan"
            assert ls.ctypes.data == batch.ctypes.data and ls.shape == batch.shape == (mp.samples, mp.h, mp.action_dim)
            v = original_check(ep, batch, *args, **kwargs)
            spy.checks.append((v, mp.last_samples.copy()))
            return v

        monkeypatch.setattr(sentinel.Episode, "loan", loan)
        monkeypatch.setattr(sentinel.Episode, "check", check)


def expected(batches: list, k: int) -> dict:
    """Per-query STAC values and temporal min from the NumPy reference (median gamma, max-eig
    bandwidth: the daemon's defaults for a task without a preset), sample 0 as the executed chunk."""
    mask = list(range(batches[0].shape[2]))
    out = {n: [0.0] for n in ("stac_mmd", "stac_kl_forward", "stac_kl_reverse", "temporal_min")}
    for i in range(1, len(batches)):
        x, y = reference.overlap(batches[i - 1], batches[i], k, mask)
        mmd, fwd, rev, _, _ = reference.stac(x, y, "median", "max_eig")
        out["stac_mmd"].append(mmd)
        out["stac_kl_forward"].append(fwd)
        out["stac_kl_reverse"].append(rev)
        out["temporal_min"].append(reference.temporal_min(batches[i - 1][0], batches[i], k, mask))
    return {n: np.array(v) for n, v in out.items()}


def test_one_batched_draw_and_one_check_per_new_chunk_with_stac_equal_to_numpy(daemon, monkeypatch):
    policy = make_policy()
    steps = 3 * K + 2  # four chunks: drawn at steps 0, 8, 16, 24
    with daemon.connect() as mon:
        mp = MonitoredPolicy(policy, mon, task="lerobot-test", samples=B, description="push the T")
        assert (mp.h, mp.k, mp.action_dim, mp.first_executed) == (H, K, A, N_OBS - 1)
        spy = Spy(monkeypatch, policy, mp)
        rng = np.random.default_rng(0)
        mp.reset()
        assert mp.last_verdict is None and mp.last_samples is None
        actions, indices = [], []
        for step in range(steps):
            with torch.inference_mode():  # as LeRobot's eval loop calls it
                action = mp.select_action(observation(rng))
            assert action.shape == (1, A) and action.dtype == torch.float32
            actions.append(action[0].numpy().copy())
            indices.append(mp.last_verdict.query_index)
        mp.end(success=True)
    chunks = (steps + K - 1) // K
    assert spy.samples_calls == chunks, "one batched sampler call per new chunk"
    assert spy.unet_batches == [B] * (chunks * STEPS), "each denoising step is one forward of all B samples"
    assert len(spy.checks) == chunks == mp.checks
    assert indices == [s // K for s in range(steps)], "a check only when a new chunk is drawn"
    batches = [s for _, s in spy.checks]
    for c, batch in enumerate(batches):
        executed = np.array(actions[c * K:(c + 1) * K])
        want = batch[0, N_OBS - 1:N_OBS - 1 + len(executed)]
        np.testing.assert_array_equal(executed, want, err_msg=f"chunk {c}: the actions are sample 0's executed slice")
        assert np.std(batch, axis=0).mean() > 1e-3, "the B samples differ: independent noise"
    want = expected(batches, K)
    for name, values in want.items():
        got = np.array([v.values[name] for v, _ in spy.checks])
        assert got[0] == 0.0
        close(got[1:], values[1:], name)
        close([v.scores[name] for v, _ in spy.checks], reference.cumulative(values), f"{name} cumulative")
    # The daemon recorded exactly what was checked.
    (folder,) = daemon.recorded("lerobot-test")
    rec = np.load(folder / "actions.npy")
    np.testing.assert_array_equal(rec, np.stack(batches))


def test_reset_begins_a_new_episode_and_ends_the_open_one_unlabelled(daemon):
    policy = make_policy(1)
    rng = np.random.default_rng(1)
    with daemon.connect() as mon:
        mp = MonitoredPolicy(policy, mon, task="lerobot-test", samples=8)
        mp.reset()
        first = mp.episode
        for _ in range(K + 1):
            mp.select_action(observation(rng))
        assert mp.last_verdict.query_index == 1
        mp.reset()  # the policy's queues are emptied too: the next step draws a new chunk
        assert first.ended and mp.episode is not first and mp.last_verdict is None
        mp.select_action(observation(rng))
        assert mp.last_verdict.query_index == 0 and mp.last_verdict.episode_id == mp.episode.id
        mp.end(success=False)
        assert mp.episode is None and mp.last_samples is None and mp.last_verdict is not None


def test_an_alarm_is_reported_not_raised_unless_asked(tmp_path):
    d = Daemon(tmp_path, "lerobot-alarm", {"lerobot-alarm": calibration_file("lerobot-alarm", 1e-9)})
    try:
        rng = np.random.default_rng(2)
        with d.connect() as mon:
            mp = MonitoredPolicy(make_policy(2), mon, task="lerobot-alarm", samples=8)
            mp.reset()
            for _ in range(2 * K):  # query 1 scores above the tiny threshold
                mp.select_action(observation(rng))
            assert mp.last_verdict.alarm and mp.alarmed and mp.last_verdict.query_index == 1
            mp.end(success=None)

            mp = MonitoredPolicy(make_policy(2), mon, task="lerobot-alarm", samples=8, raise_on_alarm=True)
            mp.reset()
            for _ in range(K):
                mp.select_action(observation(rng))
            with pytest.raises(AlarmRaised) as raised:
                mp.select_action(observation(rng))
            assert raised.value.verdict is mp.last_verdict and raised.value.verdict.alarm
            assert len(mp.policy._queues["action"]) == 0, "no action of the alarming chunk was queued"
            mp.end(success=None)
    finally:
        d.stop()


def test_bad_uses_fail_before_anything_is_sent(daemon):
    rng = np.random.default_rng(3)
    with daemon.connect() as mon:
        with pytest.raises(ValueError, match="samples must be an integer >= 2"):
            MonitoredPolicy(make_policy(), mon, task="t", samples=1)
        with pytest.raises(ValueError, match="n_action_steps < horizon"):
            MonitoredPolicy(make_policy(horizon=8, n_action_steps=8), mon, task="t")
        with pytest.raises(TypeError, match="DiffusionModel"):
            MonitoredPolicy(object(), mon, task="t")
        mp = MonitoredPolicy(make_policy(), mon, task="lerobot-test", samples=8)
        two = {k: v.repeat(2, 1) for k, v in observation(rng).items()}
        with pytest.raises(ValueError, match="observation batch must have size 1"):
            mp.select_action(two)
        assert mp.checks == 0 and mp.episode.next_query == 0
        mp.end()


def test_sentinel_and_its_lerobot_module_import_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['lerobot'] = None\n"
        "import sentinel, sentinel.lerobot\n"
        "try:\n"
        "    sentinel.lerobot.MonitoredPolicy(object(), None, task='t')\n"
        "except ImportError:\n"
        "    print('ImportError at construction')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "ImportError at construction"
