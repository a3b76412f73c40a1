"""Counters, latency samples and the exit summary of a live run."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from anytalk_rt.timebase import SAMPLE_RATE


@dataclass
class LiveStats:
    """Counters and latency samples of a live run (see :meth:`summary`)."""

    fps: float
    algorithmic_ms: float
    late_margin_ms: float = 50.0
    frames: int = 0
    late: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    audio_seconds: float = 0.0
    overrun_samples: int = 0
    sample_rate: int = SAMPLE_RATE
    reconnects: int = 0
    started_wall: float = field(default_factory=time.monotonic)
    started_cpu: float = field(default_factory=time.process_time)
    ended_wall: float | None = None
    ended_cpu: float | None = None
    input_db: float = -120.0
    gate_open: bool = False
    error: str | None = None
    sink_stats: list[dict] = field(default_factory=list)
    finished_reason: str = "running"
    flushed: bool = False
    pending_s: float = 0.0
    first_block: tuple[int, float] | None = None
    last_block: tuple[int, float] | None = None
    inference_cpu_s: float = 0.0
    """CPU time of the inference thread (engine, post-processing, sinks) from the first audio."""

    @property
    def dropped(self) -> int:
        """Frames' worth of audio lost to ring-buffer overruns."""
        return int(round(self.overrun_samples / self.sample_rate * self.fps))

    def percentile(self, q: float, last: int | None = None) -> float | None:
        """Latency percentile in ms over all (or the ``last`` n) frames."""
        data = self.latencies_ms[-last:] if last else self.latencies_ms
        return float(np.percentile(data, q)) if data else None

    def wall_seconds(self) -> float:
        return (self.ended_wall or time.monotonic()) - self.started_wall

    def cpu_percent(self) -> float:
        """Process CPU time over wall time, % of one core."""
        wall = self.wall_seconds()
        cpu = (self.ended_cpu or time.process_time()) - self.started_cpu
        return 100.0 * cpu / wall if wall > 0 else 0.0

    def inference_cpu_percent(self) -> float:
        """The inference thread's share of :meth:`cpu_percent` (the rest is the audio
        thread, the status display and anything else in the process)."""
        wall = self.wall_seconds()
        return 100.0 * self.inference_cpu_s / wall if wall > 0 else 0.0

    def drift_frames(self) -> int:
        """Frames sent minus frames the processed audio spans on the audio clock.

        A flushed run (input ended) spans all audio; a stopped one lacks the last
        ``pending_s`` (lookahead + resampler delay + audio the engine still buffered for its
        next graph call) that frames were still waiting for.
        """
        if not self.frames:
            return 0
        span = self.audio_seconds - (0.0 if self.flushed else self.pending_s)
        expected = int(math.floor(max(span, 0.0) * self.fps - 1e-9)) + 1
        return self.frames - expected

    def clock_drift_ms(self) -> float | None:
        """Audio clock minus wall clock between the first and last block (real-time
        sources: device clock drift), ms."""
        if self.first_block is None or self.last_block is None:
            return None
        (s0, w0), (s1, w1) = self.first_block, self.last_block
        if w1 - w0 < 1.0:
            return None
        return 1000.0 * ((s1 - s0) / self.sample_rate - (w1 - w0))

    def status_line(self) -> str:
        """The one-line status display."""
        wall = self.wall_seconds()
        fps = self.frames / wall if wall > 0 else 0.0
        lat = self.percentile(50, last=120)
        lat_txt = f"{lat:5.0f} ms" if lat is not None else "   -- ms"
        gate = "talk" if self.gate_open else "quiet"
        return (f"in {self.input_db:6.1f} dBFS {gate:5s} | {fps:5.1f} fps | latency {lat_txt} "
                f"| late {self.late} | dropped {self.dropped} | frames {self.frames}")

    def summary(self) -> dict:
        """Everything worth reporting at exit, JSON-able."""
        p = {f"p{q}_ms": (round(v, 2) if (v := self.percentile(q)) is not None else None)
             for q in (50, 95, 99)}
        return {"frames": self.frames, "audio_seconds": round(self.audio_seconds, 3),
                "wall_seconds": round(self.wall_seconds(), 3), "fps": self.fps,
                "algorithmic_ms": round(self.algorithmic_ms, 2), **p,
                "late": self.late, "dropped": self.dropped, "reconnects": self.reconnects,
                "cpu_percent": round(self.cpu_percent(), 2),
                "cpu_percent_inference": round(self.inference_cpu_percent(), 2),
                "drift_frames": self.drift_frames(),
                "clock_drift_ms": (round(d, 2) if (d := self.clock_drift_ms()) is not None else None),
                "sinks": self.sink_stats, "finished": self.finished_reason, "error": self.error}

    def summary_text(self) -> str:
        """Human summary printed on exit."""
        s = self.summary()
        lat = ("latency p50/p95/p99 " + "/".join(f"{s[k]:.0f}" for k in ("p50_ms", "p95_ms", "p99_ms"))
               + f" ms (algorithmic {s['algorithmic_ms']:.0f} ms)") if s["p50_ms"] is not None \
            else "no frames"
        lines = [f"{s['frames']} frames for {s['audio_seconds']:.2f} s of audio in "
                 f"{s['wall_seconds']:.2f} s; {lat}; late {s['late']}, dropped {s['dropped']}, "
                 f"reconnects {s['reconnects']}, CPU {s['cpu_percent']:.1f}% of a core"]
        for st in s["sinks"]:
            extra = "".join(f", {k.replace('_', ' ')} {v}" for k, v in st.items()
                            if k not in ("sink", "frames"))
            lines.append(f"  {st['sink']}: {st['frames']} frames{extra}")
        return "\n".join(lines)
