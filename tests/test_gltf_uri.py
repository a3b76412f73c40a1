"""glTF buffer URIs (issue 25.8): relative, ``file:`` and ``data:`` URIs inside the rig's
folder are read; URIs that leave it (absolute, ``..``, other schemes) are refused."""
from __future__ import annotations

import base64
import json
from pathlib import Path

import pytest

from anytalk_rt.errors import RigError
from anytalk_rt.gltf_read import read_gltf

PAYLOAD = bytes(range(16))


def _gltf(folder: Path, uri: str) -> Path:
    """A .gltf whose only content is one buffer with ``uri`` (buffers load eagerly)."""
    p = folder / "rig.gltf"
    p.write_text(json.dumps({"asset": {"version": "2.0"},
                             "buffers": [{"uri": uri, "byteLength": len(PAYLOAD)}]}))
    return p


@pytest.fixture()
def rig_dir(tmp_path) -> Path:
    d = tmp_path / "rig"
    (d / "bin").mkdir(parents=True)
    (d / "bin" / "my mesh.bin").write_bytes(PAYLOAD)
    (tmp_path / "secret.bin").write_bytes(b"outside the rig folder")
    return d


@pytest.mark.parametrize("uri", [
    "bin/my%20mesh.bin",
    "./bin/my%20mesh.bin",
    "bin/../bin/my%20mesh.bin",
    "file:bin/my%20mesh.bin",
    "data:application/octet-stream;base64," + base64.b64encode(PAYLOAD).decode(),
    "data:application/gltf-buffer;base64," + base64.b64encode(PAYLOAD).decode(),
    "data:," + "".join(f"%{b:02x}" for b in PAYLOAD),
])
def test_buffer_uris_inside_the_folder_are_read(rig_dir, uri):
    assert read_gltf(_gltf(rig_dir, uri)).buffers[0] == PAYLOAD


def test_file_uri_with_an_absolute_path_inside_the_folder(rig_dir):
    uri = (rig_dir / "bin" / "my mesh.bin").resolve().as_uri()
    assert read_gltf(_gltf(rig_dir, uri)).buffers[0] == PAYLOAD


@pytest.mark.parametrize("uri, words", [
    ("../secret.bin", "leaves the rig's folder"),
    ("bin/../../secret.bin", "leaves the rig's folder"),
    ("%2E%2E/secret.bin", "leaves the rig's folder"),
    ("..\\secret.bin", "leaves the rig's folder"),
    ("/etc/passwd", "absolute path"),
    ("C:/Windows/win.ini", "absolute path"),
    ("file:///etc/passwd", "outside the rig's folder"),
    ("file:../secret.bin", "leaves the rig's folder"),
    ("file://server/share/x.bin", "another machine"),
    ("https://example.com/x.bin", "scheme 'https:' is not supported"),
    ("data:application/octet-stream;base64,@@@", "malformed data URI"),
    ("data:application/octet-stream;base64", "malformed data URI"),
    ("bin/none.bin", "'bin/none.bin' is missing"),
])
def test_bad_buffer_uris_are_refused_in_one_line(rig_dir, uri, words):
    with pytest.raises(RigError) as exc:
        read_gltf(_gltf(rig_dir, uri))
    msg = str(exc.value)
    assert words in msg and "\n" not in msg and "rig.gltf" in msg, msg
