"""The full-AnyTalk teacher sub-commands of ``anytalk-rt teacher`` (registered by cli_teacher).

    anytalk-rt teacher anytalk-bundle --rig R --audio-dir A --out BUNDLE [--clips 1600] [--size 512]
    anytalk-rt teacher anytalk-run BUNDLE [--command TEMPLATE] [--address ADDR] [--retries 2]
                                   [--gpus 1] [--cwd DIR] [--dry-run]
    anytalk-rt teacher anytalk-ingest BUNDLE --out SET [--ray] [--address ADDR]
"""
from __future__ import annotations

import argparse
import sys

COMMANDS = ("anytalk-bundle", "anytalk-run", "anytalk-ingest")


def add_parsers(sub) -> None:
    """Add the bundle sub-commands to ``teacher``'s sub-parsers."""
    from anytalk_rt.train_distill.teacher.video.fanout_clip import DEFAULT_COMMAND

    b = sub.add_parser("anytalk-bundle", help="write the CsF job bundle for a GPU host (stills, clips, driver)")
    b.add_argument("--rig", default="builtin", help="rig: .glb/.gltf, .npz, OBJ folder or 'builtin'")
    b.add_argument("--landmark-vertices", default=None, metavar="FILE",
                   help="68 landmark vertex ids (JSON/text) for rigs without them")
    b.add_argument("--audio-dir", required=True, help="folder of speech (WAV/FLAC, LibriSpeech layout works)")
    b.add_argument("--out", required=True, help="bundle folder (re-run to complete it)")
    b.add_argument("--clips", type=int, default=1600, help="clips to select (default 1600)")
    b.add_argument("--size", type=int, default=512, help="still size in pixels (default 512, CsF's)")
    b.add_argument("--seed", type=int, default=0, help="clip selection seed (default 0)")
    b.add_argument("--min-s", type=float, default=2.0, help="shortest clip in seconds (default 2)")
    b.add_argument("--max-s", type=float, default=12.0, help="longest clip in seconds (default 12)")
    b.add_argument("--speakers", default=None, metavar="JSONL",
                   help="manifest of {\"audio\", \"speaker\", \"text\"} lines (default: folders)")
    b.add_argument("--ssaa", type=int, default=2, help="render supersampling 1-4 (default 2)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")

    r = sub.add_parser("anytalk-run", help="generate the bundle's videos as Ray tasks (resumable)")
    r.add_argument("bundle")
    r.add_argument("--command", default=DEFAULT_COMMAND,
                   help="per-clip command template with {source} {audio} {output} {net_dir} {clip_id} "
                        "{n_frames} {duration} {bundle} {gpu} (default: CsF inference, pose 0 / face 1 / lip 2)")
    r.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray instance)")
    r.add_argument("--retries", type=int, default=2, help="retries of a failed clip (default 2)")
    r.add_argument("--gpus", type=float, default=1.0, help="GPUs per clip (default 1; 0 for a CPU command)")
    r.add_argument("--cpus", type=float, default=1.0, help="CPUs per clip (default 1)")
    r.add_argument("--cwd", default=None,
                   help="working directory of the command, a template (e.g. /data/AnyTalk_CsF_{gpu}: "
                        "one CsF copy per GPU); default: the current directory")
    r.add_argument("--timeout", type=float, default=None, help="seconds before an attempt is killed")
    r.add_argument("--local-cpus", type=int, default=None, help="CPUs of a local Ray instance (default: all)")
    r.add_argument("--dry-run", action="store_true", help="print the commands of the unfinished clips")
    r.add_argument("--quiet", action="store_true", help="no progress bar")

    i = sub.add_parser("anytalk-ingest", help="lift a bundle's generated videos into a teacher set")
    i.add_argument("bundle")
    i.add_argument("--out", required=True, help="teacher set folder (re-run to resume)")
    i.add_argument("--ray", action="store_true", help="lift the videos as Ray tasks")
    i.add_argument("--address", default=None, help="Ray cluster address (with --ray)")
    i.add_argument("--local-cpus", type=int, default=None, help="CPUs of a local Ray instance")
    i.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run one of :data:`COMMANDS`; returns the exit code."""
    if args.teacher_cmd == "anytalk-bundle":
        return _bundle(args)
    if args.teacher_cmd == "anytalk-run":
        return _run(args)
    return _ingest(args)


def _bundle(args) -> int:
    from anytalk_rt.rig_io import load_rig
    from anytalk_rt.train_distill.teacher.video.bundle_writer import write_bundle

    rig = load_rig(args.rig, landmark_vertices=args.landmark_vertices)
    s = write_bundle(args.out, rig, args.audio_dir, clips=args.clips, size=args.size, seed=args.seed,
                     min_s=args.min_s, max_s=args.max_s, speakers_manifest=args.speakers, ssaa=args.ssaa,
                     rig_spec=args.rig, progress=not args.quiet)
    for line in s.lines():
        print(line)
    return 0


def _run(args) -> int:
    import shlex

    from anytalk_rt.train_distill.teacher.video.bundle import Bundle
    from anytalk_rt.train_distill.teacher.video.fanout import pending_clips, run_bundle
    from anytalk_rt.train_distill.teacher.video.fanout_clip import RunConfig, check_template, clip_values, format_command

    cfg = RunConfig(command=args.command, retries=args.retries, num_gpus=args.gpus, num_cpus=args.cpus,
                    timeout_s=args.timeout, cwd=args.cwd)
    if args.dry_run:
        check_template(cfg.command)
        b = Bundle(args.bundle)
        todo, done, rejected = pending_clips(b)
        for c in todo:
            print(shlex.join(format_command(cfg.command, clip_values(b, c, c.output))))
        print(f"# {len(todo)} to generate, {done} done, {len(rejected)} rejected", file=sys.stderr)
        return 0
    rep = run_bundle(args.bundle, cfg, address=args.address, progress=not args.quiet,
                     num_cpus=args.local_cpus)
    for line in rep.lines():
        print(line)
    return 1 if rep.failed else 0


def _ingest(args) -> int:
    from anytalk_rt.train_distill.teacher.video.bundle_ingest import ingest_bundle

    s = ingest_bundle(args.bundle, args.out, use_ray=args.ray, address=args.address,
                      progress=not args.quiet, num_cpus=args.local_cpus)
    for line in s.lines():
        print(line)
    return 0 if s.written or s.skipped else 2
