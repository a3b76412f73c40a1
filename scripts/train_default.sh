#!/usr/bin/env bash
# Reproduce the built-in student models from a teacher set:
#   anytalk_rt/models/default.onnx     (lookahead 70 ms, body once per 3 hops, 16 ms window, seed 1, phone head 0.3,
#                                       feature FIR sigma 2 / hw 4)
#   anytalk_rt/models/lowlatency.onnx  (lookahead 20 ms, seed LOW_SEED)
#
# Usage: scripts/train_default.sh TEACHER_SET [RUNS_DIR]
#   TEACHER_SET  the 1,600-clip phonetic set, one speaker of every engine held out:
#                'anytalk-rt teacher build --source phonetic --clips 1600 --seed 0
#                 --val-speakers per-engine --out DIR'
#   RUNS_DIR     where the two run directories go (default: runs/)
# Environment: EPOCHS (default 22), MINUTES (wall-clock budget per run, default 28),
#   SEAL (lip-sealing cue weight, default 6: on a 20-minute set 4 raised P/B/M closure
#   from 8% to 74% at equal steps, at some cost to vowel opening; 0 = the paper's loss),
#   OPEN (opening cue where the teacher's mouth is clearly open), JERK (L1 jerk penalty),
#   GATE (speech gate cross-entropy), STILL (stillness cue), SMOOTH_ON (hidden|features), LOOKAHEAD (default model),
#   BODY_STRIDE (output frames per body step: 3 = the body at 33 Hz), DILATIONS (the blocks' dilations),
#   N_FFT (analysis window in samples),
#   SEED / LOW_SEED (the two variants' seeds), ONLY (default|lowlatency: train one variant),
#   JERK_MODE (absolute|excess: all of the student's jerk, or only its excess over the teacher's),
#   SMOOTH_W_SIGMA / SMOOTH_W_HW (a second fixed causal Gaussian, on the output weights; 0 = off),
#   GAP / GAP_ASYM (inner-lip-gap term on every frame; 0 = off), VEL (velocity-matching
#   term; 0 = off), SMOOTH_SIGMA / SMOOTH_HW (the student's fixed causal Gaussian, sigma
#   and half-width in 10 ms frames); LOW_SEAL, LOW_JERK, LOW_JERK_MODE, LOW_STILL,
#   PHONE (weight of the auxiliary phone-classification loss, a training-only head; 0 = off);
#   FOCUS / FOCUS_RADIUS (a second reconstruction term on P/B/M frames and the open vowels
#   within FOCUS_RADIUS 10 ms frames of one; 0 = off), LOW_FOCUS the same for the low-latency variant;
#   FOCUS_ROUNDED=1 (also every rounded-vowel frame in the focus term), GATE_WEIGHTS=1 (the output
#   weights times the speech gate too: rest is exact when the gate closes),
#   START (stream-start rest term: a fresh stream of silence / quiet noise pulled to rest; 0 = off),
#   REST (rest-pose anchor: Feat2BS's output at the neutral features pulled to all zeros; 0 = off),
#   SETTLE (settling hinge: at-rest frames whose fastest shape moves > 0.3 units/s; 0 = off),
#   VOWEL_OPEN (opening hinge at the middle of open vowels, capped by the teacher's gap; 0 = off),
#   CLOSE (closure hinge at the middle of P/B/M, allowing 0.06 jaw gaps or the teacher's; 0 = off);
#   LOW_SMOOTH_W_SIGMA / LOW_SMOOTH_W_HW, LOW_SMOOTH_SIGMA / LOW_SMOOTH_HW, LOW_PHONE, LOW_OPEN,
#   LOW_FOCUS_RADIUS, LOW_REST, LOW_START, LOW_SETTLE, LOW_VOWEL_OPEN, LOW_CLOSE, LOW_GATE_WEIGHTS, LOW_FOCUS_ROUNDED the same for the low-latency variant. The defaults
#   reproduce the shipped models (round 9's recipe; the default one with the phone head and a
#   wider feature FIR): the default one (session 17's 33 Hz body below: seed 1, PHONE 0.3,
#   SMOOTH_SIGMA 2 SMOOTH_HW 4, OPEN 3, FOCUS 2 / FOCUS_RADIUS 30, the weight FIR 0.7/1,
#   REST 4, GATE_WEIGHTS, START 0.5, STILL 50, the three hinges SETTLE 300, VOWEL_OPEN 10,
#   CLOSE 10, JERK 26, BODY_STRIDE 3, DILATIONS 1,2,4,8,10,10, N_FFT 256, LOOKAHEAD 70) with ONLY=default on the per-engine set, the low-latency one (seed 1) with
#   ONLY=lowlatency on a set built with the default --val-speakers gender (README shows
#   both). DRY_RUN=1 prints the training commands instead of running them.
#   Rounds measured on the held-out voices, default model (closure / opening / silence /
#   jerk x teacher); rounds 1-4 had a 70 ms lookahead and smoothing on the hidden sequence:
#     round 1 (shipped until 2026-12-16): sigma 1/hw 2, seal 4:  97.7% / 93.3% / 94.8% / 4.18x
#     round 2: sigma 2/hw 4, seal 4, GAP 100 GAP_ASYM 3:        71.8% / 99.9% / 88.3% / 1.29x
#     round 3: sigma 2/hw 4, seal 8, GAP 100 GAP_ASYM 1, VEL 0.5, 26 epochs / 28 min:
#                                                              91.4% / 95.4% / 91.7% / 1.30x
#     round 4: SMOOTH_SIGMA 1.5 SMOOTH_HW 3 SEAL 6 GAP 30 GAP_ASYM 1: 93.4% / 97.5% / 92.4% / 1.80x
#   From round 5: 60 ms lookahead, smoothing on the features (SMOOTH_ON=features), speech gate:
#     round 5: sigma 1.5/hw 3, GATE 0.1 (gate before the smoothing), seal 4:
#                                                              98.3% / 91.6% / 95.3% / 2.19x
#     round 5b: as 5 plus seal 6, GAP 30 GAP_ASYM 1:           91.6% / 95.3% / 93.1% / 2.14x
#     round 6: GATE 1, OPEN 30, JERK 10, seal 4:               69.6% / 99.6% / 86.6% / 1.15x
#     round 6b: sigma 2/hw 4, GATE 1, OPEN 30, no jerk term:   78.3% / 99.6% / 88.3% / 1.84x
#     round 7: gate after the smoothing, GATE 3, JERK 15, OPEN 3: 78.2% / 95.1% / 92.4% / 0.77x
#     round 7b: as 7 with OPEN 8:                              80.2% / 98.7% / 91.9% / 0.91x
#   (the opening cue trades closure for opening; the jerk penalty removes jitter but, above
#   ~10, also the short P/B/M closures; the speech gate alone does not make silences still:
#   the student keeps the mouth moving through the ~100 ms audio tail after the last phone,
#   where the teacher is already at rest)
#     round 8: SEAL 6, OPEN 2, JERK 3, GATE 1 (lowlatency: 87.0 / 93.7 / 88.4 / 1.88x):
#                                                              96.3% / 93.9% / 92.9% / 1.51x
#     round 8c: round 8 with EPOCHS 30 (23 min):                96.6% / 94.8% / 93.7% / 1.47x
#       (better on these voices, but on the real ALSA voice silence 78.6% and Noise.wav moved
#       the jaw to 0.13: not shipped)
#     round 9 (shipped until 2026-12-17; its recipe is the defaults below, and its lowlatency
#       variant is still shipped): round 8 plus STILL 10 (stillness cue where the
#       teacher rests):                                        94.9% / 94.3% / 98.7% / 1.71x
#       lowlatency:                                            82.4% / 92.6% / 96.6% / 2.12x
#       real ALSA voice (scripts/eval_real_voice.sh): silence 99.9%, lip-gap corr 0.889;
#       Noise.wav and 2 s of digital silence: closed and still on every frame
#   From round 10: the output weights get a second fixed causal Gaussian (SMOOTH_W_SIGMA 1,
#   SMOOTH_W_HW 2; a post-hoc zero-phase sigma of 1 frame had cut round 9's jerk to 0.85x):
#     round 10a: round 9 + weight smoothing:                  91.5% / 95.5% / 98.2% / 1.14x
#     round 10b: as 10a with JERK 1:                          93.7% / 95.8% / 98.0% / 1.34x
#     round 11a: SEAL 12, JERK 5 JERK_MODE excess:            96.0% / 93.5% / 98.0% / 1.23x
#     round 11b: SEAL 12, JERK 1 (absolute):                  96.6% / 93.2% / 98.3% / 1.44x
#     round 12a: SEAL 9, OPEN 4, JERK 8 excess:                90.4% / 96.7% / 96.9% / 1.11x
#     round 12b: SEAL 9, OPEN 4, JERK 20 excess:               89.5% / 95.9% / 97.0% / 0.89x
#     round 13: SEAL 12, OPEN 3, JERK 15 excess, EPOCHS 30, louder non-speech crops
#       (augment p_nonspeech 0.08, nonspeech_range_db 5-50):    93.0% / 95.9% / 95.6% / 0.95x
#       lowlatency:                                            79.1% / 82.0% / 90.8% / 1.14x
#       (silence misses are the jaw still closing > 50 ms after the last phone; on the real
#       ALSA voice silence 84.4% and 2 s of digital silence moved the jaw: not shipped)
#     round 14: SEAL 12, OPEN 2, JERK 12 JERK_MODE excess, STILL 15, weight FIR (SMOOTH_W_SIGMA 1
#       SMOOTH_W_HW 2):                                        95.8% / 91.9% / 98.8% / 1.03x
#       lowlatency with the same recipe:                       81.2% / 74.3% / 90.6% / 1.03x
#       real ALSA voice: silence 99.8%, lip-gap corr 0.839, jerk 1.56x (round 9: 99.9%, 0.889,
#       2.71x); Noise.wav and 2 s of digital silence closed and still on every frame.
#       Not shipped: opening 2.4 points below round 9, held-out lip-gap correlation 0.765
#       (round 9: 0.798), and a 50-shape retarget from it reaches closure 87% (93% with
#       the fit's seal cue at 48) where round 9's passes (95.4% / 95.3% / 98.3%).
#       Reproduce: SEAL=12 JERK=12 JERK_MODE=excess STILL=15 SMOOTH_W_SIGMA=1 SMOOTH_W_HW=2
#     round 15a: round 14 with OPEN 3, EPOCHS 30 (23 min):    93.6% / 95.6% / 97.7% / 1.11x
#     round 15b: round 14 with EPOCHS 36 (26 min):             96.3% / 92.8% / 98.1% / 0.98x
#     round 16a: no FIRs (SMOOTH_SIGMA 0 SMOOTH_HW 0), JERK 20 excess, STILL 15, EPOCHS 30:
#                                                              67.3% / 87.0% / 99.4% / 1.24x
#       (a jerk penalty alone flattens the motion: the fixed FIRs are the better smoother)
#     round 16b: round 14 with a 2.2x wider body (channels 96, expand 192, via --config;
#       27 epochs in the 29-minute budget):                   96.7% / 93.0% / 97.5% / 1.01x
#     round 17a: SMOOTH_SIGMA 1 SMOOTH_HW 2, weight FIR, SEAL 12, OPEN 2.5, JERK 20 excess,
#       STILL 15, EPOCHS 30:                                   95.1% / 92.2% / 98.2% / 1.03x
#     round 17b: as 17a without the weight FIR:               94.1% / 92.2% / 98.8% / 1.24x
#     round 18a: round 15b with seed 2, on a rebuilt set:     96.2% / 94.0% / 98.0% / 1.00x
#       (15b's opening was 92.8%: seeds move these figures by ~1 point). Not shipped: on
#       the first 300 training clips, silence is 82.5% on piper and 86.0% on flite (round 9:
#       99.2% / 99.5%; `anytalk-rt eval --split train` prints the figures per engine); on
#       the real ALSA voice silence 79.2% (round 9: 99.9%), lip-gap corr 0.805 (0.889), and
#       2 s of digital silence moved the jaw to 0.12. The held-out espeak speakers flatter
#       every recipe with the weight FIR.
#   Round 9's recipe on a set built with `--val-speakers per-engine` (held out: espeak-ng
#   steph3 and flite rms): 86.4% / 88.4% / 99.3% / 1.19x held out; espeak steph3 97.1% /
#   90.7%, flite rms 75.4% / 85.8% (closure / opening). A held-out flite voice is far harder
#   than the two held-out espeak voices of the default split (round 9 there: 94.9% / 94.3%).
#   More speed augmentation on that set does not help (--config augment overrides):
#   p_speed 0.8, 0.75-1.35x: 86.1% / 88.0% / 99.7% / 1.19x (flite rms 75.4% / 85.5%);
#   p_speed 1.0, 0.7-1.45x: 81.5% / 86.9% / 98.6% / 1.16x (flite rms 66.2% / 84.5%).
#   More rounds on that per-engine set (22 epochs, seed 0 unless noted; closure / opening /
#   silence / jerk held out, then espeak steph3 and flite rms closure / opening, then the
#   real ALSA voice's silence and lip-gap corr and how still Noise.wav leaves the mouth):
#     round 9 (as above):                86.4 / 88.4 / 99.3 / 1.19x; 97.1/90.7, 75.4/85.8; 99.8%, 0.887; 100%
#     vocal-tract-length warp (augment p_vtlp 0.8, vtlp_range 0.88-1.12, via --config):
#                                         89.0 / 88.0 / 99.2 / 1.19x; 97.7/89.9, 80.2/85.8; opening 2/3,
#                                         corr 0.858; Noise.wav moved the jaw to 0.12 (85% still)
#     p_vtlp 0.9, 0.8-1.2:               87.3 / 86.6 / 99.7 / 1.23x
#     p_vtlp 0.5, 0.92-1.08:             87.8 / 87.5 / 98.6 / 1.17x; 98.0/88.9, 77.4/85.8; 99.9%, 0.879; 100%
#     LOOKAHEAD 50 (a microphone plan of 5 hops per call, 20 calls/s instead of 25):
#                                         86.3 / 89.1 / 98.6 / 1.35x; 95.9/90.5, 76.4/87.5; 99.0%, 0.874;
#                                         Noise.wav moved the jaw to 0.14 (75% still)
#     LOOKAHEAD 50, seed 2:                91.3 / 87.2 / 98.2 / 1.30x; 98.4/88.6, 84.0/85.6; 99.2%, 0.871; 8 of 8
#     LOOKAHEAD 50, seed 3:                86.2 / 92.1 / 98.6 / 1.31x; 97.5/91.5, 74.6/92.7; 99.9%, 0.853; 7 of 8
#       (4 seeds at 50 ms: closure 86.2-91.3, opening 87.2-92.1, mean 88.7 / 89.9 / 98.7 / 1.32x:
#       a seed moves closure or opening by up to 5 points, so one run decides little)
#     round 19 (shipped default 2026-12-17, morning): LOOKAHEAD 50, seed 1 (chosen from seeds 0 and 1; the best of the four):
#                                         91.1 / 91.0 / 99.5 / 1.32x; 97.8/92.1, 84.2/89.6; 100%, 0.871;
#                                         still on 8 of 8 noise/silence inputs (round 9: 0.889, 8 of 8);
#                                         first 300 training clips: piper 91.2/83.7, flite 88.6/93.9
#                                         (round 9: 92.3/81.6, 88.9/90.6)
#     round 15b's recipe (weight FIR, SEAL 12, JERK 12 excess, STILL 15, 36 epochs):
#                                         92.1 / 85.9 / 97.4 / 0.74x; 98.8/88.3, 85.2/83.1; 94.7%, 0.830;
#                                         2 s of digital silence moved the jaw (6 of 8 still)
#     lowlatency seed 2, round 9:         88.2 / 86.4 / 96.1 / 1.49x; 91.2/85.1, 85.2/88.0; 98.0%, 0.848;
#                                         7 of 8 still (the shipped lowlatency, on the gender split: 8)
#     lowlatency (20 ms, seed 1), round 9: 89.0 / 85.2 / 96.1 / 1.66x; 93.7/83.2, 84.2/87.5; 98.7%, 0.861;
#                                         Noise.wav 47% still (the shipped lowlatency: 100%)
#     lowlatency with p_vtlp 0.8:         86.6 / 84.1 / 95.9 / 1.60x; 92.4/81.6, 80.8/87.0; 97.5%, 0.853; 89%
#   (the warp helps the held-out flite voice's closure at 60 ms and hurts it at 20 ms: no
#   consistent gain; whether Noise.wav leaves the mouth still changes from run to run)
#   From round 20 (per-engine set, 50 ms, 22 epochs, seed 1 unless noted): an auxiliary
#   phone-classification head (PHONE: cross-entropy of a training-only 1x1 head on the body,
#   40 classes; not exported, so the graph and its cost are unchanged) and soft targets
#   (`anytalk-rt soft-targets`: the mean output of trained students, blended into the
#   targets; not used here, since they need the four earlier runs: past the 30-minute budget):
#     round 20 (shipped default 2026-12-17 to 12-18): PHONE 0.3:
#                                         91.8 / 91.8 / 99.4 / 1.23x; 97.7/93.9, 85.8/89.5; 99.8%, 0.859;
#                                         still on 8 of 8; first 300 training clips: piper 89.4/83.4,
#                                         flite 86.1/93.3 (round 19: 91.2/83.7, 88.6/93.9)
#     PHONE 0.3, seed 0:                 88.0 / 90.7 / 98.9 / 1.22x; 95.9/92.4, 80.0/88.6; 0.875; 4 of 8 still
#                                         (Noise.wav moved the jaw to 0.06: seed 0 without the head, 0.14)
#     PHONE 0.3, seed 2:                 87.5 / 86.7 / 99.4 / 1.21x; 97.5/87.7, 77.4/85.5; 0.867; 8 of 8
#     PHONE 0.3, seed 3:                 81.2 / 91.2 / 99.4 / 1.26x (seed 3 without the head: 86.2 / 92.1)
#       (paired with the same four seeds without the head: mean 87.1 / 90.1 / 99.3 / 1.23x against
#       88.7 / 89.9 / 98.7 / 1.32x; the jerk is lower on every seed, closure 1.6 points lower on
#       average, within seed noise but not a gain)
#     lowlatency (20 ms, gender set) with PHONE 0.3: 82.0 / 91.9 / 96.4 / 1.98x (the shipped one,
#       without: 82.4 / 92.6 / 96.6 / 2.12x): not shipped
#     PHONE 1.0:                         85.1 / 90.9 / 99.1 / 1.20x; 93.7/92.3, 76.2/89.3
#     PHONE 0.3 + weight FIR (SMOOTH_W_SIGMA 0.7, SMOOTH_W_HW 1):
#                                         88.6 / 90.0 / 98.5 / 1.05x; 93.7/92.0, 83.4/87.8; 99.7%, 0.867; 8 of 8
#       (the jerk target met, for 3 points of closure and 2 of opening: not shipped)
#     the mean of the four 50 ms seeds' outputs (an ensemble, not one model): 89.9 / 90.5 / 98.2 / 1.02x;
#       on 288 training clips 91.7 / 89.4 (the teacher: 100 / 99.5): the students underfit the
#       training voices as much as they miss the held-out ones; averaging removes their jitter only
#     soft targets (that mean, on the training clips), mix 0.5: 94.0 / 88.1 / 95.2 / 1.20x; mix 1.0:
#       94.3 / 86.6 / 95.3 / 1.15x (silence lost to the students' motion in pauses); mix 0.5 with the
#       teacher's rest frames kept: 92.4 / 89.5 / 99.2 / 1.18x; with PHONE 0.3 too: 93.4 / 87.9 / 99.1 /
#       1.10x; and OPEN 3: 93.0 / 87.8 / 99.3 / 1.14x (soft targets trade opening for closure and jerk)
#   (flite rms fails P far more than B or M: 24% of its P midpoints stay open, 8-9% of B/M;
#   flite's P segments are long, median 95 ms against espeak-ng's 35)
#   Round 20's recipe with one change each (session 9):
#     --norm l1, recon weight 50:        84.0 / 91.9 / 98.5 / 1.13x (espeak steph3 closure 86.7)
#     --norm l1, recon weight 25:        86.4 / 91.1 / 99.2 / 1.07x; flite rms 86.8/86.3
#     milder augmentation (p_noise 0.4, snr 15-40 dB, p_reverb 0.3, rt60 0.1-0.5 s, drr 0-12 dB):
#                                         89.8 / 91.5 / 99.3 / 1.20x
#     no augmentation (non-speech crops kept): 93.1 / 79.5 / 97.4 / 1.24x (opening needs the voices
#       augmentation makes; augmentation is not what keeps the training voices underfit)
#     --ema-decay 0.995 (parameter average: running mean, then the fixed decay):
#                                         89.0 / 90.2 / 99.2 / 1.01x (the jerk target, for 3 points of
#                                         closure, as the weight FIR); 0.998: 71.3 / 85.7 / 98.8 / 0.81x
#   Session 10, on a rebuilt per-engine set (the shipped round 20 measures 92.1 / 91.4 / 99.4 /
#   1.23x there; espeak steph3 98.2/93.1, flite rms 85.8/89.5; held-out lip-gap corr 0.770):
#     LOOKAHEAD 100:                     89.8 / 89.4 / 99.0 / 0.90x; 96.5/92.3, 83.0/86.1; corr 0.819
#     LOOKAHEAD 80:                      91.0 / 85.6 / 98.8 / 0.98x; 99.2/86.9, 82.6/84.1; corr 0.802
#       (more lookahead smooths the motion and tracks the lip gap better, but does not close or
#       open more: the phonetic misses are not for want of future audio)
#     two more festival voices in training (festvox-kdlpc16k's ked_diphone, festvox-us-slt-hts's
#       HTS slt; the same held-out voices via --val-speakers flite:rms,espeak:en-gb-scotland+steph3),
#       measured on the same held-out clips: seed 1 88.0 / 90.3 / 99.3 / 1.26x, seed 2 86.8 / 88.2 /
#       99.4 / 1.24x; flite rms closure 79.2 both (round 20: 85.8): more voices of another engine
#       do not carry over to the unseen flite voice
#     Feat2BS fed the teacher's own features (round 20's, a diagnostic): closure 100%, opening 94.0%,
#       jerk 1.07x, so 5.5 points of opening are lost in Feat2BS even with perfect features. A
#       second L_recon term on that path (Feat2BS trained on the teacher's features too), weight 1:
#       82.5 / 90.1 / 95.6 / 0.89x; weight 3: 86.9 / 93.1 / 95.9 / 1.19x. With weight 1, Feat2BS
#       given the teacher's features seals only 13.6% of the bilabials (why is not known: the seal
#       cue acts on the end-to-end path only). Opening is gained only by losing closure and
#       silence, so the code was not kept
#     a wider Feat2BS (model.feat2bs_hidden 256 via --config): 89.0 / 89.5 / 98.3 / 1.19x; 97.3/93.4,
#       80.6/85.0; fed the teacher's features it opens 93.2% (round 20's: 94.0%): width is not it
#     Feat2BS also fed the body's hidden state (model.feat2bs_skip, which would cost retargeting):
#       88.8 / 88.5 / 98.5 / 1.37x; 96.3/92.4, 81.2/84.0 (15.5 min alone with the batch worker)
#   Session 11 (same set and held-out clips; --batch-workers 0, two runs in parallel, ~21 min):
#     Feat2BS fitted alone on the teacher's features first (--feat2bs-fit-epochs 8: from the
#       teacher's own held-out features it then opens 99.7%, the joint round 20 Feat2BS 94.0%)
#       and kept fixed (--freeze-feat2bs): 82.9 / 93.8 / 95.5 / 1.26x; 91.0/96.2, 74.6/91.0
#       the same, trained on jointly from the fit:  88.9 / 89.8 / 97.9 / 1.14x; 97.1/93.4, 80.6/85.6
#       frozen with SEAL 12:                        86.6 / 91.2 / 96.6 / 1.29x; 94.3/93.7, 78.8/88.3
#       (the joint Feat2BS is biased to close: it seals from the student's inexact features and
#       pays in opening; the exact one opens and pays in closure. Neither moves both)
#     the feature FIR on the smoothing axis (round 20 otherwise): SMOOTH_SIGMA 0 (off):
#       81.0 / 87.2 / 97.8 / 2.69x; sigma 1 / hw 2: 90.4 / 89.6 / 99.1 / 1.68x; sigma 2 / hw 4:
#     round 21 (shipped default from 2026-12-18, evening): SMOOTH_SIGMA 2 SMOOTH_HW 4, seed 1:
#                                         93.2 / 88.2 / 98.1 / 1.01x; 98.4/91.8, 87.8/84.0; corr 0.767;
#                                         real ALSA voice: silence 100%, corr 0.855, jerk 2.29x (round
#                                         20: 99.8%, 0.859, 2.64x), still on 8 of 8; first 300 training
#                                         clips: piper 91.3/82.4, flite 87.7/93.0
#       the same with OPEN 3:            92.6 / 91.1 / 97.7 / 1.05x; 98.2/92.7, 86.8/89.3; real voice 100%,
#                                         corr 0.873, 8 of 8 still
#       the same (OPEN 2) with seed 2:   87.2 / 89.7 / 99.0 / 0.96x; 96.7/91.7, 77.6/87.5; 7 of 8 still
#       the same with OPEN 3 STILL 15:  87.5 / 90.1 / 98.0 / 1.01x; 97.7/91.4, 77.2/88.6
#     SMOOTH_SIGMA 2.5 SMOOTH_HW 5 (OPEN 2): 91.7 / 87.6 / 97.6 / 0.89x; 96.7/90.8, 86.6/84.0
#       (the wider FIR meets the jerk target on all four runs, 0.96-1.05x, where sigma 1.5 gave
#       1.21-1.26x on five seeds; closure and opening stay within the seed noise. Round 21 is the
#       best of these four on the held-out clips, so its figures carry that choice: it meets
#       the silence and jerk targets, round 20 the silence one only, for 3.2 points of opening)
#   (where round 20 misses on the held-out clips: 67% of the failed open vowels follow or
#   precede a P/B/M (26% of the passed ones), and vowels under 70 ms fail 21% (5% above);
#   the teacher itself opens those only to a median 0.34 jaw gaps. Failed closures are mostly
#   near misses (gap 0.10-0.15), except flite rms's P's: median 0.20, never closed in 70%)
#   (in flite rms's P segments the quietest 5 ms is mid-segment and the burst at 0.63 of it, so the
#   midpoint is in the closure; the lips close anywhere in the segment on only 83.4% of its P's)
#   (closure + opening stays at 189-190 with 36 epochs or a 2.2x wider body as well. On 240
#   training clips round 9 reaches only 91.6% / 87.3% and round 14 95.4% / 84.7%: the
#   student underfits the training voices (piper at 0.85x length: opening 80-84%), so more
#   held-out voices alone would not close the gap)
#   (closure failures are near misses, median gap 0.13 jaw gaps against the 0.10 bound, a
#   third of them P/B/M under 50 ms; excess-mode jerk costs little closure per unit of jerk:
#   8 -> 20 took 1.11x to 0.89x for 0.9 points; the opening cue costs closure and silence)
#   Sessions 12-13 (same set and held-out clips, round 21's recipe plus the change shown, seed 1,
#   two runs in parallel with --batch-workers 0; closure / opening / silence / jerk held out,
#   then espeak steph3 and flite rms closure / opening, then held-out lip-gap corr):
#     OPEN 3 with open_min 0.25 (--config): 88.8 / 87.6 / 98.5 / 1.06x; 97.7/92.4, 79.8/82.1; 0.754
#     FOCUS 2 FOCUS_RADIUS 8:            96.9 / 90.7 / 95.1 / 1.31x; 99.8/94.3, 94.0/86.5; 0.739;
#                                         real ALSA voice silence 90.4%, corr 0.830; 7 of 8 still
#     FOCUS 2, STILL 20, weight FIR (SMOOTH_W_SIGMA 0.7 SMOOTH_W_HW 1):
#                                         96.7 / 92.1 / 92.2 / 1.16x; 99.8/94.3, 93.6/89.6; 0.727;
#                                         real voice 95.5%, corr 0.788; 1 of 8 still
#     the same with FOCUS_RADIUS 30:     94.3 / 94.5 / 93.7 / 1.14x; 98.8/95.8, 89.6/93.0; 0.722;
#                                         real voice 100%, corr 0.732; 6 of 8 still
#     FOCUS 2 FOCUS_RADIUS 30, STILL 30, JERK 6, weight FIR 0.7/1:
#                                         95.5 / 93.2 / 97.4 / 1.01x; 99.4/94.3, 91.4/92.0; 0.718;
#                                         real voice 100%, corr 0.769; 5 of 8 still, and at rest
#                                         (2 s of digital silence) jawOpen 0.11, mouthPress 0.12
#     the same without the weight FIR:   93.7 / 93.1 / 98.2 / 1.12x; 98.8/96.2, 88.4/89.5; 0.726;
#                                         real voice 100%, corr 0.753; 6 of 8 still
#     the same with the weight FIR, seed 2: 94.0 / 94.9 / 97.0 / 0.99x; 96.5/95.0, 91.4/94.7; 0.727;
#                                         real voice 99.8%, corr 0.789; 8 of 8 still, at rest
#                                         mouthPress 0.11
#     the same with FOCUS 1 (seed 1):    93.9 / 90.4 / 98.2 / 0.90x; 98.2/91.4, 89.4/89.3; 0.716;
#                                         real voice 100%, corr 0.758; 5 of 8 still
#   (not shipped: the best closure + opening of any run, but the rest pose is no longer neutral.
#   A P/B/M closure looks like rest in the lip landmarks, while the teacher's weights there hold
#   the jaw slightly open with the lips pressed. Weighting those frames teaches Feat2BS to map
#   near-rest features to that pose, and it then holds that pose in silence. Round 21 rests at
#   0.00 on all 8 inputs. The lip-gap correlation is also lower: 0.72-0.74 held out and
#   0.73-0.83 on the real voice, against 0.767 and 0.855)
#   (the focus term lifts the hard flite voice's closure by 6 points and opening by up to 9,
#   but costs silence: its misses are jawOpen and mouthPress still moving > 0.5 units/s
#   50-100 ms after the last phone, 217 of 221 failed frames by speed, none by gap)
#   Post-hoc remaps of round 21's output, measured on 300 training clips and the held-out
#   ones (no retraining): jawOpen and mouthClose x1.1 to x1.2 trade 1-2 points of closure for
#   2-5 of opening with jerk up in proportion (1.10-1.29x); an unsharp mask on the mouth
#   shapes (0.2-0.4 x (w - Gaussian(w, 4-16 frames))) gains 1-2 points of closure, under 2 of
#   opening, for 1.21-1.43x jerk. Neither reaches 95 / 95 within the jerk target.
#   Session 14 (same set and held-out clips; the focus recipe above: FOCUS 2 FOCUS_RADIUS 30
#   STILL 30 JERK 6 weight FIR 0.7/1, seed 1, plus the change shown; "at rest" is the largest
#   weight on 2 s of digital silence, "F2BS(0)" Feat2BS's output at the neutral features):
#     REST 1 (rest-pose anchor):         95.8 / 92.1 / 95.7 / 0.98x; 98.8/95.3, 92.8/88.5; 0.712;
#                                         F2BS(0) 0.01, but at rest mouthPress 0.08
#     REST 4:                            95.0 / 93.1 / 97.5 / 1.02x; 97.8/94.7, 92.0/91.3; 0.713;
#                                         at rest 0.007; real voice silence 99.6%, corr 0.760; 7 of 8 still
#     REST 4, a 48/96 body (model.channels / expand via --config; 0.73x the graph's time):
#                                         95.5 / 92.6 / 94.1 / 1.01x; 98.4/93.3, 92.6/91.8; 0.696;
#                                         F2BS(0) 0.004 but at rest mouthPress 0.09 (its gate leaks 0.04)
#     REST 4, OPEN 3, STILL 40:          94.3 / 94.7 / 98.0 / 0.96x; 97.3/95.8, 91.2/93.5; 0.720;
#                                         real voice silence 99.9%, corr 0.780; at rest jawOpen 0.11
#                                         (gate leak again: F2BS(0) is 0.003)
#   (the rest anchor holds Feat2BS(0) at rest, but Feat2BS is steep near it, and a gate that
#   leaks a few percent in silence still moves the mouth: hence model.gate_weights)
#     REST 4, OPEN 3, STILL 40, GATE_WEIGHTS 1: 93.3 / 94.2 / 98.4 / 1.03x; 96.1/95.2, 90.4/93.0; 0.733;
#                                         at rest 0.000 on 2 s of digital silence; rounding narrowing
#                                         3.2% (round 21: 7.2%, the teacher 14.8%); real voice corr 0.840
#                                         but silence 92.3%: a fresh stream moves the lips at 0.3-0.4 s
#                                         (mouthPress 0.05 on zeros), where round 21 stays at 0.00.
#                                         Training crops are scored only after 0.5 s of context, so no
#                                         loss sees a stream's first half second
#     the same with FOCUS_ROUNDED 1:     19.5 / 97.2 / 97.5 / 0.82x (rounding 7.8%, but P/B/M closure collapses)
#     the same as the GATE_WEIGHTS run with START 5 (stream-start rest term):
#                                         94.1 / 74.9 / 99.1 / 1.68x; corr 0.669; with SEAL 9 too: 94.5 / 68.5 /
#                                         96.8 / 1.75x; START 0.5: 91.5 / 71.3 / 99.4 / 1.81x. All three were
#                                         trained while the silence pass ran BatchNorm in training mode
#                                         (its statistics leaked into the running ones): fixed since, the
#                                         term itself unmeasured
#   (not shipped: round 21 stays the default. The GATE_WEIGHTS run is the nearest to the four
#   targets (opening +5.9 over round 21 at equal closure, silence and jerk), but its start
#   transient would fail silence on every file and session start, and its lip-gap correlation
#   and rounding are lower. START with the BatchNorm fix is the next thing to try)
#   Session 15 (the GATE_WEIGHTS run's recipe with START fixed, plus the change shown; real voice
#   = scripts/eval_real_voice.sh: silence on the 8 clips, lip-gap corr, inputs without speech still):
#     START 0.5:                         94.2 / 93.8 / 98.3 / 1.08x; 96.9/93.9, 91.4/93.7; 0.725; real voice
#                                         99.0%, corr 0.836, 8 of 8 still (the start transient is gone)
#     START 1:                           95.5 / 94.3 / 97.3 / 1.10x; 97.7/95.0, 93.2/93.5; 0.732; real voice
#                                         99.8%, corr 0.830, 8 of 8 still
#   (jerk rises with the term's weight, lip-gap jerk 5479 -> 5743 -> 5826 widths/s^3 for START 0,
#   0.5, 1; the weights' jerk 1121 -> 1337 -> 1482 units/s^3)
#     START 0.5, JERK 9:                 94.0 / 93.9 / 97.6 / 1.02x; 96.3/95.3, 91.6/92.3; 0.734; real voice
#                                         99.9%, corr 0.833, 8 of 8 still; rounding narrowing 3.1%
#     START 0.5, JERK 9, STILL 50:       95.4 / 94.7 / 97.6 / 0.98x; 98.4/95.3, 92.2/94.0; 0.734; rounding 3.7%
#                                         (closure past 95 for the first time with opening near it; silence
#                                         is still short, real voice unmeasured)
#     START 0.5, JERK 9, seed 2:         92.7 / 93.9 / 97.4 / 0.95x; 97.1/94.7, 88.2/93.0; 0.725; rounding 4.5%
#                                         (seed 1 -> 2 moves closure 1.3 points: single runs differ by that much)
#   Narrower and cheaper graphs (CONFIG, model overrides; time of the ONNX graph relative to the
#   64/128 body's, offline, one thread; same recipe with START 0.5):
#     40/80 body, 64 mels up to 6 kHz (0.65x): 90.3 / 91.9 / 97.2 / 0.97x; 92.0/93.4, 88.6/90.2; 0.732
#     the same with n_fft 240 (0.60x):   90.0 / 91.6 / 98.0 / 0.98x; 92.0/94.5, 88.0/88.3; 0.728
#     48/96, n_fft 240, 64 mels to 6 kHz (0.70x; bench student: rtf_onnx 1903 against 1424):
#                                         92.0 / 91.7 / 96.2 / 0.95x; 94.3/94.2, 89.6/89.0; 0.728; real voice
#                                         95.8%, corr 0.845
#       the same with STILL 30:          89.9 / 93.9 / 94.5 / 0.93x; 92.6/95.8, 87.2/91.8; 0.734
#       the same with JERK 3:            91.8 / 93.7 / 97.2 / 1.08x
#   (the narrow bodies lose 2-4 points of closure to the 64/128 one and are smoother; a graph
#   fast enough for rtf_onnx >= 2000 with margin, 0.60x, loses the most)
#   (not shipped: round 21 stays the default. START 0.5 + JERK 9 is the nearest yet: +0.9 closure
#   and +5.6 opening over round 21 at equal jerk, no start transient, but silence 97.6% (round 21
#   98.1%, the target 98%), lip-gap correlation 0.734 against 0.767 (real voice 0.833 against
#   0.855) and rounding narrowing 3.1% against 7.2%: a trade, not an improvement everywhere)
#   Session 16 (START 0.5, JERK 9, STILL 50 as above, plus the change shown; every held-out
#   silence miss of that run is a speed miss 50-100 ms after the last phone, jawOpen or
#   mouthPress still closing; most opening misses are 50-80 ms vowels next to a P/B/M):
#     STILL 60 instead:                  94.1 / 92.4 / 97.7 / 0.99x; 96.1/93.3, 92.0/91.5; 0.724
#     SETTLE 200 (rest frames only):     94.8 / 90.2 / 97.9 / 0.94x; 95.9/93.9, 93.6/86.0; 0.704
#     VOWEL_OPEN 10:                     92.0 / 97.7 / 97.7 / 1.03x; 93.9/97.8, 90.0/97.7; 0.726; rounding 4.3%
#     VOWEL_OPEN 10, SETTLE 300 (rest and scored-silence frames):
#                                         92.6 / 94.8 / 98.6 / 0.97x; 92.2/94.3, 93.0/95.3; 0.658
#     VOWEL_OPEN 10, SETTLE 300, CLOSE 10: 98.3 / 97.0 / 98.8 / 1.34x; 99.6/97.2, 97.0/96.8; 0.683;
#                                         real voice 99.6%, corr 0.756, 8 of 8 still
#     VOWEL_OPEN 7, SETTLE 200, CLOSE 10: 98.0 / 96.3 / 98.0 / 1.35x; 98.6/96.8, 97.4/95.8; 0.676
#   (the three hinges, aligned with the checks' own frames, move closure, opening and silence
#   past the targets together; the closure hinge costs jerk)
#     VOWEL_OPEN 10, SETTLE 300, CLOSE 10, JERK 18: 97.5 / 96.0 / 98.2 / 1.06x; 98.6/96.2, 96.4/95.8;
#                                         0.677; real voice 99.6%, corr 0.783, jerk 1.81x, 8 of 8 still
#     VOWEL_OPEN 10, SETTLE 300, CLOSE 6, JERK 14: 96.6 / 97.0 / 97.8 / 1.14x; 98.4/97.1, 94.8/97.0; 0.683
#     VOWEL_OPEN 10, SETTLE 300, CLOSE 10, JERK 22 (shipped default from 2026-12-21; trained in
#       21 minutes beside the JERK 26 run, with --max-minutes 60 and --batch-workers 0: the
#       budget was never reached, so the schedule is the one MINUTES=28 gives):
#                                         97.4 / 96.6 / 98.3 / 1.0501x; 99.0/96.8, 95.8/96.3; 0.680;
#                                         real voice 99.6%, corr 0.786, jerk 1.76x (round 21: 100%,
#                                         0.855, 2.29x), 8 of 8 still; rounding narrowing 2.7% (round
#                                         21: 7.2%); first 300 training clips: piper 96.9/92.5
#     the same with JERK 26:             97.6 / 95.3 / 97.9 / 1.02x; 99.0/95.9, 96.2/94.7; 0.672
#   (JERK 22 passes closure, opening and silence, with jerk 0.0001 above 1.05; JERK 26 meets the
#   jerk target but misses silence by 0.1. Remaining costs of the hinge family: lip-gap
#   correlation 0.68 held out against round 21's 0.77, and rounding narrowing under half of
#   round 21's)
#   Session 17, the same recipe (START 0.5, STILL 50, SETTLE 300, VOWEL_OPEN 10, CLOSE 10):
#     JERK 23:                           97.5 / 96.6 / 97.8 / 1.045x; 0.674
#     JERK 24:                           98.5 / 96.5 / 97.9 / 1.031x; 0.663
#   (silence 0.1-0.2 short: the knife edge of the 100 Hz body.) Then the body at 50 Hz
#   (BODY_STRIDE 2: pairs of log-mel frames in, transposed-conv heads emit both frames of a
#   step; half the body's cost), LOOKAHEAD 60 (the earlier frame of a pair sees 60 ms, the
#   later 50 ms as before), DILATIONS 1,2,4,8,16,16 (the same spans in seconds):
#     JERK 22:                           96.8 / 96.7 / 98.6 / 1.074x; 0.670
#     JERK 26 (shipped for an hour on 2026-12-21; 15.3 minutes beside another run):
#                                         97.4 / 96.2 / 98.8 / 1.008x; 98.6/95.5, 96.2/97.0; 0.688;
#                                         real voice 99.9%, corr 0.779, jerk 1.66x, 8 of 8 still;
#                                         rounding narrowing 3.8%; first 300 training clips:
#                                         piper 96.5/92.0; bench student rtf_onnx 2042-2160 idle
#     5 blocks (DILATIONS 1,2,4,8,16), JERK 26: 97.2 / 96.0 / 98.1 / 1.060x
#     5 blocks, JERK 24:                 97.5 / 96.5 / 98.6 / 1.096x
#   (every target met at once for the first time, by the 50 Hz body with JERK 26; the
#   5-block body is jerkier. But bench student on this shared VM gave that graph 1,920-2,290x
#   real time over 7 runs, 2 under the 2,000 target, so coarser bodies, all with JERK 26:)
#     N_FFT 256 (16 ms window, 1.11x the graph's speed): 97.1 / 97.0 / 98.7 / 0.98x; 98.2/97.5,
#                                         96.0/96.5; 0.678; real voice 99.7%, corr 0.767, 8 of 8 still
#     BODY_STRIDE 4, LOOKAHEAD 80, DILATIONS 1,2,4,8,8,8 (1.20x):
#                                         95.2 / 97.1 / 98.2 / 1.007x; 0.651; real voice corr 0.818, 8 of 8
#       the same with CLOSE 14:           97.5 / 96.4 / 98.3 / 1.029x; 96.9/98.7, 98.2/93.8; 0.639;
#                                         real voice corr 0.763, 7 of 8 still
#     BODY_STRIDE 3, LOOKAHEAD 70, DILATIONS 1,2,4,8,10,10, N_FFT 256 (1.28x; shipped default
#       from 2026-12-22; 14.5 minutes beside another run):
#                                         96.7 / 97.4 / 98.3 / 1.018x; 96.3/98.7, 97.2/96.0; 0.660;
#                                         real voice 99.5%, corr 0.776, jerk 1.72x, 8 of 8 still;
#                                         rounding narrowing 2.0%; first 300 training clips: piper
#                                         95.2/91.8; bench student rtf_onnx 2,560-2,640 (3 runs);
#                                         live 83 ms algorithmic (the 60 ms models: 93 ms)
#       the same recipe, SEED 2:          95.9 / 97.4 / 98.6 / 0.955x; 0.668
#       SEED 3:                           96.8 / 97.6 / 98.9 / 1.024x; 0.667
#   (the 33 Hz body gives up 0.7 points of closure and 0.03 of lip-gap correlation held out
#   against the 50 Hz one, for a graph that meets the speed target with 28% to spare; all
#   three seeds meet every target)
#
# The two variants train in parallel, one torch thread each (a 2-core machine). 22 epochs
# of ~3 h of audio take about 20 minutes per run at the ~100 crops/s one thread manages;
# MINUTES is a safety budget: on a slower machine the one-cycle schedule is compressed to
# fit it (then the result depends on machine speed). An interrupted run is resumed when
# the script is run again. It builds nothing else: training and export are the CLI's.
set -euo pipefail

DATA=${1:?usage: scripts/train_default.sh TEACHER_SET [RUNS_DIR]}
RUNS=${2:-runs}
EPOCHS=${EPOCHS:-22}
MINUTES=${MINUTES:-28}
GAP=${GAP:-0}
GAP_ASYM=${GAP_ASYM:-3}
VEL=${VEL:-0}
SMOOTH_ON=${SMOOTH_ON:-features}
GATE=${GATE:-1.0}
OPEN=${OPEN:-3}
LOOKAHEAD=${LOOKAHEAD:-70}
SEED=${SEED:-1}
SMOOTH_SIGMA=${SMOOTH_SIGMA:-2.0}
SMOOTH_HW=${SMOOTH_HW:-4}
# The default variant's recipe (round 9) ...
SEAL=${SEAL:-6}
JERK=${JERK:-26}
JERK_MODE=${JERK_MODE:-absolute}
STILL=${STILL:-50}
SMOOTH_W_SIGMA=${SMOOTH_W_SIGMA:-0.7}
SMOOTH_W_HW=${SMOOTH_W_HW:-1}
PHONE=${PHONE:-0.3}
FOCUS=${FOCUS:-2}
FOCUS_RADIUS=${FOCUS_RADIUS:-30}
REST=${REST:-4}
FOCUS_ROUNDED=${FOCUS_ROUNDED:-0}
GATE_WEIGHTS=${GATE_WEIGHTS:-1}
START=${START:-0.5}
SETTLE=${SETTLE:-300}  # settling hinge in at-rest frames (--settle-weight)
VOWEL_OPEN=${VOWEL_OPEN:-10}  # opening hinge at open-vowel middles (--vowel-open-weight)
CLOSE=${CLOSE:-10}  # closure hinge at P/B/M middles (--close-weight)
BODY_STRIDE=${BODY_STRIDE:-3}  # output frames per body step (--body-stride; 2 = the body at 50 Hz)
DILATIONS=${DILATIONS:-1,2,4,8,10,10}  # residual blocks' dilations (--dilations D,D,...; empty = the model default)
N_FFT=${N_FFT:-256}  # analysis window in samples (--n-fft; 320 = the model default)
CONFIG=${CONFIG:-}  # TrainConfig JSON (model overrides, e.g. the body width); CLI options win; CONFIG= for none
# ... and the low-latency one's (round 9 too). Set apart because a 20 ms lookahead cannot
# learn away the weight FIR's delay on top of the feature FIR's (round 14's recipe at 20 ms:
# opening 74%), so a default recipe with the weight FIR needs another one here.
LOW_SEAL=${LOW_SEAL:-6}
LOW_JERK=${LOW_JERK:-3}
LOW_JERK_MODE=${LOW_JERK_MODE:-absolute}
LOW_STILL=${LOW_STILL:-10}
LOW_SMOOTH_W_SIGMA=${LOW_SMOOTH_W_SIGMA:-0}
LOW_SMOOTH_W_HW=${LOW_SMOOTH_W_HW:-0}
LOW_PHONE=${LOW_PHONE:-0}
LOW_FOCUS=${LOW_FOCUS:-0}
LOW_OPEN=${LOW_OPEN:-2}
LOW_FOCUS_RADIUS=${LOW_FOCUS_RADIUS:-8}
LOW_REST=${LOW_REST:-0}
LOW_START=${LOW_START:-0}
LOW_SETTLE=${LOW_SETTLE:-0}
LOW_VOWEL_OPEN=${LOW_VOWEL_OPEN:-0}
LOW_CLOSE=${LOW_CLOSE:-0}
LOW_CONFIG=${LOW_CONFIG:-}
LOW_BODY_STRIDE=${LOW_BODY_STRIDE:-1}
LOW_DILATIONS=${LOW_DILATIONS:-}
LOW_N_FFT=${LOW_N_FFT:-320}
LOW_GATE_WEIGHTS=${LOW_GATE_WEIGHTS:-0}
LOW_FOCUS_ROUNDED=${LOW_FOCUS_ROUNDED:-0}
LOW_SEED=${LOW_SEED:-1}
LOW_SMOOTH_SIGMA=${LOW_SMOOTH_SIGMA:-1.5}  # round 9's feature FIR
LOW_SMOOTH_HW=${LOW_SMOOTH_HW:-3}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
MODELS="$ROOT/anytalk_rt/models"

export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$RUNS"

train_variant() {  # name lookahead_ms seed seal jerk jerk_mode still weight_sigma weight_half_width phone sigma
                  # half_width focus open focus_radius rest start gate_weights(0|1) focus_rounded(0|1)
                  # config_json (may be empty) settle vowel_open close (0 = flag left out)
                  # body_stride (1 = flag left out) dilations (empty = flag left out) n_fft (320 = left out)
    local name=$1 la=$2 seed=$3 seal=$4 jerk=$5 jmode=$6 still=$7 wsig=$8 whw=$9 phone=${10} sig=${11} hw=${12}
    local focus=${13} open=${14} fradius=${15} rest=${16} start=${17} gweights=${18} frounded=${19} config=${20} settle=${21} vopen=${22} close=${23} stride=${24} dil=${25} nfft=${26} resume=()
    if [[ -f "$RUNS/$name/train_state.pt" ]]; then resume=(--resume); fi
    local cmd=(anytalk-rt train --data "$DATA" --out "$RUNS/$name" --lookahead-ms "$la" --seed "$seed"
        --threads 1 --epochs "$EPOCHS" --max-minutes "$MINUTES" --seal-weight "$seal" --gap-weight "$GAP"
        --gap-asym "$GAP_ASYM" --vel-weight "$VEL"
        --smooth-sigma "$sig" --smooth-half-width "$hw" --smooth-on "$SMOOTH_ON"
        --smooth-weights-sigma "$wsig" --smooth-weights-half-width "$whw" --jerk-mode "$jmode"
        --speech-gate --gate-weight "$GATE" --open-weight "$open" --jerk-weight "$jerk" --still-weight "$still"
        --phone-weight "$phone" --focus-weight "$focus" --focus-radius "$fradius" --rest-weight "$rest" --start-weight "$start" --no-progress "${resume[@]}")
    if [[ -n "$config" ]]; then cmd+=(--config "$config"); fi
    if [[ "$settle" != 0 ]]; then cmd+=(--settle-weight "$settle"); fi
    if [[ "$vopen" != 0 ]]; then cmd+=(--vowel-open-weight "$vopen"); fi
    if [[ "$close" != 0 ]]; then cmd+=(--close-weight "$close"); fi
    if [[ "$stride" != 1 ]]; then cmd+=(--body-stride "$stride"); fi
    if [[ -n "$dil" ]]; then cmd+=(--dilations "$dil"); fi
    if [[ "$nfft" != 320 ]]; then cmd+=(--n-fft "$nfft"); fi
    if [[ "$frounded" == 1 ]]; then cmd+=(--focus-rounded); fi
    if [[ "$gweights" == 1 ]]; then cmd+=(--gate-weights); fi
    if [[ -n "${DRY_RUN:-}" ]]; then echo "${cmd[*]}"; return 0; fi
    "${cmd[@]}" > "$RUNS/$name.log" 2>&1
}

ONLY=${ONLY:-}
case "$ONLY" in ""|default|lowlatency) ;; *) echo "ONLY must be default or lowlatency, got '$ONLY'" >&2; exit 2 ;; esac
variants=(default lowlatency)
[[ -z "$ONLY" ]] || variants=("$ONLY")

run_variant() {  # name: its recipe
    if [[ $1 == default ]]; then
        train_variant default "$LOOKAHEAD" "$SEED" "$SEAL" "$JERK" "$JERK_MODE" "$STILL" "$SMOOTH_W_SIGMA" \
            "$SMOOTH_W_HW" "$PHONE" "$SMOOTH_SIGMA" "$SMOOTH_HW" "$FOCUS" "$OPEN" "$FOCUS_RADIUS" "$REST" "$START" \
            "$GATE_WEIGHTS" "$FOCUS_ROUNDED" "$CONFIG" "$SETTLE" "$VOWEL_OPEN" "$CLOSE" "$BODY_STRIDE" "$DILATIONS" "$N_FFT"
    else
        train_variant lowlatency 20 "$LOW_SEED" "$LOW_SEAL" "$LOW_JERK" "$LOW_JERK_MODE" "$LOW_STILL" \
            "$LOW_SMOOTH_W_SIGMA" "$LOW_SMOOTH_W_HW" "$LOW_PHONE" "$LOW_SMOOTH_SIGMA" "$LOW_SMOOTH_HW" "$LOW_FOCUS" \
            "$LOW_OPEN" "$LOW_FOCUS_RADIUS" "$LOW_REST" "$LOW_START" "$LOW_GATE_WEIGHTS" "$LOW_FOCUS_ROUNDED" \
            "$LOW_CONFIG" "$LOW_SETTLE" "$LOW_VOWEL_OPEN" "$LOW_CLOSE" "$LOW_BODY_STRIDE" "$LOW_DILATIONS" "$LOW_N_FFT"
    fi
}

if [[ -n "${DRY_RUN:-}" ]]; then  # print the training commands and stop
    for name in "${variants[@]}"; do run_variant "$name"; done
    exit 0
fi
echo "training ${variants[*]} (default: $LOOKAHEAD ms, lowlatency: 20 ms) in parallel; logs in $RUNS/*.log"
pids=()
for name in "${variants[@]}"; do run_variant "$name" & pids+=($!); done
rc=0
for k in "${!variants[@]}"; do
    wait "${pids[$k]}" || { echo "${variants[$k]} run failed: see $RUNS/${variants[$k]}.log" >&2; rc=1; }
done
[[ $rc -eq 0 ]] || exit $rc

for name in "${variants[@]}"; do
    anytalk-rt export "$RUNS/$name" -o "$MODELS/$name.onnx"
    # the validation report (held-out voices) that goes with the shipped model
    cp "$RUNS/$name/metrics.json" "$MODELS/$name.metrics.json"
    # the trained checkpoint, so `anytalk-rt retarget` can refit Feat2BS for a new rig
    cp "$RUNS/$name/checkpoint.pt" "$MODELS/$name.checkpoint.pt"
    echo "$name: $(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["headline"])' \
        "$RUNS/$name/metrics.json")"
done
