"""VTube Studio public API: the JSON messages this project sends and the token store.

Every request is ``{"apiName": "VTubeStudioPublicAPI", "apiVersion": "1.0", "requestID",
"messageType", "data"}``; every response echoes ``requestID`` and carries ``messageType``
(``APIError`` with ``data.errorID``/``data.message`` on failure) and ``data``. The
messages used (github.com/DenchiSoft/VTubeStudio, README "API Details"):

* ``APIStateRequest`` -> ``data.currentSessionAuthenticated``;
* ``AuthenticationTokenRequest`` {pluginName, pluginDeveloper} -> ``data.authenticationToken``
  (VTube Studio shows the user an "allow this plugin?" popup first);
* ``AuthenticationRequest`` {pluginName, pluginDeveloper, authenticationToken} ->
  ``data.authenticated`` (false: the token was revoked; ask for a new one);
* ``InjectParameterDataRequest`` {faceFound, mode: "set", parameterValues: [{id, value,
  weight}]}: values must be re-sent at least once a second or VTube Studio hands the
  parameter back to its own tracking.

The token is kept per VTube Studio address in ``vtubestudio-token.json`` in the user's
config folder (:func:`config_dir`), file mode 0600, and reused on every later connection,
so the user allows the plugin once.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from anytalk_rt.atomic import atomic_target

API_NAME = "VTubeStudioPublicAPI"
API_VERSION = "1.0"
#: Shown in VTube Studio's popup and its plugin list (3..32 characters each).
PLUGIN_NAME = "AnyTalk-RT"
PLUGIN_DEVELOPER = "AnyTalk-RT project"
#: errorID VTube Studio answers when the user clicked "Deny".
ERROR_USER_DENIED = 50
TOKEN_FILE = "vtubestudio-token.json"


def request(message_type: str, request_id: str, data: dict | None = None) -> str:
    """One API request as JSON text (the ``data`` object omitted when None)."""
    msg = {"apiName": API_NAME, "apiVersion": API_VERSION, "requestID": request_id,
           "messageType": message_type}
    if data is not None:
        msg["data"] = data
    return json.dumps(msg, separators=(",", ":"))


def plugin_identity() -> dict:
    """The ``pluginName``/``pluginDeveloper`` pair both authentication requests carry."""
    return {"pluginName": PLUGIN_NAME, "pluginDeveloper": PLUGIN_DEVELOPER}


def config_dir() -> Path:
    """``$XDG_CONFIG_HOME/anytalk-rt``, else ``~/.config/anytalk-rt`` (not created here)."""
    base = os.environ.get("XDG_CONFIG_HOME") or ""
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".config"
    return root / "anytalk-rt"


class TokenStore:
    """Authentication tokens by VTube Studio address (``host:port``), in a 0600 JSON file."""

    def __init__(self, path: Path | None = None):
        self.path = Path(path) if path is not None else config_dir() / TOKEN_FILE

    def _all(self) -> dict:
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}  # none yet, or unreadable: VTube Studio will simply ask again
        tokens = data.get("tokens") if isinstance(data, dict) else None
        return {k: v for k, v in tokens.items() if isinstance(v, str)} if isinstance(tokens, dict) else {}

    def load(self, address: str) -> str | None:
        """The saved token for ``address``, or None."""
        return self._all().get(address)

    def save(self, address: str, token: str | None) -> None:
        """Save (or, with None, forget) the token for ``address``; the file stays 0600."""
        tokens = self._all()
        if token is None:
            tokens.pop(address, None)
        else:
            tokens[address] = token
        self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        text = json.dumps({**plugin_identity(), "tokens": tokens}, indent=1) + "\n"
        with atomic_target(self.path) as tmp:
            os.chmod(tmp, 0o600)  # before the secret is written
            tmp.write_text(text, encoding="utf-8")
