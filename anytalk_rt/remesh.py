"""Topology changes of a rig that keep its shapes: midpoint subdivision and vertex reordering.

Used to make "another character" from a known head (tests' ``second_rig``,
``scripts/retarget_check.py``): code that works on the result does not depend on the
original mesh's vertex count, order or triangle layout.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from anytalk_rt.errors import RigError
from anytalk_rt.rig import Rig


def subdivide(neutral: np.ndarray, deltas: np.ndarray, faces: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-to-4 midpoint subdivision of a triangle mesh with blendshapes.

    Args:
        neutral: (V, 3) vertex positions.
        deltas: (N, V, 3) per-shape offsets (interpolated at the new midpoints).
        faces: (T, 3) triangles.

    Returns ``(vertices (V + E, 3), deltas (N, V + E, 3), faces (4T, 3))``: the original
    vertices keep their ids, one midpoint per edge follows.
    """
    f = np.asarray(faces, np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    mid = len(neutral) + inv.reshape(3, -1).T  # (T,3): midpoint ids of edges 01, 12, 20
    v = np.concatenate([neutral, 0.5 * (neutral[uniq[:, 0]] + neutral[uniq[:, 1]])])
    d = np.concatenate([deltas, 0.5 * (deltas[:, uniq[:, 0]] + deltas[:, uniq[:, 1]])], axis=1)
    a, b, c = f.T
    m01, m12, m20 = mid.T
    new_faces = np.concatenate([np.stack(t, 1) for t in
                                ((a, m01, m20), (m01, b, m12), (m20, m12, c), (m01, m12, m20))])
    return v, d, new_faces


def subdivide_rig(rig: Rig) -> Rig:
    """``rig`` with its face mesh subdivided 1-to-4 (landmark ids unchanged: old vertices keep theirs)."""
    v, d, f = subdivide(rig.neutral.astype(np.float64), rig.deltas.astype(np.float64), rig.faces)
    return dataclasses.replace(rig, neutral=v, deltas=d, faces=f)


def permute_vertices(rig: Rig, perm: np.ndarray) -> Rig:
    """``rig`` with its vertices reordered: new vertex ``k`` is old vertex ``perm[k]``.

    Triangles and landmark vertex ids are renumbered so the surface and the landmarks stay
    the same points. Raises :class:`~anytalk_rt.errors.RigError` if ``perm`` is not a
    permutation of the rig's vertex ids.
    """
    perm = np.asarray(perm, np.int64)
    if perm.shape != (rig.n_vertices,) or not np.array_equal(np.sort(perm), np.arange(rig.n_vertices)):
        raise RigError(f"{rig.source or rig.rig_id}: vertex order must be a permutation of "
                       f"0..{rig.n_vertices - 1}")
    new_id = np.empty_like(perm)
    new_id[perm] = np.arange(len(perm))
    lm = None if rig.landmark_vertices is None else new_id[rig.landmark_vertices]
    return dataclasses.replace(rig, neutral=rig.neutral[perm], deltas=rig.deltas[:, perm],
                               faces=new_id[rig.faces], landmark_vertices=lm)
