"""Head motion removal on the rig's 3D landmarks and the peak-keeping resampler of the video teacher."""
from __future__ import annotations

import numpy as np
from anytalk_rt.train_distill.teacher.store import resample_frames
from anytalk_rt.train_distill.teacher.video.head_pose import frontalize
from anytalk_rt.train_distill.teacher.video.render import HeadPose, Renderer
from anytalk_rt.train_distill.teacher.video.video_teacher import resample_cubic

from anytalk_rt.homography import estimate_homographies, stable_landmarks, warp_points
from anytalk_rt.landmarks import TALK_LANDMARKS, RigLandmarks, rig_camera


def test_frontalize_undoes_a_10_degree_head_turn_where_a_homography_cannot(builtin_rig):
    rl = RigLandmarks(builtin_rig, rig_camera(builtin_rig, 256))
    r = Renderer(builtin_rig, size=256)
    w = np.zeros((3, builtin_rig.n_shapes), np.float32)
    w[:, builtin_rig.index("jawOpen")] = [0.0, 0.3, 0.6]
    poses = [HeadPose(yaw=10, pitch=-8, roll=6, scale=1.05, shift_px=(9, -5)),
             HeadPose(yaw=-10, pitch=8, roll=-10, scale=0.95, shift_px=(-7, 4)), HeadPose(yaw=7)]
    seen = np.stack([r.landmarks_px(wi, p) for wi, p in zip(w, poses)])
    truth = np.stack([r.landmarks_px(wi) for wi in w])
    neutral, ids, talk = r.landmarks_px(), stable_landmarks(rl), list(TALK_LANDMARKS)
    err = np.linalg.norm(frontalize(seen, rl, neutral, ids).frontal - truth, axis=2)[:, talk].mean()
    hom = warp_points(estimate_homographies(seen, neutral, ids).H, seen)
    err_h = np.linalg.norm(hom - truth, axis=2)[:, talk].mean()
    print(f"talk landmarks off by {err / rl.width_px:.4f} (rig) vs {err_h / rl.width_px:.4f} (homography) mouth widths")
    assert err / rl.width_px < 0.05 and err < err_h / 5  # mouth widths; the plane is 5x worse or more


def test_cubic_resampling_keeps_an_opening_between_two_video_frames():
    t100 = np.arange(100) / 100.0
    x100 = np.sin(2 * np.pi * 3.0 * t100 + 0.7) ** 2  # ~6 openings a second
    x25 = x100[::4, None]
    top = x100 >= np.percentile(x100, 95)
    lin = resample_frames(x25, 25.0, 100.0, 100)[:, 0]
    cub = resample_cubic(x25, 25.0, 100.0, 100)[:, 0]
    assert abs(cub[top].mean() / x100[top].mean() - 1) < 0.03 < abs(lin[top].mean() / x100[top].mean() - 1)
    assert np.allclose(cub[::4], x25[:, 0])
