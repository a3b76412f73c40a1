"""Export a trained student run to a streaming ONNX graph plus its model card, verified.

``export_run(RUN, out.onnx)`` loads ``RUN/checkpoint.pt``, exports
:class:`~anytalk_rt.train_distill.student.streaming.StreamingStudent` (explicit paired state
inputs/outputs, layout in :mod:`anytalk_rt.modelcard`), embeds the card in
``metadata_props`` and writes it next to the graph as ``out.json``. Before anything is
kept the graph must pass ``onnx.checker`` and a parity check: onnxruntime streaming the
test audio in many random chunk sizes must match PyTorch's offline forward to
:data:`PARITY_ATOL`. Any failure raises :class:`ModelError` and leaves no output file.
"""
from __future__ import annotations

import json
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anytalk_rt.atomic import atomic_write_bytes
from anytalk_rt.errors import ModelError
from anytalk_rt.modelcard import METADATA_KEY, ModelCard
from anytalk_rt.timebase import SAMPLE_RATE

OPSET = 17
PARITY_ATOL = 1e-4
#: Frames per call the runtime uses by default (amortises onnxruntime's per-call cost).
FRAMES_PER_CALL = 4
#: Largest relative change of a phonetic pass rate an int8 model may show to be kept.
INT8_TOLERANCE = 0.01


@dataclass
class ExportResult:
    """What :func:`export_run` wrote and measured."""

    onnx_path: Path
    card_path: Path
    card: ModelCard
    size_bytes: int
    parity_max_abs: dict[str, float]
    int8_path: Path | None = None
    int8_report: dict[str, Any] = field(default_factory=dict)


def speech_like_signal(seconds: float = 4.0, sr: int = SAMPLE_RATE, seed: int = 0) -> np.ndarray:
    """Deterministic speech-like test audio: voiced harmonics, noise bursts, silences."""
    rng = np.random.default_rng(seed)
    n = int(seconds * sr)
    t = np.arange(n) / sr
    f0 = 110 + 40 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / sr
    voiced = sum(np.sin(h * phase) / h for h in range(1, 12))
    env = (np.sin(2 * np.pi * 3.1 * t) > -0.2).astype(np.float64)
    noise = rng.standard_normal(n) * (np.sin(2 * np.pi * 1.3 * t + 1.0) > 0.6)
    x = 0.25 * voiced * env + 0.1 * noise
    x[: sr // 4] = 0.0  # leading silence
    x[int(0.55 * n): int(0.65 * n)] = 0.0
    return x.astype(np.float32)


def _checkpoint_path(run_dir: Path) -> Path:
    if run_dir.is_file():
        return run_dir
    ckpt = run_dir / "checkpoint.pt"
    if not ckpt.is_file():
        raise ModelError(f"{run_dir}: no checkpoint.pt in this run directory (train with 'anytalk-rt train --out RUN')")
    return ckpt


def _run_metrics(run_dir: Path) -> dict[str, Any]:
    path = (run_dir if run_dir.is_dir() else run_dir.parent) / "metrics.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return data if isinstance(data, dict) else {}
    except (OSError, json.JSONDecodeError):
        return {}


def build_card(model, streaming, extra: dict[str, Any], int8: bool = False) -> ModelCard:
    """The :class:`ModelCard` for a student and its streaming wrapper."""
    from anytalk_rt.train_distill.student.checkpoint import git_commit

    cfg = model.cfg
    return ModelCard(
        sample_rate=cfg.sample_rate, hop=cfg.hop, n_fft=cfg.n_fft,
        lookahead_ms=float(cfg.lookahead_ms), lookahead_frames=cfg.lookahead_frames,
        output_delay_frames=cfg.output_delay, receptive_field_frames=cfg.receptive_field_frames,
        receptive_field_ms=cfg.receptive_field_ms, history_samples=cfg.history_samples,
        shape_names=list(cfg.shape_names), rig_id=cfg.rig_id,
        states={k: list(v) for k, v in streaming.state_shapes().items()},
        output_rate=cfg.frame_rate, body_stride=cfg.body_stride,
        frames_per_call=-(-FRAMES_PER_CALL // cfg.body_stride) * cfg.body_stride,  # whole body steps
        feature_std=None if cfg.feat_std is None else list(cfg.feat_std),
        training_commit=str(extra.get("commit", "unknown")), export_commit=git_commit(),
        training_recipe=(extra.get("train_config") or {}).get("recipe"),
        opset=OPSET, int8=int8, n_parameters=model.n_parameters(),
        student_config=cfg.to_dict(), metrics={},
    )


def _export_graph(streaming, card: ModelCard) -> bytes:
    """Trace the streaming wrapper to ONNX bytes with the card in ``metadata_props``."""
    import io

    import onnx
    import torch

    names = list(card.states)
    args = (torch.zeros(1, card.hop * card.frames_per_call), *streaming.initial_state())
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the legacy-exporter deprecation notice
        torch.onnx.export(
            streaming, args, buf, dynamo=False, opset_version=OPSET,
            input_names=["pcm", *names], output_names=["feat", "weights", *card.state_output_names],
            dynamic_axes={"pcm": {1: "samples"}, "feat": {1: "frames"}, "weights": {1: "frames"}},
        )
    proto = onnx.load_from_string(buf.getvalue())
    export_args = {"opset": OPSET, "frames_per_call": card.frames_per_call, "int8": card.int8,
                   "exporter": "torch.onnx (TorchScript)", "torch": torch.__version__}
    onnx.helper.set_model_props(proto, {METADATA_KEY: card.to_json(), "anytalk_rt.export_args": json.dumps(export_args)})
    proto.producer_name = "anytalk-rt"
    proto.doc_string = "AnyTalk-RT streaming student (see the anytalk_rt.card metadata)"
    return proto.SerializeToString()


def _session(model_bytes: bytes):
    from anytalk_rt.runtime.onnxruntime_import import import_onnxruntime

    ort = import_onnxruntime()

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])


def stream_onnx(session, card: ModelCard, audio: np.ndarray, chunk_frames: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Run a graph over ``audio`` (+ flush zeros) in the given chunk sizes (frames, cycled;
    each rounded down to whole body steps, at least one).

    Returns (feat (F,14,2), weights (F,N)) for ``F = len(audio) // hop`` frames, the
    frames offline ``Student.forward`` returns. Independent of the runtime engine on purpose.
    """
    hop, step = card.hop, card.body_stride
    n_out = len(audio) // hop
    total = card.body_frames(n_out)
    x = np.zeros(total * hop, np.float32)
    m = min(len(audio), len(x))
    x[:m] = audio[:m]
    states = {k: np.zeros(v, np.float32) for k, v in card.states.items()}
    feats, weights, pos, i = [], [], 0, 0
    while pos < total:
        k = min(max(step, chunk_frames[i % len(chunk_frames)] // step * step), total - pos)
        i += 1
        feeds = {"pcm": x[None, pos * hop:(pos + k) * hop], **states}
        out = session.run(None, feeds)
        feats.append(out[0][0])
        weights.append(out[1][0])
        states = dict(zip(card.states, out[2:]))
        pos += k
    d = card.output_delay_frames
    return np.concatenate(feats)[d:d + n_out], np.concatenate(weights)[d:d + n_out]


def parity_check(model, session, card: ModelCard, seed: int = 0, where: str = "export") -> dict[str, float]:
    """Streaming onnxruntime (random chunk sizes) vs PyTorch offline; raise if > PARITY_ATOL."""
    import torch

    audio = speech_like_signal(4.0, card.sample_rate, seed) + np.float32(0.0)
    rng = np.random.default_rng(seed)
    chunks = [int(c) for c in rng.integers(1, 24, size=64)] + [1, 1, 2]
    with torch.no_grad():
        ref_f, ref_w = model(torch.from_numpy(audio)[None])
    f, w = stream_onnx(session, card, audio, chunks)
    err = {"feat": float(np.max(np.abs(f - ref_f[0].numpy()))), "weights": float(np.max(np.abs(w - ref_w[0].numpy())))}
    if f.shape != tuple(ref_f.shape[1:]) or w.shape != tuple(ref_w.shape[1:]) or max(err.values()) > PARITY_ATOL:
        raise ModelError(f"{where}: ONNX streaming output differs from PyTorch (max abs error feat "
                         f"{err['feat']:.2e}, weights {err['weights']:.2e} > {PARITY_ATOL:g}); the graph was not written")
    return err


def export_run(run_dir: str | os.PathLike, out_path: str | os.PathLike, int8: bool = False,
               data_dir: str | os.PathLike | None = None, progress: bool = False) -> ExportResult:
    """Export ``RUN/checkpoint.pt`` to ``out_path`` (+ ``.json`` card); see the module doc.

    With ``int8=True`` an int8 dynamically quantized copy is also made and kept as
    ``<stem>.int8.onnx`` only if its phonetic pass rates on the validation clips of
    ``data_dir`` (the teacher set) stay within 1% of the fp32 graph's.
    """
    import onnx

    from anytalk_rt.train_distill.student.checkpoint import load_checkpoint
    from anytalk_rt.train_distill.student.streaming import StreamingStudent

    run_dir = Path(run_dir)
    out_path = Path(out_path)
    if out_path.suffix.lower() != ".onnx":
        raise ModelError(f"{out_path}: the output name must end in .onnx")
    if not out_path.parent.is_dir():
        raise ModelError(f"{out_path}: output folder {out_path.parent} does not exist (create it first)")
    if int8 and data_dir is None:
        raise ModelError("--int8 needs --data TEACHER_SET: the int8 graph is kept only if its phonetic "
                         "metrics on the validation clips stay within 1% of fp32")
    model, cfg, extra = load_checkpoint(_checkpoint_path(run_dir))
    streaming = StreamingStudent(model).eval()
    card = build_card(model, streaming, extra)
    card.metrics = _run_metrics(run_dir)
    where = str(out_path)
    model_bytes = _export_graph(streaming, card)
    try:
        onnx.checker.check_model(onnx.load_from_string(model_bytes))
    except onnx.checker.ValidationError as exc:
        raise ModelError(f"{where}: exported graph fails onnx.checker ({str(exc).splitlines()[0]})") from exc
    session = _session(model_bytes)
    ModelCard.check_graph(card, _io_shapes(session.get_inputs()), _io_shapes(session.get_outputs()), where)
    err = parity_check(model, session, card, where=where)

    card_path = out_path.with_suffix(".json")
    result = ExportResult(out_path, card_path, card, len(model_bytes), err)
    if int8:
        result.int8_path, result.int8_report = _try_int8(model_bytes, card, out_path, Path(data_dir), progress)
    atomic_write_bytes(out_path, model_bytes)
    card.save(card_path)
    return result


def _io_shapes(nodes) -> dict[str, list[Any]]:
    return {n.name: list(n.shape) for n in nodes}


# --------------------------------------------------------------------------- int8
def _try_int8(model_bytes: bytes, card: ModelCard, out_path: Path, data_dir: Path,
              progress: bool) -> tuple[Path | None, dict[str, Any]]:
    """Quantize, compare phonetic metrics with fp32 on validation clips; keep if within 1%."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(model_bytes)
        quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
        proto = onnx.load(str(dst))
    card8 = ModelCard.from_dict({**card.to_dict(), "int8": True})
    onnx.helper.set_model_props(proto, {METADATA_KEY: card8.to_json()})
    q_bytes = proto.SerializeToString()
    fp32_rep = _phonetic_rates(_session(model_bytes), card, data_dir, progress)
    int8_rep = _phonetic_rates(_session(q_bytes), card8, data_dir, progress)
    # Pass rates may move by at most 1 percentage point, jerk by at most 1% relative.
    worst = max((abs(int8_rep[k] - fp32_rep[k]) / max(abs(fp32_rep[k]), 1e-9) if k == "jerk"
                 else abs(int8_rep[k] - fp32_rep[k])) for k in fp32_rep if k in int8_rep)
    report = {"fp32": fp32_rep, "int8": int8_rep, "worst_relative_change": worst,
              "kept": worst <= INT8_TOLERANCE, "size_bytes": len(q_bytes)}
    if worst > INT8_TOLERANCE:
        return None, report
    q_path = out_path.with_name(out_path.stem + ".int8.onnx")
    atomic_write_bytes(q_path, q_bytes)
    card8.save(q_path.with_suffix(".json"))
    return q_path, report


def _phonetic_rates(session, card: ModelCard, data_dir: Path, progress: bool) -> dict[str, float]:
    """Pass rates (closure, opening, silence) and mean jerk over a teacher set's val clips."""
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.train_distill.teacher.metrics import merge_reports, phonetic_report
    from anytalk_rt.train_distill.teacher.store import TeacherSet

    ts = TeacherSet(data_dir)
    if ts.rig_id != "facecap":
        raise ModelError(f"{data_dir}: the int8 check measures on the built-in facecap rig, but this set is "
                         f"for rig '{ts.rig_id}'")
    rig = load_rig("builtin")
    ids = ts.ids("val") or ts.ids()
    if not ids:
        raise ModelError(f"{data_dir}: teacher set has no clips to verify the int8 model on")
    reports = []
    for cid in ids:
        clip = ts.clip(cid)
        _, w = stream_onnx(session, card, clip.audio.astype(np.float32), [64])
        reports.append(phonetic_report(w, card.shape_names, clip.phones, card.output_rate, rig))
    merged = merge_reports(reports)
    rates: dict[str, float] = {}
    for sec in ("closure", "opening", "silence"):
        val = (merged.get(sec) or {}).get("fraction")
        if val is not None:
            rates[sec] = float(val)
    jerk = (merged.get("jerk") or {}).get("lip_gap")
    if jerk is not None:
        rates["jerk"] = float(jerk)
    if not rates:
        raise ModelError(f"{data_dir}: no phonetic metrics could be measured for the int8 check")
    return rates
