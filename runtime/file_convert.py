"""Convert one audio file to blendshape curves in flat memory, block by block.

Decode (:class:`~anytalk_rt.runtime.audio_io.AudioReader` blocks) -> mono -> the
engine's streaming path (:meth:`StreamingEngine.push` / :meth:`~StreamingEngine.flush`,
chunk-invariant: the same frames as the offline :meth:`StreamingEngine.convert`) ->
:class:`~anytalk_rt.runtime.track_resample.TrackResampler` to the output fps -> an
optional name map -> :class:`~anytalk_rt.runtime.writers.CurveWriter`. Nothing grows
with the file's length (JSON output excepted: its frames are written at the end).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from anytalk_rt.errors import AudioError
from anytalk_rt.runtime.audio_io import AudioReader, to_mono
from anytalk_rt.runtime.track_resample import TrackResampler, output_frames
from anytalk_rt.runtime.writers import CurveWriter


@dataclass
class Converted:
    """What :func:`convert_stream` wrote: output frames and the audio's length in seconds."""

    frames: int
    duration_s: float


def convert_stream(engine, reader: AudioReader, writer: CurveWriter, fps: float,
                   mapping: Mapping[str, Mapping[str, float]] | None = None) -> Converted:
    """Run every block of ``reader`` through ``engine`` (a ``StreamingEngine``, reset first)
    and write the curves at ``fps`` to ``writer``; ``writer.meta['duration_s']`` is set
    when present. Raises :class:`AudioError` for a file that decodes to no samples."""
    from anytalk_rt.runtime.namemap import apply_name_map

    names = engine.card.shape_names
    engine.reset()
    sr = reader.sample_rate
    track = TrackResampler(engine.card.output_rate, fps)
    n_in = 0

    def emit(times: np.ndarray, weights: np.ndarray) -> None:
        if len(times):
            if mapping is not None:
                weights, _ = apply_name_map(weights, names, mapping)
            writer.write(times, weights)

    for block in reader.blocks():
        n_in += len(block)
        emit(*track.push(engine.push(to_mono(block), sr).weights, output_frames(n_in, sr, fps)))
    if n_in == 0:
        raise AudioError(f"{reader.path}: contains no audio samples (zero length); give a file with sound in it")
    emit(*track.push(engine.flush().weights, output_frames(n_in, sr, fps)))
    emit(*track.finish(output_frames(n_in, sr, fps)))
    duration = round(n_in / sr, 6)
    if writer.meta is not None and "duration_s" in writer.meta:
        writer.meta = {**writer.meta, "duration_s": duration}
    return Converted(writer.n_frames, duration)
