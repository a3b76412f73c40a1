"""iFacialMocap sink: real loopback UDP, datagrams decoded by a parser written here from
the protocol's description (ifacialmocap.com/for-developer): ``name-value`` pairs 0..100
joined by ``|``, then ``=head#`` 6 numbers and ``rightEye#`` / ``leftEye#`` 3 numbers each."""
from __future__ import annotations

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.runtime.sinks.base import DEFAULT_PORTS, Frame, parse_target
from anytalk_rt.runtime.sinks.ifacialmocap import IFacialMocapSink
from anytalk_rt.runtime.sinks.network import make_network_sink


def parse_ifacialmocap(text: str) -> tuple[dict[str, int], dict[str, list[float]]]:
    """Blendshapes (name -> 0..100) and transforms (head/rightEye/leftEye -> numbers)."""
    assert text.endswith("|"), "every field ends with '|'"
    shapes: dict[str, int] = {}
    transforms: dict[str, list[float]] = {}
    for field in text[:-1].split("|"):
        if "#" in field:
            name, nums = field.split("#")
            transforms[name.lstrip("=")] = [float(x) for x in nums.split(",")]
            assert name in ("=head", "rightEye", "leftEye"), name
        else:
            assert not transforms, "blendshapes come before the transforms"
            name, value = field.rsplit("-", 1)
            assert value.isdigit() and 0 <= int(value) <= 100, field
            assert name not in shapes
            shapes[name] = int(value)
    return shapes, transforms


def _side(name: str) -> str:  # the description's spelling: mouthSmile_L, eyeBlink_R
    return name.replace("Left", "_L") if name.endswith("Left") else \
        name.replace("Right", "_R") if name.endswith("Right") else name


def test_ifacialmocap_datagram_parses_with_every_shape_and_neutral_head(udp_receiver):
    w = np.random.default_rng(3).uniform(-0.2, 1.2, 52).astype(np.float32)  # out of range too
    sink = make_network_sink("ifacialmocap", f"127.0.0.1:{udp_receiver.port}", 60.0)
    assert isinstance(sink, IFacialMocapSink) and sink.label.startswith("ifacialmocap ")
    sink.bind(ARKIT_52)
    for i in range(3):
        sink.send(Frame(i, i / 60, w))
    data = udp_receiver.wait_for(3)
    sink.close()
    assert len(data) == 3 and sink.stats()["packets"] == 3
    shapes, transforms = parse_ifacialmocap(data[0].decode("utf-8"))
    assert set(shapes) == {_side(n) for n in ARKIT_52} and "mouthSmile_L" in shapes
    expect = np.floor(np.clip(w, 0, 1) * 100 + 0.5).astype(int)  # rounded half up
    assert [shapes[_side(n)] for n in ARKIT_52] == expect.tolist()
    assert transforms == {"head": [0.0] * 6, "rightEye": [0.0] * 3, "leftEye": [0.0] * 3}


def test_ifacialmocap_default_port_and_refuses_non_arkit_models(udp_receiver):
    assert DEFAULT_PORTS["ifacialmocap"] == 49983
    assert parse_target("127.0.0.1", "ifacialmocap") == ("127.0.0.1", 49983)
    sink = IFacialMocapSink("127.0.0.1", udp_receiver.port)
    with pytest.raises(AnyTalkError, match="iFacialMocap carries the 52 ARKit"):
        sink.bind(["aa", "ih", "ou"])
    sink.close()
