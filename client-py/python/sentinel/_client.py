"""The online API: a connection to `sentineld`, episodes, zero-copy checks, verdicts."""

from __future__ import annotations

import difflib
import json
import math
import warnings
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Type, Union

import numpy as np

from . import _native
from .errors import InvalidInput, MonitorUnavailable, UncalibratedWarning

__all__ = [
    "connect",
    "Monitor",
    "Episode",
    "Verdict",
    "daemon_status",
    "status_detail",
    "StatusDetail",
    "CalibratedTask",
    "RejectedCalibration",
]

#: Names of the fixed detector slots of a verdict, in slot order.
DETECTOR_NAMES: Tuple[str, ...] = tuple(_native.DETECTOR_NAMES)
# The built-in task presets (h, k, batch, action_dim, rate_hz known without arguments).
TASK_PRESETS: Tuple[str, ...] = tuple(_native.TASK_PRESETS)

ScalarsArg = Union[Mapping[str, float], Sequence[float], np.ndarray, None]


def _check_numeric(a: np.ndarray, what: str) -> None:
    # Real numbers only: bool, complex, object and string arrays would be misread as floats.
    if a.dtype.kind not in "fiu":
        raise InvalidInput(f"{what} must hold real numbers convertible to float32, got dtype {a.dtype}")


def _loan_of(a: Any) -> Optional[_native.Loan]:
    """The loan an ndarray (or a view of it) points into, if any."""
    base = a
    while isinstance(base, np.ndarray):
        base = base.base
    return base if isinstance(base, _native.Loan) else None


@dataclass(frozen=True)
class Verdict:
    """The daemon's answer to one check.

    `values` are the raw per-query detector values (STAC distances unclamped; 0 at query 0),
    `scores` the cumulative scores (sum of ``max(value, 0)``), `thresholds` the calibrated
    thresholds (``inf`` where none) and `alarms` whether each detector's score crossed its
    threshold; all keyed by detector name (``stac_mmd``, ``stac_kl_forward``,
    ``stac_kl_reverse``, ``temporal_min``, ``output_variance``, ``scalar_<name>``), for the
    detectors computed in this episode. `alarm` is the combined alarm of the task's
    `alarm_detectors`; it is never raised while `uncalibrated`. `recording_failed` says the
    daemon could not write this episode's recording (disk full, retention budget, permissions):
    the verdict itself is valid.
    """

    alarm: bool
    episode_id: int
    query_index: int
    uncalibrated: bool
    values: Dict[str, float]
    scores: Dict[str, float]
    thresholds: Dict[str, float]
    alarms: Dict[str, bool]
    alarm_detectors: Tuple[str, ...]
    compute_us: float
    mmd_gamma: float
    kde_bandwidth: float
    vlm_status: int
    vlm_answer_unix_ns: int
    recording_failed: bool = False

    @staticmethod
    def _from_raw(raw: Mapping[str, Any], slot_names: Sequence[str]) -> "Verdict":
        mask, alarm_mask, alarm_det = raw["detector_mask"], raw["alarm_mask"], raw["alarm_detectors"]
        slots = [(i, n) for i, n in enumerate(slot_names) if n and mask & (1 << i)]
        return Verdict(
            alarm=bool(raw["alarm"]),
            episode_id=int(raw["episode_id"]),
            query_index=int(raw["query_index"]),
            uncalibrated=bool(raw["uncalibrated"]),
            values={n: raw["values"][i] for i, n in slots},
            scores={n: raw["scores"][i] for i, n in slots},
            thresholds={n: raw["thresholds"][i] for i, n in slots},
            alarms={n: bool(alarm_mask & (1 << i)) for i, n in slots},
            alarm_detectors=tuple(n for i, n in enumerate(slot_names) if n and alarm_det & (1 << i)),
            compute_us=float(raw["compute_us"]),
            mmd_gamma=float(raw["mmd_gamma"]),
            kde_bandwidth=float(raw["kde_bandwidth"]),
            vlm_status=int(raw["vlm_status"]),
            vlm_answer_unix_ns=int(raw["vlm_answer_unix_ns"]),
            recording_failed=bool(raw["recording_failed"]),
        )


class Episode:
    """An open episode; create it with `Monitor.episode` and use it as a context manager.

    Each query: ``buf = ep.loan()`` gives a writable float32 ``[B, h, A]`` numpy view straight
    onto the check request in shared memory; fill it in place (``np.copyto(buf, samples)``,
    ``torch.from_numpy(buf).copy_(t)``), then ``v = ep.check(buf)`` sends it without a copy.
    `check` also takes any array of that shape convertible to float32 (one copy into shared
    memory, any dtype of real numbers and any strides).

    A loaned view is valid until its loan ends: `check`, the next `loan`, or the end of the
    episode. Then the view is invalidated in place (it becomes an empty, read-only array of
    shape ``(0, h, A)``): indexing or filling it raises, and passing it to `check` raises
    `InvalidInput`. Views *derived* from it (slices, ``torch.from_numpy``) are not tracked:
    don't keep them past the check.

    Asynchronous check: ``ep.submit(buf)`` takes the same arguments as `check` and returns as
    soon as the request is published, so the policy executes its chunk while the daemon scores
    it; ``ep.verdict()`` (or the next `submit`, which returns it) collects the verdict. One query
    is in flight at a time.
    """

    def __init__(self, native: _native.NativeEpisode, monitor: "Monitor") -> None:
        self._native = native
        self._monitor = monitor
        self._loan: Optional[_native.Loan] = None
        self._with_executed = False
        b, h, a = native.shape
        self._batch_shape = (b, h, a)
        self._chunk_shape = (h, a)
        self._scalar_names = tuple(native.scalar_names)
        names = list(DETECTOR_NAMES) + [""] * (_native.MAX_DETECTORS - len(DETECTOR_NAMES))
        for j, s in enumerate(self._scalar_names):
            names[_native.SCALAR_BASE + j] = f"scalar_{s}"
        self._slot_names = tuple(names)

    # ----- properties -------------------------------------------------------------------------
    @property
    def id(self) -> int:
        """The daemon's id of this episode."""
        return self._native.id

    @property
    def task(self) -> str:
        """The task name."""
        return self._native.task

    @property
    def shape(self) -> Tuple[int, int, int]:
        """``(B, h, A)`` of every query's batch."""
        return self._batch_shape

    @property
    def k(self) -> int:
        """Executed steps per chunk."""
        return self._native.exec_horizon

    @property
    def scalar_names(self) -> Tuple[str, ...]:
        """Names of the per-query scalars given at begin."""
        return self._scalar_names

    @property
    def next_query(self) -> int:
        """The index the next check carries."""
        return self._native.next_query

    @property
    def uncalibrated(self) -> bool:
        """Whether the daemon has no calibration for the task (scores, never an alarm)."""
        return self._native.uncalibrated

    @property
    def uncalibrated_reason(self) -> Optional[str]:
        """Why the task is uncalibrated although a calibration file names it: the daemon's reason
        for rejecting the file (also warned as `UncalibratedWarning` at begin). None when the
        task is calibrated or has no calibration file at all."""
        return self._native.uncalibrated_reason

    @property
    def pending(self) -> bool:
        """Whether a submitted query's verdict awaits collection (`verdict`)."""
        return self._native.pending

    @property
    def ended(self) -> bool:
        """Whether the episode was ended."""
        return self._native.ended

    # ----- queries ----------------------------------------------------------------------------
    def loan(self, executed: Optional[bool] = None) -> np.ndarray:
        """Loans the next check's request and returns its batch: a writable float32 ``[B, h, A]``
        view onto shared memory (zero-filled). A previous loan not yet checked is given back.

        `executed`: whether the request has room for the executed chunk (None: as the last
        check). Checking with or without `executed=` against a loan made the other way costs one
        copy of the batch.
        """
        if executed is None:
            executed = self._with_executed
        self._release_loan()
        loan = self._native.loan(bool(executed))
        self._loan = loan
        return loan.batch

    def check(self, batch: Any, executed: Any = None, scalars: ScalarsArg = None) -> Verdict:
        """Sends one query and waits (GIL released, at most the monitor's timeout) for its verdict.

        `batch`: the array returned by `loan` (sent without a copy), or any ``[B, h, A]`` array of
        real numbers (copied once into shared memory, converted to float32). `executed`: the
        chunk ``[h, A]`` executed from this query (enables the ``temporal_min`` baseline).
        `scalars`: the per-query scalars named at begin, as a mapping name -> value or a sequence
        in that order.

        Raises `InvalidInput` (shape, dtype, NaN/inf, a stale loaned view, a submitted query
        whose verdict is not collected), `MonitorUnavailable` (daemon dead, restarted, or no
        answer within the timeout), `EpisodeEnded`.
        """
        if self.pending:
            raise InvalidInput(
                f"query {self.next_query} was submitted and its verdict is not collected: call ep.verdict() "
                "before ep.check()"
            )
        loan = self._prepare(batch, executed, scalars)
        raw = self._native.check(loan)
        return Verdict._from_raw(raw, self._slot_names)

    def submit(self, batch: Any, executed: Any = None, scalars: ScalarsArg = None) -> Optional[Verdict]:
        """Asynchronous check: sends one query (same arguments, loan rules and errors as `check`)
        and returns as soon as the request is published, without waiting for the daemon. Collect
        the verdict with `verdict`.

        If the previous submitted query's verdict was not collected, `submit` first waits for it
        and returns it (else None); if that verdict is an error, the error is raised and this
        batch is not sent (a loaned view is given back: loan and fill again). The resend at half
        the timeout that makes `check` retry-safe runs while the verdict is waited for, timed from
        the submit.
        """
        loan = self._prepare(batch, executed, scalars)
        raw = self._native.submit(loan)
        return None if raw is None else Verdict._from_raw(raw, self._slot_names)

    def verdict(self, timeout_s: Optional[float] = None) -> Optional[Verdict]:
        """The verdict of the submitted query. `timeout_s` None: waits (GIL released) up to the
        monitor's timeout counted from the submit, then raises `MonitorUnavailable` as `check`
        does. `timeout_s` given (0: just look): waits at most that long and returns None if the
        verdict has not come; the query stays submitted.

        Raises `InvalidInput` when nothing was submitted; the daemon's refusals as `check`.
        """
        if timeout_s is not None and not (isinstance(timeout_s, (int, float)) and timeout_s >= 0):
            raise InvalidInput(f"timeout_s must be a number of seconds >= 0 or None, got {timeout_s!r}")
        raw = self._native.verdict(None if timeout_s is None else float(timeout_s))
        return None if raw is None else Verdict._from_raw(raw, self._slot_names)

    def _prepare(self, batch: Any, executed: Any, scalars: ScalarsArg) -> _native.Loan:
        """The loan to send for one query: `batch` (the loaned view, or a copy of any array) with
        `executed` and `scalars` written into it; every argument checked first."""
        exec_arr = None if executed is None else self._chunk(executed)
        scalar_arr = self._scalars(scalars)
        want_exec = exec_arr is not None
        loan = self._loan
        if loan is not None and loan.active and batch is loan.batch:
            if loan.has_executed != want_exec:
                loan = self._reloan(loan, want_exec)
        else:
            owner = _loan_of(batch)
            if owner is not None and not owner.active:
                raise InvalidInput(
                    "this array was loaned for an earlier check and its loan has ended (sent, "
                    "released or episode ended); fill the array of a new ep.loan()"
                )
            arr = np.asarray(batch)
            if owner is not None:
                arr = np.array(arr, copy=True)  # a view of the live loan: copy out before re-loaning
            _check_numeric(arr, "batch")
            if arr.shape != self._batch_shape:
                raise InvalidInput(f"batch has shape {arr.shape}, expected [B, h, A] = {self._batch_shape}")
            self._release_loan()
            loan = self._native.loan(want_exec)
            np.copyto(loan.batch, arr, casting="unsafe")
        if exec_arr is not None:
            room = loan.executed
            assert room is not None, "loaned with room for the executed chunk"
            np.copyto(room, exec_arr, casting="unsafe")
        if scalar_arr is not None:
            slots = loan.scalars
            assert slots is not None, "the episode has scalars"
            np.copyto(slots, scalar_arr, casting="unsafe")
        self._loan = None
        self._with_executed = want_exec
        return loan

    def frame(self, image: Any, step: Optional[int] = None) -> None:
        """Publishes a camera frame, uint8 ``[H, W, 3]`` (made C-contiguous if it is not; one copy
        into shared memory). `step`: the control step it was taken at (default: the next query's
        first step, ``next_query * k``). Does not wait for the daemon."""
        img = np.asarray(image)
        if img.dtype != np.uint8:
            raise InvalidInput(
                f"frame must be uint8 [H, W, 3], got dtype {img.dtype} "
                "(convert float images with (img * 255).clip(0, 255).astype(np.uint8))"
            )
        if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] == 0 or img.shape[1] == 0:
            raise InvalidInput(f"frame must be uint8 [H, W, 3] with H, W > 0, got shape {img.shape}")
        if step is None:
            step = self.next_query * self.k
        if step < 0:
            raise InvalidInput(f"step must be >= 0, got {step}")
        self._native.frame(int(step), np.ascontiguousarray(img))

    def end(self, success: Optional[bool] = None) -> None:
        """Ends the episode with its success label (None: unknown). Gives back an unsent loan; a
        submitted query whose verdict was not collected is waited for first (its verdict is
        discarded), so the daemon scored and recorded it before the end."""
        self._release_loan()
        self._native.end(None if success is None else bool(success))

    # ----- context manager --------------------------------------------------------------------
    def __enter__(self) -> "Episode":
        return self

    def __exit__(
        self,
        exc_type: Optional[Type[BaseException]],
        exc: Optional[BaseException],
        tb: Optional[TracebackType],
    ) -> None:
        if self.ended:
            self._release_loan()
            return
        try:
            self.end(None)
        except MonitorUnavailable:
            if exc is None:
                raise
        except Exception:
            if exc is None:
                raise

    def __repr__(self) -> str:
        state = "ended" if self.ended else f"next query {self.next_query}"
        return f"<sentinel.Episode {self.id:#x} task={self.task!r} shape={self.shape} {state}>"

    # ----- helpers ----------------------------------------------------------------------------
    def _release_loan(self) -> None:
        if self._loan is not None:
            self._loan.release()
            self._loan = None

    def _reloan(self, loan: _native.Loan, executed: bool) -> _native.Loan:
        kept = np.array(loan.batch, copy=True)
        loan.release()
        fresh = self._native.loan(executed)
        np.copyto(fresh.batch, kept)
        return fresh

    def _chunk(self, executed: Any) -> np.ndarray:
        arr = np.asarray(executed)
        _check_numeric(arr, "executed")
        if arr.shape != self._chunk_shape:
            raise InvalidInput(f"executed has shape {arr.shape}, expected [h, A] = {self._chunk_shape}")
        return arr

    def _scalars(self, scalars: ScalarsArg) -> Optional[np.ndarray]:
        names = self._scalar_names
        if scalars is None:
            if names:
                raise InvalidInput(f"the episode was begun with scalars {list(names)}; pass scalars=")
            return None
        if not names:
            raise InvalidInput("the episode was begun without scalars; pass scalars=[...] to Monitor.episode")
        if isinstance(scalars, Mapping):
            missing = [n for n in names if n not in scalars]
            extra = [n for n in scalars if n not in names]
            if missing or extra:
                raise InvalidInput(f"scalars must name exactly {list(names)}; missing {missing}, unknown {extra}")
            arr = np.asarray([scalars[n] for n in names])
        else:
            arr = np.asarray(scalars)
            if arr.ndim > 1:
                raise InvalidInput(f"scalars must be a mapping or a flat sequence, got shape {arr.shape}")
            arr = arr.reshape(-1)
        _check_numeric(arr, "scalars")
        if arr.shape != (len(names),):
            raise InvalidInput(f"got {arr.size} scalars, expected {len(names)} ({list(names)})")
        return arr


class Monitor:
    """A connection to `sentineld`; create it with `sentinel.connect`. Usable as a context
    manager (closes the connection)."""

    def __init__(self, native: _native.NativeMonitor) -> None:
        self._native = native

    @property
    def prefix(self) -> str:
        """The daemon's service-name prefix."""
        return self._native.prefix

    @property
    def timeout_s(self) -> float:
        """The longest wait for any answer of the daemon, seconds."""
        return self._native.timeout_s

    @property
    def daemon_pid(self) -> int:
        """The daemon's process id."""
        return self._native.daemon_pid

    @property
    def limits(self) -> Dict[str, int]:
        """The daemon's maxima: ``max_batch``, ``max_horizon``, ``max_action_dim``, ``max_scalars``."""
        return dict(self._native.limits)

    def episode(
        self,
        task: str,
        *,
        h: Optional[int] = None,
        k: Optional[int] = None,
        batch: Optional[int] = None,
        action_dim: Optional[int] = None,
        description: str = "",
        time_limit_s: Optional[float] = None,
        rate_hz: Optional[float] = None,
        scalars: Sequence[str] = (),
    ) -> Episode:
        """Begins an episode of `task`. `h` (chunk horizon), `k` (executed steps), `batch`
        (samples per query B) and `action_dim` default to the task's built-in preset
        (``pusht``, ``close_box``, ``push_chair``); other tasks must give all four. `scalars`:
        names of per-query scalars sent with every check (detectors ``scalar_<name>``)."""
        dims: Dict[str, Any] = {"h": h, "k": k, "batch": batch, "action_dim": action_dim}
        if any(v is None for v in dims.values()):
            preset = _native.task_preset(task)
            if preset is None:
                missing = [n for n, v in dims.items() if v is None]
                close = difflib.get_close_matches(task, TASK_PRESETS, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise InvalidInput(
                    f"task {task!r} has no built-in preset (the presets: {', '.join(TASK_PRESETS)}{hint}); "
                    f"pass {', '.join(missing)}"
                )
            dims = {n: preset[n] if v is None else v for n, v in dims.items()}
            if rate_hz is None:
                rate_hz = float(preset["rate_hz"])
        for n, v in dims.items():
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise InvalidInput(f"{n} must be a non-negative integer, got {v!r}")
        for n, v in (("time_limit_s", time_limit_s), ("rate_hz", rate_hz)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InvalidInput(f"{n} must be a finite number > 0 or None, got {v!r}")
        if isinstance(scalars, str):
            raise InvalidInput("scalars must be a sequence of names, e.g. ['entropy'], not a string")
        native = self._native.begin(
            task,
            int(dims["h"]),
            int(dims["k"]),
            int(dims["batch"]),
            int(dims["action_dim"]),
            description,
            None if time_limit_s is None else float(time_limit_s),
            None if rate_hz is None else float(rate_hz),
            [str(s) for s in scalars],
        )
        reason = native.uncalibrated_reason
        if reason is not None:
            warnings.warn(
                f"episode {native.id:#x} of task {task!r} runs UNCALIBRATED (scores only, never an alarm): "
                f"the daemon rejected its calibration file: {reason}",
                UncalibratedWarning,
                stacklevel=2,
            )
        return Episode(native, self)

    def status_detail(self) -> "StatusDetail":
        """The daemon's detailed status (what ``sentinel status`` shows): version, calibrations in
        force and rejected, alarm counts, recording; see `StatusDetail`."""
        return status_detail(self.prefix, self.timeout_s)

    def ensure_alive(self) -> None:
        """Raises `MonitorUnavailable` if the daemon died or is gone."""
        self._native.ensure_alive()

    def close(self) -> None:
        """Leaves the daemon (episodes still open keep the connection until they end)."""
        self._native.close()

    def __enter__(self) -> "Monitor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._native.closed else f"daemon pid {self.daemon_pid}"
        return f"<sentinel.Monitor prefix={self.prefix!r} {state}>"


def connect(prefix: str = "sentinel", timeout_s: float = 2.0) -> Monitor:
    """Connects to the `sentineld` serving `prefix` (its ``service.prefix``). `timeout_s` bounds
    the wait for the daemon to appear and every later wait for an answer; raises
    `MonitorUnavailable` when it passes."""
    return Monitor(_native.NativeMonitor(prefix, float(timeout_s)))


def daemon_status(prefix: str = "sentinel", timeout_s: float = 2.0) -> Dict[str, Any]:
    """The daemon's counters (pid, uptime, clients, episodes, checks, compute-time percentiles
    in microseconds: p50, p99, p99.9, max), without registering as a client."""
    return dict(_native.daemon_status(prefix, float(timeout_s)))


@dataclass(frozen=True)
class CalibratedTask:
    """A calibration in force: its task, file, quantile rule (``conformal`` / ``reference``),
    threshold per detector, and when the daemon loaded it (Unix seconds)."""

    task: str
    file: str
    quantile: str
    thresholds: Dict[str, float]
    loaded_unix_s: float


@dataclass(frozen=True)
class RejectedCalibration:
    """A calibration file the daemon refuses: its `task` runs uncalibrated, `reason` says why."""

    task: str
    file: str
    reason: str


@dataclass(frozen=True)
class StatusDetail:
    """The daemon's detailed status (``STATUS_DETAIL``, docs/wire.md; ``sentinel status``): the
    main fields typed, the whole JSON document in `raw` (counters, compute-time percentiles,
    limits, ``alarms`` per task, ``recording``, ``vlm``; keys may be added)."""

    version: str
    protocol_version: int
    prefix: str
    pid: int
    uptime_s: float
    calibrated: Tuple[CalibratedTask, ...]
    rejected: Tuple[RejectedCalibration, ...]
    alarms: Dict[str, Any]
    raw: Dict[str, Any]

    @staticmethod
    def _from_json(text: str) -> "StatusDetail":
        doc = json.loads(text)
        cal = doc["calibration"]
        return StatusDetail(
            version=doc["version"],
            protocol_version=int(doc["protocol_version"]),
            prefix=doc["prefix"],
            pid=int(doc["pid"]),
            uptime_s=float(doc["uptime_s"]),
            calibrated=tuple(
                CalibratedTask(
                    task=c["task"],
                    file=c["file"],
                    quantile=c["quantile"],
                    thresholds={k: float(v) for k, v in c["thresholds"].items()},
                    loaded_unix_s=float(c["loaded_unix_s"]),
                )
                for c in cal["calibrated"]
            ),
            rejected=tuple(RejectedCalibration(task=r["task"], file=r["file"], reason=r["reason"]) for r in cal["rejected"]),
            alarms=dict(doc.get("alarms") or {}),
            raw=doc,
        )


def status_detail(prefix: str = "sentinel", timeout_s: float = 2.0) -> StatusDetail:
    """The detailed status of the daemon serving `prefix`, without registering as a client (works
    with or without a VLM monitor). Raises `MonitorUnavailable` when no daemon answers."""
    return StatusDetail._from_json(_native.daemon_status_detail(prefix, float(timeout_s)))
