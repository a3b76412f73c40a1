"""The project's one time base: 16 kHz mono audio, a 160-sample hop, 100 frames a second.

Teacher sets, the student, the ONNX graph and the runtime engine all count in these units;
every module takes them from here (a model card may state its own, checked against these).
"""
from __future__ import annotations

#: Audio sample rate of teacher sets and the student's input (Hz).
SAMPLE_RATE = 16000
#: Samples per frame (10 ms).
HOP = 160
#: Internal frame rate of teacher data and student output (frames per second).
FPS = SAMPLE_RATE // HOP
#: Seconds per frame.
FRAME_S = 1.0 / FPS
