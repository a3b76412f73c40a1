#!/usr/bin/env bash
# Real-voice check of the built-in models on the recordings shipped by Debian's alsa-utils.
#
#   bash scripts/eval_real_voice.sh [WORKDIR]      # WORKDIR kept if given, else a temp dir
#   MODELS="default lowlatency runs/x/model.onnx" bash scripts/eval_real_voice.sh
#
# /usr/share/sounds/alsa/{Front,Rear,Side}_*.wav are 48 kHz recordings of one human voice
# saying "front center", "rear left", ...: the only real speech on a bare machine. They
# are padded with 0.5 s of silence before and after (the align build takes clips of at
# least 2 s; the recordings' own pauses are digital zeros too), forced-aligned into a
# teacher set (`anytalk-rt teacher build --source align`, WAV + TXT pairs), and every
# model is measured on all 8 clips with `anytalk-rt eval --split all`. Tiny and without
# bilabials (closure is n/a), but real speech, unseen in training. Noise.wav (1.4 s of
# noise), 2 s of digital silence and seeded white / pink / brown noise at -30 and -40 dBFS
# check that the mouth stays closed and still.
set -euo pipefail
cd "$(dirname "$0")/.."
ALSA=/usr/share/sounds/alsa
MODELS="${MODELS:-default lowlatency}"
PY="${PYTHON:-python3}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
if [ ! -f "$ALSA/Front_Center.wav" ]; then
  echo "error: $ALSA/*.wav not found; install them with: apt-get install alsa-utils" >&2
  exit 2
fi
if [ $# -ge 1 ]; then
  WORK="$1"; mkdir -p "$WORK"
else
  WORK="$(mktemp -d)"; trap 'rm -rf "$WORK"' EXIT  # reports go with it
fi
CORPUS="$WORK/corpus"; SET="$WORK/set"

# 1. corpus: name.wav (padded) + name.txt (transcript), one speaker folder.
"$PY" - "$ALSA" "$CORPUS/alsa" <<'EOF'
import sys
from pathlib import Path

import numpy as np
import soundfile as sf

from anytalk_rt.atomic import atomic_target

src, out = Path(sys.argv[1]), Path(sys.argv[2])
out.mkdir(parents=True, exist_ok=True)
PAD_S = 0.5
for side in ("Front", "Rear", "Side"):
    for pos in ("Center", "Left", "Right"):
        if side == "Side" and pos == "Center":
            continue
        name = f"{side}_{pos}"
        x, sr = sf.read(src / f"{name}.wav", dtype="float32", always_2d=True)
        pad = np.zeros((int(PAD_S * sr), x.shape[1]), np.float32)
        with atomic_target(out / f"{name}.wav") as tmp:
            sf.write(tmp, np.concatenate([pad, x, pad]), sr, format="WAV", subtype="PCM_16")
        (out / f"{name}.txt").write_text(f"{side.lower()} {pos.lower()}\n", encoding="utf-8")
EOF

# 2. teacher set (resumes if WORKDIR already holds it).
anytalk-rt teacher build --source align --corpus "$CORPUS" --out "$SET" --workers 1 --quiet
echo "teacher set: $SET"

# 3. every model on every clip.
for m in $MODELS; do
  tag="$(basename "$m" .onnx)"
  echo
  echo "=== $m on the alsa-utils real voice (8 clips, all splits) ==="
  anytalk-rt eval --model "$m" --data "$SET" --split all --quiet --out "$WORK/report_$tag.json"
done

# 4. no speech: the mouth should stay closed (gap <= 0.10 jaw gap) and still (< 0.5 units/s).
echo
echo "=== stillness without speech (gap relative to the jawOpen=1 gap; speed in weight units/s) ==="
"$PY" - "$ALSA/Noise.wav" $MODELS <<'EOF'
import sys

import numpy as np
import soundfile as sf

from anytalk_rt.train_distill.student.audio_fx import colored_noise
from anytalk_rt.train_distill.student.evaluate import stillness

noise, sr = sf.read(sys.argv[1], dtype="float32")
inputs = {"Noise.wav": (noise, sr), "silence 2 s": (np.zeros(32000, np.float32), 16000)}
# Seeded room/fan-like noises at the level of Noise.wav (-30 dBFS, ~11 dB under the voice)
# and 10 dB quieter: one recording is a single sample of what a microphone hears.
rng = np.random.default_rng(0)
for kind in ("white", "pink", "brown"):
    base = colored_noise(32000, kind, rng).astype(np.float64)
    base /= np.sqrt(np.mean(base ** 2))
    for db in (-30, -40):
        inputs[f"{kind} {db} dB"] = ((base * 10 ** (db / 20)).astype(np.float32), 16000)
print(f"{'model':12s} {'input':12s} {'max gap':>8s} {'max speed':>10s} {'still':>7s}  busiest shape")
for m in sys.argv[2:]:
    still = 0
    for what, (x, rate) in inputs.items():
        r = stillness(m, x, rate)
        still += r["still_fraction"] >= 0.999
        print(f"{m[-12:]:12s} {what:12s} {r['max_gap_rel']:8.3f} {r['max_speed']:10.2f} "
              f"{100 * r['still_fraction']:6.1f}%  {r['busiest_shape']} (max weight {r['max_weight']:.2f})")
    print(f"{m[-12:]:12s} still on every frame of {still} of {len(inputs)} inputs without speech")
EOF
if [ $# -ge 1 ]; then echo; echo "reports: $WORK/report_*.json"; fi
