"""A loopback Live Link receiver in its own process, timestamping packets on arrival.

``bench live`` and ``live --measure-latency`` aim a Live Link sink at this receiver and
measure capture-to-arrival latency per frame. The receiver stands in for the receiving
app (Unreal, a VTuber program), which is never part of the live process, so it runs
in a child process: its CPU time and its wake-ups (one per packet) are not charged to
the pipeline's ``cpu_percent``. Both processes stamp with ``time.monotonic()``
(``CLOCK_MONOTONIC``, one clock for the whole machine on Linux, macOS and Windows), so
arrival minus capture is exact across them.

The child (``python -m anytalk_rt.runtime.latency_probe``) imports nothing but the
standard library. Protocol: it binds an ephemeral port on 127.0.0.1 and prints
``PORT <n>``; it records the first arrival of every frame number until it receives an
empty datagram (or its stdin closes because the parent died), then prints one JSON line
``{"arrivals": [[frame, t], ...], "cpu_s": ...}`` and exits.
"""
from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time

from anytalk_rt.errors import AnyTalkError

#: Seconds to wait for the child to report its port, and for its results at the end.
START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 10.0


def llf_frame_number(packet: bytes) -> int | None:
    """Frame number of a Live Link Face packet (None if it is not one)."""
    if len(packet) < 45 or packet[4:5] != b"$":
        return None
    (name_len,) = struct.unpack_from("!i", packet, 41)
    off = 45 + name_len
    if name_len < 0 or len(packet) < off + 8:
        return None
    return struct.unpack_from("!I", packet, off)[0]


class LatencyProbe:
    """Capture-to-arrival latency of Live Link packets, received in a child process.

    Add ``LiveLinkSink('127.0.0.1', probe.port)`` to the pipeline, pass
    ``probe.on_frame`` as its ``on_frame`` hook and call :meth:`attach`; after the run,
    :meth:`latencies_ms` gives arrival minus capture (ms) for every frame seen on both
    sides, and :attr:`cpu_s` the receiver's CPU time. :meth:`close` stops the child.
    """

    def __init__(self):
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, text=True)
        except OSError as exc:
            raise AnyTalkError(f"cannot start the latency probe's receiver process: {exc}") from None
        self.port = self._read_port()
        self.cpu_s = 0.0
        self.arrivals: dict[int, float] | None = None  # filled in when the child stops
        self.captured: dict[int, float] = {}
        self._clock = None

    def _read_port(self) -> int:
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(self._proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(START_TIMEOUT_S)
        text = line[0].strip() if line else ""
        if not text.startswith("PORT "):
            self._proc.kill()
            self._proc.wait()
            raise AnyTalkError("the latency probe's receiver process did not start "
                               f"(it printed {text!r}); latency cannot be measured on this machine")
        return int(text.split()[1])

    def attach(self, pipeline) -> None:
        """Record capture times from ``pipeline``'s capture clock."""
        self._clock = pipeline.clock

    def on_frame(self, frame, sent: float) -> None:
        """``on_frame`` hook: remember the capture time of the sample the frame shows."""
        if self._clock is not None:
            c = self._clock.wall_of(frame.pose_time)
            if c is not None:
                self.captured[frame.index] = c

    def _finish(self) -> dict[int, float]:
        """Stop the child (once) and collect its arrival times."""
        if self.arrivals is not None:
            return self.arrivals
        self.arrivals = {}
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.sendto(b"", ("127.0.0.1", self.port))
            out, _ = self._proc.communicate(timeout=STOP_TIMEOUT_S)
            result = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        except (OSError, subprocess.TimeoutExpired, ValueError):
            self._proc.kill()
            self._proc.wait()
            return self.arrivals
        self.arrivals = {int(n): float(t) for n, t in result.get("arrivals", [])}
        self.cpu_s = float(result.get("cpu_s", 0.0))
        return self.arrivals

    def latencies_ms(self) -> list[float]:
        """Arrival minus capture, ms, for every frame seen on both sides (stops the receiver)."""
        arrivals = self._finish()
        return [1000.0 * (arrivals[k] - c) for k, c in sorted(self.captured.items()) if k in arrivals]

    def close(self) -> None:
        """Stop the receiver process (safe to call more than once)."""
        self._finish()


def _serve() -> None:
    """The child: receive until an empty datagram, then print the arrivals as JSON."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]

    def parent_gone() -> None:  # stdin closes when the parent exits: stop receiving
        sys.stdin.read()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"", ("127.0.0.1", port))

    threading.Thread(target=parent_gone, daemon=True).start()
    print(f"PORT {port}", flush=True)
    t0 = time.thread_time()
    arrivals: dict[int, float] = {}
    while True:
        data = sock.recv(4096)  # blocking: one syscall per packet
        now = time.monotonic()
        if not data:
            break
        n = llf_frame_number(data)
        if n is not None and n not in arrivals:
            arrivals[n] = now
    cpu = time.thread_time() - t0
    sock.close()
    print(json.dumps({"arrivals": sorted(arrivals.items()), "cpu_s": round(cpu, 6)}), flush=True)


if __name__ == "__main__":
    _serve()
