"""The bash driver of a CsF bundle (``run_csf.sh``), run from the AnyTalk_CsF repo root."""
from __future__ import annotations

from anytalk_rt.train_distill.teacher.video.bundle_format import (CSF_TRAIN_STEPS, FACE_WEIGHT, FPS, FRAME_TOLERANCE,
                                                                  LIP_WEIGHT, POSE_WEIGHT)


def driver_script(name: str, n_stills: int, net_dir: str) -> str:
    """The bash driver run from the AnyTalk_CsF repo root (see its header for usage)."""
    return _DRIVER.replace("@NAME@", name).replace("@N_STILLS@", str(n_stills)) \
        .replace("@NET_DIR@", net_dir).replace("@STEPS@", str(CSF_TRAIN_STEPS)) \
        .replace("@FPS@", str(FPS)).replace("@TOL@", str(FRAME_TOLERANCE)) \
        .replace("@POSE@", f"{POSE_WEIGHT:g}").replace("@FACE@", f"{FACE_WEIGHT:g}") \
        .replace("@LIP@", f"{LIP_WEIGHT:g}")


_DRIVER = r"""#!/usr/bin/env bash
# AnyTalk CsF driver, written by 'anytalk-rt teacher anytalk-bundle'.
#
# Run from the root of an AnyTalk_CsF checkout with Hallo's pretrained_models/ in place:
#     bash /path/to/BUNDLE/run_csf.sh [--dry-run] [--step static|preprocess|train|infer|all]
# Steps (each skipped when its output exists and is valid, so a re-run resumes):
#   static      stills -> 10 s still videos (create_static_videos.py)
#   preprocess  Hallo preprocessing steps 1 and 2 + stage-2 meta info; stops if a still was dropped
#   train       character-specific fine-tuning (train_csf.py) -> @NET_DIR@
#   infer       one video per speech clip into BUNDLE/videos (pose @POSE@, face @FACE@, lip @LIP@),
#               a log per clip in BUNDLE/logs; failures listed in BUNDLE/logs/failed.txt
#               (exit status 1 when a clip failed; re-run to retry only the unfinished clips)
# Environment: PYTHON (python), ACCELERATE (accelerate), SHARD/NSHARDS (split the clips over
# several hosts by hand; or use 'anytalk-rt teacher anytalk-run' for a Ray fan-out).
# One job per working copy: CsF's cache files collide across concurrent jobs.
set -euo pipefail

BUNDLE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
CSF_ROOT="$(pwd)"
NAME="@NAME@"
N_STILLS=@N_STILLS@
FPS=@FPS@
TOL=@TOL@
NET_DIR="@NET_DIR@"
PYTHON="${PYTHON:-python}"
ACCELERATE="${ACCELERATE:-accelerate}"
SHARD="${SHARD:-0}"
NSHARDS="${NSHARDS:-1}"
DATA="data/$NAME"
DRY=0
STEP=all

while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=1 ;;
    --step) shift; STEP="${1:-}" ;;
    -h|--help) sed -n '2,16p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "run_csf.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done
case "$STEP" in static|preprocess|train|infer|all) ;; *) echo "run_csf.sh: unknown step '$STEP'" >&2; exit 2 ;; esac

mkdir -p "$BUNDLE/logs" "$BUNDLE/videos"
LOG="$BUNDLE/logs/run_csf.log"

say() {
  if [ "$DRY" = 1 ]; then echo "# $*" >&2; else echo "[$(date '+%F %T')] $*" | tee -a "$LOG" >&2; fi
}

# run LOGFILE CMD...: print the exact command; execute it unless --dry-run, output to LOGFILE.
run() {
  local logfile="$1"; shift
  printf '%q ' "$@"; echo
  if [ "$DRY" = 1 ]; then return 0; fi
  { echo "[$(date '+%F %T')] $(printf '%q ' "$@")"; } >> "$logfile"
  "$@" < /dev/null >> "$logfile" 2>&1  # stdin closed: ffmpeg & co. would eat the clip list
}

count() { find "$1" -maxdepth 1 -type f -name "$2" -size +0 2>/dev/null | wc -l | tr -d ' '; }

# valid_video FILE FRAMES: non-empty, and (with ffprobe) FRAMES +- TOL video frames.
valid_video() {
  [ -s "$1" ] || return 1
  command -v ffprobe >/dev/null 2>&1 || return 0
  local n
  n="$(ffprobe -v error -select_streams v:0 -count_packets -show_entries stream=nb_read_packets \
       -of csv=p=0 "$1" 2>/dev/null | head -n1 | tr -d '[:space:]')" || return 1
  [ -n "$n" ] || return 1
  local d=$(( n > $2 ? n - $2 : $2 - n ))
  [ "$d" -le "$TOL" ]
}

if [ "$DRY" = 0 ] && [ ! -f scripts/inference.py ]; then
  echo "run_csf.sh: run this from the AnyTalk_CsF repo root (no scripts/inference.py in $CSF_ROOT)" >&2
  exit 2
fi

step_static() {
  if [ "$(count "$DATA/videos" '*.mp4')" = "$N_STILLS" ]; then say "static: $N_STILLS still videos present, skipped"; return; fi
  mkdir -p "$DATA/videos"
  say "static: $N_STILLS stills -> $DATA/videos"
  run "$LOG" "$PYTHON" scripts/create_static_videos.py --input-dir "$BUNDLE/stills" \
      --output-dir "$DATA/videos" --duration 10 --fps "$FPS" --overwrite
}

step_preprocess() {
  if [ "$(count "$DATA/face_mask" '*.png')" = "$N_STILLS" ]; then
    say "preprocess 1: skipped"
  else
    run "$LOG" "$PYTHON" -m scripts.data_preprocess --input_dir "$DATA/videos" --step 1
  fi
  if [ "$DRY" = 0 ] && [ "$(count "$DATA/face_mask" '*.png')" != "$N_STILLS" ]; then
    say "preprocess dropped stills (no face found); missing masks:"
    for i in $(seq 0 $((N_STILLS - 1))); do
      f="$(printf '%04d' "$i")"
      [ -s "$DATA/face_mask/$f.png" ] || say "  $f.mp4 <- $(ls "$BUNDLE/stills" | sed -n "$((i + 1))p")"
    done
    exit 1
  fi
  if [ "$(count "$DATA/face_emb" '*.pt')" = "$N_STILLS" ] && [ "$(count "$DATA/audio_emb" '*.pt')" = "$N_STILLS" ]; then
    say "preprocess 2: skipped"
  else
    run "$LOG" "$PYTHON" -m scripts.data_preprocess --input_dir "$DATA/videos" --step 2
  fi
  if [ -s "data/${NAME}_stage2.json" ]; then
    say "meta info: skipped"
  else
    run "$LOG" "$PYTHON" scripts/extract_meta_info_stage2.py --root_path "$DATA" --dataset_name "$NAME"
  fi
}

step_train() {
  if [ -s "$NET_DIR" ]; then say "train: $NET_DIR present, skipped"; return; fi
  local cfg="configs/train/$NAME.yaml"
  # CsF's own config with this character's paths (BUNDLE/configs/csf_overrides.json).
  run "$LOG" "$PYTHON" -c '
import json, sys, yaml
base, over, out = sys.argv[1:4]
cfg = yaml.safe_load(open(base))
for key, value in json.load(open(over)).items():
    node = cfg
    *parents, last = key.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
open(out, "w").write(yaml.safe_dump(cfg, sort_keys=False))
' configs/train/csf.yaml "$BUNDLE/configs/csf_overrides.json" "$cfg"
  local extra=()
  [ -f accelerate_config.yaml ] && extra=(--config_file accelerate_config.yaml)
  run "$LOG" "$ACCELERATE" launch ${extra[@]+"${extra[@]}"} scripts/train_csf.py --config "$cfg"
  if [ "$DRY" = 0 ] && [ ! -s "$NET_DIR" ]; then say "train: finished without $NET_DIR; see $LOG"; exit 1; fi
}

step_infer() {
  if [ "$DRY" = 0 ] && [ ! -s "$NET_DIR" ]; then say "infer: no $NET_DIR; run the train step first"; exit 1; fi
  local i=0 done=0 made=0 failed=0
  : > "$BUNDLE/logs/failed.txt.$SHARD"
  while IFS=$'\t' read -r id audio output frames <&3; do
    [ -n "$id" ] || continue
    i=$((i + 1))
    [ $(( (i - 1) % NSHARDS )) = "$SHARD" ] || continue
    case "$audio$output" in /*|*..*) say "$id: path outside the bundle, skipped"; continue ;; esac
    local out="$BUNDLE/$output" clog="$BUNDLE/logs/$id.log"
    if valid_video "$out" "$frames"; then done=$((done + 1)); continue; fi
    local tmp="$BUNDLE/videos/.$id.partial.mp4"
    rm -f "$tmp"
    if run "$clog" "$PYTHON" scripts/inference.py --source_image "$BUNDLE/source/neutral.png" \
        --driving_audio "$BUNDLE/$audio" --net_dir "$NET_DIR" --output "$tmp" \
        --pose_weight @POSE@ --face_weight @FACE@ --lip_weight @LIP@; then
      if [ "$DRY" = 1 ]; then continue; fi
      if valid_video "$tmp" "$frames"; then mv -f "$tmp" "$out"; made=$((made + 1)); say "$id: done"; continue; fi
      echo "[$(date '+%F %T')] output is not a $frames-frame video" >> "$clog"
    fi
    failed=$((failed + 1))
    echo "$id" >> "$BUNDLE/logs/failed.txt.$SHARD"
    say "$id: FAILED (see $clog)"
  done 3< "$BUNDLE/clips.tsv"
  say "infer: $done already done, $made generated, $failed failed"
  cat "$BUNDLE"/logs/failed.txt.* > "$BUNDLE/logs/failed.txt" 2>/dev/null || true
  [ "$failed" = 0 ]
}

case "$STEP" in
  static) step_static ;;
  preprocess) step_preprocess ;;
  train) step_train ;;
  infer) step_infer ;;
  all) step_static; step_preprocess; step_train; step_infer ;;
esac
"""