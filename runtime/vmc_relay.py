"""Mouth-only merge: relay a camera face tracker's VMC stream with our mouth and jaw.

``anytalk-rt live --merge-vmc [HOST:]PORT --osc APP_HOST:APP_PORT --protocol vmc``: the
tracker (VSeeFace, OpenSeeFace, iFacialMocap via a VMC bridge, ...) sends its VMC stream
to PORT (default host 127.0.0.1) instead of to the app; :class:`VmcMergeRelay` forwards
every datagram to the app's VMC target with only the mouth and jaw
``/VMC/Ext/Blend/Val`` values replaced by ours (the channel set:
:mod:`anytalk_rt.runtime.vmc_mouth`; the patching: :mod:`anytalk_rt.runtime.vmc_patch`).
Blinks, brows, eyes, bones, root, ``/VMC/Ext/Blend/Apply`` and anything else pass
byte-identical and in order.

Latency: a datagram is patched and forwarded on the relay's receive thread as soon as it
arrives, with the newest of our frames (never waiting for one); ``anytalk-rt bench
relay`` measures what that adds (p50/p99).

When a stream stops:

* **The tracker stops** (no datagram for ``tracker_timeout``, 0.2 s; also before its
  first one): each of our frames is sent as our own VMC frame holding only the mouth
  channels (:attr:`MouthValues.send_names`: the ``--vmc-shapes`` names among them), then
  ``/VMC/Ext/Blend/Apply``, so the mouth keeps moving while the rest of the face holds.
* **Our audio stops** (no frame of ours for ``audio_timeout``, 0.2 s; also before our
  first one): the tracker's datagrams pass unchanged, its own mouth values included, so
  the camera's mouth takes over until our frames come back.

A tracker channel in the set that our model does not produce (a model with its own
shape names lacking it) keeps the tracker's value.
"""
from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence

from anytalk_rt.runtime.sinks.base import (
    DEFAULT_PORTS,
    Frame,
    Sink,
    UdpTarget,
    Warn,
    stderr_warn,
)
from anytalk_rt.runtime.sinks.osc import (
    FloatTemplate,
    bundle_parts,
    osc_message,
    osc_string,
)
from anytalk_rt.runtime.vmc_mouth import MouthValues
from anytalk_rt.runtime.vmc_patch import MouthPatcher

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.errors import AnyTalkError

#: Seconds without a tracker datagram after which we send our own mouth frames.
TRACKER_TIMEOUT_S = 0.2
#: Seconds without a frame of ours after which the tracker's mouth passes unchanged.
AUDIO_TIMEOUT_S = 0.2
#: Largest datagram relayed (UDP's limit).
MAX_DATAGRAM = 65536


def parse_listen(text: str) -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` of ``--merge-vmc`` -> (host, port); host defaults to 127.0.0.1."""
    t = str(text).strip()
    host, port = "127.0.0.1", t
    if t.count(":") == 1:
        host, port = t.split(":")
        host = host or "127.0.0.1"
    try:
        port_n = int(port)
    except ValueError:
        raise AnyTalkError(f"--merge-vmc {text!r}: write the port the tracker sends to, e.g. "
                           "--merge-vmc 39540 (or HOST:PORT)") from None
    if not 0 < port_n < 65536:
        raise AnyTalkError(f"--merge-vmc {text!r}: port must be 1-65535")
    return host, port_n


class VmcMergeRelay(Sink):
    """A sink that relays a tracker's VMC stream with our mouth (see the module docstring)."""

    def __init__(self, listen_host: str, listen_port: int, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORTS["vmc"], shapes: str = "both", bundle: bool = True,
                 tracker_timeout: float = TRACKER_TIMEOUT_S, audio_timeout: float = AUDIO_TIMEOUT_S,
                 warn: Warn = stderr_warn, clock: Callable[[], float] = time.monotonic):
        if shapes not in ("both", "vrm", "arkit"):
            raise AnyTalkError(f"--vmc-shapes {shapes!r}: choose both, vrm or arkit")
        self.label = f"vmc {host}:{port} (merging the tracker on {listen_host}:{listen_port})"
        self.shapes = shapes
        self.bundle = bool(bundle)
        self.tracker_timeout = float(tracker_timeout)
        self._clock = clock  # seconds; injectable so tests decide when a stream has stopped
        self.audio_timeout = float(audio_timeout)
        self.frames = 0
        self.relayed = 0          # tracker datagrams forwarded
        self.replaced = 0         # mouth messages written with our values
        self.passed_own_mouth = 0  # tracker datagrams forwarded with their own mouth (ours stale)
        self.malformed = 0        # datagrams that are not valid OSC (forwarded as they are)
        self.own_frames = 0       # our own mouth frames sent while the tracker was silent
        self.cpu_s = 0.0          # CPU time of the relay thread (set when it ends)
        self._ours: list[float] | None = None
        self._ours_at = float("-inf")
        self._tracker_at = float("-inf")
        self._lock = threading.Lock()  # one sender at a time on the shared target
        self.target = UdpTarget(host, port, f"vmc {host}:{port}", warn)
        self.sock = self._listen(listen_host, listen_port, host, port)
        self.listen_port = self.sock.getsockname()[1]
        self.bind(ARKIT_52)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="anytalk-vmc-relay", daemon=True)
        self._thread.start()

    def _listen(self, listen_host: str, listen_port: int, host: str, port: int) -> socket.socket:
        local = ("127.0.0.1", "localhost", "::1", "0.0.0.0", "::")
        if listen_port == port and (host == listen_host or (host in local and listen_host in local)):
            self.target.close()
            raise AnyTalkError(f"--merge-vmc {listen_port} is the app's own port: let the tracker "
                               f"send to another port (e.g. --merge-vmc {port + 1}) and set that "
                               "port in the tracker's VMC output")
        try:
            infos = socket.getaddrinfo(listen_host, listen_port, type=socket.SOCK_DGRAM)
            sock = socket.socket(infos[0][0], socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind(infos[0][4])
        except OSError as exc:
            self.target.close()
            raise AnyTalkError(f"--merge-vmc {listen_host}:{listen_port}: cannot listen "
                               f"({exc.strerror or exc}); is another program (the app?) on that "
                               "port? choose a free port and set it in the tracker") from None
        sock.settimeout(0.1)  # wake up to notice close()
        return sock

    def bind(self, shape_names: Sequence[str]) -> None:
        """Map our frame's columns to the mouth channels; build our own mouth frame."""
        super().bind(shape_names)
        mouth = MouthValues(shape_names, self.shapes)
        if not mouth.send_names:
            raise AnyTalkError("--merge-vmc: the model has no mouth or jaw shapes (ARKit names "
                               "or the VRM vowels A I U E O) to merge; use the plain VMC output")
        self._ours = None  # slots change with the layout
        self.mouth = mouth
        self.patcher = MouthPatcher(mouth.slot)
        self._prefix = [osc_string("/VMC/Ext/Blend/Val") + osc_string(",sf") + osc_string(n)
                        for n in mouth.send_names]
        self._apply = osc_message("/VMC/Ext/Blend/Apply")
        self._tmpl = FloatTemplate(bundle_parts([[p, None] for p in self._prefix] + [[self._apply]]))

    # -- our frames (the pipeline thread)
    def send(self, frame: Frame) -> None:
        ours = self.mouth.values(frame.weights)
        now = self._clock()
        self._ours, self._ours_at = ours, now  # one reference swap: the relay thread reads it whole
        self.frames += 1
        if now - self._tracker_at > self.tracker_timeout:
            vals = self.mouth.send_values(ours)
            with self._lock:
                if self.bundle:
                    self.target.send(self._tmpl.fill(vals))
                else:
                    for p, v in zip(self._prefix, vals):
                        self.target.send(p + struct.pack(">f", v))
                    self.target.send(self._apply)
            self.own_frames += 1

    # -- the tracker's datagrams (the relay thread)
    def _serve(self) -> None:
        try:
            self._relay_loop()
        finally:
            self.cpu_s = time.thread_time()  # this thread's CPU time, for bench relay

    def _relay_loop(self) -> None:
        buf = bytearray(MAX_DATAGRAM)
        view = memoryview(buf)
        sock, patcher = self.sock, self.patcher
        while not self._stop.is_set():
            try:
                n = sock.recv_into(buf)
            except TimeoutError:
                continue
            except OSError:
                break
            now = self._clock()
            self._tracker_at = now
            ours = self._ours if now - self._ours_at <= self.audio_timeout else None
            if patcher is not self.patcher:  # re-bound to another layout
                patcher = self.patcher
            k, ok = patcher.patch(buf, n, ours)
            # Counted before the send: whoever has received the datagram sees it counted.
            self.relayed += 1
            self.replaced += k
            if not ok:
                self.malformed += 1
            if ours is None:
                self.passed_own_mouth += 1
            with self._lock:
                self.target.send(view[:n])

    @property
    def tracker_active(self) -> bool:
        """Whether a tracker datagram arrived within ``tracker_timeout``."""
        return self._clock() - self._tracker_at <= self.tracker_timeout

    def close(self) -> None:
        """Stop relaying; close both sockets."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self.sock.close()
        self.target.close()

    def stats(self) -> dict:
        return {"sink": self.label, "frames": self.frames, "packets": self.target.packets,
                "send_errors": self.target.errors, "relayed": self.relayed,
                "mouth_replaced": self.replaced, "relayed_with_tracker_mouth": self.passed_own_mouth,
                "own_mouth_frames": self.own_frames, "malformed": self.malformed}


def merge_relay_sinks(listen: str, targets: Sequence[tuple[str, str]], sinks: list[Sink], *,
                      vmc_shapes: str = "both", bundle: bool = True,
                      warn: Warn = stderr_warn) -> list[Sink]:
    """``sinks`` (one per ``(protocol, target)``) with the VMC target's sink replaced by a
    :class:`VmcMergeRelay` listening on ``listen``; exactly one VMC target is needed.
    On an error every sink is closed before it is raised."""
    from anytalk_rt.runtime.sinks.base import parse_target

    try:
        lhost, lport = parse_listen(listen)
        vmc = [i for i, (p, _) in enumerate(targets) if p == "vmc"]
        if len(vmc) != 1:
            raise AnyTalkError(f"--merge-vmc relays the tracker to one VMC app; give exactly one "
                               f"--osc HOST:PORT --protocol vmc (got {len(vmc)})")
        i = vmc[0]
        host, port = parse_target(targets[i][1], "vmc")
        relay = VmcMergeRelay(lhost, lport, host, port, shapes=vmc_shapes, bundle=bundle, warn=warn)
    except BaseException:
        for s in sinks:
            s.close()
        raise
    sinks[i].close()
    out = list(sinks)
    out[i] = relay
    return out
