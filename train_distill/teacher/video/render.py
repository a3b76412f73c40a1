"""A headless CPU renderer for rigs: a vectorised numpy z-buffer rasteriser.

The rig is drawn frontally with the same orthographic camera as its landmarks
(:func:`anytalk_rt.landmarks.rig_camera`), so a vertex that
:class:`anytalk_rt.landmarks.RigLandmarks` puts at pixel ``(x, y)`` is drawn at image
column ``x``, row ``y``. Pixel ``k`` is sampled at coordinate ``k`` (pixel centres on
integers), the convention of landmark detectors such as dlib, so detected landmarks
and rig landmarks share one pixel frame with no half-pixel shift.

Shading is Lambert (ambient + diffuse) with a fixed light, interpolated per vertex
(Gouraud). Triangles seen from behind — the inside of the mouth and cheeks seen through
open lips — are drawn in a dark mouth colour, so an open mouth reads as a dark cavity,
as it does on camera. The face is grey skin; static extra meshes are coloured by name
(eyes white with a dark iris facing +Z, teeth off-white, anything else light grey).

The rasteriser groups triangles by the size of their pixel bounding box, evaluates
the three edge functions over each group's boxes at once, and resolves visibility with
``np.maximum.at`` on a depth buffer (larger world Z is nearer; +Z faces the viewer).
Writing the images (MP4, PNG, contact sheets) is :mod:`~anytalk_rt.train_distill.teacher.video.media_write`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from anytalk_rt.camera import Camera
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.landmarks import rig_camera

#: Box sizes (pixels) triangles are grouped by; ratio ~1.5 keeps wasted samples low.
_BOX_SIZES = np.array([1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384,
                       512, 768, 1024, 1536, 2048, 4096, 8192])

SKIN = (0.72, 0.70, 0.68)
MOUTH = (0.20, 0.06, 0.06)
TEETH = (0.92, 0.90, 0.84)
EYE_WHITE = (0.90, 0.90, 0.88)
IRIS = (0.22, 0.15, 0.10)
PUPIL = (0.03, 0.03, 0.03)
OTHER = (0.80, 0.80, 0.80)
BACKGROUND = (0.10, 0.12, 0.16)


@dataclass(frozen=True)
class Light:
    """A directional light: ``direction`` points from the surface towards the light."""

    direction: tuple[float, float, float] = (-0.35, 0.45, 1.0)
    ambient: float = 0.30
    diffuse: float = 0.75

    def unit(self) -> np.ndarray:
        """The light direction normalised to length 1."""
        d = np.asarray(self.direction, np.float64)
        return (d / np.linalg.norm(d)).astype(np.float32)


@dataclass(frozen=True)
class HeadPose:
    """A rigid head motion applied before projection (for synthetic talking-head videos).

    The head turns about the camera's centre by ``pitch`` (about X), ``yaw`` (about Y)
    and ``roll`` (about Z) degrees, is scaled by ``scale`` about the same centre and
    shifted by ``shift_px`` pixels (x right, y down) in the image.
    """

    pitch: float = 0.0
    yaw: float = 0.0
    roll: float = 0.0
    scale: float = 1.0
    shift_px: tuple[float, float] = (0.0, 0.0)

    def is_identity(self) -> bool:
        """True when the pose leaves the head where the rig camera sees it."""
        return (self.pitch == 0 and self.yaw == 0 and self.roll == 0 and self.scale == 1
                and tuple(self.shift_px) == (0.0, 0.0))

    def rotation(self) -> np.ndarray:
        """(3,3) rotation matrix R = Rz(roll) @ Ry(yaw) @ Rx(pitch)."""
        p, y, r = (math.radians(a) for a in (self.pitch, self.yaw, self.roll))
        rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
        ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
        rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
        return rz @ ry @ rx


@dataclass
class Raster:
    """Per-pixel result of :func:`rasterize` for an (H, W) image, flattened to H*W.

    Attributes:
        face: (H*W,) int32 triangle id of the visible fragment, -1 where empty.
        bary: (H*W, 3) float32 barycentric weights of the visible fragment.
        depth: (H*W,) float32 world Z of the visible fragment, -inf where empty.
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray


def rasterize(xy: np.ndarray, z: np.ndarray, faces: np.ndarray, height: int, width: int) -> Raster:
    """Rasterise triangles with a z-buffer (larger ``z`` wins).

    ``xy`` (V,2) are pixel coordinates (pixel ``k`` sampled at ``k``), ``z`` (V,) depth,
    ``faces`` (T,3) vertex ids. Both windings are drawn.
    """
    xy = np.asarray(xy, np.float32)
    z = np.asarray(z, np.float32)
    faces = np.asarray(faces, np.int64)
    n_pix = height * width
    out = Raster(face=np.full(n_pix, -1, np.int32), bary=np.zeros((n_pix, 3), np.float32),
                 depth=np.full(n_pix, -np.inf, np.float32))
    if len(faces) == 0:
        return out
    tri = xy[faces]  # (T,3,2)
    x0, y0 = tri[:, 0, 0], tri[:, 0, 1]
    x1, y1 = tri[:, 1, 0], tri[:, 1, 1]
    x2, y2 = tri[:, 2, 0], tri[:, 2, 1]
    area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    xmin = np.maximum(np.ceil(tri[:, :, 0].min(1)), 0).astype(np.int64)
    xmax = np.minimum(np.floor(tri[:, :, 0].max(1)), width - 1).astype(np.int64)
    ymin = np.maximum(np.ceil(tri[:, :, 1].min(1)), 0).astype(np.int64)
    ymax = np.minimum(np.floor(tri[:, :, 1].max(1)), height - 1).astype(np.int64)
    keep = (np.abs(area) > 1e-12) & (xmax >= xmin) & (ymax >= ymin) & np.isfinite(area)
    ids = np.nonzero(keep)[0]
    if len(ids) == 0:
        return out
    inv = 1.0 / area[ids]
    # Edge function e_i(p) = a_i*px + b_i*py + c_i, normalised so e0+e1+e2 = 1 inside.
    ex = np.stack([x1, x2, x0], 1)[ids], np.stack([y1, y2, y0], 1)[ids]  # edge start
    ey = np.stack([x2, x0, x1], 1)[ids], np.stack([y2, y0, y1], 1)[ids]  # edge end
    a = -(ey[1] - ex[1]) * inv[:, None]
    b = (ey[0] - ex[0]) * inv[:, None]
    c = ((ey[1] - ex[1]) * ex[0] - (ey[0] - ex[0]) * ex[1]) * inv[:, None]
    bw = xmax[ids] - xmin[ids] + 1
    bh = ymax[ids] - ymin[ids] + 1
    kx = np.searchsorted(_BOX_SIZES, bw)
    ky = np.searchsorted(_BOX_SIZES, bh)
    group = kx * len(_BOX_SIZES) + ky
    order = np.argsort(group, kind="stable")
    bounds = np.flatnonzero(np.diff(group[order])) + 1
    pix_parts, z_parts, tri_parts, bar_parts = [], [], [], []
    zf = z[faces[ids]]  # (K,3)
    for sel in np.split(order, bounds):
        gx, gy = _BOX_SIZES[kx[sel[0]]], _BOX_SIZES[ky[sel[0]]]
        px = xmin[ids][sel][:, None, None] + np.arange(gx)[None, None, :]
        py = ymin[ids][sel][:, None, None] + np.arange(gy)[None, :, None]
        pxf, pyf = px.astype(np.float32), py.astype(np.float32)
        inside = (px <= xmax[ids][sel][:, None, None]) & (py <= ymax[ids][sel][:, None, None])
        w = []
        for e in range(3):
            we = (a[sel, e][:, None, None] * pxf + b[sel, e][:, None, None] * pyf
                  + c[sel, e][:, None, None])
            inside &= we >= -1e-6
            w.append(we)
        tb, ty, tx = np.nonzero(inside)
        if len(tb) == 0:
            continue
        bary = np.stack([w[0][tb, ty, tx], w[1][tb, ty, tx], w[2][tb, ty, tx]], 1)
        k = sel[tb]
        pix_parts.append(py[tb, ty, 0] * width + px[tb, 0, tx])
        z_parts.append((bary * zf[k]).sum(1))
        tri_parts.append(ids[k])
        bar_parts.append(bary)
    if not pix_parts:
        return out
    pix = np.concatenate(pix_parts)
    zz = np.concatenate(z_parts).astype(np.float32)
    np.maximum.at(out.depth, pix, zz)
    win = zz >= out.depth[pix]
    out.face[pix[win]] = np.concatenate(tri_parts)[win].astype(np.int32)
    out.bary[pix[win]] = np.concatenate(bar_parts)[win]
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,3) unit area-weighted vertex normals (counter-clockwise winding faces out)."""
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        for axis in range(3):
            n[:, axis] += np.bincount(f[:, k], weights=fn[:, axis], minlength=len(v))
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def _extra_colours(name: str, vertices: np.ndarray) -> np.ndarray:
    """Per-vertex base colour of a static extra mesh, chosen by its name."""
    key = name.lower()
    v = np.asarray(vertices, np.float64)
    if "eye" in key:
        centre = (v.min(0) + v.max(0)) / 2
        d = v - centre
        cos = d[:, 2] / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        col = np.tile(np.array(EYE_WHITE), (len(v), 1))
        col[cos > math.cos(math.radians(28))] = IRIS
        col[cos > math.cos(math.radians(12))] = PUPIL
        return col.astype(np.float32)
    base = TEETH if ("teeth" in key or "tooth" in key) else OTHER
    return np.tile(np.array(base, np.float32), (len(v), 1))


@dataclass
class _Layer:
    """A rasterised layer: depth and linear RGB per pixel (flattened)."""

    depth: np.ndarray
    rgb: np.ndarray


@dataclass
class Renderer:
    """Render a rig at any weights, frontal, with the rig's landmark camera.

    Args:
        rig: the :class:`anytalk_rt.rig.Rig` to draw.
        size: image width and height in pixels (the camera is ``rig_camera(rig, size)``).
        ssaa: supersampling factor per axis (1 = none; 2 smooths edges, 4x the work).
        light: the fixed light.
        draw_extras: also draw the rig's static extra meshes (eyes, teeth).
    """

    rig: object
    size: int = 512
    ssaa: int = 1
    light: Light = field(default_factory=Light)
    draw_extras: bool = True

    def __post_init__(self) -> None:
        if not (16 <= int(self.size) <= 4096):
            raise AnyTalkError(f"render size must be 16..4096 pixels, got {self.size}")
        if not (1 <= int(self.ssaa) <= 4):
            raise AnyTalkError(f"supersampling must be 1..4, got {self.ssaa}")
        self.size, self.ssaa = int(self.size), int(self.ssaa)
        self.camera: Camera = rig_camera(self.rig, self.size)
        self._hi = self.size * self.ssaa
        M, o = self.camera.linear_ortho()
        # Hi-res sample k sits at low-res coordinate (k - (s-1)/2) / s, so averaging s x s
        # samples gives a pixel centred exactly on the low-res integer coordinate.
        s = self.ssaa
        self._M = (M * s).astype(np.float64)
        self._o = o * s + (s - 1) / 2.0
        self._light = self.light.unit()
        self._extras = []
        if self.draw_extras:
            for name, (v, f) in sorted(self.rig.extra_meshes.items()):
                self._extras.append((np.asarray(v, np.float32), np.asarray(f, np.int64),
                                     _extra_colours(name, v)))
        self._static: _Layer | None = None
        self._bg = np.array(BACKGROUND, np.float32)
        self._skin = self._face_colours()

    def _face_colours(self) -> np.ndarray:
        """Skin on the surface seen at neutral, mouth colour on what the neutral hides.

        What the neutral frontal view hides behind the face's own surface is its inside
        (mouth bag, inner lips); tinting it dark makes an open mouth read as a cavity.
        """
        rig = self.rig
        v = rig.neutral
        xy = self._screen(v, None)
        r = rasterize(xy, v[:, 2], rig.faces, self._hi, self._hi)
        ij = np.round(xy).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < self._hi) & (ij[:, 1] >= 0) & (ij[:, 1] < self._hi)
        depth = np.full(len(v), -np.inf, np.float32)
        depth[inside] = r.depth[ij[inside, 1] * self._hi + ij[inside, 0]]
        # Tolerance: a few pixels of depth (world units), so surface vertices count as seen.
        tol = 3.0 * self.ssaa / abs(self._M[0, 0])
        hidden = np.isfinite(depth) & (v[:, 2] < depth - tol)
        self._visible = ~hidden & np.isfinite(depth)
        col = np.tile(np.array(SKIN, np.float32), (len(v), 1))
        col[hidden] = MOUTH
        return col

    def visible_vertices(self) -> np.ndarray:
        """(V,) bool: face-mesh vertices on the surface the neutral frontal view shows."""
        return self._visible.copy()

    # ------------------------------------------------------------------ geometry
    def _posed(self, v: np.ndarray, pose: HeadPose | None) -> np.ndarray:
        if pose is None or pose.is_identity():
            return v
        c = np.asarray(self.camera.center, np.float32)
        R = (pose.rotation() * pose.scale).astype(np.float32)
        return (v - c) @ R.T + c

    def _screen(self, v: np.ndarray, pose: HeadPose | None) -> np.ndarray:
        xy = v.astype(np.float64) @ self._M.T + self._o
        if pose is not None:
            xy = xy + np.asarray(pose.shift_px, np.float64) * self.ssaa
        return xy.astype(np.float32)

    def project(self, vertices: np.ndarray, pose: HeadPose | None = None) -> np.ndarray:
        """(…,3) world points -> (…,2) output-image pixels under ``pose``."""
        v = self._posed(np.asarray(vertices, np.float32).reshape(-1, 3), pose)
        xy = (self._screen(v, pose).astype(np.float64) - (self.ssaa - 1) / 2.0) / self.ssaa
        return xy.reshape(np.shape(vertices)[:-1] + (2,))

    def landmarks_px(self, weights: np.ndarray | None = None, pose: HeadPose | None = None
                     ) -> np.ndarray:
        """(68,2) pixel positions of the rig's landmark vertices as drawn by :meth:`render`."""
        from anytalk_rt.landmarks import require_landmarks

        ids = require_landmarks(self.rig)
        w = np.zeros(self.rig.n_shapes, np.float32) if weights is None else weights
        return self.project(self.rig.deform(np.asarray(w, np.float32), vertices=ids), pose)

    # ------------------------------------------------------------------ shading
    def _shade(self, v: np.ndarray, faces: np.ndarray, colours: np.ndarray, xy: np.ndarray,
               back_colour: tuple[float, float, float] | None) -> _Layer:
        n = vertex_normals(v, faces)
        lam = np.clip(n @ self._light, 0.0, 1.0)
        inten = (self.light.ambient + self.light.diffuse * lam).astype(np.float32)
        vcol = colours * inten[:, None]
        r = rasterize(xy, v[:, 2], faces, self._hi, self._hi)
        hit = r.face >= 0
        rgb = np.zeros((len(r.face), 3), np.float32)
        fh = faces[r.face[hit]]
        rgb[hit] = np.einsum("pk,pkc->pc", r.bary[hit], vcol[fh])
        if back_colour is not None:
            # Screen-space winding tells front from back (image y is down, so front
            # faces, counter-clockwise in the world, are clockwise here: negative area).
            t = xy[faces]
            area = ((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
                    - (t[:, 1, 1] - t[:, 0, 1]) * (t[:, 2, 0] - t[:, 0, 0]))
            back = np.zeros(len(r.face), bool)
            back[hit] = area[r.face[hit]] > 0
            rgb[back] = np.asarray(back_colour, np.float32)
        return _Layer(depth=r.depth, rgb=rgb)

    def _static_layer(self, pose: HeadPose | None) -> _Layer | None:
        if not self._extras:
            return None
        identity = pose is None or pose.is_identity()
        if identity and self._static is not None:
            return self._static
        vs, fs, cs, off = [], [], [], 0
        for v, f, c in self._extras:
            vs.append(self._posed(v, pose))
            fs.append(f + off)
            cs.append(c)
            off += len(v)
        v = np.concatenate(vs)
        layer = self._shade(v, np.concatenate(fs), np.concatenate(cs), self._screen(v, pose), None)
        if identity:
            self._static = layer
        return layer

    def render(self, weights: np.ndarray | None = None, pose: HeadPose | None = None) -> np.ndarray:
        """(size, size, 3) uint8 RGB image of the rig at ``weights`` (N,) (None = neutral)."""
        rig = self.rig
        w = np.zeros(rig.n_shapes, np.float32) if weights is None else np.asarray(weights, np.float32)
        if w.shape != (rig.n_shapes,):
            raise AnyTalkError(f"render needs {rig.n_shapes} weights for this rig, got shape {w.shape}")
        v = self._posed(rig.deform(w), pose)
        face = self._shade(v, rig.faces.astype(np.int64), self._skin, self._screen(v, pose), MOUTH)
        rgb = np.where(np.isfinite(face.depth)[:, None], face.rgb, self._bg)
        static = self._static_layer(pose)
        if static is not None:
            front = static.depth > face.depth
            rgb[front] = static.rgb[front]
        img = rgb.reshape(self._hi, self._hi, 3)
        if self.ssaa > 1:
            s = self.ssaa
            img = img.reshape(self.size, s, self.size, s, 3).mean(axis=(1, 3))
        return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
