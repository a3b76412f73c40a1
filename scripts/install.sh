#!/usr/bin/env bash
# Set up AnyTalk-RT on a fresh Debian/Ubuntu machine.
#   bash scripts/install.sh          # runtime + built-in model (wav2csv, live)
#   bash scripts/install.sh dev      # everything the tests, teacher and training need
set -euo pipefail
cd "$(dirname "$0")/.."
mode="${1:-base}"
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
PY="${PYTHON:-python3}"

apt_pkgs=(libportaudio2 libsndfile1)
if [ "$mode" = "dev" ]; then
  # TTS engines with phone timings, PortAudio + a PulseAudio null sink for capture tests,
  # ffmpeg for previews, alsa-utils for its real-voice WAVs (scripts/eval_real_voice.sh).
  apt_pkgs+=(espeak-ng libespeak-ng1 flite festival festvox-kallpc16k pulseaudio pulseaudio-utils ffmpeg libdlib-data alsa-utils)
fi
missing=()
for p in "${apt_pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  echo "[install] apt: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if [ "$mode" = "dev" ]; then
  # The CPU build of torch first, so the project's torch range pulls no CUDA build.
  $PY -c "import torch" 2>/dev/null || $PY -m pip install -q torch==2.13.0
  $PY -m pip install -q -e ".[dev]"
else
  $PY -m pip install -q -e .
fi
echo "[install] done ($mode)"
