"""Mouth-only merge relay (issue 26.3): a fake tracker sends real VMC bundles over loopback
UDP to the relay; a receiver checks the mouth values are ours and every other byte the
tracker's, and both stop cases. Packets are built and decoded with python-osc."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from anytalk_rt.runtime.sinks.base import Frame
from anytalk_rt.runtime.sinks.vrm0 import vrm0_presets
from anytalk_rt.runtime.vmc_mouth import MOUTH_ARKIT, mouth_key
from anytalk_rt.runtime.vmc_relay import VmcMergeRelay
from fixtures_live import UdpReceiver, free_udp_port
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

from anytalk_rt.arkit import ARKIT_52

#: (name, tracker value, ours?) of the tracker's Blend/Val messages.
TRACKER_BLEND = [("EyeBlinkLeft", 0.9, False), ("BrowInnerUp", 0.3, False), ("JawOpen", 0.7, True),
                 ("MouthSmileLeft", 0.2, True), ("mouthClose", 0.1, True), ("A", 0.6, True),
                 ("Blink_L", 0.8, False), ("CheekPuff", 0.4, False), ("TongueOut", 0.5, False),
                 ("aa", 0.6, True), ("Joy", 0.25, False)]


def _msg(address: str, *args) -> bytes:
    b = OscMessageBuilder(address)
    for a in args:
        b.add_arg(a, "s" if isinstance(a, str) else ("i" if isinstance(a, int) else "f"))
    return b.build().dgram


def tracker_elements(t: float = 1.5) -> list[bytes]:
    """The messages of one VSeeFace-like VMC frame, in its order."""
    out = [_msg("/VMC/Ext/OK", 1), _msg("/VMC/Ext/T", t),
           _msg("/VMC/Ext/Root/Pos", "root", 0.0, 0.1, 0.2, 0.0, 0.0, 0.0, 1.0),
           _msg("/VMC/Ext/Bone/Pos", "Head", 0.0, 1.5, 0.0, 0.1, 0.2, 0.3, 0.9)]
    out += [_msg("/VMC/Ext/Blend/Val", n, v) for n, v, _ in TRACKER_BLEND]
    out.append(_msg("/VMC/Ext/Blend/Apply"))
    return out


def tracker_bundle(t: float = 1.5) -> bytes:
    b = OscBundleBuilder(IMMEDIATELY)
    for m in tracker_elements(t):
        b.add_content(OscMessage(m))
    return b.build().dgram


def _ours(w: np.ndarray, name: str) -> np.float32:
    k = mouth_key(name)
    if k in ARKIT_52:
        return np.float32(np.clip(w[ARKIT_52.index(k)], 0, 1))
    return np.float32(vrm0_presets(w)["AIUEO".index(k)])


def _frame(seed: int = 0) -> Frame:
    return Frame(0, 0.0, np.random.default_rng(seed).uniform(0, 1, 52).astype(np.float32))


class ManualClock:
    """The relay's clock in these tests: time moves only when a test moves it, so a loaded
    machine's stalls can never look like a stream that stopped."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def rig():
    """(relay, receiver standing in for the app, tracker socket); ``relay._clock`` is a
    :class:`ManualClock`."""
    recv = UdpReceiver()
    relay = VmcMergeRelay("127.0.0.1", 0, "127.0.0.1", recv.port, clock=ManualClock())
    tracker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tracker.connect(("127.0.0.1", relay.listen_port))
    yield relay, recv, tracker
    tracker.close()
    relay.close()
    recv.close()


def _relayed(recv: UdpReceiver, n: int) -> list[bytes]:
    """Datagrams from the tracker (they start with /VMC/Ext/OK), waiting for ``n``."""
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        got = [d for _, d in recv.packets if b"/VMC/Ext/OK" in d]
        if len(got) >= n:
            return got
        time.sleep(0.01)
    return [d for _, d in recv.packets if b"/VMC/Ext/OK" in d]


def test_mouth_channels_are_ours_and_the_rest_byte_identical(rig):
    relay, recv, tracker = rig
    frame = _frame(1)
    relay.send(frame)  # our newest frame
    sent = tracker_bundle()
    tracker.send(sent)
    (got,) = _relayed(recv, 1)
    assert len(got) == len(sent) and got[:16] == sent[:16]  # same size, same time tag
    elems = tracker_elements()
    contents = list(OscBundle(got))
    assert len(contents) == len(elems)
    blend = {n: ours for n, _, ours in TRACKER_BLEND}
    replaced = 0
    for orig, m in zip(elems, contents):
        om = OscMessage(orig)
        assert m.address == om.address
        if m.address == "/VMC/Ext/Blend/Val" and blend[om.params[0]]:
            assert m.params[0] == om.params[0]
            assert np.float32(m.params[1]) == _ours(frame.weights, om.params[0])
            assert m.dgram[:-4] == orig[:-4]
            replaced += 1
        else:
            assert m.dgram == orig  # blinks, brows, cheeks, tongue, bones, root, Apply
    assert replaced == sum(o for *_, o in TRACKER_BLEND)
    assert relay.stats()["mouth_replaced"] == replaced and relay.stats()["relayed"] == 1


def test_unbundled_messages_and_garbage_pass_as_datagrams(rig):
    relay, recv, tracker = rig
    frame = _frame(2)
    relay.send(frame)
    jaw, blink, junk = _msg("/VMC/Ext/Blend/Val", "JawOpen", 0.5), _msg("/VMC/Ext/Blend/Val", "EyeBlinkLeft", 0.5), \
        b"#bundle\0\0\0\0\0\0\0\0\1\0\0\0\x40/VMC/Ext/OK"
    for d in (_msg("/VMC/Ext/OK", 1), jaw, blink, junk):
        tracker.send(d)
    got = recv.wait_for(5)[1:]  # the first is our own frame (no tracker yet)
    assert got[1][:-4] == jaw[:-4] and np.float32(OscMessage(got[1]).params[1]) == _ours(frame.weights, "JawOpen")
    assert got[2] == blink and got[3] == junk
    assert relay.stats()["malformed"] == 1


def test_when_the_tracker_stops_our_mouth_still_flows(rig):
    relay, recv, tracker = rig
    tracker.send(tracker_bundle())
    _relayed(recv, 1)
    relay.send(_frame(3))  # tracker is active: nothing of our own
    assert relay.own_frames == 0
    relay._clock.advance(relay.tracker_timeout + 0.1)  # the tracker has gone quiet
    frame = _frame(4)
    relay.send(frame)
    own = [d for _, d in recv.packets if b"/VMC/Ext/OK" not in d]
    deadline = time.monotonic() + 10
    while not own and time.monotonic() < deadline:
        time.sleep(0.01)
        own = [d for _, d in recv.packets if b"/VMC/Ext/OK" not in d]
    msgs = list(OscBundle(own[-1]))
    assert msgs[-1].address == "/VMC/Ext/Blend/Apply"
    names = [m.params[0] for m in msgs[:-1]]
    assert names[:5] == list("AIUEO") and len(names) == 5 + len(MOUTH_ARKIT)
    for m in msgs[:-1]:
        assert mouth_key(m.params[0]) is not None  # only mouth channels: the rest holds
        assert np.float32(m.params[1]) == _ours(frame.weights, m.params[0])


def test_when_our_audio_stops_the_tracker_passes_with_its_own_mouth(rig):
    relay, recv, tracker = rig
    relay.send(_frame(5))
    relay._clock.advance(relay.audio_timeout + 0.1)  # no frame of ours since
    sent = tracker_bundle(2.0)
    tracker.send(sent)
    (got,) = _relayed(recv, 1)
    assert got == sent
    assert relay.stats()["relayed_with_tracker_mouth"] == 1
    relay.send(_frame(6))  # our frames are back: the mouth is ours again
    tracker.send(sent)
    got = _relayed(recv, 2)[1]
    assert got != sent and len(got) == len(sent)


def test_cli_live_merges_a_tracker(lowlatency_model, live_wav):
    recv = UdpReceiver()
    port = free_udp_port()
    p = subprocess.Popen([sys.executable, "-m", "anytalk_rt", "live", "--input-wav", str(live_wav),
                          "--model", str(lowlatency_model), "--merge-vmc", str(port),
                          "--osc", f"127.0.0.1:{recv.port}", "--protocol", "vmc", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tracker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = tracker_bundle()
    deadline = time.monotonic() + 30
    while p.poll() is None and time.monotonic() < deadline:
        tracker.sendto(sent, ("127.0.0.1", port))
        time.sleep(1 / 60)
    out, err = p.communicate(timeout=30)
    tracker.close()
    recv.close()
    assert p.returncode == 0, err
    relay = json.loads(out.strip().splitlines()[-1])["sinks"][0]
    assert relay["relayed"] > 0 and relay["mouth_replaced"] > 0, relay
    assert "merging the tracker" in err


@pytest.mark.parametrize("argv, words", [
    (["--merge-vmc", "x"], "--merge-vmc 'x': write the port"),
    (["--merge-vmc", "39539"], "--merge-vmc 39539 is the app's own port"),
    (["--merge-vmc", "39540", "--osc", "127.0.0.1:9000", "--protocol", "osc"], "exactly one"),
])
def test_merge_vmc_bad_arguments_are_one_line_errors(argv, words, lowlatency_model, capsys):
    from anytalk_rt.cli import main

    assert main(["live", "--model", str(lowlatency_model), "--input-wav", "x.wav", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and words in err[0], err


def test_merge_vmc_port_in_use_is_one_line_error(lowlatency_model, capsys):
    from anytalk_rt.cli import main

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        assert main(["live", "--model", str(lowlatency_model), "--input-wav", "x.wav",
                     "--merge-vmc", str(busy.getsockname()[1])]) == 2
    finally:
        busy.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot listen" in err[0], err


def test_mouth_set_for_a_model_with_its_own_names():
    from anytalk_rt.runtime.vmc_mouth import MouthValues

    names = ["aa", "ih", "blinkLeft", "mouthSmile_L", "custom", "browInnerUp"]
    mv = MouthValues(names)
    assert mv.keys == ["A", "I", "mouthSmileLeft"] and mv.send_names == ["A", "I", "mouthSmile_L"]
    assert mv.slot("MouthSmileLeft") == 2 and mv.slot("ih") == 1 and mv.slot("Blink_L") is None
    assert mv.slot("JawOpen") is None  # in the set, but the model lacks it: the tracker's stays
    w = np.array([0.5, 1.5, 0.9, 0.25, 0.7, 0.1], np.float32)
    assert mv.values(w) == [0.5, 1.0, 0.25]
    assert MouthValues(names, "vrm").send_names == ["A", "I"]


def test_bench_relay_reports_added_latency(lowlatency_model):
    from anytalk_rt.bench.relay import run_bench

    res = run_bench(seconds=0.5, rate=60, model=lowlatency_model)
    assert res["sent"] == 30 and res["mouth_replaced_per_packet"] == 32
    for part in ("relay", "direct", "added"):
        assert set(res[part]) == {"p50_ms", "p95_ms", "p99_ms"}
    assert res["our_frames"] > 0 and res["relayed_with_tracker_mouth"] == 0
