"""``bench noise``: runs one tiny case end to end (real TTS set, real models, real WAVs) and
its JSON has the fields; the noises are seeded; bad options are one-line errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fixtures_teacher import fast_engines_available


@pytest.fixture(scope="module")
def one_clip_set(tmp_path_factory):
    """A one-clip phonetic teacher set built with a fast engine."""
    engines = fast_engines_available()
    if not engines:
        pytest.skip("no fast TTS engine (espeak-ng, flite) installed")
    from anytalk_rt.train_distill.teacher.build import build_phonetic_set

    out = tmp_path_factory.mktemp("noise") / "set"
    build_phonetic_set(out, clips=1, engines=engines[:1], seed=3, workers=1, progress=False)
    return out


def test_bench_noise_json_has_the_fields(one_clip_set, tmp_path, capsys):
    from anytalk_rt.cli import main

    rc = main(["bench", "noise", "--models", "lowlatency", "--noises", "mouse", "--levels=-35",
               "--seconds", "1", "--under", "music", "--clips", "1", "--data", str(one_clip_set),
               "--work-dir", str(tmp_path), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["models"] == ["lowlatency"]
    (a,) = res["case_a"]["rows"]
    assert {"model", "noise", "level_dbfs", "peak_hop_dbfs", "gate_opened", "still", "max_gap",
            "max_speed", "raw_still", "n_frames"} <= set(a)
    assert a["noise"] == "mouse" and a["level_dbfs"] == -35 and a["n_frames"] == 100
    assert 0.0 <= a["still"] <= 1.0
    rows = res["case_b"]["rows"]
    assert [r["condition"] for r in rows] == ["clean", "music"]
    for r in rows:
        assert {"closure", "opening", "silence", "lip_gap_r", "n_clips", "snr_db"} <= set(r)
        assert r["n_clips"] == 1
    assert rows[1]["snr_db"] == 10.0
    assert not list(tmp_path.rglob("*.wav"))  # the bench's clips are cleaned up


def test_noises_are_seeded_and_scaled(tmp_path):
    from anytalk_rt.bench.noise_cases import mix_at_snr
    from anytalk_rt.bench.noise_sources import make_noise, scale_to_db
    from anytalk_rt.runtime.postprocess import rms_db

    a = make_noise("keyboard", 2.0, 5, tmp_path)
    assert np.array_equal(a, make_noise("keyboard", 2.0, 5))  # cached == fresh
    assert not np.array_equal(a, make_noise("keyboard", 2.0, 6))
    assert rms_db(scale_to_db(make_noise("fan", 2.0, 5), -35.0)) == pytest.approx(-35.0, abs=0.05)
    speech = np.sin(np.linspace(0, 800, 16000)).astype(np.float32) * 0.1
    noise = make_noise("music", 2.0, 5)
    y = mix_at_snr(speech, noise, 10.0, float(np.mean(speech.astype(np.float64) ** 2)))
    n = y.astype(np.float64) - speech
    assert 10 * np.log10(np.mean(speech.astype(np.float64) ** 2) / np.mean(n * n)) == pytest.approx(10.0, abs=0.01)


def test_bench_noise_rejects_an_unknown_noise(capsys):
    from anytalk_rt.cli import main

    assert main(["bench", "noise", "--noises", "traffic", "--clips", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown noise 'traffic'" in err[0] and "keyboard" in err[0]
