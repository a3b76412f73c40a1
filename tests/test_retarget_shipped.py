"""Retarget from the shipped default checkpoint (what a user's ``retarget`` does without --run).

The random-init student of ``retargeted_pair`` checks the plumbing; this checks the product:
the shipped Audio2Feat is kept bit for bit, and the new rig's mouth follows the shipped
model's mouth on speech that neither the teacher set nor the refit saw.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

EXAMPLE = Path(__file__).resolve().parents[1] / "anytalk_rt" / "data" / "example.wav"


def test_retarget_from_the_shipped_checkpoint_keeps_its_audio2feat(second_rig, builtin_rig,
                                                                  tiny_teacher_set, tmp_path):
    from anytalk_rt.export.retarget import retarget
    from anytalk_rt.export.retarget_config import RetargetConfig
    from anytalk_rt.landmarks import RigLandmarks
    from anytalk_rt.modelcard import ModelCard
    from anytalk_rt.runtime.engine import StreamingEngine
    from anytalk_rt.runtime.audio_io import load_mono_16k
    from anytalk_rt.runtime.models import builtin_model_path

    # Fixed step count (minutes=0) so the fit does not depend on the machine's speed; the
    # rest is the user's default configuration (audio pass, sealing and opening cues on).
    cfg = RetargetConfig(minutes=0.0, min_steps=600, max_steps=600)
    result = retarget(second_rig, tiny_teacher_set, tmp_path / "model", None, cfg, progress=False)

    shipped = StreamingEngine(builtin_model_path("default"))
    ours = StreamingEngine(result.out_dir)
    card = ModelCard.load(result.out_dir / "model.json")
    assert card.shape_names == second_rig.names
    assert card.lookahead_ms == shipped.card.lookahead_ms

    audio = load_mono_16k(EXAMPLE)
    fr_ship, fr_ours = shipped.frames(audio, 16000), ours.frames(audio, 16000)
    np.testing.assert_allclose(fr_ours.feat, fr_ship.feat, atol=1e-4)  # Audio2Feat unchanged

    gap_ship = RigLandmarks(builtin_rig).inner_lip_gap(fr_ship.weights)
    gap_ours = RigLandmarks(second_rig).inner_lip_gap(fr_ours.weights)
    assert np.ptp(gap_ours) > 0.05, "the retargeted mouth moves"
    corr = np.corrcoef(gap_ship, gap_ours)[0, 1]
    assert corr >= 0.9, corr
