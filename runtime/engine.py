"""The streaming student engine: audio in, timestamped blendshape frames out (numpy + onnxruntime).

The exported graph carries its own streaming state (layout in
:mod:`anytalk_rt.modelcard`); this module feeds it. Any chunk length and sample rate is
accepted: audio is mixed to mono, resampled to the model's rate with the chunk-invariant
:class:`~anytalk_rt.runtime.resample.StreamResampler`, buffered to whole hops and run
``frames_per_call`` hops at a time (onnxruntime's fixed per-call cost is then shared).
Because the graph is causal with a fixed output delay, the frames are the same whatever
the chunking, and :meth:`StreamingEngine.convert` (offline) is the same computation in
large calls (and the same resampler design, see ``resampler``).

Cost per call is kept low for live use: pending samples live in one preallocated buffer
(no per-push concatenation), streaming calls of ``frames_per_call`` hops run through
onnxruntime IO bindings on preallocated state/output buffers (no conversions or
allocations per call, see :class:`_GraphStream`), and a push that completes no call
costs a copy and a few comparisons. :meth:`StreamingEngine.samples_needed` tells a
consumer how many input samples the next graph call still needs, so a live loop can
sleep until then instead of waking for every audio block. Offline (:meth:`frames`) a
clip and its flush zeros go through the graph in as few calls as possible (one for
clips up to :data:`MAX_CALL_FRAMES` hops).

Frame ``i`` of a stream is the model's output at time ``i * hop / sample_rate`` seconds of
audio; it is emitted once ``lookahead_ms`` of audio after that time has been pushed.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anytalk_rt.errors import AudioError, ModelError
from anytalk_rt.modelcard import METADATA_KEY, ModelCard
from anytalk_rt.runtime.models import resolve_model
from anytalk_rt.runtime.track_resample import output_frames, resample_track

#: Most frames one graph call processes (bounds memory on long offline files).
MAX_CALL_FRAMES = 2048
#: Longest call (hops) run through preallocated IO bindings (live pushes are far shorter).
MAX_BOUND_FRAMES = 32
#: Input resampler designs (names of :data:`anytalk_rt.runtime.resample.PROFILES`; kept
#: here so that importing the engine does not import the resampler).
RESAMPLERS = ("standard", "low-delay")
#: Card fields that must agree between the embedded card and a sidecar ``.json``.
_CARD_KEYS = ("sample_rate", "hop", "lookahead_frames", "output_delay_frames", "shape_names", "states", "rig_id")


@dataclass
class Frames:
    """Frames produced by one :meth:`StreamingEngine.push` / :meth:`~StreamingEngine.flush`.

    Attributes:
        index: (n,) int64 frame numbers since the stream started (model rate).
        times: (n,) float64 audio time of each frame in seconds.
        weights: (n, N) float32 blendshape weights in [0, 1], columns ``card.shape_names``.
        feat: (n, 14, 2) float32 talk-landmark features.
    """

    index: np.ndarray
    times: np.ndarray
    weights: np.ndarray
    feat: np.ndarray

    def __len__(self) -> int:
        return int(self.index.shape[0])


def load_session(path: str | os.PathLike, threads: int = 1):
    """Open an exported student -> (onnxruntime session, validated :class:`ModelCard`)."""
    from anytalk_rt.runtime.onnxruntime_import import import_onnxruntime

    ort = import_onnxruntime()  # telemetry off before the first import (README "Privacy")
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: model file not found")
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL  # conv+BN/activation fusion
    # Idle worker threads must not busy-wait: the live budget is one core shared with audio I/O.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    try:
        session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own pybind types for bad files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{path}: not a readable ONNX model ({first[:160]})") from exc
    text = session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
    sidecar = path.with_suffix(".json")
    if text is not None:
        card = ModelCard.from_json(text, f"{path} (embedded card)")
        if sidecar.is_file():
            side = ModelCard.load(sidecar)
            diff = [k for k in _CARD_KEYS if getattr(side, k) != getattr(card, k)]
            if diff:
                raise ModelError(f"{sidecar}: model card disagrees with the card inside {path.name} on "
                                 f"{', '.join(diff)}; delete or re-export the .json")
    elif sidecar.is_file():
        card = ModelCard.load(sidecar)
    else:
        raise ModelError(f"{path}: no AnyTalk-RT model card (metadata '{METADATA_KEY}' or {sidecar.name}); "
                         "export the model with 'anytalk-rt export'")
    shapes_in = {i.name: list(i.shape) for i in session.get_inputs()}
    shapes_out = {o.name: list(o.shape) for o in session.get_outputs()}
    card.check_graph(shapes_in, shapes_out, str(path))
    return session, card


def _finite(x: np.ndarray) -> bool:
    """True when no sample is NaN/Inf (a sum first: one pass, no temporary mask)."""
    return math.isfinite(np.add.reduce(x, dtype=np.float64)) or bool(np.isfinite(x).all())


def _as_mono_float(samples, where: str = "audio") -> np.ndarray:
    """Any (T,) or (T, C) numeric array -> (T,) float32, ints scaled to [-1, 1)."""
    if type(samples) is np.ndarray and samples.dtype == np.float32 and samples.ndim == 1:
        # The live path (mono float32 blocks): no conversions, one finiteness pass.
        x = samples if samples.flags.c_contiguous else np.ascontiguousarray(samples)
        if x.size and not _finite(x):
            raise AudioError(f"{where}: audio contains NaN or Inf samples")
        return x
    x = np.asarray(samples)
    if x.ndim == 2:
        x = x.astype(np.float64).mean(axis=1) if not np.issubdtype(x.dtype, np.integer) else x
    if x.ndim not in (1, 2):
        raise AudioError(f"{where}: expected samples shaped (T,) or (T, channels), got {x.shape}")
    if np.issubdtype(x.dtype, np.integer):
        info = np.iinfo(x.dtype)
        scale = float(max(-int(info.min), int(info.max) + 1))
        x = x.astype(np.float64)
        if info.min == 0:  # unsigned PCM (8-bit WAV) is offset
            x = x - scale / 2
            scale /= 2
        x = x / scale
        if x.ndim == 2:
            x = x.mean(axis=1)
    elif not np.issubdtype(x.dtype, np.floating):
        raise AudioError(f"{where}: samples must be numeric, got dtype {x.dtype}")
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.size and not _finite(x):
        raise AudioError(f"{where}: audio contains NaN or Inf samples")
    return x


class _GraphStream:
    """One stream through the graph: states, pending samples, frame counters.

    States live in two preallocated sets that the calls ping-pong between. A streaming
    push runs every whole hop it completed in *one* graph call (one call per wake-up of
    the live loop, however long the audio block). Calls of up to
    :data:`MAX_BOUND_FRAMES` hops go through onnxruntime IO bindings, two per call size
    (state set 0 -> 1 and 1 -> 0), made the first time that size is run: the inputs
    (``pcm`` and the states of one set) and the outputs (``feat``, ``weights`` and the
    states of the other set) are bound to :class:`onnxruntime.OrtValue` views of numpy
    buffers, so a call converts and allocates nothing (about 20% less time per call
    than :meth:`InferenceSession.run` between sleeps, measured). Longer calls (offline
    clips, a large flush) use ``run`` on the same state buffers.
    """

    def __init__(self, session, card: ModelCard, call_frames: int = 1, bind: bool = True):
        self.session = session
        self.card = card
        self.hop = card.hop
        self.step = card.body_stride  # every call runs whole body steps of this many hops
        self.k = min(MAX_CALL_FRAMES, max(1, int(call_frames)))
        self.out_names = ["feat", "weights", *card.state_output_names]
        self.state_names = list(card.states)
        self._sets = [{k: np.zeros(v, np.float32) for k, v in card.states.items()} for _ in range(2)]
        self._cur = 0  # index of the set holding the current state
        self._buf = np.zeros(self.k * card.hop * 2, np.float32)  # pending samples
        self.fill = 0  # pending samples in _buf (less than one call's worth between feeds)
        self.n_in = 0  # model-rate samples received
        self.n_body = 0  # body frames computed so far (output frame = body frame - delay)
        self._step = card.hop / card.sample_rate
        self._bound: dict[int, tuple] = {}  # call size (hops) -> see _binding
        self._state_values = self._wrap_states() if bind else None

    def _wrap_states(self):
        """OrtValue views of both state sets (shared by every call size's bindings), or
        None where this onnxruntime has no IO binding (plain ``run`` is used then)."""
        try:
            from onnxruntime import OrtValue

            if not hasattr(self.session, "io_binding"):
                return None
            return [{n: OrtValue.ortvalue_from_numpy(a) for n, a in st.items()} for st in self._sets]
        except Exception:  # an onnxruntime without OrtValue, or a wrapped session
            return None

    def _binding(self, n: int):
        """The bound buffers and two IO bindings for calls of ``n`` hops (made once), or None."""
        rec = self._bound.get(n)
        if rec is not None or self._state_values is None or n > MAX_BOUND_FRAMES:
            return rec
        try:
            from onnxruntime import OrtValue

            card = self.card
            pcm = np.zeros((1, n * card.hop), np.float32)
            w = np.zeros((1, n, card.n_shapes), np.float32)
            f = np.zeros((1, n, 14, 2), np.float32)
            wrap = OrtValue.ortvalue_from_numpy  # shares the numpy memory (CPU)
            values = (wrap(pcm), wrap(w), wrap(f))
            sets = self._state_values
            bindings = []
            for i in (0, 1):
                b = self.session.io_binding()
                b.bind_ortvalue_input("pcm", values[0])
                for name in self.state_names:
                    b.bind_ortvalue_input(name, sets[i][name])
                    b.bind_ortvalue_output(name + "_out", sets[1 - i][name])
                b.bind_ortvalue_output("feat", values[2])
                b.bind_ortvalue_output("weights", values[1])
                bindings.append(b)
        except Exception:  # binding refused: plain run from now on
            self._state_values = None
            return None
        # (pcm, feat, weights buffers, a runner per state set; the bindings and OrtValues kept alive)
        rec = (pcm, f, w, [self._runner(b) for b in bindings], bindings, values)
        self._bound[n] = rec
        return rec

    def _runner(self, binding):
        """A no-argument call running ``binding``: straight into onnxruntime's C++ session
        where its Python wrapper exposes it (the wrapper's per-call WebGPU capture checks
        cost ~40 µs after a sleep, for a CPU session that never captures), else the
        public :meth:`InferenceSession.run_with_iobinding`."""
        sess, raw = getattr(self.session, "_sess", None), getattr(binding, "_iobinding", None)
        if sess is not None and raw is not None and hasattr(sess, "run_with_iobinding"):
            return lambda: sess.run_with_iobinding(raw, None)
        return lambda: self.session.run_with_iobinding(binding)

    def _run(self, pcm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One graph call on ``pcm`` (n * hop samples) -> (feat (n, 14, 2), weights (n, N))."""
        cur = self._cur
        rec = self._binding(len(pcm) // self.hop)
        if rec is not None:
            buf, f, w, run = rec[0], rec[1], rec[2], rec[3]
            buf[0] = pcm
            run[cur]()
            self._cur = 1 - cur
            return f[0].copy(), w[0].copy()
        out = self.session.run(self.out_names, {"pcm": pcm[None], **self._sets[cur]})
        nxt = self._sets[1 - cur]
        for name, value in zip(self.state_names, out[2:]):
            np.copyto(nxt[name], value)
        self._cur = 1 - cur
        return out[0][0], out[1][0]

    def _append(self, x: np.ndarray) -> None:
        end = self.fill + len(x)
        if end > len(self._buf):
            grown = np.empty(max(end, 2 * len(self._buf)), np.float32)
            grown[:self.fill] = self._buf[:self.fill]
            self._buf = grown
        self._buf[self.fill:end] = x
        self.fill = end

    def feed(self, x: np.ndarray, min_frames: int, limit: int | None = None) -> Frames:
        """Append samples; run the graph on whole hops if >= ``min_frames`` are pending.

        All pending whole hops go into one call (up to :data:`MAX_CALL_FRAMES`)."""
        card, hop = self.card, self.hop
        if limit is None:
            self.n_in += len(x)
        total = self.fill + len(x)
        n_full = total // (hop * self.step) * self.step  # whole body steps only
        if n_full < max(1, min_frames):
            self._append(x)
            return _empty(card)
        used = n_full * hop
        if self.fill == 0:  # nothing pending (offline clips, aligned pushes): use x in place
            src, rest = x, x[used:]
        else:
            self._append(x)
            src, rest = self._buf, None
        feats, weights, pos = [], [], 0
        while pos < n_full:  # one call for a streaming push; offline, calls as large as allowed
            n = min(MAX_CALL_FRAMES // self.step * self.step, n_full - pos)
            f, w = self._run(src[pos * hop:(pos + n) * hop])
            feats.append(f)
            weights.append(w)
            pos += n
        if rest is None:  # keep the tail (< one body step) at the front of the buffer
            r = total - used
            self._buf[:r] = self._buf[used:total]
            self.fill = r
        else:
            self.fill = 0
            self._append(rest)
        start = self.n_body - card.output_delay_frames  # output index of the first new frame
        self.n_body += n_full
        f = np.concatenate(feats) if len(feats) > 1 else feats[0]
        w = np.concatenate(weights) if len(weights) > 1 else weights[0]
        a = max(0, -start)  # frames before time 0 are dropped
        b = n_full if limit is None else max(a, min(n_full, limit - start))
        if a >= b:
            return _empty(card)
        idx = np.arange(start + a, start + b, dtype=np.int64)
        return Frames(idx, idx * self._step, w[a:b], f[a:b])

    def finish(self) -> Frames:
        """Feed the flush zeros and return the stream's last frames (up to ceil(n_in / hop))."""
        hop = self.hop
        n_frames = -(-self.n_in // hop)
        need = self.card.body_frames(n_frames) * hop  # samples the last frame's body step needs
        have = self.n_body * hop + self.fill
        return self.feed(np.zeros(max(0, need - have), np.float32), 1, limit=n_frames)


_EMPTY: dict[int, Frames] = {}


def _empty(card: ModelCard) -> Frames:
    """A shared, read-only empty result (most pushes of a few samples return nothing)."""
    fr = _EMPTY.get(card.n_shapes)
    if fr is None:
        arrays = [np.zeros(0, np.int64), np.zeros(0), np.zeros((0, card.n_shapes), np.float32),
                  np.zeros((0, 14, 2), np.float32)]
        for a in arrays:
            a.flags.writeable = False
        fr = _EMPTY[card.n_shapes] = Frames(*arrays)
    return fr


def _cat(parts: list[Frames], card: ModelCard) -> Frames:
    parts = [p for p in parts if len(p)]
    if not parts:
        return _empty(card)
    if len(parts) == 1:
        return parts[0]
    return Frames(*(np.concatenate([getattr(p, a) for p in parts]) for a in ("index", "times", "weights", "feat")))


class StreamingEngine:
    """Push audio, get blendshape frames at the model's rate; see the module docstring.

    Args:
        model_path: an exported ``.onnx`` (or a folder holding one, or a built-in name);
            ``None`` = the built-in default model.
        threads: onnxruntime intra-op threads (1: the runtime's budget is one core).
        frames_per_call: hops batched per graph call when streaming (default: the card's).
        resampler: input resampler design for other sample rates, ``"standard"`` or
            ``"low-delay"`` (:data:`anytalk_rt.runtime.resample.PROFILES`); streaming and
            offline (:meth:`frames`, :meth:`convert`) use the same one.
    """

    def __init__(self, model_path: str | os.PathLike | None = None, threads: int = 1,
                 frames_per_call: int | None = None, resampler: str = "standard"):
        self.model_path = resolve_model(model_path)
        self.session, self.card = load_session(self.model_path, threads)
        self.frames_per_call = self.card.frames_per_call
        self.resampler = "standard"
        self.configure(frames_per_call, resampler)

    def configure(self, frames_per_call: int | None = None, resampler: str | None = None) -> None:
        """Change batching and/or the resampler design (``None`` = keep); starts a new stream."""
        if frames_per_call is not None:
            if int(frames_per_call) != frames_per_call or int(frames_per_call) < 1:
                raise ModelError(f"frames_per_call must be an integer >= 1, got {frames_per_call}")
            step = self.card.body_stride
            if int(frames_per_call) % step:
                raise ModelError(f"frames_per_call must be a multiple of {step} for this model (its body "
                                 f"runs one step per {step} hops), got {frames_per_call}")
            self.frames_per_call = int(frames_per_call)
        if resampler is not None:
            if resampler not in RESAMPLERS:
                raise ModelError(f"unknown resampler {resampler!r}: use {' or '.join(RESAMPLERS)}")
            self.resampler = resampler
        self.reset()

    # ----------------------------------------------------------------- streaming
    def reset(self) -> None:
        """Start a new stream (zero state, time zero)."""
        self._stream = _GraphStream(self.session, self.card, self.frames_per_call)
        self._resampler = None
        self._sr: int | None = None

    def resampler_latency_ms(self, sample_rate: int) -> float:
        """Signal the input resampler holds back at ``sample_rate`` Hz, ms (0 at the model's rate)."""
        if int(sample_rate) == self.card.sample_rate:
            return 0.0
        from anytalk_rt.runtime.resample import StreamResampler

        return 1000.0 * StreamResampler(int(sample_rate), self.card.sample_rate, self.resampler).latency_s

    @property
    def buffered_s(self) -> float:
        """Model-rate audio pushed but not yet run through the graph (waiting for a call), s."""
        return self._stream.fill / self.card.sample_rate

    @property
    def latency_ms(self) -> float:
        """Engine-side buffering beyond the model's lookahead: batching + resampler delay."""
        batch = (self.frames_per_call - self.card.body_stride) * 1000.0 * self.card.hop / self.card.sample_rate
        res = self._resampler.latency_s * 1000.0 if self._resampler is not None else 0.0
        return batch + res

    def samples_needed(self, sample_rate: int | None = None) -> int:
        """Input samples (at ``sample_rate``, default the stream's) still to push before
        the next graph call runs; pushing fewer returns no frames. At least 1."""
        card = self.card
        need = max(1, self.frames_per_call * card.hop - self._stream.fill)  # model-rate samples
        sr = self._sr or (int(sample_rate) if sample_rate else card.sample_rate)
        if sr == card.sample_rate:
            return need
        res = self._resampler
        if res is None:
            from anytalk_rt.runtime.resample import StreamResampler

            res = StreamResampler(sr, card.sample_rate, self.resampler)
        return res.inputs_needed(need)

    def _to_model_rate(self, x: np.ndarray, sample_rate: int) -> np.ndarray:
        if self._sr is None:
            self._sr = int(sample_rate)
            if self._sr != self.card.sample_rate:
                from anytalk_rt.runtime.resample import StreamResampler

                self._resampler = StreamResampler(self._sr, self.card.sample_rate, self.resampler)
        elif int(sample_rate) != self._sr:
            raise AudioError(f"sample rate changed mid-stream ({self._sr} -> {sample_rate} Hz); "
                             "call flush() or reset() before switching")
        if self._resampler is None:
            return x
        return self._resampler.process(x).astype(np.float32)

    def push(self, samples, sample_rate: int | None = None) -> Frames:
        """Add audio ((T,) or (T, C), any length and rate); return the frames now complete."""
        return self._stream.feed(self.to_model_rate(samples, sample_rate), self.frames_per_call)

    def to_model_rate(self, samples, sample_rate: int | None = None) -> np.ndarray:
        """The first half of :meth:`push`: audio -> mono float32 at the model's rate (the
        stream's resampler advances). Feed the result to :meth:`push_model_rate`; the live
        loop calls the halves apart to time them."""
        sr = self.card.sample_rate if sample_rate is None else int(sample_rate)
        if sr <= 0:
            raise AudioError(f"sample rate must be positive, got {sample_rate}")
        return self._to_model_rate(_as_mono_float(samples), sr)

    def push_model_rate(self, x: np.ndarray) -> Frames:
        """The second half of :meth:`push`: model-rate samples from :meth:`to_model_rate`
        into the graph; returns the frames now complete."""
        return self._stream.feed(x, self.frames_per_call)

    def flush(self) -> Frames:
        """End the stream: emit the remaining frames (zeros stand in for future audio), reset."""
        parts = []
        if self._resampler is not None:
            parts.append(self._stream.feed(self._resampler.flush().astype(np.float32), self.frames_per_call))
        parts.append(self._stream.finish())
        self.reset()
        return _cat(parts, self.card)

    # ----------------------------------------------------------------- offline
    def frames(self, audio, sr: int) -> Frames:
        """Offline: every model-rate frame of a whole clip (does not touch the live stream)."""
        x = _as_mono_float(audio)
        if x.size == 0:
            raise AudioError("audio is empty (0 samples)")
        if int(sr) != self.card.sample_rate:
            from anytalk_rt.runtime.resample import resample

            x = np.asarray(resample(x, int(sr), self.card.sample_rate, self.resampler), dtype=np.float32)
        # The clip and its flush zeros in one buffer: one graph call per MAX_CALL_FRAMES
        # (a 10 s clip is a single call), no IO bindings, no concatenation of parts.
        card = self.card
        n_frames = -(-len(x) // card.hop)
        padded = np.zeros(card.body_frames(n_frames) * card.hop, np.float32)
        padded[:len(x)] = x
        stream = _GraphStream(self.session, card, bind=False)
        return stream.feed(padded, 1, limit=n_frames)

    def convert(self, audio, sr: int, fps: float = 60.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Offline clip -> (times (n,), weights (n, N), feats (n, 14, 2)) at ``fps``.

        ``n = ceil(duration * fps)``; frame ``j`` is at ``j / fps`` s, linearly interpolated
        from the model-rate track on audio time.
        """
        if not (fps > 0 and math.isfinite(fps)):
            raise AudioError(f"fps must be a positive number, got {fps}")
        x = _as_mono_float(audio)
        fr = self.frames(x, sr)
        n_out = output_frames(len(x), sr, fps)
        times = np.arange(n_out, dtype=np.float64) / float(fps)
        weights, feats = resample_track(fr.weights, fr.feat, self.card.output_rate, times)
        return times, weights, feats


def convert(audio, sr: int, fps: float = 60.0, model_path: str | os.PathLike | None = None):
    """Offline conversion with a one-off engine -> (times, weights, feats); see :meth:`StreamingEngine.convert`."""
    return StreamingEngine(model_path).convert(audio, sr, fps)
