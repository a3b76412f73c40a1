"""``anytalk-rt bench student``: the student in fp32 PyTorch eager vs onnxruntime, one thread each.

Same model, same audio, one run; each PyTorch measurement is interleaved with its
onnxruntime counterpart (A, B, A, B, ...) and the best of ``--repeats`` is kept, so both
sides see the same machine conditions. Times are the CPU time of the calling thread
(``time.thread_time``; both runtimes compute on that one thread): on an idle machine it
equals wall time, on a busy one it is not inflated by other processes' scheduling.

Reports:

* ``speedup_vs_torch`` = ``speedup_vs_torch_streaming``: the paper's setting (the
  student runs frame by frame as audio arrives, 110 FPS in the paper), measured per
  10 ms hop: the same streaming step with explicit state, ``--frames-per-call`` hops per
  call (default: the model card's), PyTorch eager
  (``StreamingStudent``) vs onnxruntime through the runtime engine (pushes of one hop, as
  live audio arrives). Per-call overhead dominates there, which is where onnxruntime
  wins; ``speedup_vs_torch_streaming_k1`` is the same at the smallest call, one body step
  (one hop; two for a model with ``body_stride`` 2);
* ``speedup_vs_torch_offline`` = rtf_onnx / rtf_torch: whole clip in one call
  (``Student.forward`` vs ``StreamingEngine.frames``). This tiny network (~175k
  multiply-adds per frame) is compute-bound there in both runtimes, so the offline ratio
  is small (~1.5-2x);
* ``rtf_onnx`` / ``rtf_torch``: seconds of audio per second of compute, offline;
* ``frames_per_s_onnx``: output frames per second of compute for ``convert`` at ``--fps``;
* ``streaming_ms_per_hop`` (+ ``_torch``, ``_k1``): cost per 10 ms hop when streaming;
  ``streaming_max_abs_diff``: largest difference between the streamed and the offline
  weights (the engine's streaming output equals offline up to float rounding);
* ``resampler_us_per_10ms``: the live input resampler (:class:`StreamResampler`) fed
  10 ms chunks of 48 kHz and 44.1 kHz audio (to the model's rate), µs per chunk;
* ``peak_rss_mb_runtime``: peak RSS of a subprocess that imports only the runtime and
  streams + converts the same audio (and whether torch/librosa got imported there).

The model: ``--run RUN`` (its checkpoint, exported to a temporary ONNX so both sides are
the same weights), else ``--model X.onnx`` or the built-in default model (PyTorch side
rebuilt from the card's config; weights from ``RUN`` if ``--run`` is given too, else
random — timing of this dense network does not depend on the weights, noted in the
output), else a random-init network.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    parser.add_argument("--run", default=None, help="training run directory (checkpoint.pt)")
    parser.add_argument("--model", default=None, help="exported .onnx (default: the built-in default model)")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the test audio (default 10)")
    parser.add_argument("--repeats", type=int, default=7, help="timing repeats, best is reported (default 7)")
    parser.add_argument("--frames-per-call", type=int, default=None, metavar="K",
                        help="hops per streaming call on both sides (default: the model card's)")
    parser.add_argument("--fps", type=float, default=60.0, help="output fps for frames_per_s_onnx (default 60)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")


def _best(fns: dict, repeats: int) -> dict:
    """Best thread-CPU time of each function over ``repeats`` interleaved rounds."""
    for fn in fns.values():
        fn()  # warm-up
    best = {name: float("inf") for name in fns}
    for _ in range(max(1, repeats)):
        for name, fn in fns.items():
            t0 = time.thread_time()
            fn()
            best[name] = min(best[name], time.thread_time() - t0)
    return best


def _resampler_cost(seconds: float, sr_out: int, repeats: int) -> dict:
    """µs of thread CPU per 10 ms chunk of the streaming input resampler, per input rate."""
    import numpy as np

    from anytalk_rt.runtime.resample import StreamResampler

    out = {}
    for sr_in in (48000, 44100):
        x = np.random.default_rng(7).standard_normal(int(seconds * sr_in)).astype(np.float32)
        hop = sr_in // 100

        def stream(x=x, hop=hop, sr_in=sr_in):
            s = StreamResampler(sr_in, sr_out)
            for i in range(0, len(x), hop):
                s.process(x[i:i + hop])

        t = _best({"r": stream}, max(3, repeats // 2))["r"]
        out[str(sr_in)] = round(1e6 * t / (len(x) / hop), 2)
    return out


def _rss_probe(model_path: Path, seconds: float) -> dict:
    """Peak RSS of the runtime path, measured in a fresh interpreter."""
    code = (
        "import json, resource, sys\n"
        "import numpy as np\n"
        "from anytalk_rt.runtime.engine import StreamingEngine\n"
        "x = np.load(sys.argv[1])\n"
        "e = StreamingEngine(sys.argv[2])\n"
        "e.convert(x, 16000, 60.0)\n"
        "for i in range(0, len(x), 160):\n"
        "    e.push(x[i:i + 160], 16000)\n"
        "e.flush()\n"
        # VmHWM, not ru_maxrss: Linux keeps ru_maxrss across exec (it would report the parent's peak).
        "try:\n"
        "    hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]\n"
        "    peak = int(hwm.split()[1]) / 1024.0\n"
        "except (OSError, IndexError):\n"
        "    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0\n"
        "print(json.dumps({'peak_rss_mb': round(peak, 1),\n"
        "                  'torch_imported': 'torch' in sys.modules, 'librosa_imported': 'librosa' in sys.modules}))\n"
    )
    import numpy as np

    from anytalk_rt.export.onnx_export import speech_like_signal

    with tempfile.TemporaryDirectory() as tmp:
        wav = Path(tmp) / "x.npy"
        np.save(wav, speech_like_signal(seconds))
        env = dict(os.environ, OMP_NUM_THREADS="1")
        out = subprocess.run([sys.executable, "-c", code, str(wav), str(model_path)], capture_output=True,
                             text=True, env=env, timeout=300)
    if out.returncode != 0:
        return {"error": (out.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _models(args, tmp: Path):
    """(torch Student, onnx path, note) for the options given."""
    import torch

    from anytalk_rt.export.onnx_export import export_run
    from anytalk_rt.train_distill.student.checkpoint import load_checkpoint, save_checkpoint
    from anytalk_rt.train_distill.student.config import StudentConfig
    from anytalk_rt.train_distill.student.model import Student

    if args.run and not args.model:
        model, _, _ = load_checkpoint(Path(args.run) / "checkpoint.pt" if Path(args.run).is_dir() else args.run)
        out = tmp / "run.onnx"
        export_run(args.run, out)
        return model, out, f"trained run {args.run} (same weights on both sides)"
    from anytalk_rt.errors import ModelError
    from anytalk_rt.runtime.engine import load_session
    from anytalk_rt.runtime.models import resolve_model

    try:
        path = resolve_model(args.model)
    except ModelError:
        if args.model:
            raise
        path = None
    if path is not None:
        _, card = load_session(path)
        if args.run:
            model, _, _ = load_checkpoint(Path(args.run) / "checkpoint.pt" if Path(args.run).is_dir() else args.run)
            note = f"{path.name}; PyTorch weights from {args.run}"
        else:
            torch.manual_seed(0)
            model = Student(StudentConfig.from_dict(dict(card.student_config))).eval()
            note = f"{path.name}; PyTorch side: same architecture, random weights (timing is weight-independent)"
        return model, path, note
    torch.manual_seed(0)
    model = Student(StudentConfig()).eval()
    save_checkpoint(tmp / "checkpoint.pt", model, {"note": "bench random init"})
    out = tmp / "random.onnx"
    export_run(tmp, out)
    return model, out, "no trained model found: random-init default network (timing only)"


def measure(args) -> dict:
    """Run every measurement; returns the results dict."""
    import numpy as np
    import torch

    from anytalk_rt.errors import AnyTalkError
    from anytalk_rt.export.onnx_export import speech_like_signal
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.train_distill.student.streaming import StreamingStudent

    if args.frames_per_call is not None and args.frames_per_call < 1:
        raise AnyTalkError(f"--frames-per-call must be >= 1, got {args.frames_per_call}")
    if not args.seconds > 0:
        raise AnyTalkError(f"--seconds must be > 0, got {args.seconds:g}")
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmpd:
        model, onnx_path, note = _models(args, Path(tmpd))
        eng = StreamingEngine(onnx_path, threads=1, frames_per_call=args.frames_per_call)
        card = eng.card
        x = speech_like_signal(args.seconds, card.sample_rate)
        dur = len(x) / card.sample_rate
        xt = torch.from_numpy(x)[None]
        hop = card.hop
        n_out = int(np.ceil(dur * args.fps))

        def torch_offline():
            with torch.no_grad():
                model(xt)

        off = _best({"torch": torch_offline, "onnx": lambda: eng.frames(x, card.sample_rate),
                     "convert": lambda: eng.convert(x, card.sample_rate, args.fps)}, args.repeats)

        stream = StreamingStudent(model).eval()
        streamed: list = []

        def streaming_pair(k: int):
            """(torch step, onnx engine) over the same hops, k hops per call."""
            n_calls = max(1, min(len(x) // (k * hop), 1000 // k))  # eager is slow: <= 10 s of hops
            n_hops = n_calls * k

            def torch_stream():
                st = stream.initial_state()
                with torch.no_grad():
                    for c in range(n_calls):
                        out = stream(xt[:, c * k * hop:(c + 1) * k * hop], *st)
                        st = list(out[2:])

            def onnx_stream():
                eng.reset()
                parts = [eng.push(x[i:i + hop], card.sample_rate) for i in range(0, n_hops * hop, hop)]
                if not streamed:
                    streamed.append(np.concatenate([p.weights for p in parts] + [eng.flush().weights]))

            eng.configure(frames_per_call=k)
            t = _best({"torch": torch_stream, "onnx": onnx_stream}, max(3, args.repeats // 2))
            return {name: 1000.0 * v / n_hops for name, v in t.items()}

        k = eng.frames_per_call
        per_hop = streaming_pair(k)
        ref = eng.frames(x[: len(x) // (k * hop) * k * hop], card.sample_rate).weights
        n_cmp = min(len(ref), len(streamed[0]))
        diff = float(np.abs(streamed[0][:n_cmp] - ref[:n_cmp]).max()) if n_cmp else 0.0
        step = card.body_stride  # the smallest call: one body step
        per_hop_k1 = streaming_pair(step) if k != step else per_hop
        eng.configure(frames_per_call=k)
        resampler_us = _resampler_cost(args.seconds, card.sample_rate, args.repeats)
        rss = _rss_probe(onnx_path, args.seconds)
        size = os.path.getsize(onnx_path)

    hop_ms = 1000.0 * hop / card.sample_rate
    res = {
        "model": note, "audio_seconds": round(dur, 3), "threads": 1, "timer": "thread CPU time, best of repeats",
        "n_parameters": card.n_parameters, "onnx_bytes": size, "lookahead_ms": card.lookahead_ms,
        "rtf_onnx": dur / off["onnx"], "rtf_torch": dur / off["torch"],
        "speedup_vs_torch_offline": off["torch"] / off["onnx"],
        "frames_per_s_onnx": n_out / off["convert"], "fps": args.fps,
        "frames_per_call": k, "body_stride": card.body_stride,
        "streaming_ms_per_hop": per_hop["onnx"], "streaming_ms_per_hop_torch": per_hop["torch"],
        "speedup_vs_torch_streaming": per_hop["torch"] / per_hop["onnx"],
        "streaming_ms_per_hop_k1": per_hop_k1["onnx"], "streaming_ms_per_hop_torch_k1": per_hop_k1["torch"],
        "speedup_vs_torch_streaming_k1": per_hop_k1["torch"] / per_hop_k1["onnx"],
        "streaming_max_abs_diff": diff, "resampler_us_per_10ms": resampler_us,
        "peak_rss_mb_runtime": rss.get("peak_rss_mb"), "runtime_imports_torch": rss.get("torch_imported"),
        "runtime_imports_librosa": rss.get("librosa_imported"),
        "targets": {"rtf_onnx": 2000, "speedup_vs_torch": 5, "streaming_ms_per_hop": 0.1},
    }
    res["speedup_vs_torch"] = res["speedup_vs_torch_streaming"]  # the paper's (streaming) setting
    res["core_fraction_streaming"] = res["streaming_ms_per_hop"] / hop_ms
    if "error" in rss:
        res["rss_error"] = rss["error"]
    return res


def run(args: argparse.Namespace) -> int:
    """Measure and print a table (or JSON)."""
    res = measure(args)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    t = res["targets"]
    k = res["frames_per_call"]
    rows = [
        ("model", res["model"], ""),
        ("parameters / ONNX size", f"{res['n_parameters']:,} / {res['onnx_bytes'] / 1e6:.2f} MB", "<= 2 MB"),
        (f"speedup_vs_torch (streaming, {k} hop/call)", f"{res['speedup_vs_torch']:.2f}x",
         f">= {t['speedup_vs_torch']} (the paper's frame-by-frame setting)"),
        (f"  ... at {res['body_stride']} hop(s)/call", f"{res['speedup_vs_torch_streaming_k1']:.2f}x", ""),
        ("speedup_vs_torch_offline (whole clip)", f"{res['speedup_vs_torch_offline']:.2f}x",
         "(compute-bound on both sides)"),
        ("rtf_onnx (offline, 1 thread)", f"{res['rtf_onnx']:.0f}", f">= {t['rtf_onnx']}"),
        ("rtf_torch (fp32 eager, 1 thread)", f"{res['rtf_torch']:.0f}", ""),
        (f"frames_per_s_onnx at {res['fps']:g} fps", f"{res['frames_per_s_onnx']:.0f}", ""),
        (f"streaming ms per 10 ms hop ({k} hop/call)", f"{res['streaming_ms_per_hop']:.4f}",
         f"<= {t['streaming_ms_per_hop']}"),
        ("  ... torch eager", f"{res['streaming_ms_per_hop_torch']:.4f}", ""),
        (f"  ... at {res['body_stride']} hop(s)/call: onnx / torch",
         f"{res['streaming_ms_per_hop_k1']:.4f} / {res['streaming_ms_per_hop_torch_k1']:.4f}", ""),
        ("streamed vs offline weights, max diff", f"{res['streaming_max_abs_diff']:.1e}", "float rounding"),
        ("input resampler, µs per 10 ms (48k / 44.1k)",
         f"{res['resampler_us_per_10ms']['48000']:.1f} / {res['resampler_us_per_10ms']['44100']:.1f}", ""),
        ("peak RSS of runtime path", f"{res['peak_rss_mb_runtime']} MB" if res["peak_rss_mb_runtime"] else
         res.get("rss_error", "n/a"), ""),
        ("runtime imports torch / librosa", f"{res['runtime_imports_torch']} / {res['runtime_imports_librosa']}", "False / False"),
    ]
    print(f"(times: {res['timer']}, one thread each, PyTorch and onnxruntime interleaved)")
    w = max(len(r[0]) for r in rows)
    for name, val, target in rows:
        print(f"{name:<{w}}  {val:<24} {target}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser(prog="anytalk-rt bench student")
    add_arguments(p)
    sys.exit(run(p.parse_args()))
