"""The rig: a neutral mesh plus blendshape deltas, and its native ``.npz`` format.

Conventions: world is Y-up with +Z towards the viewer (glTF's), ``_L``/``Left`` is the
character's left (+X). Loaders for other formats live in :mod:`anytalk_rt.rig_io`.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from anytalk_rt.atomic import atomic_target
from anytalk_rt.arkit import MOUTH_OPENING_SHAPES, SPEECH_SHAPES, arkit_name, match_arkit
from anytalk_rt.errors import RigError

RIG_FORMAT_VERSION = 1


@dataclass
class Rig:
    """A blendshape rig.

    Attributes:
        neutral: (V, 3) float32 neutral vertex positions of the face mesh.
        deltas: (N, V, 3) float32 per-shape vertex offsets.
        names: N shape names in the rig's own spelling.
        faces: (T, 3) int32 triangles of the face mesh.
        landmark_vertices: (68,) int64 vertex ids of the iBUG-68 landmarks, or ``None``.
        extra_meshes: name -> (vertices (K,3), faces (J,3)) static meshes (eyes, teeth).
        rig_id: short identifier stored in teacher sets and model cards.
        source: where the rig was loaded from (for messages only).
    """

    neutral: np.ndarray
    deltas: np.ndarray
    names: list[str]
    faces: np.ndarray
    landmark_vertices: np.ndarray | None = None
    extra_meshes: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    rig_id: str = "rig"
    source: str = ""

    def __post_init__(self) -> None:
        self.neutral = np.ascontiguousarray(self.neutral, dtype=np.float32)
        self.deltas = np.ascontiguousarray(self.deltas, dtype=np.float32)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        self.names = [str(n) for n in self.names]
        if self.neutral.ndim != 2 or self.neutral.shape[1] != 3:
            raise RigError(f"{self._where()}neutral vertices must be (V,3), got {self.neutral.shape}")
        if self.deltas.ndim != 3 or self.deltas.shape[1:] != self.neutral.shape:
            raise RigError(
                f"{self._where()}blendshape deltas have shape {self.deltas.shape}, expected "
                f"(N,{self.neutral.shape[0]},3): every blendshape must have the neutral's vertex count"
            )
        if len(self.names) != self.deltas.shape[0]:
            raise RigError(f"{self._where()}{len(self.names)} names for {self.deltas.shape[0]} shapes")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= self.n_vertices):
            raise RigError(f"{self._where()}triangle indices out of range")
        if self.landmark_vertices is not None:
            lv = np.asarray(self.landmark_vertices, dtype=np.int64)
            if lv.shape != (68,) or lv.min() < 0 or lv.max() >= self.n_vertices:
                raise RigError(f"{self._where()}landmark_vertices must be 68 vertex ids in range")
            self.landmark_vertices = lv

    def _where(self) -> str:
        return f"{self.source}: " if self.source else ""

    @property
    def n_vertices(self) -> int:
        """Number of vertices of the face mesh."""
        return int(self.neutral.shape[0])

    @property
    def n_shapes(self) -> int:
        """Number of blendshapes."""
        return int(self.deltas.shape[0])

    def index(self, name: str) -> int:
        """Index of a shape by exact name or ARKit spelling; raises :class:`RigError`."""
        if name in self.names:
            return self.names.index(name)
        target = arkit_name(name)
        for i, n in enumerate(self.names):
            if target is not None and arkit_name(n) == target:
                return i
        raise RigError(f"{self._where()}rig has no blendshape named '{name}'")

    def arkit_coverage(self) -> dict[str, int]:
        """ARKit name -> shape index for the ARKit shapes this rig has."""
        return match_arkit(self.names)

    def speech_mask(self) -> np.ndarray:
        """Boolean (N,) mask of mouth/jaw/cheek shapes (ARKit names), the solver's default.

        Rigs with no ARKit names at all get every shape that moves a vertex.
        """
        cov = self.arkit_coverage()
        mask = np.zeros(self.n_shapes, dtype=bool)
        for n in SPEECH_SHAPES:
            if n in cov:
                mask[cov[n]] = True
        if not cov:
            mask[:] = True
        mask &= np.abs(self.deltas).reshape(self.n_shapes, -1).max(axis=1) > 0
        return mask

    def opening_shapes(self) -> list[int]:
        """Indices of shapes that open the mouth (ARKit jawOpen/lower-down/upper-up).

        Rigs without any of those ARKit names fall back to shapes whose name says
        "open" (``Mouth_Open``, ``JawOpen_A``), the common spelling outside ARKit.
        """
        cov = self.arkit_coverage()
        found = [cov[n] for n in MOUTH_OPENING_SHAPES if n in cov]
        if not found:
            found = [i for i, n in enumerate(self.names)
                     if "open" in n.lower() and "eye" not in n.lower()]
        return found

    def deform(self, weights: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
        """Deformed positions for weights (N,) or (F,N): returns (V,3) or (F,V,3).

        ``vertices`` restricts the result to those vertex ids (fast path for landmarks).
        """
        w = np.asarray(weights, dtype=np.float32)
        base = self.neutral if vertices is None else self.neutral[vertices]
        d = self.deltas if vertices is None else self.deltas[:, vertices]
        out = np.tensordot(w, d, axes=([w.ndim - 1], [0]))
        return base + out

    def warnings(self) -> list[str]:
        """Human-readable problems that would make the rig speak badly."""
        out = []
        if not self.opening_shapes() and not self.arkit_coverage():
            out.append("no ARKit-named shapes: speech shapes cannot be identified by name")
        elif not self.opening_shapes():
            out.append("no jaw/mouth-opening shape (jawOpen, mouthLowerDown*, mouthUpperUp*): "
                       "the mouth cannot open")
        cov = self.arkit_coverage()
        if cov and "mouthClose" not in cov and not any(k.startswith("mouthPress") for k in cov):
            out.append("no mouthClose/mouthPress shape: lips may not seal on p/b/m")
        zero = [self.names[i] for i in range(self.n_shapes) if not np.any(self.deltas[i])]
        if zero:
            out.append(f"{len(zero)} shape(s) move no vertex: {', '.join(zero[:8])}"
                       + (" ..." if len(zero) > 8 else ""))
        if self.landmark_vertices is None:
            out.append("no landmark vertices assigned (68 iBUG ids)")
        return out

    def require_mouth_opening(self) -> None:
        """Raise :class:`RigError` if the rig has no shape that opens the mouth."""
        if not self.opening_shapes():
            raise RigError(
                f"{self._where()}rig has no mouth-opening blendshape (jawOpen, mouthLowerDown*, "
                "mouthUpperUp*); add one or name an existing one so, or a mouth cannot be animated"
            )

    # ------------------------------------------------------------------ npz format
    def save(self, path: str | os.PathLike) -> None:
        """Write the rig as a pickle-free ``.npz`` atomically."""
        path = Path(path)
        meta = {"format": "anytalk-rig", "version": RIG_FORMAT_VERSION, "rig_id": self.rig_id,
                "names": self.names, "extra_meshes": sorted(self.extra_meshes)}
        arrays: dict[str, np.ndarray] = {
            "meta": np.array(json.dumps(meta)),
            "neutral": self.neutral, "deltas": self.deltas, "faces": self.faces,
        }
        if self.landmark_vertices is not None:
            arrays["landmark_vertices"] = self.landmark_vertices
        for k, (v, f) in self.extra_meshes.items():
            arrays[f"extra_v_{k}"] = np.asarray(v, np.float32)
            arrays[f"extra_f_{k}"] = np.asarray(f, np.int32)
        atomic_savez(path, arrays)

    @classmethod
    def load_npz(cls, path: str | os.PathLike) -> "Rig":
        """Read a rig written by :meth:`save`."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta.get("format") != "anytalk-rig":
                    raise RigError(f"{path}: not an AnyTalk rig .npz (no rig metadata)")
                extras = {k: (z[f"extra_v_{k}"], z[f"extra_f_{k}"]) for k in meta.get("extra_meshes", [])}
                return cls(neutral=z["neutral"], deltas=z["deltas"], names=meta["names"],
                           faces=z["faces"],
                           landmark_vertices=z["landmark_vertices"] if "landmark_vertices" in z else None,
                           extra_meshes=extras, rig_id=meta.get("rig_id", path.stem), source=str(path))
        except RigError:
            raise
        except (OSError, ValueError, KeyError) as exc:
            raise RigError(f"{path}: cannot read rig .npz ({exc})") from exc


def atomic_savez(path: Path, arrays: dict[str, np.ndarray], compressed: bool = False) -> None:
    """Save arrays to ``path`` via a temp file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_target(path) as tmp, open(tmp, "wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **arrays)
