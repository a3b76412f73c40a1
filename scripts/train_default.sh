#!/usr/bin/env bash
# Reproduce the built-in student models from a teacher set with the shipped recipes
# (train_distill/student/recipes/{default,lowlatency}.json; what was tried: docs/TUNING.md):
#   anytalk_rt/models/default.onnx     (anytalk-rt train --recipe default: 70 ms lookahead)
#   anytalk_rt/models/lowlatency.onnx  (anytalk-rt train --recipe lowlatency: 20 ms)
#
# Usage: scripts/train_default.sh TEACHER_SET [RUNS_DIR [TRAIN_OPTIONS...]]
#   TEACHER_SET    the 1,600-clip phonetic set: 'anytalk-rt teacher build --source phonetic
#                  --clips 1600 --seed 0 --val-speakers per-engine --out DIR' (both models)
#   RUNS_DIR       where the run directories go (default: runs/)
#   TRAIN_OPTIONS  passed to 'anytalk-rt train' after the recipe, e.g. --seed 2 --set jerk_weight=22
# Environment: ONLY=default|lowlatency trains one variant; DRY_RUN=1 prints the commands.
#
# The two variants train in parallel, one torch thread each; 22 epochs took 19-24 minutes
# per run on 2 cores. An interrupted run is resumed (with the config it recorded) when the script is
# run again. Then each run is exported into anytalk_rt/models with its metrics and checkpoint.
set -euo pipefail

DATA=${1:?usage: scripts/train_default.sh TEACHER_SET [RUNS_DIR [TRAIN_OPTIONS...]]}
RUNS=${2:-runs}
shift $(( $# < 2 ? $# : 2 ))
ROOT=$(cd "$(dirname "$0")/.." && pwd)
MODELS="$ROOT/anytalk_rt/models"
ONLY=${ONLY:-}
case "$ONLY" in ""|default|lowlatency) ;; *) echo "ONLY must be default or lowlatency, got '$ONLY'" >&2; exit 2 ;; esac
variants=(default lowlatency)
[[ -z "$ONLY" ]] || variants=("$ONLY")
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

EXTRA=("$@")
train_cmd() {  # name: sets cmd to that variant's training command (a resume when its run exists)
    if [[ -f "$RUNS/$1/train_state.pt" ]]; then
        cmd=(anytalk-rt train --data "$DATA" --out "$RUNS/$1" --resume --threads 1 --no-progress)
    else
        cmd=(anytalk-rt train --recipe "$1" --data "$DATA" --out "$RUNS/$1" --threads 1 --no-progress
             ${EXTRA[@]+"${EXTRA[@]}"})
    fi
}

if [[ -n "${DRY_RUN:-}" ]]; then
    for name in "${variants[@]}"; do train_cmd "$name"; echo "${cmd[*]}"; done
    exit 0
fi
mkdir -p "$RUNS"
echo "training ${variants[*]} in parallel; logs in $RUNS/*.log"
pids=()
for name in "${variants[@]}"; do
    train_cmd "$name"
    "${cmd[@]}" > "$RUNS/$name.log" 2>&1 & pids+=($!)
done
rc=0
for k in "${!variants[@]}"; do
    wait "${pids[$k]}" || { echo "${variants[$k]} run failed: see $RUNS/${variants[$k]}.log" >&2; rc=1; }
done
[[ $rc -eq 0 ]] || exit $rc

for name in "${variants[@]}"; do
    anytalk-rt export "$RUNS/$name" -o "$MODELS/$name.onnx"
    cp "$RUNS/$name/metrics.json" "$MODELS/$name.metrics.json"      # held-out report
    cp "$RUNS/$name/checkpoint.pt" "$MODELS/$name.checkpoint.pt"    # for anytalk-rt retarget
    echo "$name: $(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["headline"])' \
        "$RUNS/$name/metrics.json")"
done
