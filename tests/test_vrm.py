"""VRM 0.x / 1.0 import: expression groups become the rig's shapes."""
from __future__ import annotations

import json

import numpy as np
import pytest

from anytalk_rt.errors import RigError
from anytalk_rt.rig_io import load_rig
from anytalk_rt.vrm import VrmRig, load_vrm, vrm_expressions
from fixtures_retarget import VRM_GROUPS, write_vrm


def _expected(rig, mix):
    return sum(w * rig.deltas[rig.names.index(m)] for m, w in mix.items())


@pytest.mark.parametrize("version,names", [
    ("0.x", ["A", "I", "U", "E", "O", "Blink"]),
    ("1.0", ["aa", "ih", "ou", "ee", "oh", "blink"]),
])
def test_vrm_groups_become_shapes(tmp_path, second_rig, version, names):
    path = write_vrm(tmp_path / f"avatar{version}.vrm", second_rig, version)
    rig = load_rig(path)
    assert isinstance(rig, VrmRig) and rig.vrm_version == version
    assert rig.names == names
    assert rig.presets == ["a", "i", "u", "e", "o", "blink"]
    assert rig.morph_names == second_rig.names
    # Faces +Z whatever the version: the neutral matches the source rig's after the node transform.
    np.testing.assert_allclose(rig.neutral, second_rig.neutral, atol=1e-4)
    for name, (_p0, _p1, mix) in zip(names, VRM_GROUPS.values()):
        np.testing.assert_allclose(rig.deltas[rig.names.index(name)], _expected(second_rig, mix), atol=1e-4)
    np.testing.assert_array_equal(rig.landmark_vertices, second_rig.landmark_vertices)
    # speech shapes are the vowels only; the jaw opener is the A / aa preset
    assert [n for n, m in zip(rig.names, rig.speech_mask()) if m] == names[:5]
    assert rig.opening_shapes()[0] == 0
    assert rig.rig_id == f"avatar{version}"


def test_vrm0_weights_are_percent_and_vrm1_binds_by_node(tmp_path, second_rig):
    p0 = write_vrm(tmp_path / "a0.vrm", second_rig, "0.x")
    p1 = write_vrm(tmp_path / "a1.vrm", second_rig, "1.0")
    from anytalk_rt.gltf_read import read_gltf

    e0 = {e.name: e for e in vrm_expressions(read_gltf(p0).json)}
    e1 = {e.name: e for e in vrm_expressions(read_gltf(p1).json)}
    i_open = second_rig.names.index("Mouth_Open")
    assert (0, i_open, pytest.approx(1.0)) in [(m, i, pytest.approx(w)) for m, i, w in e0["A"].binds]
    assert e0["A"].binds == [(m, i, pytest.approx(w)) for m, i, w in e1["aa"].binds]
    assert e1["aa"].preset == "a" and e0["A"].preset == "a"


def test_vrm1_custom_perfect_sync_expression_is_a_speech_shape(tmp_path, second_rig):
    path = write_vrm(tmp_path / "ps.vrm", second_rig, "1.0",
                     custom={"MouthClose": {"lipsClosed": 1.0}, "Sparkle": {"Brows_Up": 1.0}})
    rig = load_vrm(path)
    assert rig.names[-2:] == ["MouthClose", "Sparkle"]
    assert rig.presets[-2:] == [None, None]
    mask = dict(zip(rig.names, rig.speech_mask()))
    assert mask["MouthClose"] and not mask["Sparkle"] and not mask["blink"]


def test_landmark_override_keeps_vrm_rig(tmp_path, second_rig):
    path = write_vrm(tmp_path / "a.vrm", second_rig, "0.x")
    ids = list(range(68))
    (tmp_path / "ids.json").write_text(json.dumps(ids))
    rig = load_rig(path, tmp_path / "ids.json")
    assert isinstance(rig, VrmRig) and rig.landmark_vertices.tolist() == ids


def test_vrm_without_groups_gives_morph_rig(tmp_path, second_rig):
    rig = load_vrm(write_vrm(tmp_path / "plain.vrm", second_rig, "0.x", groups={}))
    assert not isinstance(rig, VrmRig) and rig.names == second_rig.names
    np.testing.assert_allclose(rig.neutral, second_rig.neutral, atol=1e-4)


def _edit_glb_json(path, edit) -> None:
    """Rewrite the JSON chunk of a GLB in place (the BIN chunk is kept as it is)."""
    import struct

    data = path.read_bytes()
    js_len = int.from_bytes(data[12:16], "little")
    doc = json.loads(data[20:20 + js_len])
    edit(doc)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = data[20 + js_len:]
    head = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + len(rest))
    path.write_bytes(head + struct.pack("<II", len(js), 0x4E4F534A) + js + rest)


def test_bad_vrm_inputs_raise_rig_errors(tmp_path, second_rig):
    from fixtures_rig import write_glb

    not_vrm = tmp_path / "x.vrm"
    not_vrm.write_bytes(write_glb(tmp_path / "x.glb", second_rig).read_bytes())
    with pytest.raises(RigError, match="no VRM extension"):
        load_rig(not_vrm)

    bad = write_vrm(tmp_path / "bad.vrm", second_rig, "0.x")

    def past_end(doc):
        doc["extensions"]["VRM"]["blendShapeMaster"]["blendShapeGroups"][0]["binds"][0]["index"] = 999

    _edit_glb_json(bad, past_end)
    with pytest.raises(RigError, match="binds morph target 999"):
        load_rig(bad)

    def text_weight(doc):
        doc["extensions"]["VRM"]["blendShapeMaster"]["blendShapeGroups"][0]["binds"][0]["weight"] = "lots"

    bad2 = write_vrm(tmp_path / "bad2.vrm", second_rig, "0.x")
    _edit_glb_json(bad2, text_weight)
    with pytest.raises(RigError, match="bind weight must be a number"):
        load_rig(bad2)
