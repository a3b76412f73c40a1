"""A local VTube Studio stand-in: a real websockets server speaking the public API's
documented schema (github.com/DenchiSoft/VTubeStudio README, "API Details").

It checks every request's envelope (apiName, apiVersion, requestID 1..64 ASCII,
messageType) and the fields of APIStateRequest, AuthenticationTokenRequest (plugin name
and developer 3..32 characters), AuthenticationRequest (same names + the token it issued)
and InjectParameterDataRequest (authenticated session, faceFound bool, mode set/add,
parameterValues with known ids, values within +-1e6, weight 0..1). Anything else is
recorded in ``problems`` and answered with an ``APIError``.
"""
from __future__ import annotations

import json
import threading
import time

import pytest

#: The default input parameters the stand-in knows (a parameter VTube Studio lacks is an error).
KNOWN_PARAMS = frozenset({
    "FacePositionX", "FacePositionY", "FacePositionZ", "FaceAngleX", "FaceAngleY", "FaceAngleZ",
    "MouthSmile", "MouthOpen", "Brows", "TongueOut", "EyeOpenLeft", "EyeOpenRight", "EyeLeftX",
    "EyeLeftY", "EyeRightX", "EyeRightY", "CheekPuff", "BrowLeftY", "BrowRightY", "MouthX",
})


class FakeVtubeStudio:
    """Serves the API on 127.0.0.1:``port`` (0: a free one) until :meth:`stop`."""

    def __init__(self, port: int = 0, token: str = "token-0123456789", deny: bool = False):
        from websockets.sync.server import serve

        self.token = token
        self.deny = deny  # the user clicks "Deny" on every token request
        self.problems: list[str] = []
        self.messages: list[tuple[float, str, dict]] = []  # (arrival, messageType, data)
        self.token_requests = 0
        self._conns: list = []
        self.server = serve(self._handle, "127.0.0.1", port, compression=None)
        self.port = self.server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._thread.start()

    def injections(self) -> list[tuple[float, dict]]:
        """(arrival time, data) of every InjectParameterDataRequest accepted."""
        return [(t, d) for t, k, d in self.messages if k == "InjectParameterDataRequest"]

    def wait_for(self, cond, timeout: float = 5.0) -> bool:
        """Poll ``cond()`` until true or timeout."""
        end = time.monotonic() + timeout
        while not cond() and time.monotonic() < end:
            time.sleep(0.01)
        return bool(cond())

    def _problem(self, text: str) -> dict:
        self.problems.append(text)
        return {"errorID": 2, "message": text}

    def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        self._conns.append(ws)
        authed = False
        for raw in ws:
            msg = json.loads(raw)
            rid = msg.get("requestID")
            kind = msg.get("messageType")
            data = msg.get("data") or {}
            err = None
            if msg.get("apiName") != "VTubeStudioPublicAPI" or msg.get("apiVersion") != "1.0":
                err = self._problem(f"bad envelope {msg}")
            elif not (isinstance(rid, str) and 1 <= len(rid) <= 64 and rid.isascii()):
                err = self._problem(f"bad requestID {rid!r}")
            self.messages.append((time.monotonic(), kind, data))
            reply: dict = {}
            names_ok = all(isinstance(data.get(k), str) and 3 <= len(data[k]) <= 32
                           for k in ("pluginName", "pluginDeveloper"))
            if err:
                pass
            elif kind == "APIStateRequest":
                reply = {"active": True, "vTubeStudioVersion": "1.28.0",
                         "currentSessionAuthenticated": authed}
            elif kind == "AuthenticationTokenRequest":
                if not names_ok:
                    err = self._problem(f"token request without plugin name/developer: {data}")
                elif self.deny:
                    self.token_requests += 1
                    err = {"errorID": 50, "message": "User has denied API access for your plugin."}
                else:
                    self.token_requests += 1
                    self.identity = (data["pluginName"], data["pluginDeveloper"])
                    reply = {"authenticationToken": self.token}
            elif kind == "AuthenticationRequest":
                if not names_ok or not isinstance(data.get("authenticationToken"), str):
                    err = self._problem(f"bad authentication request: {data}")
                else:
                    authed = data["authenticationToken"] == self.token
                    reply = {"authenticated": authed, "reason": "ok" if authed else "invalid token"}
            elif kind == "InjectParameterDataRequest":
                err = self._check_injection(data, authed)
            else:
                err = self._problem(f"unexpected request {kind}")
            out = {"apiName": "VTubeStudioPublicAPI", "apiVersion": "1.0",
                   "timestamp": int(time.time() * 1000), "requestID": rid,
                   "messageType": "APIError" if err else str(kind).replace("Request", "Response"),
                   "data": err or reply}
            try:
                ws.send(json.dumps(out))
            except ConnectionClosed:  # the plugin hung up while we answered
                return

    def _check_injection(self, data: dict, authed: bool) -> dict | None:
        if not authed:
            return self._problem("injection before authentication")
        if not isinstance(data.get("faceFound"), bool) or data.get("mode") not in ("set", "add"):
            return self._problem(f"bad faceFound/mode: {data}")
        values = data.get("parameterValues")
        if not isinstance(values, list) or not values:
            return self._problem("parameterValues must be a non-empty list")
        for p in values:
            if p.get("id") not in KNOWN_PARAMS:
                return {"errorID": 453, "message": f"Parameter {p.get('id')} not found."}
            v, w = p.get("value"), p.get("weight", 1.0)
            if not isinstance(v, (int, float)) or not -1e6 <= v <= 1e6 or not 0 <= w <= 1:
                return self._problem(f"bad value/weight {p}")
        return None

    def stop(self) -> None:
        """Close like a quitting VTube Studio: stop listening, drop every connection."""
        self.server.shutdown()
        for ws in self._conns:
            ws.close(1001, "VTube Studio closed")
        self._thread.join(timeout=5)


@pytest.fixture
def fake_vts():
    """A running :class:`FakeVtubeStudio` on a free port (stopped afterwards)."""
    pytest.importorskip("websockets")
    vts = FakeVtubeStudio()
    yield vts
    vts.stop()
