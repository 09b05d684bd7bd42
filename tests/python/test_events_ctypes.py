"""The event stream `<prefix>/events` read as a third party would, from docs/wire.md ("The event
stream") with the official iceoryx2 Python bindings and ctypes alone: while the ctypes example
client runs an episode against a real sentineld, a subscriber sees its BEGIN, every check (the
MMD each carries is the NumPy formula's on the batches the daemon recorded, the cumulative score
their running sum) and its END with the label, in order with consecutive sequence numbers."""

from __future__ import annotations

import ctypes as C
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "client-py" / "tests"))

import reference  # noqa: E402

iox = pytest.importorskip("iceoryx2", reason="the official iceoryx2 bindings (scripts/python-env.sh installs them)")

from client_helpers import Daemon  # noqa: E402

EXAMPLE = ROOT / "docs" / "examples" / "python_ctypes_client.py"
BEGIN, CHECK, END, VLM_ANSWER, RELOAD = 1, 2, 3, 4, 5


class Event(C.Structure):
    """docs/wire.md, "Event (1080 bytes, payload of /events)", field by field."""

    _fields_ = [
        ("sequence", C.c_uint64), ("unix_ns", C.c_uint64), ("episode_id", C.c_uint64),
        ("query_index", C.c_uint64), ("vlm_answer_unix_ns", C.c_uint64), ("compute_us", C.c_double),
        ("values", C.c_double * 16), ("scores", C.c_double * 16), ("thresholds", C.c_double * 16),
        ("kind", C.c_uint32), ("protocol_version", C.c_uint32), ("flags", C.c_uint32),
        ("detector_mask", C.c_uint32), ("alarm_mask", C.c_uint32), ("alarm_detectors", C.c_uint32),
        ("vlm_status", C.c_uint32), ("error", C.c_uint32), ("success", C.c_uint32), ("aborted", C.c_uint32),
        ("batch", C.c_uint32), ("horizon", C.c_uint32), ("exec_horizon", C.c_uint32),
        ("action_dim", C.c_uint32), ("scalar_count", C.c_uint32), ("calibrated_tasks", C.c_uint32),
        ("rejected_files", C.c_uint32), ("reserved", C.c_uint32), ("task", C.c_uint8 * 64),
        ("text", C.c_uint8 * 512),
    ]

    @staticmethod
    def type_name():
        return "sentinel.v1.Event"


def text(field) -> str:
    return bytes(field).split(b"\0", 1)[0].decode()


def test_the_documented_layout():
    assert (C.sizeof(Event), C.alignment(Event)) == (1080, 8)
    offsets = {"kind": 432, "flags": 440, "error": 460, "success": 464, "batch": 472, "task": 504, "text": 568}
    for name, offset in offsets.items():
        assert getattr(Event, name).offset == offset, name


def test_a_ctypes_subscriber_sees_the_episode(tmp_path):
    daemon = Daemon(tmp_path, "events-py")
    try:
        iox.set_log_level_from_env_or(iox.LogLevel.Error)
        node = iox.NodeBuilder.new().signal_handling_mode(iox.SignalHandlingMode.Disabled).create(iox.ServiceType.Ipc)
        subscriber = (
            node.service_builder(iox.ServiceName.new(f"{daemon.prefix}/events"))
            .publish_subscribe(Event)
            .open()
            .subscriber_builder()
            .create()
        )
        queries = 12
        out = subprocess.run(
            [sys.executable, str(EXAMPLE), "--prefix", daemon.prefix, "--queries", str(queries)],
            capture_output=True, text=True, timeout=120,
        )
        assert out.returncode == 0, f"{out.stdout}\n{out.stderr}\n{daemon.log.read_text()}"
        events = []
        deadline = time.monotonic() + 10
        while not any(e.kind == END for e in events):
            sample = subscriber.receive()
            if sample is None:
                assert time.monotonic() < deadline, f"no END among {[e.kind for e in events]}"
                time.sleep(0.01)
                continue
            events.append(Event.from_buffer_copy(sample.payload().contents))
            del sample
        start = next(i for i, e in enumerate(events) if e.kind == BEGIN)
        events = events[start:]
        assert [e.kind for e in events] == [BEGIN] + [CHECK] * queries + [END]
        assert [e.sequence for e in events] == list(range(events[0].sequence, events[0].sequence + len(events)))
        begin, checks, end = events[0], events[1:-1], events[-1]
        assert text(begin.task) == "python_ctypes"
        assert (begin.batch, begin.horizon, begin.exec_horizon, begin.action_dim) == (32, 16, 8, 2)
        assert begin.flags & 2, "uncalibrated (no calibration file for the task)"
        assert [e.query_index for e in checks] == list(range(queries))
        assert all(e.episode_id == begin.episode_id and e.error == 0 and not e.flags & 1 for e in checks)

        # The values are the NumPy formula's on the batches the daemon recorded.
        (episode,) = daemon.recorded("python_ctypes")
        actions = np.load(episode / "actions.npy")
        mask = np.ones(2, dtype=bool)
        mmd = [0.0] + [
            reference.stac(*reference.overlap(actions[q - 1], actions[q], 8, mask), "median", "max_eig")[0]
            for q in range(1, queries)
        ]
        got = np.array([e.values[0] for e in checks])
        np.testing.assert_allclose(got, mmd, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose([e.scores[0] for e in checks], np.cumsum(np.maximum(got, 0)), rtol=1e-9)
        assert all(np.isinf(e.thresholds[0]) for e in checks)

        assert (end.episode_id, end.query_index, end.success, end.aborted) == (begin.episode_id, queries, 1, 0)
        assert text(end.text) == "ended by client"
        assert end.scores[0] == checks[-1].scores[0]
    finally:
        daemon.stop()
