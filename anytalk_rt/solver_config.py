"""Options and result of the blendshape solver (:mod:`anytalk_rt.solver`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from anytalk_rt.config import check_config_keys, config_to_dict
from anytalk_rt.errors import AnyTalkError

METHODS = ("fast", "adam")
KERNELS = ("auto", "numba", "numpy")


@dataclass
class SolverConfig:
    """Options of :func:`solve`; the defaults are the paper's."""

    method: str = "fast"
    """``"fast"`` (exact active-set method) or ``"adam"`` (the paper's reference)."""
    w_talk: float = 1e5
    """Weight of L_talk (mean squared talk-landmark error, image-size units)."""
    w_open: float = 8e3
    """Weight of L_open (squared error of the 51-57 lip opening)."""
    w_asym: float = 3.0
    """Factor on L_open when the model's mouth is less open than the target's."""
    w_reg: float = 10.0
    """Weight of L_reg, the mean of |w| over solved shapes (L1 sparsity)."""
    smooth: float = 0.0
    """lambda of the optional temporal term lambda * sum ||w_t - w_{t-1}||^2 (0 = off)."""
    sigma: float = 1.0
    """Gaussian filter in time applied after solving, in frames (0 = off)."""
    unit_px: float | None = None
    """Pixels per coordinate unit; None = the camera's image size (512 by default)."""
    shapes: list[str] | None = None
    """Names of the shapes to solve; None = the rig's speech shapes (``rig.speech_mask()``).
    Other shapes stay at 0."""
    adam_iters: int = 200
    """Adam: number of iterations."""
    adam_lr: float = 5e-3
    """Adam: learning rate."""
    max_iter: int = 100
    """fast: most active-set iterations per batch of frames (numpy) or per frame (numba);
    a frame still failing the KKT test then is returned as it is (feasible, better than
    its start) and counted in ``SolveResult.converged``."""
    tol: float = 1e-7
    """fast: KKT tolerance on the projected gradient (objective units per unit weight)."""
    kernel: str = "auto"
    """fast: ``"auto"`` (the compiled numba kernel when numba imports, else numpy),
    ``"numba"`` (error when numba is missing) or ``"numpy"``. Both reach the same
    minimiser (up to ``tol``)."""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of every field."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SolverConfig":
        """Build from :meth:`to_dict` output; unknown keys are an error."""
        cfg = cls(**check_config_keys(cls, d, "solver config"))
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Raise :class:`AnyTalkError` naming the first bad option."""
        if self.method not in METHODS:
            raise AnyTalkError(f"solver method must be one of {', '.join(METHODS)}, got '{self.method}'")
        for name in ("w_talk", "w_open", "w_asym", "w_reg", "smooth", "sigma", "adam_lr", "tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise AnyTalkError(f"solver option {name} must be a finite number >= 0, got {v}")
        if self.kernel not in KERNELS:
            raise AnyTalkError(f"solver kernel must be one of {', '.join(KERNELS)}, got '{self.kernel}'")
        if self.unit_px is not None and not (np.isfinite(self.unit_px) and self.unit_px > 0):
            raise AnyTalkError(f"solver option unit_px must be > 0, got {self.unit_px}")
        if self.adam_iters < 0 or self.max_iter < 1:
            raise AnyTalkError("solver options adam_iters must be >= 0 and max_iter >= 1")


@dataclass
class SolveResult:
    """Output of :func:`solve`.

    Attributes:
        weights: (F, N) float32 weights for every rig shape (masked shapes are 0), after
            the Gaussian filter when ``config.sigma > 0``.
        objective: (F,) float64 objective of the minimiser, before the filter.
        iterations: iterations run (fast: active-set + fallback steps; adam: Adam steps).
        converged: fraction of frames whose minimiser passed the KKT test.
        raw_weights: (F, N) float32 minimiser before the filter.
        config: the options used (``SolverConfig.to_dict()``).
    """

    weights: np.ndarray
    objective: np.ndarray
    iterations: int
    converged: float
    raw_weights: np.ndarray
    config: dict[str, Any] = field(default_factory=dict)
