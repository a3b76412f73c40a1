"""VTube Studio sink: mouth parameters over its public websocket API (default
ws://127.0.0.1:8001), the messages in :mod:`~anytalk_rt.runtime.sinks.vts_protocol`.

The audio path only computes the parameter values (:mod:`~anytalk_rt.runtime.sinks.vts_map`,
one small matrix product) and leaves them in a one-slot mailbox; it never touches the
socket. A worker thread owns the connection: connect, ``APIStateRequest``, authenticate
(saved token, else ``AuthenticationTokenRequest`` and the user's "Allow" click), then
send the newest values as ``InjectParameterDataRequest`` — values that arrived while a
send was in progress are replaced by newer ones (counted as ``dropped``), and the last
values are re-sent every ``resend_interval`` s (VTube Studio wants them at least once a
second). When VTube Studio closes or restarts, the worker reconnects with a growing
back-off (``backoff_min`` .. ``backoff_max`` s) and reuses the token. Outages are
logged once ("... unreachable, retrying" / "... connected").
"""
from __future__ import annotations

import itertools
import json
import threading
import time
from typing import Sequence

import numpy as np
from websockets.exceptions import WebSocketException
from websockets.sync.client import ClientConnection, connect

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.runtime.sinks.base import DEFAULT_PORTS, Frame, Sink, Warn, stderr_warn
from anytalk_rt.runtime.sinks.vts_map import VtsMapping, load_map
from anytalk_rt.runtime.sinks.vts_protocol import ERROR_USER_DENIED, TokenStore, plugin_identity, request


class _Denied(Exception):
    """The user refused the plugin in VTube Studio (wait long before asking again)."""


class VtubeStudioSink(Sink):
    """Mouth parameters to VTube Studio from a worker thread (see module docstring)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["vtubestudio"],
                 map_path: str | None = None, weight: float = 1.0, face_found: bool = False,
                 tokens: TokenStore | None = None, warn: Warn = stderr_warn,
                 resend_interval: float = 0.5, backoff_min: float = 0.5, backoff_max: float = 5.0):
        if not (0.0 <= weight <= 1.0):
            raise AnyTalkError(f"--vts-weight must be in [0, 1], got {weight:g}")
        self.address = f"{host}:{port}" if ":" not in host else f"[{host}]:{port}"
        self.url = f"ws://{self.address}"
        self.label = f"vtubestudio {self.url}"
        self.mapping = VtsMapping(load_map(map_path), self.label)
        self.mapping.bind(self.names_in)
        self.weight = float(weight)
        self.face_found = bool(face_found)
        self.tokens = tokens if tokens is not None else TokenStore()
        self.warn = warn
        self.resend_interval = float(resend_interval)
        self.backoff_min, self.backoff_max = float(backoff_min), float(backoff_max)
        self.frames = 0
        self.sent = 0
        self.dropped = 0
        self.connects = 0
        self.errors = 0
        self.connected = False
        self._ids = itertools.count(1)
        self._cv = threading.Condition()
        self._pending: np.ndarray | None = None
        self._stop = threading.Event()
        self._reported: set = set()
        self._thread = threading.Thread(target=self._run, name="vtubestudio", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ audio side
    def bind(self, shape_names: Sequence[str]) -> None:
        """Resolve the mapping against the model's shapes (refuses missing shapes)."""
        self.mapping.bind(shape_names)
        super().bind(shape_names)

    def send(self, frame: Frame) -> None:
        """Hand the frame's values to the worker; never blocks on the network."""
        values = self.mapping.values(frame.weights)
        with self._cv:
            if self._pending is not None:
                self.dropped += 1  # the worker has not sent the previous one: newest wins
            self._pending = values
            self._cv.notify()
        self.frames += 1

    def close(self) -> None:
        """Stop the worker (it closes the connection) and wait briefly for it."""
        self._stop.set()
        with self._cv:
            self._cv.notify()
        self._thread.join(timeout=5.0)

    def stats(self) -> dict:
        return {"sink": self.label, "frames": self.frames, "sent": self.sent,
                "dropped": self.dropped, "connects": self.connects, "send_errors": self.errors}

    # ------------------------------------------------------------ worker side
    def _run(self) -> None:
        backoff = self.backoff_min
        down_reported = False
        while not self._stop.is_set():
            authenticated = False
            try:
                with connect(self.url, proxy=None, open_timeout=3.0, close_timeout=1.0,
                             compression=None, ping_interval=None) as ws:
                    self._authenticate(ws)
                    authenticated = True
                    self.connects += 1
                    self.connected = True
                    down_reported = False
                    backoff = self.backoff_min
                    self.warn(f"{self.label} connected")
                    self._stream(ws)
            except _Denied:  # asking again would pop the question up again: stay idle
                self.warn(f"{self.label}: the plugin was denied in VTube Studio; nothing is sent "
                          "to it in this run (run again and click \"Allow\")")
                self.errors += 1
                self._stop.wait()
                break
            except (OSError, TimeoutError, WebSocketException, ValueError) as exc:
                if self._stop.is_set():
                    break
                self.errors += 1
                if self.connected or not down_reported:
                    what = "lost" if self.connected else "unreachable"
                    hint = "" if self.connected or self.connects else \
                        " (is VTube Studio running with \"Start API (allow plugins)\" on, on this port?)"
                    self.warn(f"{self.label} {what} ({type(exc).__name__}: {exc}){hint}; retrying")
                    down_reported = True
            finally:
                self.connected = False
            if not authenticated:
                backoff = min(backoff * 2, self.backoff_max)
            self._stop.wait(backoff if not authenticated else self.backoff_min)

    def _call(self, ws: ClientConnection, message_type: str, data: dict | None = None,
              timeout: float | None = 5.0) -> dict:
        """Send one request and wait for its response (other messages are skipped)."""
        rid = f"anytalk-{next(self._ids)}"
        ws.send(request(message_type, rid, data))
        end = None if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set():
            wait = 0.25 if end is None else min(0.25, end - time.monotonic())
            if wait <= 0:
                raise TimeoutError(f"no answer to {message_type}")
            try:
                msg = json.loads(ws.recv(timeout=wait))
            except TimeoutError:
                continue
            if isinstance(msg, dict) and msg.get("requestID") == rid:
                if msg.get("messageType") == "APIError":
                    err = msg.get("data") or {}
                    if err.get("errorID") == ERROR_USER_DENIED:
                        raise _Denied()
                    raise ValueError(f"{message_type}: VTube Studio error {err.get('errorID')}: "
                                     f"{err.get('message')}")
                return msg.get("data") or {}
            self._check(msg)
        raise TimeoutError("stopping")

    def _authenticate(self, ws: ClientConnection) -> None:
        state = self._call(ws, "APIStateRequest")
        if state.get("currentSessionAuthenticated"):
            return
        token = self.tokens.load(self.address)
        for _ in range(2):  # a saved token may have been revoked: then ask once for a new one
            if token is None:
                self.warn(f"{self.label}: click \"Allow\" in VTube Studio to let AnyTalk-RT "
                          "drive the mouth (asked once; the token is saved)")
                got = self._call(ws, "AuthenticationTokenRequest", plugin_identity(), timeout=None)
                token = got.get("authenticationToken")
                if not isinstance(token, str) or not token:
                    raise ValueError("AuthenticationTokenResponse without a token")
                self.tokens.save(self.address, token)
            reply = self._call(ws, "AuthenticationRequest",
                               {**plugin_identity(), "authenticationToken": token})
            if reply.get("authenticated"):
                return
            self.tokens.save(self.address, None)
            token = None
        raise ValueError("VTube Studio refused the new token")

    def _take(self) -> np.ndarray | None:
        """The newest values, or None after ``resend_interval`` s without new ones."""
        with self._cv:
            if self._pending is None and not self._stop.is_set():
                self._cv.wait(self.resend_interval)
            values, self._pending = self._pending, None
        return values

    def _stream(self, ws: ClientConnection) -> None:
        last: np.ndarray | None = None
        while not self._stop.is_set():
            values = self._take()
            if values is not None:
                last = values
            if last is None or self._stop.is_set():
                continue
            params = [{"id": pid, "value": round(v, 5) + 0.0, "weight": self.weight}  # no -0.0
                      for pid, v in zip(self.mapping.ids, last.tolist())]
            ws.send(request("InjectParameterDataRequest", "anytalk-inject",
                            {"faceFound": self.face_found, "mode": "set", "parameterValues": params}))
            self.sent += 1
            while True:  # drain the answers without waiting: only errors matter
                try:
                    self._check(json.loads(ws.recv(timeout=0)))
                except TimeoutError:
                    break

    def _check(self, msg) -> None:
        """Log each kind of API error once (e.g. a mapped parameter VTube Studio lacks)."""
        if isinstance(msg, dict) and msg.get("messageType") == "APIError":
            err = msg.get("data") or {}
            key = (err.get("errorID"), err.get("message"))
            self.errors += 1
            if key not in self._reported:
                self._reported.add(key)
                self.warn(f"{self.label}: VTube Studio error {key[0]}: {key[1]}")
