"""Convert one audio file to blendshape curves in flat memory, block by block.

Decode (:class:`~anytalk_rt.runtime.audio_io.AudioReader` blocks) -> mono -> the
optional input level normaliser (:mod:`~anytalk_rt.runtime.level_norm`, ``--level-norm``)
-> the engine's streaming path (:meth:`StreamingEngine.push` / :meth:`~StreamingEngine.flush`,
chunk-invariant: the same frames as the offline :meth:`StreamingEngine.convert`) ->
:class:`~anytalk_rt.runtime.track_resample.TrackResampler` to the output fps -> live's
post-processing chain (:class:`~anytalk_rt.runtime.postprocess.PostChain`: smoothing,
silence gate, optional blinks; fed the same mono audio) -> an optional name map ->
:class:`~anytalk_rt.runtime.writers.CurveWriter`. Nothing grows with the file's length
(JSON output excepted: its frames are written at the end).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from anytalk_rt.errors import AudioError
from anytalk_rt.runtime.audio_io import BLOCK_FRAMES, AudioReader, to_mono
from anytalk_rt.runtime.level_norm import LevelNormaliser
from anytalk_rt.runtime.postprocess import PostChain, PostConfig
from anytalk_rt.runtime.track_resample import TrackResampler, output_frames
from anytalk_rt.runtime.writers import CurveWriter


@dataclass
class Converted:
    """What :func:`convert_stream` wrote: output frames, the audio's length in seconds and
    whether the silence gate ever opened (None without a gate; False: a silent frame track)."""

    frames: int
    duration_s: float
    gate_opened: bool | None = None


def convert_stream(engine, reader: AudioReader, writer: CurveWriter, fps: float,
                   mapping: Mapping[str, Mapping[str, float]] | None = None,
                   post: PostConfig | None = None) -> Converted:
    """Run every block of ``reader`` through ``engine`` (a ``StreamingEngine``, reset first)
    and the post-processing chain ``post`` (None: :meth:`PostConfig.offline`, live's
    defaults without blinks; :meth:`PostConfig.raw` for the model's output as it is), and
    write the curves at ``fps`` to ``writer``; ``writer.meta['duration_s']`` is set when
    present. Raises :class:`AudioError` for a file that decodes to no samples."""
    from anytalk_rt.runtime.namemap import apply_name_map

    names = engine.card.shape_names
    engine.reset()
    sr = reader.sample_rate
    track = TrackResampler(engine.card.output_rate, fps)
    # Frames lag the decoded audio by up to a block: keep that much input level and more.
    post = PostConfig.offline() if post is None else post
    chain = PostChain(names, sr, engine.card.lookahead_ms / 1000.0, post, keep_s=5.0 + BLOCK_FRAMES / sr)
    norm = LevelNormaliser(sr) if post.level_norm else None
    n_in = 0

    def emit(times: np.ndarray, weights: np.ndarray) -> None:
        if len(times):
            weights = np.stack([chain.frame(float(t), w) for t, w in zip(times, weights)])
            if mapping is not None:
                weights, _ = apply_name_map(weights, names, mapping)
            writer.write(times, weights)

    for block in reader.blocks():
        n_in += len(block)
        mono = to_mono(block)
        chain.push_audio(mono)  # before the frames it gates, as in live; the raw level
        x = mono if norm is None else norm.process(mono)
        emit(*track.push(engine.push(x, sr).weights, output_frames(n_in, sr, fps)))
    if n_in == 0:
        raise AudioError(f"{reader.path}: contains no audio samples (zero length); give a file with sound in it")
    emit(*track.push(engine.flush().weights, output_frames(n_in, sr, fps)))
    emit(*track.finish(output_frames(n_in, sr, fps)))
    duration = round(n_in / sr, 6)
    if writer.meta is not None and "duration_s" in writer.meta:
        writer.meta = {**writer.meta, "duration_s": duration}
    gate = chain.gate
    return Converted(writer.n_frames, duration, None if gate is None else gate.transitions > 0)
