"""Hand skeletons drawn with matplotlib (millimetres on the axes, labelled)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ._fk import skeleton_points
from ._geometry import HandGeometry
from ._names import FINGERS

FINGER_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd")


def _axes_equal(ax, pts):
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, max((hi - lo).max() / 2, 1e-3)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)


def draw_hand(ax, geometry: HandGeometry, q, title: str | None = None):
    """Draw one posture ``q (24,)`` radians on a 3-D matplotlib axis, in millimetres."""
    pts = np.asarray(skeleton_points(geometry, np.asarray(q, dtype=float))) * 1000.0  # (5, 6, 3)
    wrist = np.zeros(3)
    for f, name in enumerate(FINGERS):
        chain = np.vstack([wrist, pts[f]])
        ax.plot(chain[:, 0], chain[:, 2], chain[:, 1], "-o", color=FINGER_COLOURS[f], ms=3, lw=2, label=name)
    ax.scatter([0], [0], [0], color="k", s=20)
    allp = np.vstack([pts.reshape(-1, 3), wrist[None]])
    _axes_equal(ax, allp[:, [0, 2, 1]])
    ax.set_xlabel("x distal (mm)")
    ax.set_ylabel("z radial (mm)")
    ax.set_zlabel("y palmar (mm)")
    ax.view_init(elev=35, azim=-120)
    if title:
        ax.set_title(title)
    return ax


def plot_postures(geometry: HandGeometry, postures: Sequence, titles: Sequence[str] | None = None, path=None, dpi: int = 110):
    """Render postures side by side; save a PNG to ``path`` if given. Returns the figure.

    ``postures`` is a sequence of ``(24,)`` radians or an array ``(n, 24)``.
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    postures = np.asarray(postures, dtype=float).reshape(-1, 24)
    n = len(postures)
    fig = plt.figure(figsize=(4.2 * n, 4.4))
    for i, q in enumerate(postures):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        draw_hand(ax, geometry, q, titles[i] if titles else None)
    fig.axes[0].legend(loc="upper left", fontsize=7)
    fig.suptitle(f"{geometry.side} hand (wrist frame, mm)")
    fig.tight_layout()
    if path is not None:
        from .io import save_figure

        save_figure(fig, path, dpi=dpi)
        plt.close(fig)
    return fig


# lines of a keypoint skeleton: the palm (wrist to each finger's first point) and the bones
_KEYPOINT_LINES = [(0, 1), (0, 5), (0, 9), (0, 13), (0, 17), (5, 9), (9, 13), (13, 17), (1, 2), (2, 3), (3, 4)] + [
    (o + i, o + i + 1) for o in (5, 9, 13, 17) for i in range(3)]


def plot_keypoint_fit(geometry: HandGeometry | Sequence[HandGeometry], q, wrist, points, titles: Sequence[str] | None = None, path=None,
                      dpi: int = 110):
    """Fitted hands over their keypoints, one panel per frame, in the data's frame (mm).

    ``q (n, 24)`` radians and ``wrist (n, 4, 4)`` from ``solve_keypoints``/``fit_keypoints``,
    ``points (n, 21, 3)`` metres (NaN missing). The model's skeleton is drawn in colour
    (by finger), the data as black crosses. ``geometry`` may be one hand per panel.
    Returns the figure; saves it to ``path``.
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from ._keypoints import KEYPOINT_FINGER, keypoints

    q = np.asarray(q, float).reshape(-1, 24)
    wrist = np.asarray(wrist, float).reshape(-1, 4, 4)
    points = np.asarray(points, float).reshape(-1, 21, 3)
    n = len(q)
    hands = list(geometry) if isinstance(geometry, (list, tuple)) else [geometry] * n
    fig = plt.figure(figsize=(max(4.2 * n, 6.0), 4.6))
    for i in range(n):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        ok = np.isfinite(q[i]).all() and np.isfinite(wrist[i]).all()
        model = (np.asarray(keypoints(hands[i], q[i])) @ wrist[i, :3, :3].T + wrist[i, :3, 3]) * 1000.0 if ok else None
        data = points[i] * 1000.0
        if model is not None:
            for a, b in _KEYPOINT_LINES:
                f = max(KEYPOINT_FINGER[b], 0)
                ax.plot(*model[[a, b]].T, "-", color=FINGER_COLOURS[f] if KEYPOINT_FINGER[b] >= 0 else "0.4", lw=2)
            ax.scatter(*model.T, color="0.3", s=6)
        ax.scatter(*data.T, color="k", marker="x", s=18, label="keypoints")
        shown = np.vstack([x for x in (model, data) if x is not None])
        _axes_equal(ax, shown[np.isfinite(shown).all(-1)])
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        if titles:
            ax.set_title(titles[i], fontsize=9)
    fig.axes[0].legend(loc="upper left", fontsize=7)
    fig.suptitle(f"fitted {hands[0].side} hand (colour) over its keypoints (x); data frame, mm", fontsize=10)
    fig.tight_layout()
    if path is not None:
        from .io import save_figure

        save_figure(fig, path, dpi=dpi)
        plt.close(fig)
    return fig
