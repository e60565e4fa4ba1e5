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
