"""A third-party sentineld client written against the official iceoryx2 0.10.0 Python
bindings and ctypes alone (no Sentinel code), following docs/wire.md.

    pip install iceoryx2==0.10.0 numpy
    python docs/examples/python_ctypes_client.py --prefix sentinel --queries 20

It begins an episode (without HELLO, polling for answers), sends checks with a numpy batch
written straight into the loaned request, prints each verdict and ends the episode.
"""

import argparse
import ctypes as C
import os
import time

import iceoryx2 as iox
import numpy as np

PROTOCOL_VERSION = 1
OP_BEGIN, OP_END, OP_STATUS = 2, 3, 4


class ControlRequest(C.Structure):
    _fields_ = [
        ("node_id_lo", C.c_uint64), ("node_id_hi", C.c_uint64), ("episode_id", C.c_uint64),
        ("time_limit_s", C.c_double), ("rate_hz", C.c_double),
        ("protocol_version", C.c_uint32), ("op", C.c_uint32), ("pid", C.c_uint32),
        ("horizon", C.c_uint32), ("exec_horizon", C.c_uint32), ("batch", C.c_uint32),
        ("action_dim", C.c_uint32), ("scalar_count", C.c_uint32), ("success", C.c_uint32),
        ("flags", C.c_uint32), ("task", C.c_uint8 * 64), ("scalar_names", C.c_uint8 * 256),
        ("description", C.c_uint8 * 1024),
    ]

    @staticmethod
    def type_name():
        return "sentinel.v1.ControlRequest"


class ControlResponse(C.Structure):
    _fields_ = [
        ("episode_id", C.c_uint64), ("daemon_node_id_lo", C.c_uint64), ("daemon_node_id_hi", C.c_uint64),
        ("checks_served", C.c_uint64), ("episodes_begun", C.c_uint64), ("uptime_s", C.c_double),
        ("compute_us_p50", C.c_double), ("compute_us_p99", C.c_double), ("compute_us_p999", C.c_double),
        ("compute_us_max", C.c_double), ("protocol_version", C.c_uint32), ("error", C.c_uint32),
        ("op", C.c_uint32), ("flags", C.c_uint32), ("clients", C.c_uint32), ("open_episodes", C.c_uint32),
        ("daemon_pid", C.c_uint32), ("max_batch", C.c_uint32), ("max_action_dim", C.c_uint32),
        ("max_horizon", C.c_uint32), ("max_scalars", C.c_uint32), ("compute_samples", C.c_uint32),
        ("message", C.c_uint8 * 128),
    ]

    @staticmethod
    def type_name():
        return "sentinel.v1.ControlResponse"


class CheckHeader(C.Structure):
    _fields_ = [
        ("episode_id", C.c_uint64), ("query_index", C.c_uint64), ("protocol_version", C.c_uint32),
        ("batch", C.c_uint32), ("horizon", C.c_uint32), ("action_dim", C.c_uint32),
        ("flags", C.c_uint32), ("scalar_count", C.c_uint32),
    ]

    @staticmethod
    def type_name():
        return "sentinel.v1.CheckHeader"


class Verdict(C.Structure):
    _fields_ = [
        ("episode_id", C.c_uint64), ("query_index", C.c_uint64), ("vlm_answer_unix_ns", C.c_uint64),
        ("compute_us", C.c_double), ("mmd_gamma", C.c_double), ("kde_bandwidth", C.c_double),
        ("values", C.c_double * 16), ("scores", C.c_double * 16), ("thresholds", C.c_double * 16),
        ("protocol_version", C.c_uint32), ("error", C.c_uint32), ("flags", C.c_uint32),
        ("detector_mask", C.c_uint32), ("alarm_mask", C.c_uint32), ("alarm_detectors", C.c_uint32),
        ("vlm_status", C.c_uint32), ("reserved", C.c_uint32), ("message", C.c_uint8 * 128),
    ]

    @staticmethod
    def type_name():
        return "sentinel.v1.Verdict"


assert [C.sizeof(t) for t in (ControlRequest, ControlResponse, CheckHeader, Verdict)] == [1424, 256, 40, 592]


def text(field):
    return bytes(field).split(b"\0", 1)[0].decode()


def wait(pending, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        response = pending.receive()
        if response is not None:
            return response
        time.sleep(0.0002)
    raise TimeoutError("sentineld did not answer")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--prefix", default="sentinel")
    parser.add_argument("--queries", type=int, default=20)
    args = parser.parse_args()
    b, h, k, a = 32, 16, 8, 2

    iox.set_log_level_from_env_or(iox.LogLevel.Error)
    node = iox.NodeBuilder.new().signal_handling_mode(iox.SignalHandlingMode.Disabled).create(iox.ServiceType.Ipc)
    control = (
        node.service_builder(iox.ServiceName.new(f"{args.prefix}/control"))
        .request_response(ControlRequest, ControlResponse)
        .open()
        .client_builder()
        .create()
    )
    check = (
        node.service_builder(iox.ServiceName.new(f"{args.prefix}/check"))
        .request_response(iox.Slice[C.c_float], Verdict)
        .request_header(CheckHeader)
        .open()
        .client_builder()
        .initial_max_slice_len(b * h * a)
        .allocation_strategy(iox.AllocationStrategy.PowerOfTwo)
        .create()
    )
    wake = node.service_builder(iox.ServiceName.new(f"{args.prefix}/daemon")).event().open().notifier_builder().create()

    begin = ControlRequest(protocol_version=PROTOCOL_VERSION, op=OP_BEGIN, pid=os.getpid(), horizon=h,
                           exec_horizon=k, batch=b, action_dim=a, rate_hz=10.0)
    # The real node id lets the daemon notice this process dying (episode finalised as aborted).
    node_id = node.id.value
    begin.node_id_lo, begin.node_id_hi = node_id & (2**64 - 1), node_id >> 64
    C.memmove(begin.task, b"python_ctypes", 13)
    pending = control.send_copy(begin)
    wake.notify()
    answer = wait(pending).payload().contents
    assert answer.error == 0, text(answer.message)
    episode_id = answer.episode_id
    print(f"episode {episode_id:016x}, uncalibrated: {bool(answer.flags & 2)}")

    rng = np.random.default_rng(0)
    rtts = []
    for q in range(args.queries):
        request = check.loan_slice_uninit(b * h * a)
        header = request.user_header().contents
        header.episode_id, header.query_index, header.protocol_version = episode_id, q, PROTOCOL_VERSION
        header.batch, header.horizon, header.action_dim, header.flags, header.scalar_count = b, h, a, 0, 0
        # A numpy view straight onto the request's shared memory (element count from the header).
        view = np.ctypeslib.as_array((C.c_float * (b * h * a)).from_address(request.payload_ptr)).reshape(b, h, a)
        view[:] = np.sin(np.arange(h)[None, :, None] * 0.2 + q) + 0.05 * rng.standard_normal((b, h, a))
        start = time.perf_counter()
        pending = request.assume_init().send()
        wake.notify()
        verdict = wait(pending).payload().contents
        rtts.append((time.perf_counter() - start) * 1e6)
        assert verdict.error == 0, text(verdict.message)
        print(f"q={verdict.query_index:3d} mmd={verdict.values[0]:.5f} score={verdict.scores[0]:.4f} "
              f"alarm={bool(verdict.flags & 1)} compute={verdict.compute_us:.0f}us")
    end = ControlRequest(protocol_version=PROTOCOL_VERSION, op=OP_END, episode_id=episode_id, success=1)
    pending = control.send_copy(end)
    wake.notify()
    assert wait(pending).payload().contents.error == 0
    print(f"round trip (polling) p50 {np.percentile(rtts, 50):.0f} us")


if __name__ == "__main__":
    main()
