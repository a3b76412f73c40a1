"""Rig loading (builtin/meshopt glTF, plain glTF/GLB, OBJ folder, npz), facecap landmarks, `rig info`."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from anytalk_rt import arkit, builtin
from anytalk_rt.errors import RigError
from anytalk_rt.landmarks import RigLandmarks
from anytalk_rt.rig import Rig
from anytalk_rt.obj_io import save_obj_folder
from anytalk_rt.rig_io import load_rig
from fixtures_rig import SECOND_RIG_SHAPES, write_glb


def _w(rig: Rig, **kw: float) -> np.ndarray:
    w = np.zeros(rig.n_shapes)
    for k, v in kw.items():
        w[rig.index(k)] = v
    return w


def _same(a: Rig, b: Rig, atol: float = 1e-6) -> None:
    assert a.names == b.names
    np.testing.assert_allclose(a.neutral, b.neutral, atol=atol)
    np.testing.assert_allclose(a.deltas, b.deltas, atol=atol)
    np.testing.assert_array_equal(a.faces, b.faces)
    if a.landmark_vertices is None:
        assert b.landmark_vertices is None
    else:
        np.testing.assert_array_equal(a.landmark_vertices, b.landmark_vertices)


def _cli(*args: str, env_extra: dict | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "anytalk_rt", *args], capture_output=True, text=True,
                          env=env, timeout=60)


# ------------------------------------------------------------------ built-in facecap head
def test_builtin_has_52_arkit_shapes_in_apple_order(builtin_rig):
    assert builtin_rig.names == list(arkit.ARKIT_52)
    assert builtin_rig.n_vertices == 2694 and builtin_rig.rig_id == "facecap"
    assert builtin_rig.landmark_vertices is not None and len(set(builtin_rig.landmark_vertices)) == 68
    assert set(builtin_rig.extra_meshes) == {"eyeLeft", "eyeRight", "teeth"}
    lo, hi = builtin_rig.neutral.min(0), builtin_rig.neutral.max(0)
    assert 2.2 < hi[1] - lo[1] < 2.4  # head height ~2.31 units, Y up
    # _L is the character's left (+X); jawOpen drops the lower face.
    d = np.linalg.norm(builtin_rig.deltas[builtin_rig.index("eyeBlinkLeft")], axis=1)
    assert builtin_rig.neutral[d > 0.5 * d.max(), 0].mean() > 0.2
    assert builtin_rig.deltas[builtin_rig.index("jawOpen")][:, 1].min() < -0.1 * (hi[1] - lo[1])
    assert not np.any(builtin_rig.deltas[builtin_rig.index("tongueOut")])
    assert [w for w in builtin_rig.warnings() if "move no vertex" not in w] == []


def test_builtin_cache_equals_fresh_decode(tmp_path, monkeypatch):
    monkeypatch.setenv("ANYTALK_CACHE", str(tmp_path))
    fresh = builtin.decode_builtin()
    first = builtin._cached_decode()  # decodes and writes the cache
    files = list(tmp_path.glob("facecap-*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp"))
    cached = builtin._cached_decode()  # reads the cache
    _same(fresh, first, atol=0)
    _same(fresh, cached, atol=0)
    assert cached.extra_meshes.keys() == fresh.extra_meshes.keys()
    # A damaged cache is rebuilt, not an error.
    files[0].write_bytes(b"garbage")
    _same(fresh, builtin._cached_decode(), atol=0)


def test_builtin_rig_returns_independent_copies(builtin_rig):
    a = load_rig("builtin")
    a.deltas[:] = 0
    assert np.any(load_rig("builtin").deltas)
    assert np.any(builtin_rig.deltas)


def test_capture_animation():
    w, fps = builtin.capture_animation()
    assert w.shape == (335, 52) and w.dtype == np.float32 and fps == 30.0
    assert w.min() >= 0 and w.max() <= 1
    jaw = w[:, arkit.ARKIT_52.index("jawOpen")]
    assert jaw.max() > 0.3 and jaw.std() > 0.05  # a real capture: the jaw moves
    blink = w[:, arkit.ARKIT_52.index("eyeBlinkLeft")]
    assert blink.max() > 0.5  # and the eyes blink


def test_facecap_landmarks_behave_like_lips(builtin_rig):
    rl = RigLandmarks(builtin_rig)
    p0 = rl.landmarks_px(_w(builtin_rig))[0]
    pj = rl.landmarks_px(_w(builtin_rig, jawOpen=1))[0]
    dy = pj[:, 1] - p0[:, 1]
    assert dy[57] > 0.5 * rl.width_px and dy[66] > 0.5 * rl.width_px
    assert abs(dy[51]) < 0.1 * dy[57] and abs(dy[62]) < 0.1 * dy[66]
    # Chin points follow the jaw; stable points (eyes, nose bridge) do not move.
    assert dy[7] > 0.2 * dy[57] and dy[9] > 0.2 * dy[57]
    assert np.abs(dy[[27, 36, 39, 42, 45]]).max() < 1.0
    g_open = rl.inner_lip_gap(_w(builtin_rig, jawOpen=1))[0]
    assert abs(rl.inner_lip_gap(_w(builtin_rig))[0]) < 0.05 * g_open
    assert rl.inner_lip_gap(_w(builtin_rig, jawOpen=1, mouthClose=1))[0] <= 0.10 * g_open

    def width(**kw):
        p = rl.landmarks_px(_w(builtin_rig, **kw))[0]
        return np.hypot(*(p[54] - p[48]))

    assert width(mouthPucker=1) < 0.85 * width()
    assert width(mouthSmileLeft=1, mouthSmileRight=1) > 1.2 * width()
    # iBUG layout: subject's right (image left) first, mouth below nose below eyes.
    assert p0[36, 0] < p0[39, 0] < p0[42, 0] < p0[45, 0]
    assert p0[0, 0] < p0[8, 0] < p0[16, 0] and p0[8, 1] == p0[:17, 1].max()
    assert p0[[36, 45], 1].mean() < p0[30, 1] < p0[51, 1] < p0[57, 1] < p0[8, 1]
    assert p0[48, 0] <= p0[60, 0] and p0[54, 0] >= p0[64, 0]


# ------------------------------------------------------------------ ARKit names
def test_arkit_name_normalisation_and_llf_order():
    for spelling in ("mouthSmile_L", "mouthSmileLeft", "MouthSmileLeft", "mouth_smile_left"):
        assert arkit.arkit_name(spelling) == "mouthSmileLeft"
    assert arkit.arkit_name("Mouth_Open") is None
    cols = arkit.LLF_CSV_COLUMNS
    assert cols[:2] == ("Timecode", "BlendshapeCount") and len(cols) == 2 + 61
    assert cols.index("JawRight") < cols.index("JawLeft")
    assert cols.index("MouthRight") < cols.index("MouthLeft")
    assert cols[-9:] == arkit.LLF_HEAD_EYE


# ------------------------------------------------------------------ round trips
def test_npz_round_trip(builtin_rig, tmp_path):
    p = tmp_path / "r.npz"
    builtin_rig.save(p)
    back = load_rig(p)
    _same(builtin_rig, back, atol=0)
    assert back.rig_id == "facecap" and back.extra_meshes.keys() == builtin_rig.extra_meshes.keys()


@pytest.mark.parametrize("fmt", ["glb", "gltf"])
def test_plain_gltf_round_trip(builtin_rig, tmp_path, fmt):
    p = write_glb(tmp_path / f"face.{fmt}", builtin_rig, node_scale=2.0, fmt=fmt)
    back = load_rig(p)
    _same(builtin_rig, back, atol=1e-5)  # mesh.weights (0.5) must not leak into the neutral
    assert set(back.extra_meshes) == set(builtin_rig.extra_meshes)
    np.testing.assert_allclose(back.extra_meshes["teeth"][0], builtin_rig.extra_meshes["teeth"][0], atol=1e-6)


def test_obj_folder_round_trip(builtin_rig, tmp_path):
    small = Rig(neutral=builtin_rig.neutral, deltas=builtin_rig.deltas[[17, 18, 23]],
                names=["jawOpen", "mouthClose", "mouthSmile_L"], faces=builtin_rig.faces,
                landmark_vertices=builtin_rig.landmark_vertices)
    save_obj_folder(small, tmp_path / "objrig")
    back = load_rig(tmp_path / "objrig")
    order = [back.names.index(n) for n in small.names]
    np.testing.assert_allclose(back.neutral, small.neutral, atol=1e-5)
    np.testing.assert_allclose(back.deltas[order], small.deltas, atol=1e-5)
    np.testing.assert_array_equal(back.faces, small.faces)
    np.testing.assert_array_equal(back.landmark_vertices, small.landmark_vertices)
    assert back.index("mouthSmileLeft") == back.names.index("mouthSmile_L")


def test_second_rig_differs_but_means_the_same(second_rig, builtin_rig):
    assert second_rig.n_vertices != builtin_rig.n_vertices
    assert sorted(second_rig.names) == sorted(SECOND_RIG_SHAPES)
    assert second_rig.arkit_coverage() == {}
    assert second_rig.opening_shapes() == [second_rig.index("Mouth_Open")]
    size = np.ptp(second_rig.neutral, axis=0) / np.ptp(builtin_rig.neutral, axis=0)
    np.testing.assert_allclose(size, 3.0, rtol=1e-4)
    # Features are normalised by the mouth: the same motion gives the same features.
    fa = RigLandmarks(builtin_rig).features(_w(builtin_rig, jawOpen=1))
    fb = RigLandmarks(second_rig).features(_w(second_rig, Mouth_Open=1))
    np.testing.assert_allclose(fa, fb, atol=1e-4)


# ------------------------------------------------------------------ bad input
def test_bad_inputs_raise_one_line_rig_errors(tmp_path, builtin_rig):
    rnd = tmp_path / "noise.glb"
    rnd.write_bytes(np.random.default_rng(0).bytes(4096))
    txt = tmp_path / "notes.glb"
    txt.write_text("this is not a mesh\n")
    glb = write_glb(tmp_path / "ok.glb", builtin_rig)
    cut = tmp_path / "cut.glb"
    cut.write_bytes(glb.read_bytes()[:50_000])
    cases = {tmp_path / "missing.glb": "not found", rnd: "not a glTF", txt: "not a glTF",
             cut: "truncated", tmp_path / "x.fbx": "not found"}
    (tmp_path / "y.fbx").write_bytes(b"\0")
    cases[tmp_path / "y.fbx"] = "unknown rig format"
    for path, words in cases.items():
        with pytest.raises(RigError) as exc:
            load_rig(path)
        msg = str(exc.value)
        assert words in msg and str(path.name) in msg and "\n" not in msg


def test_obj_folder_vertex_count_mismatch_names_file_and_counts(tmp_path):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "neutral.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (folder / "jawOpen.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 2\n")
    with pytest.raises(RigError, match=r"jawOpen\.obj: has 2 vertices but neutral\.obj has 3"):
        load_rig(folder)
    (folder / "neutral.obj").unlink()
    with pytest.raises(RigError, match="neutral.obj"):
        load_rig(folder)


def test_no_mouth_opening_shape(builtin_rig, tmp_path):
    rig = Rig(neutral=builtin_rig.neutral, deltas=builtin_rig.deltas[[0, 23]],
              names=["eyeBlinkLeft", "mouthSmileLeft"], faces=builtin_rig.faces)
    with pytest.raises(RigError, match="mouth-opening"):
        rig.require_mouth_opening()
    p = tmp_path / "closed.npz"
    rig.save(p)
    r = _cli("rig", "info", str(p))
    assert r.returncode == 0 and "Traceback" not in r.stderr
    warn = [line for line in r.stdout.splitlines() if line.startswith("warning:")]
    assert any("mouth cannot open" in line for line in warn)


# ------------------------------------------------------------------ CLI
def test_cli_rig_info_builtin_json(tmp_path):
    r = _cli("rig", "info", "builtin", "--json", env_extra={"ANYTALK_CACHE": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["shapes"] == 52 and s["arkit_covered"] == 52 and s["arkit_missing"] == []
    assert s["vertices"] == 2694 and s["landmarks"] is True
    assert list(tmp_path.glob("facecap-*.npz"))  # the decode was cached where asked


def test_cli_rig_info_text_and_errors(tmp_path, second_rig):
    r = _cli("rig", "info", second_rig.source)
    assert r.returncode == 0 and "0/52 covered" in r.stdout and "Mouth_Open" in r.stdout
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"\x00" * 100)
    for target in (str(tmp_path / "nope.glb"), str(bad)):
        r = _cli("rig", "info", target)
        assert r.returncode == 2
        assert "Traceback" not in r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:")
