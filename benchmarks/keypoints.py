"""Keypoints -> joint angles: jaxhand's solve_keypoints beside scipy's least_squares; then
solve_markers on a glove's 13 markers (the shared Qualisys recording's layout), no peer.

Run: python benchmarks/keypoints.py [--sizes 1 1000 10000] [--baseline-frames 30] [--float32] [--json PATH]
Synthetic frames (random postures within the limits, a random rigid frame, 1 mm noise).
The baseline in the same run fits the same 30 unknowns per frame (wrist rotation vector,
translation, 24 bounded angles) with ``scipy.optimize.least_squares`` (trust-region
reflective, bounds) on a NumPy chain of the same keypoints (tests/oracle.py's plain DH
product), one frame at a time, as a per-frame retargeting optimiser does. Compile time
is reported apart from steady state. The marker frames: random postures near rest (the
markers do not fix every joint), a random rigid frame, 1 mm noise, the back-of-hand
offsets placed as ``fitting.fit_markers`` would start them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

import jaxhand
from _timing import best_of, figure, size_key, write_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import oracle  # noqa: E402


def _frames(n, seed=0):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    lim = jaxhand.joint_limits("active")
    g = jaxhand.HandGeometry.from_hand_size(0.18, 0.082)
    q = rng.uniform(lim.lower, lim.upper, (n, 24))
    kp = np.asarray(jaxhand.keypoints(g, q))
    R = Rotation.random(n, random_state=seed).as_matrix()
    y = np.einsum("nij,nkj->nki", R, kp) + rng.normal(0, 0.3, (n, 1, 3)) + rng.normal(0, 0.001, kp.shape)
    return g, q, y


def _numpy_keypoints(g, q):
    """The 21 keypoints from tests/oracle.py's DH chain (frames after each joint)."""
    frames = []
    thumb, fingers, bases = (np.asarray(x) for x in (g.thumb_lengths, g.finger_lengths, g.bases))
    o = 0
    pts = [np.zeros(3), bases[0, :3, 3]]
    for f in range(5):
        n = 4 if f == 0 else 5
        a = np.concatenate([[0.0], thumb]) if f == 0 else np.array([fingers[f - 1, 0], 0.0, *fingers[f - 1, 1:]])
        alpha = [np.pi / 2, 0, 0, 0] if f == 0 else [np.pi / 2, -np.pi / 2, 0, 0, 0]
        T = bases[f].copy()
        frames = []
        for j in range(n):
            T = T @ oracle.dh(q[o + j], 0.0, a[j], alpha[j])
            frames.append(T[:3, 3])
        pts += frames[1:] if f == 0 else [frames[0]] + frames[2:]
        o += n
    return np.stack(pts)


def _scipy_fit(g, y, n):
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    lim = jaxhand.joint_limits("active")
    lo = np.concatenate([np.full(6, -np.inf), lim.lower])
    hi = np.concatenate([np.full(6, np.inf), lim.upper])
    x0 = np.concatenate([np.zeros(6), np.clip(np.zeros(24), lim.lower, lim.upper)])
    errs = []
    t = time.perf_counter()
    for k in range(n):
        def res(x):
            R = Rotation.from_rotvec(x[:3]).as_matrix()
            return (_numpy_keypoints(g, x[6:]) @ R.T + x[3:6] - y[k]).ravel()
        c = y[k].mean(0)
        start = x0.copy()
        start[3:6] = c
        sol = least_squares(res, start, bounds=(lo, hi), method="trf")
        errs.append(np.median(np.linalg.norm(sol.fun.reshape(21, 3), axis=1)) * 1000)
    return (time.perf_counter() - t) / n, np.median(errs)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1000, 10000])
    ap.add_argument("--baseline-frames", type=int, default=30)
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--json", help="also write the figures here (benchmarks/run.py)")
    args = ap.parse_args(argv)
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    dtype = np.float32 if args.float32 else np.float64
    print(f"solve_keypoints, {dtype.__name__}, {jax.devices()[0].platform}")
    base_s, base_res = _scipy_fit(*_frames(args.baseline_frames, 1)[::2], args.baseline_frames)
    print(f"scipy least_squares (per frame): {base_s * 1e3:.1f} ms/frame, median residual {base_res:.2f} mm")
    figures = []
    for n in args.sizes:
        g, q, y = _frames(n)
        g, y = g.astype(dtype), y.astype(dtype)
        t = time.perf_counter()
        jax.block_until_ready(jaxhand.solve_keypoints(g, y).q)
        first = time.perf_counter() - t
        steady = best_of(lambda: jax.block_until_ready(jaxhand.solve_keypoints(g, y).q), 3)
        sol = jaxhand.solve_keypoints(g, y)
        rms = np.degrees(np.sqrt(np.nanmean((np.asarray(sol.q) - q) ** 2)))
        print(f"batch {n:6d}: first call {first:6.2f} s; {n / steady:9.0f} frames/s ({steady / n * 1e3:.3f} ms/frame; "
              f"{base_s / (steady / n):.1f}x scipy); angle error {rms:.2f} deg RMS; "
              f"{np.mean(np.asarray(sol.result) == 0) * 100:.1f} % converged")
        d = np.dtype(dtype).name
        common = dict(batch=n, dtype=d, first_s=first, peer="scipy least_squares, one frame at a time",
                      success=float(np.mean(np.asarray(sol.result) == 0)), note=f"angle error {rms:.2f} deg RMS")
        if n == 1:
            figures.append(figure(f"keypoints.{d}.1", "solve_keypoints (21 keypoints)", steady * 1e3, "ms",
                                  peer_value=base_s * 1e3, **common))
        else:
            figures.append(figure(f"keypoints.{d}.{size_key(n)}", "solve_keypoints (21 keypoints)", n / steady,
                                  "frames/s", peer_value=1 / base_s, **common))
    figures += _markers(args.sizes, dtype)
    write_json(args.json, figures)


GLOVE = ["hand_top", "hand_left", "hand_right", "thumb_tip", "thumb_middle", "little_tip", "little_middle", "ring_tip",
         "ring_middle", "middle_middle", "middle_tip", "index_tip", "index_middle"]


def glove_marker_set(g):
    """The benchmarks' 13 glove markers (``GLOVE``) on hand ``g``: ``fitting.glove_markers``'
    set, the three back-of-hand markers placed (its offsets for them are unknown, NaN)."""
    import fitting

    ms, _ = fitting.glove_markers(GLOVE, g)
    off = np.asarray(ms.offsets)
    off[:3] = [[0.03, -0.02, 0.02], [0.07, -0.02, -0.02], [0.06, -0.02, 0.04]]
    return ms.with_offsets(off)


def _markers(sizes, dtype):
    """``solve_markers`` rows: first call and steady state per batch size."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(2)
    lim = jaxhand.joint_limits("active")
    g = jaxhand.HandGeometry.from_hand_size(0.18, 0.082)
    ms = glove_marker_set(g)
    figures, d = [], np.dtype(dtype).name
    for n in sizes:
        q = np.clip(np.asarray(jaxhand.resting_prior(lim)) + rng.normal(0, 0.25, (n, 24)), lim.lower, lim.upper)
        m = np.asarray(jaxhand.marker_positions(g, q, ms))
        R = Rotation.random(n, random_state=3).as_matrix()
        y = (np.einsum("nij,nkj->nki", R, m) + rng.normal(0, 0.3, (n, 1, 3)) + rng.normal(0, 0.001, m.shape))
        gd, y = g.astype(dtype), y.astype(dtype)
        t = time.perf_counter()
        jax.block_until_ready(jaxhand.solve_markers(gd, y, ms).q)
        first = time.perf_counter() - t
        steady = best_of(lambda: jax.block_until_ready(jaxhand.solve_markers(gd, y, ms).q), 3)
        sol = jaxhand.solve_markers(gd, y, ms)
        ok = float(np.mean(np.asarray(sol.result) == 0))
        res = float(np.nanmedian(np.asarray(sol.residual_mm)))
        print(f"solve_markers, batch {n:6d}: first call {first:6.2f} s; {n / steady:9.0f} frames/s; "
              f"{ok * 100:.1f} % converged; median residual {res:.2f} mm")
        common = dict(batch=n, dtype=d, first_s=first, success=ok, note=f"median residual {res:.2f} mm")
        what = "solve_markers (13 glove markers)"
        if n == 1:
            figures.append(figure(f"markers.{d}.1", what, steady * 1e3, "ms", **common))
        else:
            figures.append(figure(f"markers.{d}.{size_key(n)}", what, n / steady, "frames/s", **common))
    return figures


if __name__ == "__main__":
    main()
