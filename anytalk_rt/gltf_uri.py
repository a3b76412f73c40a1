"""glTF buffer URIs -> bytes, confined to the rig's folder.

A ``.gltf`` names its buffers by URI: a relative path next to it (percent-encoded), a
``file:`` URI, or an embedded ``data:`` URI. A rig is often downloaded, so a URI that
leaves the rig's folder (an absolute path, ``..``, another drive, a remote scheme) is
refused rather than read: loading a rig must never read arbitrary files.
"""
from __future__ import annotations

import base64
import binascii
import posixpath
from pathlib import Path
from urllib.parse import unquote, unquote_to_bytes, urlsplit

from anytalk_rt.errors import RigError


def _data_uri(uri: str, where: str) -> bytes:
    """Decode ``data:[<media type>][;base64],<data>`` (RFC 2397)."""
    head, sep, payload = uri[5:].partition(",")
    if not sep:
        raise RigError(f"{where} has a malformed data URI (no ',' before the data); re-export the rig")
    if head.split(";")[-1].strip().lower() == "base64":
        try:
            return base64.b64decode(unquote(payload), validate=True)
        except (binascii.Error, ValueError):
            raise RigError(f"{where} has a malformed data URI (bad base64); re-export the rig") from None
    return unquote_to_bytes(payload)


def _inside(rel: str, where: str, uri: str) -> str:
    """``rel`` (a URI path) normalised, or a :class:`RigError` when it leaves the folder."""
    parts = rel.replace("\\", "/")
    if parts.startswith("/") or (len(parts) > 1 and parts[1] == ":"):
        raise RigError(f"{where}: buffer URI '{uri}' is an absolute path; a rig may only use files in "
                       "its own folder (copy the .bin next to the .gltf and name it relatively)")
    norm = posixpath.normpath(parts)
    if norm == ".." or norm.startswith("../") or not parts.strip():
        raise RigError(f"{where}: buffer URI '{uri}' leaves the rig's folder; a rig may only use files "
                       "in its own folder (copy the .bin next to the .gltf)")
    return norm


def read_buffer_uri(uri: str, folder: Path, source: str, index: int) -> bytes:
    """The bytes buffer ``index`` of the glTF ``source`` names by ``uri``.

    Relative paths and ``file:`` URIs resolve inside ``folder`` (the .gltf's folder);
    ``data:`` URIs are decoded. Raises :class:`RigError` with a one-line message for a
    URI outside the folder, an unsupported scheme, a malformed data URI or a missing file.
    """
    where = f"{source}: buffer {index}"
    if uri[:5].lower() == "data:":
        return _data_uri(uri, where)
    parts = urlsplit(uri)
    scheme = parts.scheme.lower()
    if scheme == "file":
        if parts.netloc not in ("", "localhost"):
            raise RigError(f"{where}: buffer URI '{uri}' names another machine; copy the .bin next to the .gltf")
        path = unquote(parts.path)
        if path.startswith("/"):  # file:///abs: allowed only when it is inside the folder
            try:
                path = Path(path).resolve().relative_to(folder.resolve()).as_posix()
            except ValueError:
                raise RigError(f"{where}: buffer URI '{uri}' is outside the rig's folder '{folder}'; a rig "
                               "may only use files in its own folder") from None
    elif len(scheme) > 1:  # one letter is a Windows drive ('C:/x.bin'), handled as absolute below
        raise RigError(f"{where}: buffer URI scheme '{scheme}:' is not supported; download the buffer "
                       "next to the .gltf (or export a .glb)")
    else:
        path = unquote(uri.split("#", 1)[0].split("?", 1)[0])
    rel = _inside(path, where, uri)
    target = folder / rel
    try:
        return target.read_bytes()
    except IsADirectoryError:
        raise RigError(f"{where}: buffer URI '{uri}' names a folder, not a file") from None
    except OSError:
        raise RigError(f"{source}: buffer file '{rel}' is missing next to the .gltf") from None
