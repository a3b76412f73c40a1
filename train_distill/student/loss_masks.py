"""Frame masks and targets the loss terms use: (B, F) float 0/1 arrays made from a batch's
teacher features or phone tracks (numpy; no torch)."""
from __future__ import annotations

import numpy as np


def gate_target(feat: np.ndarray, rest_eps: float, dilate: int) -> np.ndarray:
    """(B,F,14,2) teacher features -> (B,F) float 0/1: 1 where the mouth is away from rest.

    A frame is active when any talk landmark is displaced by more than ``rest_eps`` mouth
    widths; activity is widened by ``dilate`` frames on both sides so the gate opens a
    little before the first visible motion and closes a little after the last.
    """
    active = np.abs(feat).reshape(feat.shape[0], feat.shape[1], -1).max(axis=2) > rest_eps
    if dilate > 0:
        grown = active.copy()
        for k in range(1, dilate + 1):
            grown[:, k:] |= active[:, :-k]
            grown[:, :-k] |= active[:, k:]
        active = grown
    return active.astype(np.float32)


def focus_mask(phones: np.ndarray, radius: int) -> np.ndarray:
    """(B, F, P) phone tracks -> (B, F) float 0/1: frames of P/B/M, and of open vowels
    (AA AE AH AO) within ``radius`` frames of a P/B/M frame (see ``TrainConfig.focus_weight``)."""
    from anytalk_rt.train_distill.student.dataset import PHONE_CLASSES
    from anytalk_rt.train_distill.teacher.speech.phones import BILABIAL, SCORED_OPEN_VOWELS

    idx = {p: i for i, p in enumerate(PHONE_CLASSES)}

    def any_of(names) -> np.ndarray:
        return phones[..., sorted(idx[p] for p in names)].sum(-1) > 0.5

    bil = any_of(BILABIAL)
    near = bil.copy()
    for k in range(1, radius + 1):
        near[:, k:] |= bil[:, :-k]
        near[:, :-k] |= bil[:, k:]
    return (bil | (any_of(SCORED_OPEN_VOWELS) & near)).astype(np.float32)


def silence_check_mask(phones: np.ndarray, min_frames: int = 20, margin: int = 5) -> np.ndarray:
    """(B, F, P) phone tracks -> (B, F) float 0/1: the frames the silence check scores —
    runs of silence (or no phone) at least ``min_frames`` long, less ``margin`` frames at
    each end. Unlike the check, the margin is kept at the crop's edges too, since speech may
    lie just beyond them."""
    sil = (phones.max(-1) <= 0.5) | (phones.argmax(-1) == 0)  # class 0 is "sil"
    mask = np.zeros(sil.shape, np.float32)
    for b in range(sil.shape[0]):
        for a, e in _runs(sil[b]):
            if sil[b, a] and e - a >= min_frames:
                mask[b, a + margin:max(a + margin, e - margin)] = 1.0
    return mask


def vowel_middle_mask(phones: np.ndarray, min_frames: int = 5, half: int = 1) -> np.ndarray:
    """(B, F, P) phone tracks -> (B, F) float 0/1: the middle frame +-``half`` of every run of
    one open vowel (AA AE AH AO) at least ``min_frames`` long (runs cut by the crop's edges
    included: their middle is a guess, but the vowel is open there too)."""
    from anytalk_rt.train_distill.student.dataset import PHONE_CLASSES
    from anytalk_rt.train_distill.teacher.speech.phones import SCORED_OPEN_VOWELS

    open_ids = np.array([i for i, p in enumerate(PHONE_CLASSES) if p in SCORED_OPEN_VOWELS])
    cls = np.where(phones.max(-1) > 0.5, phones.argmax(-1), -1)
    return run_middles(cls, np.isin(cls, open_ids), min_frames, half)


def closure_middles(bilabial: np.ndarray) -> np.ndarray:
    """(B, F) bool P/B/M frames -> (B, F) float 0/1: the middle frame +-1 of every P/B/M run,
    where the closure check looks (the closure hinges of training and of the retarget fit)."""
    return run_middles(bilabial.astype(np.int8), bilabial)


def run_middles(labels: np.ndarray, keep: np.ndarray, min_frames: int = 1, half: int = 1) -> np.ndarray:
    """(B, F) frame labels and a (B, F) bool of frames to consider -> (B, F) float 0/1: the
    middle frame +-``half`` (within the run) of every run of one label inside ``keep`` at least
    ``min_frames`` long."""
    mask = np.zeros(labels.shape, np.float32)
    for b in range(labels.shape[0]):
        for a, e in _runs(np.where(keep[b], labels[b], -1)):
            if e - a >= min_frames and keep[b, a]:
                m = (a + e - 1) // 2
                mask[b, max(a, m - half):min(e, m + half + 1)] = 1.0  # never past the run
    return mask


def _runs(row: np.ndarray) -> list[tuple[int, int]]:
    """``(start, end)`` (end exclusive) of every run of equal values in a 1-D array."""
    if len(row) == 0:
        return []
    edges = (np.flatnonzero(np.diff(row)) + 1).tolist()
    return list(zip([0] + edges, edges + [len(row)]))
