"""Write tests/data/regression.npz: outputs of the kinematics and solvers on fixed seeded
inputs, float64, so that refactors can be checked to keep them (tests/test_regression.py).

Run from the repository root, against the version whose outputs are the reference:
``python tests/make_regression_fixtures.py``. Inputs are rebuilt from the seed, so the
file holds outputs only.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import jaxhand  # noqa: E402

OUT = Path(__file__).parent / "data" / "regression.npz"


def inputs():
    """Seeded inputs: a geometry of each side and postures within the active limits."""
    rng = np.random.default_rng(20261215)
    lim = jaxhand.joint_limits("active")
    q = rng.uniform(lim.lower, lim.upper, size=(64, 24))
    right = jaxhand.HandGeometry.from_hand_size(0.181, 0.083)
    left = jaxhand.HandGeometry.from_hand_size(0.196, 0.088, side="left")
    return q, right, left


def _point_solvers(name, g, q):
    """``solve_keypoints`` and ``solve_markers`` on the model's own points, rigidly moved,
    with 1 mm of seeded noise and some points missing. 64 frames: the solvers' second pass
    (``STRAGGLER_BUCKET``) then runs the first pass's program, one compile each."""
    rng = np.random.default_rng(20261217)
    angle = rng.uniform(-np.pi, np.pi, len(q))
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    R = np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)
    t = rng.normal(0.0, 0.2, (len(q), 3))

    def placed(points):
        y = np.einsum("nij,nkj->nki", R, np.asarray(points)) + t[:, None] + rng.normal(0.0, 0.001, np.shape(points))
        y[rng.uniform(size=y.shape[:2]) < 0.05] = np.nan
        return y

    kp = jaxhand.solve_keypoints(g, placed(jaxhand.keypoints(g, q)))
    segments = ["palm"] * 3 + [f"{f}_L{i}" for f in jaxhand.FINGERS[1:] for i in (4, 5, 6, 7)] + \
        ["thumb_L1", "thumb_L2", "thumb_L3"]
    offsets = rng.normal(0.0, 0.004, (len(segments), 3))
    offsets[:3] = [[0.03, 0.0, -0.015], [0.07, 0.02, -0.01], [0.07, -0.02, -0.01]]  # on the back of the palm
    ms = jaxhand.MarkerSet([f"m{i}" for i in range(len(segments))], segments, offsets)
    mk = jaxhand.solve_markers(g, placed(jaxhand.marker_positions(g, q, ms)), ms)
    return {f"{name}_{kind}_{field}": np.asarray(getattr(sol, field)) for kind, sol in (("keypoints", kp), ("markers", mk))
            for field in ("q", "wrist", "result")}


def outputs() -> dict:
    q, right, left = inputs()
    out = {}
    for name, g in (("right", right), ("left", left)):
        out[f"{name}_poses"] = np.asarray(jaxhand.fingertip_poses(g, q))
        out[f"{name}_frames"] = np.asarray(jaxhand.forward_kinematics(g, q))
        tips = jaxhand.fingertip_positions(g, q)
        out[f"{name}_positions"] = np.asarray(tips)
        out[f"{name}_jacobian"] = np.asarray(jaxhand.fingertip_jacobian(g, q))
        out[f"{name}_ik_positions"] = np.asarray(jaxhand.solve_ik(g, tips).q)
        out[f"{name}_ik_poses"] = np.asarray(jaxhand.solve_ik(g, jaxhand.fingertip_poses(g, q[:16])).q)
        out[f"{name}_analytic_ik"] = np.asarray(jaxhand.analytic_ik(g, jaxhand.fingertip_poses(g, q))[0])
        out.update(_point_solvers(name, g, q))
    d = jaxhand.reduced_description("circular-9")
    out["reconstruct_9"] = np.asarray(jaxhand.reconstruct(right, d, q).q)
    out["project_9"] = np.asarray(d.project(q))
    return out


if __name__ == "__main__":
    OUT.parent.mkdir(exist_ok=True)
    np.savez_compressed(OUT, **outputs())
    print(f"wrote {OUT}", file=sys.stderr)
