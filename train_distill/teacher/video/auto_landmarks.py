"""Automatic landmark vertices and the face-detection preflight of rig renders.

AnyTalk finds a rig's 68 landmark vertices by detecting landmarks on its neutral
render and casting a ray from each into the mesh, taking the nearest vertex of the hit
triangle. Under the frontal orthographic camera a pixel's ray runs along -Z, so the hit
triangle is the front-most face-mesh triangle that contains the landmark in screen
space. A landmark whose ray misses the mesh, or whose nearest vertex the neutral view
does not show (eyelid rims over the eyeballs, lips over the teeth), takes the nearest
*visible* vertex on screen instead. On a closed mouth both inner-lip rays hit the same
lip, so every lip landmark is then moved onto its own lip as the rig's lip-separating
shape tells them apart (:mod:`.lip_sides`), and the 68 vertices are checked for
plausibility (one-line :class:`RigError` when they are not). Rigs whose dental or mask geometry defeats this can
be given ids by hand (``--landmark-vertices``, :func:`anytalk_rt.rig_io.load_rig`).

The preflight renders the neutral and every shape alone and stops, naming the failing
shapes, when the detector finds no face on one of them: CsF preprocessing silently
drops such renders.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anytalk_rt.errors import RigError
from anytalk_rt.rig import Rig
from anytalk_rt.train_distill.teacher.video.landmark_detect import LandmarkDetector
from anytalk_rt.train_distill.teacher.video.lip_sides import check_landmarks, find_lip_sides, put_lips_on_sides
from anytalk_rt.train_distill.teacher.video.render import Renderer


@dataclass
class AutoLandmarks:
    """Result of :func:`auto_landmark_vertices`.

    Attributes:
        ids: (68,) int64 vertex ids.
        detected_px: (68, 2) landmarks the detector found on the neutral render.
        vertex_px: (68, 2) where the chosen vertices project.
        ray_hit: (68,) bool, True where the ray hit the mesh and its vertex was used.
        size: render size the pixels refer to.
        lip_shape: index of the shape that told the lips apart (None: no shape parts them).
    """

    ids: np.ndarray
    detected_px: np.ndarray
    vertex_px: np.ndarray
    ray_hit: np.ndarray
    size: int
    lip_shape: int | None = None

    @property
    def snap_px(self) -> np.ndarray:
        """(68,) distance between each detected landmark and its vertex, in pixels."""
        return np.linalg.norm(self.vertex_px - self.detected_px, axis=1)


def cast_rays(points_px: np.ndarray, xy: np.ndarray, z: np.ndarray, faces: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Front-most triangle under each screen point: (P,) triangle ids (-1 = miss) and (P,3) barycentrics."""
    pts = np.asarray(points_px, np.float64)
    t = np.asarray(xy, np.float64)[faces]  # (T,3,2)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ok = np.abs(area) > 1e-12

    def edge(p, q, r):  # (T,2),(T,2),(P,2) -> (P,T)
        return ((q[None, :, 0] - p[None, :, 0]) * (r[:, None, 1] - p[None, :, 1])
                - (q[None, :, 1] - p[None, :, 1]) * (r[:, None, 0] - p[None, :, 0]))

    safe = np.where(ok, area, 1.0)
    w0, w1, w2 = edge(b, c, pts) / safe, edge(c, a, pts) / safe, edge(a, b, pts) / safe
    inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9) & ok[None]
    zt = np.asarray(z, np.float64)[faces]
    depth = np.where(inside, w0 * zt[None, :, 0] + w1 * zt[None, :, 1] + w2 * zt[None, :, 2], -np.inf)
    best = depth.argmax(1)
    hit = np.isfinite(depth[np.arange(len(pts)), best])
    rows = np.arange(len(pts))
    bary = np.stack([w0[rows, best], w1[rows, best], w2[rows, best]], 1)
    return np.where(hit, best, -1), bary


def auto_landmark_vertices(rig: Rig, detector: LandmarkDetector, size: int = 512,
                           renderer: Renderer | None = None) -> AutoLandmarks:
    """Find 68 landmark vertices of ``rig`` from a detector run on its neutral render.

    Raises :class:`RigError` when no face is found on the neutral render or the
    assignment is implausible (mirrored, upside down, lips on the wrong lip).
    """
    r = renderer or Renderer(rig, size=size, ssaa=2)
    img = r.render()
    det = detector.detect(img)
    if det is None:
        raise RigError(f"{rig.source or rig.rig_id}: {detector.name} finds no face on the neutral "
                       "render; give the 68 landmark vertex ids by hand (--landmark-vertices)")
    det = np.asarray(det, np.float64)
    v = rig.neutral.astype(np.float64)
    xy = r.project(v)
    faces = rig.faces.astype(np.int64)
    tri, bary = cast_rays(det, xy, v[:, 2], faces)
    visible = r.visible_vertices()
    vis_ids = np.flatnonzero(visible)
    ids = np.zeros(68, np.int64)
    used_ray = np.zeros(68, bool)
    for k in range(68):
        if tri[k] >= 0:
            corners = faces[tri[k]]
            hit3d = bary[k] @ v[corners]
            j = corners[np.argmin(np.linalg.norm(v[corners] - hit3d, axis=1))]
            if visible[j]:
                ids[k], used_ray[k] = j, True
                continue
        ids[k] = vis_ids[np.argmin(np.linalg.norm(xy[vis_ids] - det[k], axis=1))]
    sides = find_lip_sides(rig, r.project, det)
    if sides is not None:
        fixed = put_lips_on_sides(ids, det, xy, visible, sides)
        used_ray &= fixed == ids
        ids = fixed
    check_landmarks(rig.source or rig.rig_id, xy[ids], sides, ids)
    return AutoLandmarks(ids=ids, detected_px=det, vertex_px=xy[ids], ray_hit=used_ray, size=r.size,
                         lip_shape=None if sides is None else sides.shape)


def with_landmarks(rig: Rig, ids: np.ndarray) -> Rig:
    """A copy of ``rig`` carrying ``ids`` as its landmark vertices (save it with ``rig.save``)."""
    return Rig(neutral=rig.neutral, deltas=rig.deltas, names=rig.names, faces=rig.faces,
               landmark_vertices=np.asarray(ids, np.int64), extra_meshes=rig.extra_meshes,
               rig_id=rig.rig_id, source=rig.source)


def compare_landmarks(rig: Rig, ids_a: np.ndarray, ids_b: np.ndarray, size: int = 512) -> np.ndarray:
    """(68,) pixel distances between two landmark-vertex assignments on the neutral render."""
    r = Renderer(rig, size=size)
    pa = r.project(rig.neutral[np.asarray(ids_a)])
    pb = r.project(rig.neutral[np.asarray(ids_b)])
    return np.linalg.norm(pa - pb, axis=1)


@dataclass
class PreflightResult:
    """Which renders the detector found a face on (``detected[name]``; 'neutral' included)."""

    detected: dict[str, bool]

    @property
    def failed(self) -> list[str]:
        """Names of the renders without a detected face."""
        return [k for k, ok in self.detected.items() if not ok]


def preflight(rig: Rig, detector: LandmarkDetector, size: int = 512, weight: float = 1.0,
              shapes: list[str] | None = None, raise_on_fail: bool = True,
              renderer: Renderer | None = None) -> PreflightResult:
    """Check that a face is detected on the neutral and on every single-shape still.

    ``shapes`` limits the shapes checked (default: all). With ``raise_on_fail`` a
    :class:`RigError` names the failing renders.
    """
    r = renderer or Renderer(rig, size=size, ssaa=2)
    detected = {"neutral": detector.detect(r.render()) is not None}
    for name in (shapes if shapes is not None else rig.names):
        w = np.zeros(rig.n_shapes, np.float32)
        w[rig.index(name)] = weight
        detected[name] = detector.detect(r.render(w)) is not None
    result = PreflightResult(detected)
    if raise_on_fail and result.failed:
        bad = result.failed
        raise RigError(
            f"{rig.source or rig.rig_id}: {detector.name} finds no face on the render(s) of "
            f"{', '.join(bad[:10])}{' ...' if len(bad) > 10 else ''} ({len(bad)} of {len(detected)}); "
            "CsF would silently drop them: tone those shapes down or leave them out (--shapes)")
    return result
