"""The far ends of ``bench relay``, in a child process: a fake face tracker and the app.

Run as ``python -m anytalk_rt.bench.relay_peer RATE SECONDS``. It binds a receiving
socket on 127.0.0.1 and prints ``PORT <n>``; then it reads one line from stdin, the
relay's port, and sends a VSeeFace-like VMC bundle (OK, time, root, 55 bones, 52
perfect-sync blendshapes and 5 vowels, Apply) ``RATE`` times a second for ``SECONDS``,
first straight to its own receiver (the loopback baseline), then through the relay. Each
bundle carries its sequence number as the ``/VMC/Ext/T`` value (a channel the relay never
touches), so the receiver matches each arrival to its send time (one monotonic clock).
It prints one JSON line ``{"direct_ms": [...], "relay_ms": [...], "sent": n}``.
"""
from __future__ import annotations

import json
import socket
import struct
import sys
import threading
import time

from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from anytalk_rt.arkit import ARKIT_52, pascal
from anytalk_rt.vrm_names import VMC_VOWELS


def _msg(address: str, *args):
    b = OscMessageBuilder(address)
    for a in args:
        b.add_arg(a, "s" if isinstance(a, str) else ("i" if isinstance(a, int) else "f"))
    return b.build()


def tracker_bundle() -> tuple[bytearray, int]:
    """One tracker frame and the byte offset of its ``/VMC/Ext/T`` value."""
    b = OscBundleBuilder(IMMEDIATELY)
    for m in [_msg("/VMC/Ext/OK", 1), _msg("/VMC/Ext/T", 0.0),
              _msg("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)]:
        b.add_content(m)
    for k in range(55):
        b.add_content(_msg("/VMC/Ext/Bone/Pos", f"Bone{k}", 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0))
    for n in [pascal(n) for n in ARKIT_52] + list(VMC_VOWELS):
        b.add_content(_msg("/VMC/Ext/Blend/Val", n, 0.5))
    b.add_content(_msg("/VMC/Ext/Blend/Apply"))
    data = bytearray(b.build().dgram)
    return data, data.index(b"/VMC/Ext/T\0\0,f\0\0") + 16


def _send(sock: socket.socket, addr, data: bytearray, at: int, seq0: int, n: int, rate: float,
          sent: dict[int, float]) -> None:
    t0 = time.monotonic()
    for k in range(n):
        wake = t0 + k / rate
        delay = wake - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        struct.pack_into(">f", data, at, float(seq0 + k))
        sent[seq0 + k] = time.monotonic()
        sock.sendto(data, addr)


def main() -> None:
    rate, seconds = float(sys.argv[1]), float(sys.argv[2])
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    print(f"PORT {rx.getsockname()[1]}", flush=True)
    relay_port = int(sys.stdin.readline())
    data, at = tracker_bundle()
    arrived: dict[int, float] = {}
    done = threading.Event()

    def receive() -> None:
        while not done.is_set():
            try:
                got = rx.recv(65536)
            except TimeoutError:
                continue
            t = time.monotonic()
            if len(got) >= at + 4 and b"/VMC/Ext/OK" in got:
                arrived.setdefault(int(struct.unpack_from(">f", got, at)[0]), t)

    th = threading.Thread(target=receive, daemon=True)
    th.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n = max(1, int(rate * seconds))
    sent: dict[int, float] = {}
    _send(tx, rx.getsockname(), data, at, 0, n, rate, sent)
    _send(tx, ("127.0.0.1", relay_port), data, at, n, n, rate, sent)
    time.sleep(0.3)
    done.set()
    th.join()
    lat = {k: 1000.0 * (t - sent[k]) for k, t in arrived.items() if k in sent}
    print(json.dumps({"direct_ms": [v for k, v in lat.items() if k < n],
                      "relay_ms": [v for k, v in lat.items() if k >= n], "sent": n}), flush=True)


if __name__ == "__main__":
    main()
