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
    d = jaxhand.reduced_description("circular-9")
    out["reconstruct_9"] = np.asarray(jaxhand.reconstruct(right, d, q).q)
    out["project_9"] = np.asarray(d.project(q))
    return out


if __name__ == "__main__":
    OUT.parent.mkdir(exist_ok=True)
    np.savez_compressed(OUT, **outputs())
    print(f"wrote {OUT}", file=sys.stderr)
