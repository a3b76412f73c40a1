"""What every live sink shares: the :class:`Frame`, the :class:`Sink` base class and the
UDP transport.

All UDP sinks send their datagrams from a non-blocking socket *connected* to the
target, so an unreachable receiver shows up as an error on a later send (Linux
reports ICMP port-unreachable as ``ECONNREFUSED``). Errors are counted and logged
once per outage ("... unreachable, continuing" / "... reachable again"); they never
stop the stream. (VTube Studio's sink speaks TCP websockets from its own thread instead:
``sinks.vtubestudio``.)

**Models with their own shape names** (retargeted rigs, ``docs/RETARGET.md``): the
pipeline calls :meth:`Sink.bind` with the names of the frame's columns — the 52 ARKit
names for ARKit models, otherwise the model's own names in its own order. VMC then
sends the model's names (VRM preset names such as ``aa``/``blinkLeft`` in their VRM0
spelling ``A``/``Blink_L``; ``--vmc-shapes vrm`` keeps only the presets), plain OSC
sends its own names (``single``: the model's order), the CSV recorder writes the
plain layout (``time`` + the model's names), Live Link and iFacialMocap refuse with a
one-line error (they only carry the 52 ARKit shapes) and VTube Studio needs a
``--vts-map`` table over the model's names.

Speed: every datagram of a frame is a precomputed byte template; per frame only the
big-endian floats are written into it (one numpy scatter) and it is sent with one
``send`` — no per-shape Python work on the hot path.
"""
from __future__ import annotations

import errno
import socket
import sys
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52, reorder_to
from anytalk_rt.errors import AnyTalkError

#: Default port of each network protocol (UDP; VTube Studio: its websocket API's TCP port).
DEFAULT_PORTS = {"vmc": 39539, "osc": 9000, "livelink": 11111, "ifacialmocap": 49983,
                 "vtubestudio": 8001}
PROTOCOLS = tuple(DEFAULT_PORTS)

Warn = Callable[[str], None]


def stderr_warn(msg: str) -> None:
    """The default warning hook: one line on stderr."""
    print(f"warning: {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Frame:
    """One output frame: ``index`` at audio time ``time`` (s), ``weights`` float32 over
    the names the sinks were bound to (default: the 52 ARKit shapes in Apple's order,
    :data:`anytalk_rt.arkit.ARKIT_52`)."""

    index: int
    time: float
    weights: np.ndarray
    shown_time: float | None = None
    """Audio time of the pose the weights show, when it is not ``time`` (held frames)."""

    @property
    def pose_time(self) -> float:
        """Audio time of the pose the weights show (latency is measured from it)."""
        return self.time if self.shown_time is None else self.shown_time


def arkit_vector(names: Sequence[str], weights: np.ndarray) -> np.ndarray:
    """Reorder ``weights`` over ``names`` into the 52 ARKit shapes (missing ones = 0)."""
    idx = reorder_to(names, ARKIT_52)
    w = np.asarray(weights, dtype=np.float32)
    out = np.zeros(len(ARKIT_52), dtype=np.float32)
    for k, i in enumerate(idx):
        if i is not None:
            out[k] = w[i]
    return out


def is_arkit_layout(names: Sequence[str]) -> bool:
    """True when ``names`` are exactly :data:`ARKIT_52` (the pipeline's ARKit frames)."""
    return list(names) == list(ARKIT_52)


def require_arkit_layout(label: str, protocol: str, names: Sequence[str]) -> None:
    """Refuse a model whose shapes are not the 52 ARKit ones, for a protocol that carries only
    those (one line naming the sink and the protocols that carry a rig's own names)."""
    if not is_arkit_layout(names):
        raise AnyTalkError(
            f"{label}: {protocol} carries the 52 ARKit blendshapes, but this model "
            f"has its own shape names ({', '.join(list(names)[:4])}...); "
            "use --protocol vmc or osc for it")


# ---------------------------------------------------------------- transport
def parse_target(text: str, protocol: str) -> tuple[str, int]:
    """``HOST:PORT``, ``HOST`` or ``:PORT`` -> (host, port) with the protocol's default."""
    if protocol not in DEFAULT_PORTS:
        raise AnyTalkError(f"--protocol {protocol!r}: choose one of {', '.join(PROTOCOLS)}")
    t = text.strip()
    if not t:  # an empty --osc is a mistake (an unset variable?), not "the default target"
        raise AnyTalkError(f"--osc {text!r}: empty target; write HOST:PORT (e.g. "
                           f"127.0.0.1:{DEFAULT_PORTS[protocol]}) or leave --osc out for the default")
    host, port = t, DEFAULT_PORTS[protocol]
    if t.startswith("["):  # [ipv6]:port
        end = t.find("]")
        host = t[1:end]
        rest = t[end + 1:]
        if rest.startswith(":"):
            port = rest[1:]
    elif t.count(":") == 1:
        host, port = t.split(":")
    host = host or "127.0.0.1"
    try:
        port = int(port)
    except ValueError:
        raise AnyTalkError(f"--osc {text!r}: port {port!r} is not a number (write HOST:PORT)") from None
    if not 0 < port < 65536:
        raise AnyTalkError(f"--osc {text!r}: port must be 1-65535")
    return host, port


class UdpTarget:
    """A non-blocking UDP socket connected to one receiver; send errors are counted."""

    def __init__(self, host: str, port: int, label: str, warn: Warn = stderr_warn,
                 recover_after: float = 1.0):
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise AnyTalkError(f"{label}: cannot resolve host {host!r} ({exc.strerror}); "
                               "check --osc HOST:PORT") from None
        family, _, _, _, addr = infos[0]
        self.addr = addr
        self.label = label
        self.warn = warn
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.packets = 0
        self.errors = 0
        self._down = False
        self._last_error = 0.0
        # A send "succeeds" even to a closed port (the ICMP error arrives later), so
        # only an error-free stretch this long counts as reachable again.
        self.recover_after = float(recover_after)
        try:
            self.sock.connect(addr)
        except OSError as exc:  # e.g. network unreachable at start: keep trying on send
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self._last_error = time.monotonic()
        if not self._down:
            self._down = True
            reason = errno.errorcode.get(exc.errno or 0, str(exc))
            self.warn(f"{self.label} unreachable ({reason}); continuing, will keep sending")

    def send(self, data: bytes) -> bool:
        """Send one datagram; returns False (and counts) on any socket error."""
        try:
            self.sock.send(data)
        except BlockingIOError:
            self.errors += 1  # socket buffer full: drop this datagram, never block
            return False
        except OSError as exc:
            self.errors += 1
            if exc.errno == errno.EDESTADDRREQ or exc.errno == errno.ENOTCONN:
                try:
                    self.sock.connect(self.addr)
                except OSError:
                    pass
            self._fail(exc)
            return False
        self.packets += 1
        if self._down and time.monotonic() - self._last_error >= self.recover_after:
            self._down = False
            self.warn(f"{self.label} reachable again")
        return True

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


# ---------------------------------------------------------------- sinks
class Sink:
    """Base class: ``send(frame)`` for every frame, ``close()`` once."""

    label = "sink"
    frames = 0
    #: Names of the frames' weight columns (set by :meth:`bind`).
    names_in: list[str] = list(ARKIT_52)

    def bind(self, shape_names: Sequence[str]) -> None:
        """Declare the frames' columns: :data:`ARKIT_52` or a model's own names.

        Called by the pipeline before the first frame; raises :class:`AnyTalkError`
        when the sink cannot carry those shapes."""
        self.names_in = list(shape_names)

    def send(self, frame: Frame) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Release resources."""

    def stats(self) -> dict:
        """Counters for the summary."""
        return {"sink": self.label, "frames": self.frames}


class UdpSink(Sink):
    """A sink that sends its frames to one UDP receiver (:class:`UdpTarget`)."""

    def __init__(self, host: str, port: int, protocol: str, warn: Warn):
        self.label = f"{protocol} {host}:{port}"
        self.target = UdpTarget(host, port, self.label, warn)
        self.frames = 0

    def close(self) -> None:
        self.target.close()

    def stats(self) -> dict:
        return {"sink": self.label, "frames": self.frames, "packets": self.target.packets,
                "send_errors": self.target.errors}
