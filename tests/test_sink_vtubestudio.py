"""VTube Studio sink against a local websockets server speaking the documented API schema
(tests/fixtures_vtubestudio.py): authentication and token reuse, injections with the
mapping, re-sends at least once a second, reconnect after a restart, a non-blocking audio
path."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("websockets")

from anytalk_rt.arkit import ARKIT_52  # noqa: E402
from anytalk_rt.cli import main  # noqa: E402
from anytalk_rt.errors import AnyTalkError  # noqa: E402
from anytalk_rt.runtime.sinks.base import DEFAULT_PORTS, Frame, parse_target  # noqa: E402
from anytalk_rt.runtime.sinks.vts_map import DEFAULT_MAP, load_map  # noqa: E402
from anytalk_rt.runtime.sinks.vts_protocol import TokenStore, config_dir  # noqa: E402
from anytalk_rt.runtime.sinks.vtubestudio import VtubeStudioSink  # noqa: E402
from fixtures_vtubestudio import FakeVtubeStudio  # noqa: E402

J = ARKIT_52.index


def _frame(i: int, jaw: float, smile: float = 0.0) -> Frame:
    w = np.zeros(52, dtype=np.float32)
    w[J("jawOpen")], w[J("mouthClose")] = jaw, 0.1
    w[J("mouthSmileLeft")] = w[J("mouthSmileRight")] = smile
    return Frame(i, i / 60, w)


def _params(data: dict) -> dict[str, float]:
    return {p["id"]: p["value"] for p in data["parameterValues"]}


def _sink(port: int, log: list, **kw) -> VtubeStudioSink:
    return VtubeStudioSink("127.0.0.1", port, warn=log.append, backoff_min=0.05, backoff_max=0.2, **kw)


def test_vts_authenticates_injects_resends_and_reconnects(fake_vts, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    assert config_dir() == tmp_path / "cfg" / "anytalk-rt"
    log: list[str] = []
    sink = _sink(fake_vts.port, log, weight=0.8)
    sink.bind(ARKIT_52)
    try:
        assert fake_vts.wait_for(lambda: sink.connected)
        # token asked once, saved 0600 in the config folder
        token_file = tmp_path / "cfg" / "anytalk-rt" / "vtubestudio-token.json"
        assert fake_vts.token_requests == 1 and fake_vts.identity == ("AnyTalk-RT", "AnyTalk-RT project")
        assert stat.S_IMODE(os.stat(token_file).st_mode) == 0o600
        assert json.loads(token_file.read_text())["tokens"] == {f"127.0.0.1:{fake_vts.port}": fake_vts.token}
        kinds = [k for _, k, _ in fake_vts.messages]
        assert kinds[:3] == ["APIStateRequest", "AuthenticationTokenRequest", "AuthenticationRequest"]

        # a burst of frames: send() never waits, the newest values win
        took = []
        for i in range(200):
            t0 = time.perf_counter()
            sink.send(_frame(i, jaw=0.1 + 0.002 * i, smile=0.4))
            took.append(time.perf_counter() - t0)
        # no network wait (the worst case is a GIL hand-over on a busy machine, not a socket)
        assert np.median(took) < 0.0005 and max(took) < 0.05 and sink.stats()["frames"] == 200
        want = pytest.approx(1.5 * (0.1 + 0.002 * 199 - 0.1), abs=1e-4)
        assert fake_vts.wait_for(lambda: fake_vts.injections()
                                 and _params(fake_vts.injections()[-1][1])["MouthOpen"] == want)
        data = fake_vts.injections()[-1][1]
        assert data["faceFound"] is False and data["mode"] == "set"
        assert {p["weight"] for p in data["parameterValues"]} == {0.8}
        assert set(_params(data)) == {"MouthOpen", "MouthSmile", "MouthX", "CheekPuff", "TongueOut"}
        assert _params(data)["MouthSmile"] == pytest.approx(0.5 + 0.5 * 0.4, abs=1e-4)

        # no new frames: the last values are re-sent, never a gap of a second
        t_quiet = time.monotonic()
        time.sleep(2.2)
        quiet = [t for t, _ in fake_vts.injections() if t > t_quiet]
        gaps = np.diff([t_quiet, *quiet, time.monotonic()])
        assert len(quiet) >= 3 and gaps.max() < 1.0, gaps
        assert fake_vts.problems == []

        # VTube Studio quits: the audio path still never blocks; one warning for the outage
        port = fake_vts.port
        fake_vts.stop()
        assert fake_vts.wait_for(lambda: not sink.connected)
        for i in range(30):
            t0 = time.perf_counter()
            sink.send(_frame(i, jaw=0.3))
            assert time.perf_counter() - t0 < 0.05  # never the connect/back-off wait
            time.sleep(0.02)
        assert sum("lost" in m or "unreachable" in m for m in log) == 1, log

        # ... and comes back on the same port: reconnect, reuse the saved token
        again = FakeVtubeStudio(port=port, token=fake_vts.token)
        try:
            assert again.wait_for(lambda: again.injections(), timeout=5)
            assert again.token_requests == 0
            auth = [d for _, k, d in again.messages if k == "AuthenticationRequest"]
            assert auth and auth[0]["authenticationToken"] == fake_vts.token
            sink.send(_frame(0, jaw=0.5))
            assert again.wait_for(lambda: _params(again.injections()[-1][1])["MouthOpen"]
                                  == pytest.approx(0.6, abs=1e-4))
            assert again.problems == [] and sink.stats()["connects"] == 2
            assert sum("connected" in m for m in log) == 2, log
        finally:
            sink.close()
            again.stop()
    finally:
        sink.close()
    assert not sink._thread.is_alive()


def test_vts_revoked_token_is_replaced(fake_vts, tmp_path):
    store = TokenStore(tmp_path / "tokens.json")
    address = f"127.0.0.1:{fake_vts.port}"
    store.save(address, "revoked-token")
    sink = _sink(fake_vts.port, [], tokens=store)
    try:
        assert fake_vts.wait_for(lambda: sink.connected)
        assert fake_vts.token_requests == 1 and store.load(address) == fake_vts.token
    finally:
        sink.close()


def test_vts_denied_plugin_is_not_asked_again(tmp_path):
    vts = FakeVtubeStudio(deny=True)
    log: list[str] = []
    sink = _sink(vts.port, log, tokens=TokenStore(tmp_path / "t.json"))
    try:
        assert vts.wait_for(lambda: any("denied" in m for m in log))
        for i in range(20):
            sink.send(_frame(i, jaw=0.2))
            time.sleep(0.02)
        assert vts.token_requests == 1 and not vts.injections() and not sink.connected
        assert not (tmp_path / "t.json").exists()
    finally:
        sink.close()
        vts.stop()
    assert not sink._thread.is_alive()


_NO_WEBSOCKETS = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "websockets":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, _Block())
from anytalk_rt.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_cli_without_websockets_names_the_extra(lowlatency_model, live_wav, tmp_path):
    rec = tmp_path / "rec.csv"
    p = subprocess.run([sys.executable, "-c", _NO_WEBSOCKETS, "live", "--input-wav", str(live_wav),
                        "--model", str(lowlatency_model), "--protocol", "vtubestudio", "--record", str(rec)],
                       capture_output=True, text=True, timeout=120, check=False)
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1, p.stderr
    assert "websockets" in err[0] and "anytalk-rt[vtubestudio]" in err[0] and not rec.exists()


def test_vts_unknown_parameter_is_reported_once_and_streaming_goes_on(fake_vts, tmp_path):
    custom = tmp_path / "map.json"
    custom.write_text(json.dumps({"parameters": {
        "MouthOpen": {"terms": {"jawOpen": 1.0}},
        "NoSuchParam": {"terms": {"tongueOut": 1.0}}}}))
    log: list[str] = []
    sink = _sink(fake_vts.port, log, map_path=str(custom), tokens=TokenStore(tmp_path / "t.json"))
    try:
        for i in range(5):
            sink.send(_frame(i, jaw=0.2))
            time.sleep(0.05)
        assert fake_vts.wait_for(lambda: any("NoSuchParam" in m for m in log))
        assert sum("NoSuchParam" in m for m in log) == 1 and sink.connected
    finally:
        sink.close()


def test_vts_map_errors_are_one_line_and_refuse_missing_shapes(tmp_path):
    assert DEFAULT_PORTS["vtubestudio"] == 8001
    assert parse_target("127.0.0.1", "vtubestudio") == ("127.0.0.1", 8001)
    assert [r.id for r in load_map()] == ["MouthOpen", "MouthSmile", "MouthX", "CheekPuff", "TongueOut"]
    bad = tmp_path / "bad.json"
    for text, words in (("{", "not valid JSON"), ('{"parameters": {}}', "non-empty"),
                        ('{"parameters": {"MouthOpen": {"terms": {"jawOpen": "x"}}}}', "not a finite"),
                        ('{"parameters": {"MouthOpen": {"gain": 1}}}', "unknown keys")):
        bad.write_text(text)
        with pytest.raises(AnyTalkError, match=words) as exc:
            load_map(bad)
        assert "\n" not in str(exc.value)
    with pytest.raises(AnyTalkError, match="cannot read"):
        load_map(tmp_path / "missing.json")
    with pytest.raises(AnyTalkError, match="weight"):
        VtubeStudioSink("127.0.0.1", 1, weight=1.5)
    sink = VtubeStudioSink("127.0.0.1", 1, tokens=TokenStore(tmp_path / "t.json"), warn=lambda m: None)
    try:
        with pytest.raises(AnyTalkError, match="lacks"):
            sink.bind(["aa", "ih", "ou"])
    finally:
        sink.close()
    assert DEFAULT_MAP.is_file()


def test_cli_vts_map_missing_is_a_one_line_error(capsys, tmp_path, lowlatency_model):
    argv = ["live", "--model", str(lowlatency_model), "--input-wav", str(tmp_path / "none.wav"),
            "--osc", "127.0.0.1:1", "--protocol", "vtubestudio", "--vts-map", str(tmp_path / "m.json")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --vts-map") and "cannot read" in err[0], err


def test_cli_live_to_vtubestudio_and_ifacialmocap(fake_vts, lowlatency_model, live_wav, udp_receiver,
                                                 tmp_path):
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "cfg"))
    p = subprocess.run([sys.executable, "-m", "anytalk_rt", "live", "--input-wav", str(live_wav),
                        "--model", str(lowlatency_model), "--json",
                        "--osc", f"127.0.0.1:{fake_vts.port}", "--protocol", "vtubestudio",
                        "--osc", f"127.0.0.1:{udp_receiver.port}", "--protocol", "ifacialmocap"],
                       capture_output=True, text=True, env=env, timeout=120, check=False)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    vts, ifm = summary["sinks"]
    assert vts["sink"] == f"vtubestudio ws://127.0.0.1:{fake_vts.port}" and vts["frames"] == summary["frames"]
    assert fake_vts.injections() and fake_vts.problems == []
    assert (tmp_path / "cfg" / "anytalk-rt" / "vtubestudio-token.json").is_file()
    assert len(udp_receiver.wait_for(summary["frames"])) == summary["frames"] == ifm["packets"]
    assert udp_receiver.packets[0][1].decode().endswith("|leftEye#0,0,0|")
