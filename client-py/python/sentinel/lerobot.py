"""Sentinel for LeRobot policies: `MonitoredPolicy` wraps a chunking LeRobot policy so that every
new action chunk it draws is checked by `sentineld`.

::

    from sentinel.lerobot import MonitoredPolicy

    mon = sentinel.connect()
    mp = MonitoredPolicy(policy, mon, task="pusht", samples=64)
    mp.reset()                                   # begins an episode
    action = mp.select_action(obs)               # same contract as policy.select_action
    mp.last_verdict                              # the Verdict of the last check, or None
    mp.end(success=True)                         # label and end

How a query works (DiffusionPolicy): ``mp.select_action(obs)`` calls the policy's own
``select_action``, so its observation and action queues behave exactly as in LeRobot. When the
action queue is empty the policy asks its model for a new chunk; at that moment, and only
then, `MonitoredPolicy` draws ``samples`` (B) chunks in ONE batched call of the model's
sampler (``DiffusionModel.conditional_sample``): the encoded observation (the policy's global
conditioning) repeated B times, with B independent noise draws, reaching the FULL predicted
horizon ``h = config.horizon`` (``predict_action_chunk`` returns only the executed slice, and
STAC needs the overlap of consecutive chunks). The B chunks are copied once into the loaned
shared memory (CPU: one copy; CUDA: one device-to-host copy straight into it), sample 0's full
chunk is sent as the executed chunk, and the check's verdict is kept in `last_verdict`. Sample
0 is what the robot executes: its slice ``n_obs_steps - 1 ... n_obs_steps - 1 + n_action_steps``
fills the policy's action queue, which ``select_action`` pops from as usual.

``h = config.horizon``, ``k = config.n_action_steps`` (the execution horizon: consecutive
queries are k control steps apart, so ``prev[:, k:]`` and ``curr[:, :h-k]`` cover the same
steps), ``|A|`` = the action feature's size. The actions checked are the policy's own, i.e.
normalised by LeRobot's processor pipeline (see docs/lerobot.md).

An alarm never raises in the control loop unless ``raise_on_alarm=True`` (then `AlarmRaised`
is raised by the `select_action` that drew the alarming chunk, and no action is returned).
Errors of the monitor itself (`sentinel.MonitorUnavailable`, ...) propagate.

torch and lerobot are imported only when a `MonitoredPolicy` is made: ``import sentinel`` and
``import sentinel.lerobot`` work without them.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ._client import Episode, Monitor, Verdict
from .errors import SentinelError

__all__ = ["MonitoredPolicy", "AlarmRaised"]


class AlarmRaised(SentinelError):
    """Raised by `MonitoredPolicy.select_action` with ``raise_on_alarm=True`` when the check of
    the chunk it drew alarms; ``verdict`` is that check's `Verdict`. No action was returned: the
    drawn chunk is not in the policy's queue."""

    def __init__(self, verdict: Verdict) -> None:
        super().__init__(
            f"Sentinel alarm at query {verdict.query_index} of episode {verdict.episode_id:#x}: "
            f"{', '.join(d for d, a in verdict.alarms.items() if a) or 'combined'}"
        )
        self.verdict = verdict


def _sampler_owner(policy: Any) -> Any:
    """The module whose ``conditional_sample(batch_size, global_cond=...)`` draws the policy's full
    ``[batch, horizon, |A|]`` chunks (LeRobot's DiffusionPolicy: ``policy.diffusion``)."""
    model = getattr(policy, "diffusion", None)
    if model is not None and callable(getattr(type(model), "conditional_sample", None)):
        return model
    raise TypeError(
        f"MonitoredPolicy supports LeRobot policies that sample action chunks with a "
        f"DiffusionModel (DiffusionPolicy); {type(policy).__name__} has no `diffusion.conditional_sample`"
    )


class MonitoredPolicy:
    """A LeRobot chunking policy whose every new action chunk is checked by `sentineld`.

    `policy`: a LeRobot ``DiffusionPolicy`` (in eval mode, on any device). `monitor`: a
    `sentinel.Monitor` (``sentinel.connect(...)``). `task`: the daemon's task name (its STAC
    settings and calibration). `samples`: B, the chunks drawn per query. `description`,
    `time_limit_s`, `rate_hz`: passed to `Monitor.episode` (for the VLM monitor and recordings).
    `raise_on_alarm`: raise `AlarmRaised` from `select_action` when a check alarms (default:
    never; read `last_verdict` or `alarmed`).
    """

    def __init__(
        self,
        policy: Any,
        monitor: Monitor,
        task: str,
        samples: int = 64,
        *,
        description: str = "",
        time_limit_s: Optional[float] = None,
        rate_hz: Optional[float] = None,
        raise_on_alarm: bool = False,
    ) -> None:
        import torch  # noqa: F401  (fails here, not in the control loop, without torch)

        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 2:
            raise ValueError(f"samples must be an integer >= 2 (STAC compares distributions), got {samples!r}")
        self._model = _sampler_owner(policy)
        cfg = policy.config
        self.policy = policy
        self.monitor = monitor
        self.task = task
        self.samples = int(samples)
        #: chunk horizon h (``config.horizon``), execution horizon k (``config.n_action_steps``),
        #: action size |A|, and the first executed step of a chunk (``n_obs_steps - 1``).
        self.h = int(cfg.horizon)
        self.k = int(cfg.n_action_steps)
        self.action_dim = int(cfg.action_feature.shape[0])
        self.first_executed = int(cfg.n_obs_steps) - 1
        if not 0 < self.k < self.h:
            raise ValueError(
                f"STAC needs 0 < n_action_steps < horizon (consecutive chunks must overlap); "
                f"the policy has n_action_steps={self.k}, horizon={self.h}"
            )
        self._episode_args = dict(description=description, time_limit_s=time_limit_s, rate_hz=rate_hz)
        self.raise_on_alarm = bool(raise_on_alarm)
        self._episode: Optional[Episode] = None
        self._last_verdict: Optional[Verdict] = None
        self._last_samples: Optional[np.ndarray] = None
        self._alarmed = False
        self._checks = 0

    # ----- the LeRobot surface ----------------------------------------------------------------
    def reset(self) -> None:
        """Begins an episode: resets the policy's queues (``policy.reset()``) and begins a new
        Sentinel episode; an open one is ended unlabelled first."""
        self._end_open(None)
        self.policy.reset()
        self._episode = self.monitor.episode(
            self.task, h=self.h, k=self.k, batch=self.samples, action_dim=self.action_dim, **self._episode_args
        )
        self._last_verdict = None
        self._alarmed = False

    def select_action(self, batch: Any, **kwargs: Any) -> Any:
        """``policy.select_action(batch)``, with the check of every newly drawn chunk. Same
        arguments, same return value (the next action, ``[1, |A|]``, normalised as the policy
        returns it). Without an open episode (none begun yet, or after `end`) it calls `reset`
        first. One robot per `MonitoredPolicy`: the observation batch must have size 1. An episode
        the daemon ended (aborted) raises `sentinel.EpisodeEnded` at the next check: call `reset`."""
        if self._episode is None:
            self.reset()
        model = self._model
        original = type(model).conditional_sample

        def conditional_sample(batch_size: int, global_cond: Any = None, **kw: Any) -> Any:
            return self._draw(original, batch_size, global_cond, kw)

        # Intercepts the model's sampler for this call only (an instance attribute shadows the
        # method), so the policy's own select_action keeps its queue logic and LeRobot's slicing.
        model.conditional_sample = conditional_sample
        try:
            return self.policy.select_action(batch, **kwargs)
        finally:
            del model.conditional_sample

    def end(self, success: Optional[bool] = None) -> None:
        """Labels and ends the open episode (`success`: True, False, or None when unknown; an
        episode cut short by an alarm is not a success). Only episodes labelled successful go
        into ``sentinel calibrate``."""
        self._end_open(success)

    @property
    def last_verdict(self) -> Optional[Verdict]:
        """The `Verdict` of the last check (of this episode, or the last one ended), or None."""
        return self._last_verdict

    @property
    def last_samples(self) -> Optional[np.ndarray]:
        """The float32 ``[B, h, |A|]`` batch of the last check: a read-only view onto the shared
        memory that was sent (no copy), None before the episode's first check. The daemon keeps
        that memory unchanged until the next check; valid until the next chunk is drawn, `reset`
        or `end` (then None), while the monitor is open. Copy it to keep it."""
        return self._last_samples

    @property
    def alarmed(self) -> bool:
        """Whether any check of the current (or last ended) episode alarmed."""
        return self._alarmed

    @property
    def episode(self) -> Optional[Episode]:
        """The open `sentinel.Episode` (e.g. for ``mp.episode.frame(image)``), or None."""
        return self._episode if self._episode is not None and not self._episode.ended else None

    @property
    def checks(self) -> int:
        """Checks sent by this `MonitoredPolicy` (one per drawn chunk), all episodes."""
        return self._checks

    # ----- internals --------------------------------------------------------------------------
    def _end_open(self, success: Optional[bool]) -> None:
        ep, self._episode = self._episode, None
        self._last_samples = None
        if ep is not None and not ep.ended:
            ep.end(success=success)

    def _draw(self, original: Any, batch_size: int, global_cond: Any, kw: dict) -> Any:
        """Draws B full chunks in one batched call, checks them, returns sample 0 as a batch of one
        (LeRobot then slices its executed steps into the action queue)."""
        import torch

        if batch_size != 1:
            raise ValueError(
                f"MonitoredPolicy monitors one robot: the observation batch must have size 1, got {batch_size} "
                "(use one MonitoredPolicy, and one Sentinel episode, per environment)"
            )
        ep = self._episode
        assert ep is not None
        b = self.samples
        noise = kw.get("noise")
        if noise is not None and tuple(noise.shape) != (b, self.h, self.action_dim):
            raise ValueError(
                f"select_action(noise=...) must hold the B starting samples, {(b, self.h, self.action_dim)}, "
                f"got {tuple(noise.shape)} (or leave it out: B independent draws)"
            )
        # The encoded observation (the policy's global conditioning), repeated along the batch:
        # the same as repeating the observation batch B times, without B encoder passes.
        cond = None if global_cond is None else global_cond.expand(b, *global_cond.shape[1:])
        chunks = original(self._model, b, global_cond=cond, **kw)  # [B, h, |A|], B independent noises
        if tuple(chunks.shape) != (b, self.h, self.action_dim):
            raise RuntimeError(f"the policy sampled {tuple(chunks.shape)}, expected {(b, self.h, self.action_dim)}")
        buf = ep.loan(executed=True)  # float32 [B, h, |A|] view onto the request in shared memory
        torch.from_numpy(buf).copy_(chunks)  # the one copy (device-to-host for a CUDA policy)
        view = buf.view()  # outlives the loan's invalidation at check: same memory
        view.flags.writeable = False
        self._last_samples = view
        verdict = ep.check(buf, executed=buf[0])
        self._checks += 1
        self._last_verdict = verdict
        if verdict.alarm:
            self._alarmed = True
            if self.raise_on_alarm:
                raise AlarmRaised(verdict)
        return chunks[:1]

    def __repr__(self) -> str:
        return (
            f"MonitoredPolicy({type(self.policy).__name__}, task={self.task!r}, B={self.samples}, "
            f"h={self.h}, k={self.k}, A={self.action_dim}, checks={self._checks})"
        )
