"""``anytalk-rt bench student``: the student in fp32 PyTorch eager vs onnxruntime, one thread each.

Same model, same audio, one run. Reports:

* ``rtf_onnx`` / ``rtf_torch``: seconds of audio per second of compute, offline, whole clip
  (onnxruntime through the runtime engine, PyTorch through ``Student.forward``);
* ``speedup_vs_torch`` = rtf_onnx / rtf_torch (offline), and ``speedup_vs_torch_streaming``
  (the streaming step of each, per hop);
* ``frames_per_s_onnx``: output frames per second of compute for ``convert`` at ``--fps``;
* ``streaming_ms_per_hop``: engine cost per 10 ms hop fed in 160-sample pushes;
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
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats, best is reported (default 5)")
    parser.add_argument("--fps", type=float, default=60.0, help="output fps for frames_per_s_onnx (default 60)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")


def _best(fn, repeats: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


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
    from anytalk_rt.train_distill.model import Student, StudentConfig, load_checkpoint, save_checkpoint

    if args.run and not args.model:
        model, _, _ = load_checkpoint(Path(args.run) / "checkpoint.pt" if Path(args.run).is_dir() else args.run)
        out = tmp / "run.onnx"
        export_run(args.run, out)
        return model, out, f"trained run {args.run} (same weights on both sides)"
    from anytalk_rt.errors import ModelError
    from anytalk_rt.modelcard import ModelCard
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

    from anytalk_rt.export.onnx_export import speech_like_signal
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.train_distill.model import StreamingStudent

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmpd:
        model, onnx_path, note = _models(args, Path(tmpd))
        eng = StreamingEngine(onnx_path, threads=1)
        card = eng.card
        x = speech_like_signal(args.seconds, card.sample_rate)
        dur = len(x) / card.sample_rate
        xt = torch.from_numpy(x)[None]

        def torch_offline():
            with torch.no_grad():
                model(xt)

        t_torch = _best(torch_offline, args.repeats)
        t_onnx = _best(lambda: eng.frames(x, card.sample_rate), args.repeats)
        t_conv = _best(lambda: eng.convert(x, card.sample_rate, args.fps), args.repeats)
        n_out = int(np.ceil(dur * args.fps))

        hop = card.hop
        n_hops = len(x) // hop

        def onnx_stream():
            eng.reset()
            for i in range(0, n_hops * hop, hop):
                eng.push(x[i:i + hop], card.sample_rate)

        t_stream = _best(onnx_stream, max(1, args.repeats // 2))
        eng.reset()

        stream = StreamingStudent(model).eval()
        k = eng.frames_per_call
        n_calls = max(1, min(n_hops // k, 250))  # eager is slow: time a bounded number of calls

        def torch_stream():
            st = stream.initial_state()
            with torch.no_grad():
                for c in range(n_calls):
                    out = stream(xt[:, c * k * hop:(c + 1) * k * hop], *st)
                    st = list(out[2:])

        t_tstream = _best(torch_stream, max(1, args.repeats // 2))
        rss = _rss_probe(onnx_path, args.seconds)
        size = os.path.getsize(onnx_path)

    res = {
        "model": note, "audio_seconds": round(dur, 3), "threads": 1,
        "n_parameters": card.n_parameters, "onnx_bytes": size, "lookahead_ms": card.lookahead_ms,
        "rtf_onnx": dur / t_onnx, "rtf_torch": dur / t_torch, "speedup_vs_torch": t_torch / t_onnx,
        "frames_per_s_onnx": n_out / t_conv, "fps": args.fps,
        "streaming_ms_per_hop": 1000.0 * t_stream / n_hops, "frames_per_call": k,
        "streaming_ms_per_hop_torch": 1000.0 * t_tstream / (n_calls * k),
        "peak_rss_mb_runtime": rss.get("peak_rss_mb"), "runtime_imports_torch": rss.get("torch_imported"),
        "runtime_imports_librosa": rss.get("librosa_imported"),
        "targets": {"rtf_onnx": 2000, "speedup_vs_torch": 5, "streaming_ms_per_hop": 0.1},
    }
    res["speedup_vs_torch_streaming"] = res["streaming_ms_per_hop_torch"] / res["streaming_ms_per_hop"]
    res["core_fraction_streaming"] = res["streaming_ms_per_hop"] / (1000.0 * hop / card.sample_rate)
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
    rows = [
        ("model", res["model"], ""),
        ("parameters / ONNX size", f"{res['n_parameters']:,} / {res['onnx_bytes'] / 1e6:.2f} MB", "<= 2 MB"),
        ("rtf_onnx (offline, 1 thread)", f"{res['rtf_onnx']:.0f}", f">= {t['rtf_onnx']}"),
        ("rtf_torch (fp32 eager, 1 thread)", f"{res['rtf_torch']:.0f}", ""),
        ("speedup_vs_torch (offline)", f"{res['speedup_vs_torch']:.2f}x", f">= {t['speedup_vs_torch']}"),
        ("speedup_vs_torch (streaming)", f"{res['speedup_vs_torch_streaming']:.2f}x", ""),
        (f"frames_per_s_onnx at {res['fps']:g} fps", f"{res['frames_per_s_onnx']:.0f}", ""),
        (f"streaming ms per 10 ms hop (k={res['frames_per_call']})", f"{res['streaming_ms_per_hop']:.4f}",
         f"<= {t['streaming_ms_per_hop']}"),
        ("streaming ms per hop, torch eager", f"{res['streaming_ms_per_hop_torch']:.4f}", ""),
        ("peak RSS of runtime path", f"{res['peak_rss_mb_runtime']} MB" if res["peak_rss_mb_runtime"] else
         res.get("rss_error", "n/a"), ""),
        ("runtime imports torch / librosa", f"{res['runtime_imports_torch']} / {res['runtime_imports_librosa']}", "False / False"),
    ]
    w = max(len(r[0]) for r in rows)
    for name, val, target in rows:
        print(f"{name:<{w}}  {val:<24} {target}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser(prog="anytalk-rt bench student")
    add_arguments(p)
    sys.exit(run(p.parse_args()))
