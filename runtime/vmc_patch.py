"""Patch our mouth values into a face tracker's VMC datagram, in place.

A VMC datagram is one OSC message or an OSC bundle (``#bundle``, 8-byte time tag, then
size-prefixed elements, which may be bundles again). :meth:`MouthPatcher.patch` walks
the bundle structure and, for each ``/VMC/Ext/Blend/Val ,sf NAME VALUE`` message whose
name is a mouth channel (:mod:`anytalk_rt.runtime.vmc_mouth`), overwrites the 4 bytes
of VALUE with ours. Nothing else is touched: every other byte of the datagram (other
messages, the time tags, bones, ``/VMC/Ext/Blend/Apply``, root) stays identical and in
its order, and the datagram keeps its length.

Speed: the relay forwards on its receive thread, so the per-packet work must stay far
below the 5 ms budget. A message is parsed with python-osc
(:class:`pythonosc.osc_message.OscMessage`) only the first time its bytes before the
value are seen; after that the slot is one dict lookup keyed by those bytes (the
address, type tags and name). A datagram that is not valid OSC is left as it is
(counted by the relay).
"""
from __future__ import annotations

import struct
from collections.abc import Callable, Sequence

from pythonosc.osc_message import OscMessage, ParseError

_VAL = b"/VMC/Ext/Blend/Val\0\0"  # the address, OSC-padded
_BUNDLE = b"#bundle\0"
_SIZE = struct.Struct(">i")
_FLOAT = struct.Struct(">f")
#: Distinct message heads remembered; a tracker sends a fixed set, so this is only a bound.
CACHE_MAX = 4096


class MouthPatcher:
    """Finds the mouth ``Blend/Val`` messages of datagrams and writes our values in.

    ``slot_of(name)`` gives the slot of a channel name in the value lists passed to
    :meth:`patch` (None: not ours)."""

    def __init__(self, slot_of: Callable[[str], int | None]):
        self._slot_of = slot_of
        self._cache: dict[bytes, int] = {}

    def _slot(self, buf: bytearray, start: int, end: int) -> int:
        head = bytes(buf[start:end - 4])
        slot = self._cache.get(head)
        if slot is None:
            slot = -1
            try:
                msg = OscMessage(bytes(buf[start:end]))
                p = msg.params
                if (msg.address == "/VMC/Ext/Blend/Val" and len(p) == 2 and isinstance(p[0], str)
                        and isinstance(p[1], float) and head.endswith(_pad(p[0]))):
                    s = self._slot_of(p[0])
                    slot = -1 if s is None else s
            except (ParseError, ValueError, IndexError, struct.error):
                slot = -1
            if len(self._cache) >= CACHE_MAX:
                self._cache.clear()
            self._cache[head] = slot
        return slot

    def patch(self, buf: bytearray, n: int, values: Sequence[float] | None) -> tuple[int, bool]:
        """Write ``values`` (by slot) into the first ``n`` bytes of ``buf``.

        Returns (mouth messages replaced, datagram well-formed). With ``values`` None
        nothing is written; the datagram is still checked."""
        return self._walk(buf, 0, n, values, 0)

    def _walk(self, buf: bytearray, start: int, end: int, values, depth: int) -> tuple[int, bool]:
        if not buf.startswith(_BUNDLE, start):
            return self._message(buf, start, end, values), True
        if depth > 8 or end - start < 16:
            return 0, False
        # One flat loop over the elements (a tracker frame holds ~100): no slicing of
        # elements that are not Blend/Val, one dict lookup for those that are.
        unpack, cache, pack = _SIZE.unpack_from, self._cache, _FLOAT.pack_into
        pos, done = start + 16, 0
        while pos < end:
            if pos + 4 > end:
                return done, False
            size = unpack(buf, pos)[0]
            pos += 4
            stop = pos + size
            if size < 0 or size % 4 or stop > end:
                return done, False
            if buf.startswith(_VAL, pos):
                if size >= 32:
                    slot = cache.get(bytes(buf[pos:stop - 4]))
                    if slot is None:
                        slot = self._slot(buf, pos, stop)
                    if slot >= 0 and values is not None:
                        pack(buf, stop - 4, values[slot])
                        done += 1
            elif buf.startswith(_BUNDLE, pos):
                k, ok = self._walk(buf, pos, stop, values, depth + 1)
                done += k
                if not ok:
                    return done, False
            pos = stop
        return done, True

    def _message(self, buf: bytearray, start: int, end: int, values) -> int:
        if end - start < 32 or not buf.startswith(_VAL, start):
            return 0
        slot = self._slot(buf, start, end)
        if slot < 0 or values is None:
            return 0
        _FLOAT.pack_into(buf, end - 4, values[slot])
        return 1


def _pad(name: str) -> bytes:
    b = name.encode("utf-8") + b"\0"
    return b + b"\0" * (-len(b) % 4)
