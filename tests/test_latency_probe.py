"""The loopback latency probe: a child process receiving real Live Link packets."""
from __future__ import annotations

import socket
import time

import numpy as np

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.runtime.latency_probe import LatencyProbe, llf_frame_number
from anytalk_rt.runtime.sinks.base import Frame
from anytalk_rt.runtime.sinks.livelink import LiveLinkSink


class _Clock:
    """Capture clock stand-in: every pose was captured at ``t0`` (wall time)."""

    def __init__(self, t0: float):
        self.t0 = t0

    def wall_of(self, pose_time: float) -> float:
        return self.t0


class _Pipe:
    def __init__(self, clock):
        self.clock = clock


def test_probe_times_packets_in_a_child_process():
    probe = LatencyProbe()
    try:
        sink = LiveLinkSink("127.0.0.1", probe.port, fps=60.0, subject="probe-test")
        sink.bind(list(ARKIT_52))
        t0 = time.monotonic()
        probe.attach(_Pipe(_Clock(t0)))
        for i in range(5):
            frame = Frame(i, i / 60.0, np.full(52, 0.5, np.float32))
            sink.send(frame)
            probe.on_frame(frame, time.monotonic())
        probe.captured[99] = t0  # a frame never sent: no latency for it
        time.sleep(0.05)
        lat = probe.latencies_ms()
        sink.close()
    finally:
        probe.close()
    assert len(lat) == 5
    assert all(0.0 <= v < 5000.0 for v in lat)  # same monotonic clock in both processes
    assert probe.cpu_s >= 0.0
    probe.close()  # a second close is harmless
    assert probe._proc.poll() is not None  # the child has exited


def test_probe_ignores_other_datagrams():
    probe = LatencyProbe()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"not a live link packet", ("127.0.0.1", probe.port))
        time.sleep(0.05)
        assert probe.latencies_ms() == []
    finally:
        probe.close()
    assert llf_frame_number(b"short") is None
