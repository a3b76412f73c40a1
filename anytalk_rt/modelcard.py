"""The student's model card: what the runtime needs to drive an exported ONNX graph.

Written by ``anytalk-rt export`` as JSON next to the ``.onnx`` file (same stem,
``.json``) and inside the graph's ``metadata_props`` under :data:`METADATA_KEY`.

Streaming graph layout (format version 1):

* input ``pcm`` float32 (1, k*hop) for any k >= 1 frames that is a multiple of
  ``body_stride`` (mono, ``sample_rate`` Hz);
* inputs ``state_*`` float32, shapes in :attr:`ModelCard.states`, all zeros at stream
  start; ``state_pcm`` is the front end's last ``history_samples`` PCM samples,
  ``state_<i>`` block i's cached causal-conv inputs (1, channels, (kernel-1)*dilation),
  ``state_smooth`` (when the student's fixed smoothing FIR is on) that FIR's cached
  inputs (1, channels, taps-1), ``state_smooth_weights`` (when the FIR on the output
  weights is on) the last weights before it (1, N, taps-1);
* outputs ``feat`` (1, k, 14, 2), ``weights`` (1, k, N) in [0, 1] and one
  ``<state>_out`` per state, to feed back as that state on the next call.

Calls produce the body's frame sequence; its first ``output_delay_frames`` frames lie
before time 0 and are dropped, frame ``n`` after that is the frame at ``n * hop /
sample_rate`` seconds. The last frames are obtained by pushing ``lookahead_frames * hop``
zeros at the end of the audio (and more, to complete the last body step of ``body_stride``
hops).
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from anytalk_rt.atomic import atomic_write_text
from anytalk_rt.errors import ModelError

CARD_FORMAT = "anytalk-rt-student"
CARD_VERSION = 3  # 2: body_stride (version-1 cards are read as body_stride 1); 3: training_recipe
#: Output frames per body step a student may use (``body_stride``; the one home of this fact).
BODY_STRIDES = (1, 2, 3, 4)
#: Key of the card's JSON in the ONNX ``metadata_props``.
METADATA_KEY = "anytalk_rt.card"


@dataclass
class ModelCard:
    """Description of an exported student graph (see the module docstring for the layout)."""

    sample_rate: int
    """Sample rate of the ``pcm`` input in Hz."""
    hop: int
    """Samples per output frame."""
    n_fft: int
    """Analysis window length in samples."""
    lookahead_ms: float
    """Audio after a frame's time that the frame depends on."""
    lookahead_frames: int
    """``lookahead_ms`` in frames: zeros to push (in frames) to flush the stream."""
    output_delay_frames: int
    """Leading frames of a stream that belong to negative times (drop them):
    ``lookahead_frames - body_stride``."""
    receptive_field_frames: int
    """Frames of context one output depends on: the causal body's receptive field
    widened by the smoothing FIR (``taps - 1`` frames)."""
    receptive_field_ms: float
    """Total span of audio one output frame depends on, in milliseconds."""
    history_samples: int
    """Length of ``state_pcm``."""
    shape_names: list[str]
    """Names of the ``weights`` columns, in order."""
    rig_id: str
    """Rig the weights were trained for."""
    states: dict[str, list[int]]
    """State input name -> shape (float32, zeros at start); outputs are ``<name>_out``."""
    output_rate: float = 100.0
    """Frames per second of the graph's output (``sample_rate / hop``)."""
    frames_per_call: int = 4
    """Frames the runtime batches per call when streaming (any multiple of ``body_stride``)."""
    body_stride: int = 1
    """Frames per body step: every call's ``pcm`` must hold a multiple of this many hops
    (2: the body runs at half the output rate)."""
    feature_std: list[float] | None = None
    """Per-coordinate std of the (14, 2) features (flattened); ``feat`` is in physical units."""
    training_commit: str = "unknown"
    """Git commit of the code that trained the model."""
    training_recipe: dict[str, Any] | None = None
    """The recipe that trained it (``name``, ``version``, ``sha256`` of the recipe file, as
    ``anytalk-rt train --recipe`` recorded it), or None for a run trained without one."""
    export_commit: str = "unknown"
    """Git commit of the code that exported it."""
    opset: int = 17
    """ONNX opset of the graph."""
    int8: bool = False
    """Whether the weights are dynamically quantized to int8."""
    n_parameters: int = 0
    """Trainable parameters of the student."""
    student_config: dict[str, Any] = field(default_factory=dict)
    """The full training-side :class:`StudentConfig` (for reference)."""
    metrics: dict[str, Any] = field(default_factory=dict)
    """Validation metrics copied from the run, if any."""
    format: str = CARD_FORMAT
    """Always ``anytalk-rt-student``."""
    format_version: int = CARD_VERSION
    """Version of this card layout."""

    @property
    def n_shapes(self) -> int:
        """Number of output weights."""
        return len(self.shape_names)

    def body_frames(self, n_frames: int) -> int:
        """Frames of the graph's output sequence a stream must compute to emit its first
        ``n_frames`` frames: those plus the output delay, rounded up to whole body steps."""
        step = self.body_stride
        return -(-(int(n_frames) + self.output_delay_frames) // step) * step

    @property
    def state_output_names(self) -> list[str]:
        """Names of the state outputs, in :attr:`states` order."""
        return [f"{name}_out" for name in self.states]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def to_json(self) -> str:
        """Indented JSON text."""
        return json.dumps(self.to_dict(), indent=2)  # key order kept: states follow the graph

    @classmethod
    def from_dict(cls, data: Any, where: str = "model card") -> "ModelCard":
        """Parse a card dict; wrong format, newer version or unknown keys -> :class:`ModelError`."""
        if not isinstance(data, dict):
            raise ModelError(f"{where}: the model card must be a JSON object")
        if data.get("format") != CARD_FORMAT:
            raise ModelError(f"{where}: not an AnyTalk-RT student card (format={data.get('format')!r})")
        version = data.get("format_version")
        if not isinstance(version, int) or version > CARD_VERSION:
            raise ModelError(f"{where}: card format_version {version!r} is newer than this anytalk-rt "
                             f"supports ({CARD_VERSION}); upgrade anytalk-rt")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ModelError(f"{where}: unknown model card keys {unknown}")
        try:
            card = cls(**data)
        except TypeError as exc:
            raise ModelError(f"{where}: incomplete model card ({exc})") from exc
        card.validate(where)
        return card

    @classmethod
    def from_json(cls, text: str, where: str = "model card") -> "ModelCard":
        """Parse JSON text (see :meth:`from_dict`)."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ModelError(f"{where}: model card is not valid JSON ({exc})") from exc
        return cls.from_dict(data, where)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ModelCard":
        """Read a card JSON file."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ModelError(f"{path}: cannot read model card ({exc.strerror or exc})") from exc
        return cls.from_json(text, str(path))

    def save(self, path: str | os.PathLike) -> None:
        """Write the card as JSON atomically."""
        atomic_write_text(path, self.to_json() + "\n")

    def validate(self, where: str = "model card") -> None:
        """Check internal consistency; raise :class:`ModelError` naming the problem."""
        def bad(msg: str) -> None:
            raise ModelError(f"{where}: {msg}")

        if self.sample_rate <= 0 or self.hop <= 0:
            bad(f"sample_rate and hop must be positive (got {self.sample_rate}, {self.hop})")
        if self.body_stride not in BODY_STRIDES:
            bad(f"body_stride must be one of {min(BODY_STRIDES)}..{max(BODY_STRIDES)}, got {self.body_stride!r}")
        if self.lookahead_frames < self.body_stride or \
                self.output_delay_frames != self.lookahead_frames - self.body_stride:
            bad(f"lookahead_frames={self.lookahead_frames} / output_delay_frames={self.output_delay_frames} "
                f"inconsistent (body_stride {self.body_stride})")
        if not self.shape_names:
            bad("shape_names must be a non-empty list of distinct names")
        dup = sorted({n for n in self.shape_names if self.shape_names.count(n) > 1})
        if dup:  # name them: a retargeted card with a repeated column is hard to spot by eye
            bad(f"shape_names must be distinct, but {', '.join(map(repr, dup))} appear more than "
                "once; re-export the model with unique shape names")
        if "state_pcm" not in self.states or list(self.states["state_pcm"]) != [1, self.history_samples]:
            bad(f"state_pcm must have shape [1, {self.history_samples}]")
        for name, shape in self.states.items():
            if not name.startswith("state_") or not all(isinstance(d, int) and d >= 0 for d in shape):
                bad(f"bad state entry {name!r}: {shape!r}")
        if self.frames_per_call < 1 or self.frames_per_call % self.body_stride:
            bad(f"frames_per_call must be a positive multiple of body_stride {self.body_stride}, "
                f"got {self.frames_per_call}")

    def check_graph(self, inputs: dict[str, list[Any]], outputs: dict[str, list[Any]], where: str) -> None:
        """Check a graph's input/output names and shapes (name -> dims, str/None = dynamic)."""
        expected_in = ["pcm", *self.states]
        expected_out = ["feat", "weights", *self.state_output_names]
        if sorted(inputs) != sorted(expected_in) or sorted(outputs) != sorted(expected_out):
            raise ModelError(
                f"{where}: graph inputs {sorted(inputs)} / outputs {sorted(outputs)} do not match its "
                f"model card (expected {sorted(expected_in)} / {sorted(expected_out)}); re-export the model")
        for name, shape in self.states.items():
            for label, dims in ((name, inputs[name]), (name + "_out", outputs[name + "_out"])):
                static = [d if isinstance(d, int) else None for d in dims]
                if len(static) != len(shape) or any(s is not None and s != e for s, e in zip(static, shape)):
                    raise ModelError(f"{where}: {label} has shape {dims} in the graph but {shape} in the "
                                     "model card; re-export the model")
        wdims = outputs["weights"]
        if len(wdims) != 3 or (isinstance(wdims[2], int) and wdims[2] != self.n_shapes):
            raise ModelError(f"{where}: graph 'weights' has shape {wdims} but the card lists "
                             f"{self.n_shapes} shape names; re-export the model")
