"""Table VI reproduced in kind, and the error-versus-k curve."""

from __future__ import annotations

import numpy as np

from ._geometry import HandGeometry
from ._names import N_JOINTS
from ._reduced import ReducedDescription, greedy_joint_order, reconstruct, reduced_description

PAPER_TABLE_VI = {("9", "circular"): 7.67, ("9", "prismatic"): 5.90, ("6", "circular"): 13.14, ("6", "prismatic"): 9.18}


def evaluate_description(geometry: HandGeometry, description, q) -> tuple[float, float, int]:
    """(mean error %, mean error mm, postures reconstructed outside the limits) of ``q (N, 24)``."""
    r = reconstruct(geometry, description, q)
    return (float(np.mean(np.asarray(r.error.percent))), float(np.mean(np.asarray(r.error.mm))),
            int(np.count_nonzero(~np.asarray(r.within_limits))))


def table_vi(geometry: HandGeometry, postures: dict[str, np.ndarray]) -> dict:
    """Error index (% of finger length, mean over fingers and frames) of each preset on
    ``postures[grasp] (N, 24)`` radians, beside the paper's Table VI numbers."""
    out = {}
    for grasp, q in postures.items():
        for k in ("9", "6"):
            name = f"{grasp}-{k}"
            pct, mm, outside = evaluate_description(geometry, reduced_description(name), q)
            out[(k, grasp)] = {"description": name, "error_percent": pct, "error_mm": mm, "out_of_limits": outside,
                               "paper_percent": PAPER_TABLE_VI[(k, grasp)], "frames": int(len(q))}
    return out


def format_table_vi(result: dict) -> str:
    rows = ["Table VI (error index: mean fingertip error, % of finger length; paper's value in brackets)",
            f"{'':24s} {'circular':>20s} {'prismatic':>20s}"]
    for k in ("9", "6"):
        cells = []
        for grasp in ("circular", "prismatic"):
            v = result.get((k, grasp))
            cells.append(f"{v['error_percent']:7.2f} % [{v['paper_percent']:5.2f} %]" if v else f"{'-':>20s}")
        rows.append(f"{k + ' DoF hand description':24s} {cells[0]:>20s} {cells[1]:>20s}")
    return "\n".join(rows)


def error_versus_k(geometry: HandGeometry, q_fit: np.ndarray, q_eval: np.ndarray, k_max: int = N_JOINTS) -> list[dict]:
    """Fitted maps with k = 1..k_max independent joints (greedy order on ``q_fit``), error on ``q_eval``."""
    order = greedy_joint_order(q_fit, k_max)
    curve = []
    from ._error import fingertip_error

    for k in range(1, len(order) + 1):
        d = ReducedDescription.fit(q_fit, order[:k])
        # expand in NumPy: one compiled error function serves every k
        z = q_eval[:, d.indices]
        q_rec = z @ np.asarray(d.matrix).T + np.asarray(d.offset)
        e = fingertip_error(geometry, q_eval, q_rec)
        curve.append({"k": k, "added": order[k - 1], "error_percent": float(np.mean(np.asarray(e.percent))),
                      "error_mm": float(np.mean(np.asarray(e.mm)))})
    return curve


def plot_error_versus_k(curve: list[dict], path):
    """PNG of the error-versus-k curve (``error_versus_k`` output); returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([c["k"] for c in curve], [c["error_percent"] for c in curve], "o-")
    ax.set_xlabel("independent joints k")
    ax.set_ylabel("fingertip error (% of finger length)")
    ax.set_title("reconstruction error versus DoF (fitted maps, held-out frames)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    from .io import save_figure

    save_figure(fig, path, dpi=100)
    plt.close(fig)
    return path
