#!/usr/bin/env python3
"""Derive the 68 iBUG landmark vertex ids of the built-in facecap head, geometrically.

Writes ``anytalk_rt/data/facecap_landmarks.json`` and (``--png``) a picture of the
neutral frontal projection with the 68 points numbered. Run it again only when the
derivation changes:

    python3 scripts/derive_facecap_landmarks.py --png /tmp/facecap_landmarks.png

Method (frontal orthographic view, ``anytalk_rt.landmarks.rig_camera``; image x = world
x, so the subject's right side -- iBUG's first eye/brow -- is on the image left):

* visibility: a small z-buffer of the face mesh; landmarks snap to visible vertices;
* inner lips 60-67: the mouth-hole boundary loop (boundary edges near the mouth);
  corners 60/64 at its x extremes, the lower chain is the one ``jawOpen`` moves down;
* outer lips 48-59: on the same columns, at the lip thickness above/below the inner
  contour; the thickness at the centre is where the lip profile is most protrusive
  (labrale superius / inferius), tapering towards the corners; 48/54 slightly outside
  60/64;
* eyes 36-47: the eye-opening boundary loops (corners at x extremes, lids at thirds);
* jaw 0-16: the face silhouette (vertices in front of the ears) from eye-corner height
  down round the chin, resampled evenly by arc length, 8 at the chin bottom;
* brows 17-26: per column above each eye, the vertex browDown moves most;
* nose 27-35: bridge on the midline from the eye-corner level to the tip (most
  protrusive midline vertex), base at the subnasale with the alae at ~ the
  intercanthal width.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from anytalk_rt.builtin import decode_builtin  # noqa: E402
from anytalk_rt.landmarks import rig_camera  # noqa: E402

OUT = ROOT / "anytalk_rt" / "data" / "facecap_landmarks.json"


# ------------------------------------------------------------------ mesh helpers
def boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Ordered vertex loops of the mesh's boundary edges (edges used by one triangle)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    u, c = np.unique(np.sort(e, 1), axis=0, return_counts=True)
    adj: dict[int, list[int]] = {}
    for a, b in u[c == 1]:
        adj.setdefault(int(a), []).append(int(b))
        adj.setdefault(int(b), []).append(int(a))
    seen: set[int] = set()
    loops = []
    for start in sorted(adj):
        if start in seen:
            continue
        loop, prev, cur = [start], -1, start
        seen.add(start)
        while True:
            nxt = [n for n in adj[cur] if n != prev and n not in seen]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            seen.add(cur)
            loop.append(cur)
        loops.append(loop)
    return loops


def visible_vertices(P: np.ndarray, z: np.ndarray, faces: np.ndarray, size: int = 512) -> np.ndarray:
    """Boolean (V,) mask: vertex not hidden behind a triangle in the frontal view."""
    depth = np.full((size, size), -np.inf)
    for tri in faces:
        p, d = P[tri], z[tri]
        x0, y0 = np.floor(p.min(0)).astype(int)
        x1, y1 = np.ceil(p.max(0)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, size - 1), min(y1, size - 1)
        if x1 < x0 or y1 < y0:
            continue
        gx, gy = np.meshgrid(np.arange(x0, x1 + 1) + 0.5, np.arange(y0, y1 + 1) + 0.5)
        (ax, ay), (bx, by), (cx, cy) = p
        den = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        if abs(den) < 1e-12:
            continue
        l1 = ((by - cy) * (gx - cx) + (cx - bx) * (gy - cy)) / den
        l2 = ((cy - ay) * (gx - cx) + (ax - cx) * (gy - cy)) / den
        l3 = 1 - l1 - l2
        inside = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
        zz = l1 * d[0] + l2 * d[1] + l3 * d[2]
        sub = depth[y0:y1 + 1, x0:x1 + 1]
        np.copyto(sub, np.where(inside, np.maximum(sub, zz), sub))
    xi = np.clip(P[:, 0].astype(int), 0, size - 1)
    yi = np.clip(P[:, 1].astype(int), 0, size - 1)
    head_depth = z.max() - z.min()
    return z >= depth[yi, xi] - 0.01 * head_depth


class Snapper:
    """Nearest visible vertex to a pixel position."""

    def __init__(self, P: np.ndarray, visible: np.ndarray) -> None:
        self.P, self.ids = P, np.where(visible)[0]

    def __call__(self, xy, exclude: set[int] | None = None) -> int:
        d = np.hypot(*(self.P[self.ids] - np.asarray(xy, float)).T)
        for k in np.argsort(d):
            v = int(self.ids[k])
            if not exclude or v not in exclude:
                return v
        raise RuntimeError("no vertex")


# ------------------------------------------------------------------ landmark groups
def eye_points(loop: list[int], P: np.ndarray) -> list[int]:
    """Six iBUG eye points from an eye-opening loop (clockwise from the image-left corner)."""
    lp = np.asarray(loop)
    left, right = lp[np.argmin(P[lp, 0])], lp[np.argmax(P[lp, 0])]
    xl, xr = P[left, 0], P[right, 0]
    cy = P[lp, 1].mean()
    upper = lp[P[lp, 1] < cy]
    lower = lp[P[lp, 1] >= cy]

    def at(chain, frac):
        x = xl + frac * (xr - xl)
        return int(chain[np.argmin(np.abs(P[chain, 0] - x))])

    # iBUG order for both eyes: left corner, upper 1/3, upper 2/3, right corner, lower 2/3, lower 1/3.
    return [int(left), at(upper, 1 / 3), at(upper, 2 / 3), int(right), at(lower, 2 / 3), at(lower, 1 / 3)]


def split_mouth_loop(loop: list[int], P: np.ndarray, jaw_dy: np.ndarray):
    """Corners and upper/lower chains of the mouth-hole loop."""
    lp = np.asarray(loop)
    i_l, i_r = int(np.argmin(P[lp, 0])), int(np.argmax(P[lp, 0]))
    a, b = sorted((i_l, i_r))
    chain1 = lp[a:b + 1]
    chain2 = np.concatenate([lp[b:], lp[:a + 1]])
    # The lower lip is the chain jawOpen moves down (image y grows) the most.
    if jaw_dy[chain1].mean() > jaw_dy[chain2].mean():
        lower, upper = chain1, chain2
    else:
        lower, upper = chain2, chain1
    return int(lp[i_l]), int(lp[i_r]), upper, lower


def chain_at(chain: np.ndarray, P: np.ndarray, x: float) -> int:
    return int(chain[np.argmin(np.abs(P[chain, 0] - x))])


def lip_thickness(P, z, visible, x_c, y_inner, direction, max_px):
    """Distance from the inner contour to the most protrusive lip point on column ``x_c``."""
    band = visible & (np.abs(P[:, 0] - x_c) < 4.0)
    dy = (P[:, 1] - y_inner) * direction  # >0 away from the mouth opening
    cand = np.where(band & (dy > 1.0) & (dy < max_px))[0]
    if cand.size == 0:
        return 0.15 * max_px
    return float(dy[cand[np.argmax(z[cand])]])


def clip_at_y(path: np.ndarray, y_top: float) -> np.ndarray:
    """A polyline starting at the chin, cut where it first rises above ``y_top`` (image y)."""
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        if b[1] < y_top:
            t = (a[1] - y_top) / max(a[1] - b[1], 1e-9)
            out.append(a + t * (b - a))
            break
        out.append(b)
    return np.asarray(out)


def derive(rig) -> tuple[list[int], dict]:
    """68 landmark vertex ids for ``rig`` (the decoded facecap head) and diagnostics."""
    cam = rig_camera(rig)
    V = rig.neutral.astype(np.float64)
    P = cam.project(V)
    z = V[:, 2]
    faces = rig.faces.astype(np.int64)
    vis = visible_vertices(P, z, faces, cam.width)
    snap = Snapper(P, vis)
    jaw = rig.names.index("jawOpen")
    jaw_dy = cam.project(V + rig.deltas[jaw])[:, 1] - P[:, 1]
    cx = float(np.median(P[vis, 0]))

    loops = [l for l in boundary_loops(faces) if len(l) >= 12]
    # Eye openings: visible loops in the upper half, one each side of the midline.
    info = []
    for l in loops:
        lp = np.asarray(l)
        info.append((l, P[lp].mean(0), vis[lp].mean(), np.ptp(P[lp, 0])))
    upper_y = np.percentile(P[vis, 1], 50)
    eyes = [t for t in info if t[2] > 0.5 and t[1][1] < upper_y and 20 < t[3] < 120]
    eyes.sort(key=lambda t: t[1][0])
    if len(eyes) != 2:
        raise RuntimeError(f"expected 2 eye loops, found {len(eyes)}")
    lm = [0] * 68
    lm[36:42] = eye_points(eyes[0][0], P)
    lm[42:48] = eye_points(eyes[1][0], P)
    eye_y = float(np.mean([P[lm[i], 1] for i in (36, 39, 42, 45)]))
    inner_x = (P[lm[39], 0], P[lm[42], 0])
    intercanthal = inner_x[1] - inner_x[0]

    # Mouth hole: the visible loop below the nose that jawOpen opens the most, in front.
    mouths = [t for t in info if t[1][1] > eye_y + intercanthal and t[3] > intercanthal * 0.8]
    mouth = max(mouths, key=lambda t: np.mean(z[np.asarray(t[0])]))
    c_l, c_r, upper, lower = split_mouth_loop(mouth[0], P, jaw_dy)
    xl, xr = P[c_l, 0], P[c_r, 0]
    mw = xr - xl
    mx = 0.5 * (xl + xr)
    lm[60], lm[64] = c_l, c_r
    for k, f in zip((61, 62, 63), (0.25, 0.5, 0.75)):
        lm[k] = chain_at(upper, P, xl + f * mw)
    for k, f in zip((67, 66, 65), (0.25, 0.5, 0.75)):
        lm[k] = chain_at(lower, P, xl + f * mw)

    # Outer lips on the lip/skin border.
    t_up = lip_thickness(P, z, vis, mx, P[lm[62], 1], -1, 0.4 * mw)
    t_lo = lip_thickness(P, z, vis, mx, P[lm[66], 1], +1, 0.5 * mw)
    corner_out = 0.04 * mw
    lm[48] = snap((xl - corner_out, P[c_l, 1]))
    lm[54] = snap((xr + corner_out, P[c_r, 1]))
    used = {lm[48], lm[54]}
    # Column fractions across the mouth; thickness tapers towards the corners.
    for k_up, k_lo, f in ((49, 59, 0.2), (50, 58, 0.37), (51, 57, 0.5), (52, 56, 0.63), (53, 55, 0.8)):
        x = xl + f * mw
        taper = np.sqrt(max(1 - (2 * (f - 0.5)) ** 2, 0.0)) * 0.8 + 0.2
        y_u = P[chain_at(upper, P, x), 1] - t_up * taper
        y_d = P[chain_at(lower, P, x), 1] + t_lo * taper
        if k_up in (50, 52):
            y_u -= 0.1 * t_up  # Cupid's bow peaks stand slightly above the centre dip
        lm[k_up] = snap((x, y_u), exclude=used)
        lm[k_lo] = snap((x, y_d), exclude=used)
        used |= {lm[k_up], lm[k_lo]}

    # Jaw: the convex outline of the face in front of the ears, from eye-corner height
    # down round the chin (the hull keeps the contour smooth), resampled by arc length.
    from scipy.spatial import ConvexHull

    front = vis & (z > z.min() + 0.5 * (z.max() - z.min()))
    y_top = eye_y + 0.15 * intercanthal
    ids = np.where(front & (P[:, 1] >= y_top - 0.3 * intercanthal))[0]
    hull = ids[ConvexHull(P[ids]).vertices]
    # The centre (cx, y_top) sees the hull star-shaped: sort by angle, image-left first.
    ang = np.arctan2(P[hull, 1] - y_top, P[hull, 0] - cx)
    hull = hull[np.argsort(-ang)]
    chin = int(hull[np.argmax(P[hull, 1])])
    ic = list(hull).index(chin)
    contour = np.vstack([clip_at_y(P[hull[:ic + 1]][::-1], y_top)[::-1],
                         clip_at_y(P[hull[ic:]], y_top)[1:]])
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(contour, axis=0).T))])
    half = s[int(np.argmax(contour[:, 1]))]  # arc length at the chin
    taken: set[int] = set()
    snap_front = Snapper(P, front)
    for k in range(17):
        target = half * k / 8 if k <= 8 else half + (s[-1] - half) * (k - 8) / 8
        xy = np.array([np.interp(target, s, contour[:, 0]), np.interp(target, s, contour[:, 1])])
        lm[k] = chin if k == 8 else snap_front(xy, exclude=taken)
        taken.add(lm[k])

    # Brows: per column above each eye, the vertex browDown moves most (the brow itself).
    brow_move = np.zeros(len(V))
    for n in ("browDownLeft", "browDownRight"):
        brow_move += np.hypot(*(cam.project(V + rig.deltas[rig.names.index(n)]) - P).T)
    for eye_ids, brow_ids in ((lm[36:42], range(17, 22)), (lm[42:48], range(22, 27))):
        ex0, ex1 = P[eye_ids[0], 0], P[eye_ids[3], 0]
        ew = ex1 - ex0
        ey = P[eye_ids, 1].mean()
        outer_left = brow_ids.start == 17
        xs, ys = [], []
        for j in range(5):
            f = j / 4
            # Both brows run image left -> right (17 outer .. 21 inner, 22 inner .. 26 outer).
            x = (ex0 - 0.2 * ew) + f * (1.25 * ew) if outer_left else (ex0 - 0.05 * ew) + f * (1.25 * ew)
            band = np.where(vis & (np.abs(P[:, 0] - x) < 4) & (P[:, 1] < ey - 0.25 * ew)
                            & (P[:, 1] > ey - 1.3 * ew))[0]
            xs.append(x)
            ys.append(P[band[np.argmax(brow_move[band])], 1] if band.size else ey - 0.7 * ew)
        # The sparse forehead mesh makes single columns jump: follow a smooth arch through
        # the brow height found, highest a third of the way from the outer end.
        brow_y = float(np.median(ys))
        for j, k in enumerate(brow_ids):
            u = j / 4 if outer_left else 1 - j / 4  # 0 at the outer end
            arch = max(1.0 - ((u - 0.4) / 0.6) ** 2, 0.0)  # 1 at the peak, 0 at the inner end
            y = brow_y + 0.06 * ew - 0.15 * ew * arch
            lm[k] = snap((xs[j], y), exclude=set(lm[17:27]) - {0})

    # Nose: bridge 27-30 on the midline, tip = most protrusive midline vertex above the mouth.
    mid = np.where(vis & (np.abs(P[:, 0] - cx) < 0.06 * intercanthal))[0]
    above_mouth = mid[(P[mid, 1] > eye_y) & (P[mid, 1] < P[lm[51], 1] - 0.2 * intercanthal)]
    tip = int(above_mouth[np.argmax(z[above_mouth])])
    lm[30] = tip
    y27 = eye_y - 0.05 * intercanthal
    for k, f in zip((27, 28, 29), (0.0, 1 / 3, 2 / 3)):
        y = y27 + f * (P[tip, 1] - y27)
        band = mid[np.abs(P[mid, 1] - y) < 4]
        lm[k] = int(band[np.argmax(z[band])]) if band.size else snap((cx, y))
    # Subnasale: least protrusive midline point between the tip and the upper lip.
    between = mid[(P[mid, 1] > P[tip, 1] + 2) & (P[mid, 1] < P[lm[51], 1] - 2)]
    sub_y = float(P[between[np.argmin(z[between])], 1]) if between.size else P[tip, 1] + 0.3 * intercanthal
    base_y = P[tip, 1] + 0.75 * (sub_y - P[tip, 1])
    ala = 0.5 * intercanthal * 0.95
    lm[33] = snap((cx, base_y + 0.15 * (sub_y - P[tip, 1])))
    lm[31] = snap((cx - ala, base_y - 0.05 * intercanthal))
    lm[35] = snap((cx + ala, base_y - 0.05 * intercanthal))
    lm[32] = snap((cx - 0.5 * ala, base_y + 0.05 * intercanthal))
    lm[34] = snap((cx + 0.5 * ala, base_y + 0.05 * intercanthal))

    diag = {"mouth_width_px": float(mw), "upper_lip_px": t_up, "lower_lip_px": t_lo,
            "intercanthal_px": float(intercanthal)}
    return [int(i) for i in lm], diag


def check(rig, ids: list[int]) -> dict:
    """Numbers that show the landmarks behave like lips (printed and reported)."""
    from anytalk_rt.landmarks import RigLandmarks
    from anytalk_rt.rig import Rig

    r = Rig(neutral=rig.neutral, deltas=rig.deltas, names=rig.names, faces=rig.faces,
            landmark_vertices=np.asarray(ids), rig_id=rig.rig_id)
    rl = RigLandmarks(r)
    n = r.n_shapes

    def w(**kw):
        out = np.zeros(n)
        for k, v in kw.items():
            out[r.names.index(k)] = v
        return out

    def px(weights):
        return rl.landmarks_px(weights)[0]

    p0, pj = px(w()), px(w(jawOpen=1))
    width = lambda p: float(np.hypot(*(p[54] - p[48])))  # noqa: E731
    gap = lambda weights: float((px(weights)[66, 1] - px(weights)[62, 1]) / rl.width_px)  # noqa: E731
    return {
        "jawOpen_dy_px": {str(k): round(float(pj[k, 1] - p0[k, 1]), 2) for k in (51, 57, 62, 66, 8)},
        "inner_gap_neutral": round(gap(w()), 4),
        "inner_gap_jawOpen": round(gap(w(jawOpen=1)), 4),
        "inner_gap_jawOpen_mouthClose": round(gap(w(jawOpen=1, mouthClose=1)), 4),
        "width_neutral_px": round(width(p0), 2),
        "width_pucker_px": round(width(px(w(mouthPucker=1))), 2),
        "width_smile_px": round(width(px(w(mouthSmileLeft=1, mouthSmileRight=1))), 2),
    }


def plot(rig, ids: list[int], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    cam = rig_camera(rig)
    P = cam.project(rig.neutral)
    F = rig.faces.astype(np.int64)
    V = rig.neutral
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fig, ax = plt.subplots(figsize=(10, 10))
    ax.add_collection(PolyCollection(P[F[n[:, 2] > 0]], facecolors="none", edgecolors="0.75", linewidths=0.3))
    q = P[ids]
    ax.scatter(q[:, 0], q[:, 1], s=12, c="red", zorder=3)
    for i, (x, y) in enumerate(q):
        ax.annotate(str(i), (x, y), fontsize=7, color="blue", xytext=(2, -2), textcoords="offset points")
    for grp in (range(0, 17), range(17, 22), range(22, 27), range(27, 31), range(31, 36)):
        ax.plot(q[list(grp), 0], q[list(grp), 1], "g-", lw=0.7)
    for grp in (range(36, 42), range(42, 48), range(48, 60), range(60, 68)):
        g = list(grp) + [grp.start]
        ax.plot(q[g, 0], q[g, 1], "g-", lw=0.7)
    lo, hi = q.min(0) - 30, q.max(0) + 30
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])
    ax.set_aspect("equal")
    ax.set_title("facecap: 68 iBUG landmark vertices (frontal orthographic)")
    fig.savefig(path, dpi=90, bbox_inches="tight")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--png", default=None, help="also save a numbered picture of the landmarks")
    args = ap.parse_args()
    rig = decode_builtin()
    ids, diag = derive(rig)
    if len(set(ids)) != 68:
        print(f"warning: {68 - len(set(ids))} duplicate vertex ids", file=sys.stderr)
    numbers = check(rig, ids)
    out = Path(args.out)
    payload = {"rig": "facecap", "convention": "iBUG-68, 0-based",
               "derived_by": "scripts/derive_facecap_landmarks.py", "landmark_vertices": ids}
    tmp = out.with_name(f".{out.name}.tmp")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_text(json.dumps(payload, indent=1) + "\n")
    os.replace(tmp, out)
    print(json.dumps({"diagnostics": diag, "checks": numbers}, indent=1))
    print(f"wrote {out}")
    if args.png:
        plot(rig, ids, args.png)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
