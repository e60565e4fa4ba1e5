"""Motion-capture markers on the fingertips (and optionally joints), as a system reports them."""

from __future__ import annotations

import numpy as np

import jaxhand


def marker_positions(geometry, q, seed: int = 0, noise_mm: float = 1.0, occlusion_rate: float = 0.0,
                     mean_gap_frames: int = 20, wrist_offset=None, joints: bool = False, marker_set=None):
    """Noisy marker positions, metres, in the marker (mocap) frame.

    Returns ``(markers, truth)``: ``markers (N, 5, 3)`` fingertips (or ``(N, 5, 6, 3)``
    joint centres if ``joints``, or ``(N, M, 3)`` the markers of a ``jaxhand.MarkerSet``
    at their offsets if ``marker_set``) with NaN during occlusion gaps, and the noise-free
    positions. Markers are expressed in the mocap frame: ``x_mocap = R x_wrist + t`` with
    ``wrist_offset = (R, t)``, ``R (3, 3)`` or ``(N, 3, 3)``, ``t (3,)`` or ``(N, 3)``
    (identity by default: a hand moving in the room has one pose per frame).
    """
    rng = np.random.default_rng(seed)
    q = np.asarray(q, float)
    if marker_set is not None:
        truth = np.asarray(jaxhand.marker_positions(geometry, q, marker_set))
    elif joints:
        truth = np.asarray(jaxhand.skeleton_points(geometry, q))
    else:
        truth = np.asarray(jaxhand.fingertip_positions(geometry, q))
    if wrist_offset is not None:
        R, t = (np.asarray(x, float) for x in wrist_offset)
        lead = truth.ndim - 2 - (q.ndim - 1)  # point axes beyond the frames'
        R = R.reshape(R.shape[:-2] + (1,) * lead + (3, 3))
        t = t.reshape(t.shape[:-1] + (1,) * lead + (1, 3))
        truth = np.einsum("...ij,...mj->...mi", R, truth) + t
    m = truth + rng.normal(0.0, noise_mm / 1000.0, truth.shape)
    if occlusion_rate > 0:
        n = len(q)
        lead = m.shape[1:-1]
        occl = np.zeros((n,) + lead, bool)
        for idx in np.ndindex(*lead):
            t0 = 0
            while t0 < n:
                t0 += int(rng.exponential(mean_gap_frames / occlusion_rate))
                gap = int(rng.exponential(mean_gap_frames)) + 1
                occl[(slice(t0, t0 + gap),) + idx] = True
                t0 += gap
        m[occl] = np.nan
    return m, truth
