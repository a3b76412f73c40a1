"""Expression-invariant landmarks, homography estimation, degenerate frames, warping."""
from __future__ import annotations

import numpy as np
import pytest

from anytalk_rt.errors import AnyTalkError
from anytalk_rt.homography import (estimate_homographies, landmark_displacement,
                                   stable_landmarks, warp_points)
from anytalk_rt.landmarks import OUTER_LIP, RigLandmarks

pytest.importorskip("cv2")
from anytalk_rt.bench.solver import random_homography  # noqa: E402


@pytest.fixture(scope="module")
def rl(builtin_rig):
    return RigLandmarks(builtin_rig)


def test_stable_landmarks_builtin(rl):
    ids = stable_landmarks(rl)
    assert len(ids) == 34 and np.all(np.diff(ids) > 0)
    assert not set(OUTER_LIP) & set(ids.tolist())  # lips move with speech: never "stable"
    disp = landmark_displacement(rl)
    dropped = np.setdiff1d(np.arange(68), ids)
    assert disp[ids].max() <= disp[dropped].min()
    assert len(stable_landmarks(rl, keep=0.25)) == 17
    assert len(stable_landmarks(rl, keep=0.01)) == 4
    with pytest.raises(AnyTalkError):
        stable_landmarks(rl, keep=0.0)


def test_stable_landmarks_second_rig(second_rig):
    ids = stable_landmarks(RigLandmarks(second_rig))
    assert len(ids) == 34 and not set(OUTER_LIP) & set(ids.tolist())


def test_recovers_known_homography(rl):
    rng = np.random.default_rng(0)
    F, noise = 12, 0.5
    ids = stable_landmarks(rl)
    H = np.stack([random_homography(rng, 512.0, 2.0) for _ in range(F)])
    clean = np.repeat(rl.base[None], F, axis=0)
    obs = warp_points(H, clean) + rng.normal(size=clean.shape) * noise
    res = estimate_homographies(obs, rl.base, ids)
    assert res.n_interpolated == 0 and res.valid.all()
    np.testing.assert_allclose(res.H[:, 2, 2], 1.0)
    back = warp_points(res.H, warp_points(H, clean))  # noise-free points, estimated inverse
    err = np.sqrt(((back - clean) ** 2).sum(-1))
    assert err.mean() < noise and err.max() < 4 * noise
    # Without noise the homography is exact.
    exact = estimate_homographies(warp_points(H, clean), rl.base, ids)
    Hn = np.linalg.inv(H)
    Hn /= Hn[:, 2:3, 2:3]
    np.testing.assert_allclose(exact.H, Hn, atol=1e-4, rtol=1e-3)


def test_degenerate_frames_interpolated_and_counted(rl):
    ids = stable_landmarks(rl)
    F = 9
    shift = np.array([[1, 0, 5.0], [0, 1, -3.0], [0, 0, 1]])
    H = np.repeat(shift[None], F, axis=0)
    H[5:, 0, 2] = 9.0  # the head moves between frames 4 and 5
    obs = warp_points(H, np.repeat(rl.base[None], F, axis=0))
    obs[0] = np.nan  # no face at all
    obs[3, ids[3:]] = np.nan  # only 3 valid points
    obs[4, :, :] = 100.0  # all points on top of each other: no homography
    res = estimate_homographies(obs, rl.base, ids)
    assert res.n_interpolated == 3
    assert list(np.flatnonzero(~res.valid)) == [0, 3, 4]
    inv = np.linalg.inv(H)
    # Frame 0 copies its neighbour; 3 and 4 interpolate between frames 2 and 5.
    np.testing.assert_allclose(res.H[0], inv[1], atol=1e-4)
    np.testing.assert_allclose(res.H[3, 0, 2], inv[2, 0, 2] + (inv[5, 0, 2] - inv[2, 0, 2]) / 3, atol=1e-3)
    np.testing.assert_allclose(res.H[4, 0, 2], inv[2, 0, 2] + 2 * (inv[5, 0, 2] - inv[2, 0, 2]) / 3, atol=1e-3)
    assert np.all(np.isfinite(res.H))


def test_all_frames_degenerate_gives_identity(rl):
    ids = stable_landmarks(rl)
    res = estimate_homographies(np.full((3, 68, 2), np.nan), rl.base, ids)
    assert res.n_interpolated == 3
    np.testing.assert_array_equal(res.H, np.repeat(np.eye(3)[None], 3, axis=0))


def test_bad_input(rl):
    ids = stable_landmarks(rl)
    with pytest.raises(AnyTalkError, match="68, 2"):
        estimate_homographies(np.zeros((2, 14, 2)), rl.base, ids)
    with pytest.raises(AnyTalkError, match="at least 4"):
        estimate_homographies(np.zeros((2, 68, 2)), rl.base, ids[:3])
    with pytest.raises(AnyTalkError):
        warp_points(np.eye(3), np.zeros((4, 3)))
    with pytest.raises(AnyTalkError):
        warp_points(np.zeros((2, 3, 3)), np.zeros((3, 4, 2)))


def test_warp_points_shapes():
    rng = np.random.default_rng(2)
    H = random_homography(rng, 512.0)
    pts = rng.uniform(0, 512, size=(5, 7, 2))
    one = warp_points(H, pts)
    many = warp_points(np.repeat(H[None], 5, axis=0), pts)
    np.testing.assert_allclose(one, many)
    back = warp_points(np.linalg.inv(H), one)
    np.testing.assert_allclose(back, pts, atol=1e-9)
    # Matches OpenCV's perspectiveTransform.
    import cv2

    ref = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), H).reshape(pts.shape)
    np.testing.assert_allclose(one, ref, atol=1e-8)
