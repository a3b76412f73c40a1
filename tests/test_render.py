"""Tests of the CPU renderer, the MP4 writer and ``anytalk-rt render``."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest

from anytalk_rt.arkit import ARKIT_52
from anytalk_rt.cli import main
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.landmarks import RigLandmarks, rig_camera
from anytalk_rt.runtime.writers import write_curves
from anytalk_rt.train_distill.teacher.video.cli_render import curves_to_rig, read_curves, sample_at
from anytalk_rt.train_distill.teacher.video.media_write import contact_sheet, write_mp4, write_png
from anytalk_rt.train_distill.teacher.video.render import BACKGROUND, HeadPose, Renderer, rasterize

BG = np.round(np.array(BACKGROUND) * 255).astype(np.uint8)


def _decode(path, size):
    raw = subprocess.run(["ffmpeg", "-loglevel", "error", "-i", str(path), "-f", "rawvideo",
                          "-pix_fmt", "rgb24", "-"], capture_output=True, check=True).stdout
    return np.frombuffer(raw, np.uint8).reshape(-1, size, size, 3)


# ---------------------------------------------------------------- rasteriser
def test_rasterize_covers_exactly_the_pixel_centres_inside():
    # Right triangle (0,0)-(10,0)-(0,10): centre (x,y) inside iff x,y >= 0 and x+y <= 10.
    xy = np.array([[0, 0], [10, 0], [0, 10]], np.float32)
    r = rasterize(xy, np.zeros(3), np.array([[0, 1, 2]]), 16, 16)
    cov = (r.face >= 0).reshape(16, 16)
    yy, xx = np.mgrid[0:16, 0:16]
    assert np.array_equal(cov, (xx + yy) <= 10)
    # Barycentrics interpolate position exactly.
    hit = np.flatnonzero(r.face >= 0)
    p = r.bary[hit] @ xy
    assert np.allclose(p[:, 0], hit % 16, atol=1e-4) and np.allclose(p[:, 1], hit // 16, atol=1e-4)


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_rasterize_nearer_triangle_wins_in_any_order(order):
    quad = np.array([[2, 2], [30, 2], [2, 30]], np.float32)
    xy = np.concatenate([quad, quad])
    z = np.array([0, 0, 0, 1, 1, 1], np.float32)  # second copy is nearer (+Z)
    faces = np.array([[0, 1, 2], [3, 5, 4]])[list(order)]  # windings differ too
    r = rasterize(xy, z, faces, 32, 32)
    near = list(order).index(1)
    assert np.all(r.face[r.face >= 0] == near)
    assert np.allclose(r.depth[r.face >= 0], 1.0)


# ---------------------------------------------------------------- renderer
def test_silhouette_matches_landmark_camera(builtin_rig, renderer_256):
    img = renderer_256.render()
    fg = np.any(img != BG, axis=2)
    ys, xs = np.nonzero(fg)
    xy = rig_camera(builtin_rig, 256).project(builtin_rig.neutral)
    assert abs(xs.min() - xy[:, 0].min()) <= 1.0 and abs(xs.max() - xy[:, 0].max()) <= 1.0
    assert abs(ys.min() - xy[:, 1].min()) <= 1.0 and abs(ys.max() - xy[:, 1].max()) <= 1.0


def test_landmarks_agree_with_rig_landmarks(builtin_rig):
    r = Renderer(builtin_rig, size=512)
    w = np.zeros(builtin_rig.n_shapes, np.float32)
    w[builtin_rig.index("jawOpen")] = 0.6
    assert np.allclose(r.landmarks_px(w), RigLandmarks(builtin_rig).landmarks_px(w)[0], atol=1e-3)


def test_open_mouth_is_dark_and_neutral_lips_are_skin(builtin_rig, renderer_256):
    rl = RigLandmarks(builtin_rig, rig_camera(builtin_rig, 256))
    w = np.zeros(builtin_rig.n_shapes, np.float32)
    w[builtin_rig.index("jawOpen")] = 0.8
    p = rl.landmarks_px(w)[0]
    # Probe midway between the inner lips, below the static upper teeth.
    x, y = np.round((p[62] + 2 * p[66]) / 3).astype(int)
    open_img, neutral_img = renderer_256.render(w), renderer_256.render()
    assert open_img[y - 1:y + 2, x - 1:x + 2].mean() < 80
    assert neutral_img[y - 1:y + 2, x - 1:x + 2].mean() > 100


def test_supersampling_keeps_the_image_registered(builtin_rig):
    a = Renderer(builtin_rig, size=96).render().astype(float)
    b = Renderer(builtin_rig, size=96, ssaa=2).render().astype(float)

    def centroid(img):
        m = np.abs(img - BG).sum(2)
        yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
        return np.array([(m * xx).sum(), (m * yy).sum()]) / m.sum()

    assert np.linalg.norm(centroid(a) - centroid(b)) < 0.3


def test_pose_moves_image_and_landmarks_together(builtin_rig, renderer_256):
    pose = HeadPose(shift_px=(7.0, -5.0))
    lm0, lm1 = renderer_256.landmarks_px(), renderer_256.landmarks_px(pose=pose)
    assert np.allclose(lm1 - lm0, [7.0, -5.0], atol=1e-4)
    a, b = renderer_256.render(), renderer_256.render(pose=pose)
    # Integer shift: same pixels, up to float ties on triangle edges.
    same = np.all(a[20:200, 20:200] == b[15:195, 27:207], axis=2)
    assert same.mean() > 0.995
    rolled = renderer_256.landmarks_px(pose=HeadPose(roll=10.0))
    v0, v1 = lm0[45] - lm0[36], rolled[45] - rolled[36]  # eye corner to eye corner
    ang = np.degrees(np.arctan2(v1[1], v1[0]) - np.arctan2(v0[1], v0[0]))
    assert ang == pytest.approx(-10.0, abs=0.01)  # counter-clockwise on screen (y down)


def test_render_rejects_wrong_weight_count(renderer_256):
    with pytest.raises(AnyTalkError, match="52 weights"):
        renderer_256.render(np.zeros(3))


# ---------------------------------------------------------------- files
def test_write_png_and_contact_sheet(tmp_path):
    import cv2

    imgs = [np.full((8, 10, 3), i * 40, np.uint8) for i in range(5)]
    sheet = contact_sheet(imgs, columns=3)
    assert sheet.shape == (16, 30, 3) and sheet[8, 10, 0] == 160
    write_png(tmp_path / "s.png", sheet)
    back = cv2.imread(str(tmp_path / "s.png"))[:, :, ::-1]
    assert np.array_equal(back, sheet)


def test_write_mp4_frames_audio_and_atomicity(tmp_path):
    from fixtures_render import write_tone

    frames = [np.full((32, 32, 3), 20 * i, np.uint8) for i in range(10)]
    wav = write_tone(tmp_path / "a.wav", 0.4)
    out = tmp_path / "v.mp4"
    assert write_mp4(out, frames, 25, (32, 32), audio=wav) == 10
    dec = _decode(out, 32)
    assert len(dec) == 10 and abs(dec[9].mean() - 180) < 4
    streams = subprocess.run(["ffprobe", "-v", "error", "-show_entries", "stream=codec_name",
                              "-of", "csv=p=0", str(out)], capture_output=True, text=True).stdout
    assert streams.split() == ["h264", "aac"]
    bad = frames[:3] + [np.zeros((16, 16, 3), np.uint8)]
    with pytest.raises(AnyTalkError, match="frame 3"):
        write_mp4(tmp_path / "bad.mp4", bad, 25, (32, 32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.wav", "v.mp4"]


# ---------------------------------------------------------------- curves and CLI
@pytest.mark.parametrize("fmt", ["llf", "plain", "json"])
def test_read_curves_round_trips_wav2csv_formats(tmp_path, builtin_rig, fmt):
    rng = np.random.default_rng(1)
    fps, n = 30.0, 45
    w = rng.uniform(0, 1, (n, 52))
    t = np.arange(n) / fps
    path = tmp_path / f"c.{'json' if fmt == 'json' else 'csv'}"
    write_curves(path, fmt, t, w, list(ARKIT_52), fps)
    c = read_curves(path)
    assert c.fps == pytest.approx(fps)
    assert np.allclose(c.times, t, atol=1e-6)
    assert np.allclose(curves_to_rig(c, builtin_rig), w, atol=1e-6)
    mid = sample_at(c.times, curves_to_rig(c, builtin_rig), np.array([0.5 / fps]))
    assert np.allclose(mid[0], (w[0] + w[1]) / 2, atol=1e-5)


def test_read_curves_bad_inputs(tmp_path, builtin_rig):
    (tmp_path / "x.csv").write_text("foo,bar\n1,2\n")
    with pytest.raises(AnyTalkError, match="unknown CSV layout"):
        read_curves(tmp_path / "x.csv")
    (tmp_path / "y.csv").write_text("time,jawOpen\n0.0,abc\n")
    with pytest.raises(AnyTalkError, match="not a number"):
        read_curves(tmp_path / "y.csv")
    (tmp_path / "z.csv").write_text("time,Nope\n0.0,0.5\n")
    with pytest.raises(AnyTalkError, match="no column names a shape"):
        curves_to_rig(read_curves(tmp_path / "z.csv"), builtin_rig)
    with pytest.raises(AnyTalkError, match="not found"):
        read_curves(tmp_path / "missing.csv")


def test_cli_render_video_and_still(tmp_path, capsys):
    from fixtures_render import write_tone

    fps = 30.0
    t = np.arange(20) / fps
    w = np.zeros((20, 52))
    w[:, ARKIT_52.index("jawOpen")] = np.linspace(0, 1, 20)
    write_curves(tmp_path / "a.csv", "llf", t, w, list(ARKIT_52), fps)
    wav = write_tone(tmp_path / "a.wav", 0.5)
    out = tmp_path / "p.mp4"
    rc = main(["render", "--csv", str(tmp_path / "a.csv"), "--csv-fps", "30", "--audio", str(wav),
               "-o", str(out), "--size", "64", "--fps", "20", "--no-progress"])
    assert rc == 0 and "10 frames" in capsys.readouterr().out  # ceil(0.5 s * 20 fps)
    dec = _decode(out, 64)
    assert len(dec) == 10
    still = tmp_path / "s.png"
    assert main(["render", "--png", "--set", "jawOpen=1", "--size", "64", "-o", str(still)]) == 0
    assert still.stat().st_size > 100
    rc = main(["render", "--csv", str(tmp_path / "a.csv"), "-o", str(tmp_path / "x.avi")])
    assert rc == 2 and "must end in .mp4" in capsys.readouterr().err
