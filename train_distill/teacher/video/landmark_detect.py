"""Pluggable 68-point (iBUG) face landmark detectors for renders and video frames.

A detector is anything with a ``name`` and ``detect(image) -> (68, 2) | None`` (see
:class:`LandmarkDetector`); images are (H, W, 3) uint8 RGB, landmarks are pixel
coordinates with pixel ``k`` centred on coordinate ``k`` (the renderer's convention).

:class:`DlibDetector` uses dlib's HOG face detector and its 68-point shape predictor
(the iBUG-68 convention of the paper's X-Pose). Install: ``pip install dlib-bin`` and
the model from Debian's ``libdlib-data`` (``/usr/share/dlib/shape_predictor_68_face_landmarks.dat``)
or any copy named by ``$ANYTALK_DLIB_PREDICTOR``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from anytalk_rt.errors import AnyTalkError, MissingDependency

#: Where the predictor is looked for when ``$ANYTALK_DLIB_PREDICTOR`` is not set.
PREDICTOR_PATHS = (
    "/usr/share/dlib/shape_predictor_68_face_landmarks.dat",
    "/usr/local/share/dlib/shape_predictor_68_face_landmarks.dat",
)


@runtime_checkable
class LandmarkDetector(Protocol):
    """The detector interface: iBUG-68 landmarks of the most prominent face, or None."""

    name: str

    def detect(self, image: np.ndarray) -> np.ndarray | None:
        """(68, 2) float64 pixel landmarks of the largest face in ``image``, or None."""
        ...


def _check_image(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise AnyTalkError(f"landmark detection needs an (H,W,3) uint8 RGB image, got "
                           f"{img.shape} {img.dtype}")
    return np.ascontiguousarray(img)


def find_predictor(path: str | os.PathLike | None = None) -> Path:
    """The dlib 68-point predictor file: ``path``, ``$ANYTALK_DLIB_PREDICTOR`` or the Debian copy."""
    candidates = [path] if path else ([os.environ["ANYTALK_DLIB_PREDICTOR"]]
                                      if os.environ.get("ANYTALK_DLIB_PREDICTOR") else PREDICTOR_PATHS)
    for c in candidates:
        if c and Path(c).is_file():
            return Path(c)
    raise MissingDependency(
        f"dlib's 68-point model not found at {', '.join(str(c) for c in candidates)}: "
        "apt-get install libdlib-data (or set ANYTALK_DLIB_PREDICTOR to "
        "shape_predictor_68_face_landmarks.dat)")


class DlibDetector:
    """dlib HOG face detection + 68-point shape prediction.

    Args:
        predictor: path of ``shape_predictor_68_face_landmarks.dat`` (default: found by
            :func:`find_predictor`).
        upsample: image upsampling steps of the face detector (finds smaller faces, slower).
        retry_upsample: when no face is found, try once more with one more upsampling step.
    """

    name = "dlib"

    def __init__(self, predictor: str | os.PathLike | None = None, upsample: int = 0,
                 retry_upsample: bool = True) -> None:
        try:
            import dlib
        except ImportError:
            raise MissingDependency("landmark detection needs dlib: pip install dlib-bin "
                                    "(or pip install 'anytalk-rt[teacher]')") from None
        self._dlib = dlib
        self.predictor_path = find_predictor(predictor)
        self._detector = dlib.get_frontal_face_detector()
        try:
            self._predictor = dlib.shape_predictor(str(self.predictor_path))
        except RuntimeError as exc:
            raise AnyTalkError(f"{self.predictor_path}: not a dlib shape predictor ({exc}); "
                               "reinstall libdlib-data") from None
        self.upsample = int(upsample)
        self.retry_upsample = bool(retry_upsample)

    def face_box(self, image: np.ndarray) -> tuple[int, int, int, int] | None:
        """(left, top, right, bottom) of the largest detected face, or None."""
        img = _check_image(image)
        rects = self._detector(img, self.upsample)
        if len(rects) == 0 and self.retry_upsample:
            rects = self._detector(img, self.upsample + 1)
        if len(rects) == 0:
            return None
        r = max(rects, key=lambda r: r.width() * r.height())
        return int(r.left()), int(r.top()), int(r.right()), int(r.bottom())

    def landmarks_in_box(self, image: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """(68, 2) landmarks predicted inside a given face box (for tracking across frames)."""
        img = _check_image(image)
        shape = self._predictor(img, self._dlib.rectangle(*[int(v) for v in box]))
        return np.array([[shape.part(i).x, shape.part(i).y] for i in range(68)], np.float64)

    def detect(self, image: np.ndarray) -> np.ndarray | None:
        """(68, 2) float64 pixel landmarks of the largest face, or None when none is found."""
        box = self.face_box(image)
        return None if box is None else self.landmarks_in_box(image, box)


#: Detector name -> factory. Others (e.g. mediapipe) can be registered by plugins.
DETECTORS = {"dlib": DlibDetector}


def get_detector(name: str = "dlib", **kwargs) -> LandmarkDetector:
    """A detector by name (see :data:`DETECTORS`)."""
    try:
        factory = DETECTORS[name]
    except KeyError:
        raise AnyTalkError(f"unknown landmark detector '{name}' (known: {', '.join(DETECTORS)})") from None
    return factory(**kwargs)
