"""Sinks: real loopback UDP, packets decoded with python-osc's parser and struct."""
from __future__ import annotations

import struct
import time
import uuid

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

from anytalk_rt.arkit import ARKIT_52, LLF_CSV_COLUMNS, pascal
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.runtime.sinks.base import Frame, arkit_vector, parse_target
from anytalk_rt.runtime.sinks.csv import CsvRecorder
from anytalk_rt.runtime.sinks.livelink import LiveLinkSink
from anytalk_rt.runtime.sinks.osc import OscSink, osc_message
from anytalk_rt.runtime.sinks.vmc import VmcSink
from anytalk_rt.runtime.sinks.vrm0 import vrm0_presets
from anytalk_rt.vrm_names import VMC_PRESETS
from fixtures_live import UdpReceiver, free_udp_port


def _frame(index=0, seed=0) -> Frame:
    w = np.random.default_rng(seed).uniform(0, 1, 52).astype(np.float32)
    return Frame(index, index / 60.0, w)


def test_osc_encoder_matches_python_osc_builder():
    b = OscMessageBuilder("/VMC/Ext/Blend/Val")
    b.add_arg("MouthSmileLeft", "s")
    b.add_arg(0.25, "f")
    assert osc_message("/VMC/Ext/Blend/Val", "MouthSmileLeft", 0.25) == b.build().dgram
    assert osc_message("/VMC/Ext/Blend/Apply") == OscMessageBuilder("/VMC/Ext/Blend/Apply").build().dgram


def _check_vmc_messages(msgs, frame):
    *vals, apply = msgs
    assert apply.address == "/VMC/Ext/Blend/Apply" and apply.params == []
    assert all(m.address == "/VMC/Ext/Blend/Val" for m in vals)
    names = [m.params[0] for m in vals]
    assert names == list(VMC_PRESETS) + [pascal(n) for n in ARKIT_52]
    got = np.array([m.params[1] for m in vals], dtype=np.float32)
    assert np.all((got >= 0) & (got <= 1))
    np.testing.assert_array_equal(got[len(VMC_PRESETS):], frame.weights)
    np.testing.assert_array_equal(got[:len(VMC_PRESETS)], vrm0_presets(frame.weights))


def test_vmc_bundled_frame_is_vals_then_apply(udp_receiver):
    sink = VmcSink("127.0.0.1", udp_receiver.port, bundle=True)
    frames = [_frame(i, seed=i) for i in range(3)]
    for f in frames:
        sink.send(f)
    data = udp_receiver.wait_for(3)
    sink.close()
    assert len(data) == 3  # one datagram per frame
    for raw, f in zip(data, frames):
        assert OscBundle.dgram_is_bundle(raw)
        bundle = OscBundle(raw)
        _check_vmc_messages(list(bundle), f)


def test_vmc_unbundled_sends_one_message_per_datagram(udp_receiver):
    sink = VmcSink("127.0.0.1", udp_receiver.port, bundle=False)
    f = _frame(0, seed=4)
    sink.send(f)
    n = len(VMC_PRESETS) + 52 + 1
    data = udp_receiver.wait_for(n)
    sink.close()
    assert len(data) == n
    assert not any(OscBundle.dgram_is_bundle(d) for d in data)
    _check_vmc_messages([OscMessage(d) for d in data], f)


def test_vrm0_mapping_documented_cases():
    w = np.zeros(52, dtype=np.float32)
    assert np.all(vrm0_presets(w) == 0)  # neutral face: no vowel
    j = ARKIT_52.index
    w[j("jawOpen")] = 0.6
    p = dict(zip(VMC_PRESETS, vrm0_presets(w)))
    assert p["A"] == pytest.approx(1.0) and p["O"] == 0 and p["E"] == 0
    w[j("mouthClose")] = 0.6  # lips sealed over an open jaw: not an "A"
    assert dict(zip(VMC_PRESETS, vrm0_presets(w)))["A"] == pytest.approx(0.0)
    w[:] = 0
    w[j("mouthPucker")] = 1.0
    p = dict(zip(VMC_PRESETS, vrm0_presets(w)))
    assert p["U"] == pytest.approx(1.0) and p["O"] == 0
    w[j("eyeBlinkLeft")] = 0.7
    p = dict(zip(VMC_PRESETS, vrm0_presets(w)))
    assert p["Blink_L"] == pytest.approx(0.7) and p["Blink_R"] == 0
    rng = np.random.default_rng(1)
    for _ in range(50):
        v = vrm0_presets(rng.uniform(0, 1, 52))
        assert v[:5].sum() <= 1 + 1e-6 and np.all(v >= 0)


def test_plain_osc_per_shape_and_single(udp_receiver):
    f = _frame(0, seed=2)
    per = OscSink("127.0.0.1", udp_receiver.port, mode="per-shape", address="/face/{name}")
    per.send(f)
    data = udp_receiver.wait_for(52)
    msgs = [OscMessage(d) for d in data]
    assert [m.address for m in msgs] == [f"/face/{n}" for n in ARKIT_52]
    np.testing.assert_array_equal(np.array([m.params[0] for m in msgs], np.float32), f.weights)
    per.close()
    udp_receiver.packets.clear()
    single = OscSink("127.0.0.1", udp_receiver.port, mode="single")
    single.send(f)
    (raw,) = udp_receiver.wait_for(1)
    m = OscMessage(raw)
    assert m.address == "/anytalk/weights" and len(m.params) == 52
    np.testing.assert_array_equal(np.array(m.params, np.float32), f.weights)
    single.close()
    with pytest.raises(AnyTalkError):
        OscSink("127.0.0.1", udp_receiver.port, mode="per-shape", address="/no/placeholder")


def _decode_llf(raw: bytes) -> dict:
    """Decode per DESIGN section 4 with struct only."""
    (version,) = struct.unpack_from("<I", raw, 0)
    device = raw[4:41].decode("ascii")
    (name_len,) = struct.unpack_from("!i", raw, 41)
    off = 45
    name = raw[off:off + name_len].decode("utf-8")
    off += name_len
    frame, sub = struct.unpack_from("!II", raw, off)
    fps, den = struct.unpack_from("!II", raw, off + 8)
    (count,) = struct.unpack_from("!B", raw, off + 16)
    values = struct.unpack_from(f"!{count}f", raw, off + 17)
    assert off + 17 + 4 * count == len(raw)
    return dict(version=version, device=device, name=name, frame=frame, sub=sub, fps=fps,
                den=den, count=count, values=np.array(values, dtype=np.float32))


def test_livelink_packets_decode_with_documented_layout(udp_receiver):
    dev = "123e4567-e89b-12d3-a456-426614174000"
    sink = LiveLinkSink("127.0.0.1", udp_receiver.port, fps=60, subject="Face", device_id=dev)
    frames = [_frame(i, seed=i) for i in range(5)]
    for f in frames:
        sink.send(f)
    data = udp_receiver.wait_for(5)
    sink.close()
    assert len(data) == 5
    decoded = [_decode_llf(d) for d in data]
    for d, f in zip(decoded, frames):
        assert d["version"] == 6 and d["device"] == "$" + dev and d["name"] == "Face"
        assert data[0][4] == 36  # the '$' stands where a big-endian length 36 would be
        assert d["fps"] == 60 and d["den"] == 1 and d["count"] == 61 and d["sub"] == 0
        np.testing.assert_array_equal(d["values"][:52], f.weights)  # Apple's ARKit order
        assert np.all(d["values"][52:] == 0)
    nums = [d["frame"] for d in decoded]
    assert nums == sorted(nums) and len(set(nums)) == 5
    assert uuid.UUID(LiveLinkSink("127.0.0.1", 9).device_id[1:])  # random default is a UUID


def test_livelink_frame_numbers_always_increase(udp_receiver):
    sink = LiveLinkSink("127.0.0.1", udp_receiver.port)
    for idx in (5, 5, 3, 9):  # a restarted clock must not make numbers go back
        sink.send(_frame(idx))
    nums = [_decode_llf(d)["frame"] for d in udp_receiver.wait_for(4)]
    sink.close()
    assert nums == [5, 6, 7, 9]


def test_unreachable_target_never_stops_the_stream():
    port = free_udp_port()
    warnings = []
    sink = VmcSink("127.0.0.1", port, bundle=False, warn=warnings.append)
    sink.target.recover_after = 0.2
    for i in range(20):  # ICMP port-unreachable surfaces as ECONNREFUSED on later sends
        sink.send(_frame(i))
    assert sink.frames == 20
    assert sink.target.errors > 0
    assert len(warnings) == 1 and "unreachable" in warnings[0]
    rx = UdpReceiver(port)  # the receiver comes up: packets flow again
    try:
        for i in range(20, 40):
            sink.send(_frame(i))
            time.sleep(0.02)
        assert len(rx.wait_for(20 * 64)) > 0
        assert any("reachable again" in w for w in warnings)
    finally:
        rx.close()
        sink.close()


def test_parse_target():
    assert parse_target("10.0.0.2:1234", "vmc") == ("10.0.0.2", 1234)
    assert parse_target("localhost", "livelink") == ("localhost", 11111)
    assert parse_target(":39540", "vmc") == ("127.0.0.1", 39540)
    for bad in ("host:notaport", "host:0", "host:70000"):
        with pytest.raises(AnyTalkError):
            parse_target(bad, "vmc")
    with pytest.raises(AnyTalkError):
        VmcSink("no-such-host.invalid", 39539)


def test_csv_recorder_matches_wav2csv_layout(tmp_path):
    from anytalk_rt.runtime.writers import format_llf

    out = tmp_path / "rec.csv"
    rec = CsvRecorder(str(out), fps=60)
    rng = np.random.default_rng(3)
    frames = [Frame(i, i / 60.0, rng.uniform(0, 1, 52).astype(np.float32)) for i in range(70)]
    for f in frames:
        rec.send(f)
    assert not out.exists()  # only finalised on close
    rec.close()
    times = np.array([f.time for f in frames])
    weights = np.stack([f.weights for f in frames])
    assert out.read_text() == format_llf(times, weights, list(ARKIT_52), 60)
    assert out.read_text().splitlines()[0] == ",".join(LLF_CSV_COLUMNS)
    assert [p.name for p in tmp_path.iterdir()] == ["rec.csv"]  # no temp file left
    empty = CsvRecorder(str(tmp_path / "empty.csv"), fps=60)
    empty.close()
    assert not (tmp_path / "empty.csv").exists()


def test_arkit_vector_matches_any_spelling():
    names = ["mouthSmile_L", "JawOpen", "notAShape"]
    v = arkit_vector(names, np.array([0.2, 0.7, 0.9]))
    assert v[ARKIT_52.index("mouthSmileLeft")] == pytest.approx(0.2)
    assert v[ARKIT_52.index("jawOpen")] == pytest.approx(0.7)
    assert v.sum() == pytest.approx(0.9)


def _vmc_values(udp_receiver, weights) -> dict[str, float]:
    """Send one ARKit frame through a real VMC sink; the decoded name -> value map."""
    n = len(udp_receiver.packets) + 1
    sink = VmcSink("127.0.0.1", udp_receiver.port, bundle=True, shapes="vrm")
    sink.send(Frame(0, 0.0, np.asarray(weights, dtype=np.float32)))
    raw = udp_receiver.wait_for(n)[-1]
    sink.close()
    return {m.params[0]: m.params[1] for m in OscBundle(raw) if m.params}


def test_vrm0_presets_over_vmc_equal_hand_derived_values(udp_receiver):
    """Expected values worked out by hand from the formulas in DESIGN / the vrm0 docstring:
    open = (0.45 - 0.15) / 0.6 = 0.5, round = max(0.2, 0.4) = 0.4,
    wide = max((0.1 + 0.3) / 2, (0.5 + 0.3) / 2) = 0.4, so A = 0.5 * 0.6 * 0.6 = 0.18,
    I = 0.5 * 0.6 * 0.4 = 0.12, U = 0.5 * 0.4 = 0.2, E = 0.5 * 0.6 * 0.4 = 0.12, O = 0.5 * 0.4 = 0.2."""
    w = dict(jawOpen=0.45, mouthClose=0.15, mouthFunnel=0.2, mouthPucker=0.4,
             mouthStretchLeft=0.1, mouthStretchRight=0.3, mouthSmileLeft=0.5,
             mouthSmileRight=0.3, eyeBlinkLeft=0.3, eyeBlinkRight=0.9, browInnerUp=0.7)
    got = _vmc_values(udp_receiver, [w.get(n, 0.0) for n in ARKIT_52])
    want = {"A": 0.18, "I": 0.12, "U": 0.2, "E": 0.12, "O": 0.2, "Blink_L": 0.3,
            "Blink_R": 0.9, "Joy": 0.0, "Angry": 0.0, "Sorrow": 0.0, "Fun": 0.0}
    assert list(got) == list(want)  # --vmc-shapes vrm: the 11 presets, in this order
    for k, v in want.items():
        assert got[k] == pytest.approx(v, abs=1e-6), k


def test_vrm0_presets_saturate_by_hand(udp_receiver):
    """jawOpen 0.9 > 0.6 opens fully (open = 1), nothing round or wide: a pure A; a jaw
    sealed by mouthClose 0.9 has no opening at all, and a wide mouth then is a pure I."""
    j = ARKIT_52.index
    w = np.zeros(52)
    w[j("jawOpen")] = 0.9
    got = _vmc_values(udp_receiver, w)
    assert [got[k] for k in ("A", "I", "U", "E", "O")] == [1.0, 0.0, 0.0, 0.0, 0.0]
    w[j("mouthClose")] = 0.9
    w[j("mouthSmileLeft")] = w[j("mouthSmileRight")] = 1.0
    got = _vmc_values(udp_receiver, w)
    assert [got[k] for k in ("A", "I", "U", "E", "O")] == [0.0, 1.0, 0.0, 0.0, 0.0]


def test_livelink_ntsc_rate_is_the_rational_30000_over_1001(udp_receiver):
    for n, (fps, want) in enumerate(((29.97, (30000, 1001)), (59.94, (60000, 1001)),
                                     (23.976, (24000, 1001)), (30000 / 1001, (30000, 1001)),
                                     (60, (60, 1)), (24.5, (24500, 1000))), start=1):
        sink = LiveLinkSink("127.0.0.1", udp_receiver.port, fps=fps)
        sink.send(_frame(0))
        raw = udp_receiver.wait_for(n)[-1]
        sink.close()
        d = _decode_llf(raw)
        assert (d["fps"], d["den"]) == want, fps


def test_livelink_packet_equals_bytes_built_by_hand(udp_receiver):
    """DESIGN section 4, byte by byte: <I version 6; '$' + 36-char UUID; !i name length in
    UTF-8 bytes + name; !II frame, subframe; !II fps, denominator; !B 61; 61 big-endian
    float32 (52 ARKit in Apple's order, clipped to [0, 1], then 9 zero rotations)."""
    dev = "123e4567-e89b-12d3-a456-426614174000"
    subject = "Gesicht-\u00c4\U0001F600"  # 10 characters, 14 UTF-8 bytes
    w = np.zeros(52, dtype=np.float32)
    j = ARKIT_52.index
    w[j("jawOpen")], w[j("mouthClose")] = 0.5, 0.25
    w[j("eyeBlinkLeft")], w[j("tongueOut")] = 1.5, -0.5  # clipped to 1 and 0
    sink = LiveLinkSink("127.0.0.1", udp_receiver.port, fps=29.97, subject=subject, device_id=dev)
    sink.send(Frame(7, 7 / 29.97, w))
    (raw,) = udp_receiver.wait_for(1)
    sink.close()
    floats = [b"\x00\x00\x00\x00"] * 61
    floats[j("jawOpen")] = bytes.fromhex("3f000000")  # 0.5
    floats[j("mouthClose")] = bytes.fromhex("3e800000")  # 0.25
    floats[j("eyeBlinkLeft")] = bytes.fromhex("3f800000")  # 1.0
    want = (bytes.fromhex("06000000") + b"$" + dev.encode("ascii")
            + bytes.fromhex("0000000e") + b"Gesicht-" + bytes.fromhex("c384") + bytes.fromhex("f09f9880")
            + bytes.fromhex("00000007") + bytes.fromhex("00000000")
            + bytes.fromhex("00007530") + bytes.fromhex("000003e9")  # 30000 / 1001
            + bytes.fromhex("3d") + b"".join(floats))
    assert raw == want


def test_float_template_pack_gives_fill_s_bytes_and_vmc_sends_them():
    """The per-frame path (Python floats through one struct.pack) gives the bytes of the
    numpy scatter (:meth:`FloatTemplate.fill`), for evenly and unevenly spaced slots and
    for every VMC shape set, ARKit frames and a model's own names."""
    from anytalk_rt.arkit import ARKIT_52
    from anytalk_rt.runtime.sinks.base import Frame
    from anytalk_rt.runtime.sinks.osc import FloatTemplate
    from anytalk_rt.runtime.sinks.vmc import VmcSink

    rng = np.random.default_rng(5)
    for parts in ([b"ab", None, None, b"cdef", None], [None, b"xy", None], [b"#bundle\0", b"", None]):
        t = FloatTemplate(parts)
        v = rng.random(t.n).astype(np.float32)
        assert t.pack(v.tolist()) == bytes(t.fill(v))
    for shapes in ("both", "vrm", "arkit"):
        for names in (list(ARKIT_52), ["aa", "ih", "blinkLeft", "Custom", "ou"]):
            sink = VmcSink("127.0.0.1", 9, shapes=shapes, warn=lambda m: None)
            sink.bind(names)
            for i in range(20):
                w = (rng.random(len(names)) * 1.4 - 0.2).astype(np.float32)  # clipped on the way
                fr = Frame(i, i / 60, w)
                assert sink._bundle_tmpl.pack(sink.value_list(fr)) == bytes(sink._bundle_tmpl.fill(sink.values(fr)))
            sink.close()
