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


def _fits(g, q) -> dict:
    """The fitting package's answers on seeded synthetic data: a marker calibration
    (fingertips of another hand, 1 mm noise), coupling ratios and a 9-DoF description
    (600 postures that follow circular-9, 1 degree noise)."""
    import fitting

    rng = np.random.default_rng(20261218)
    user = jaxhand.HandGeometry.from_hand_size(0.192, 0.087)
    tips = np.asarray(jaxhand.fingertip_positions(user, q)) + rng.normal(0.0, 0.001, (len(q), 5, 3))
    cal = fitting.calibrate_geometry(q, tips, initial=g)
    lim = jaxhand.joint_limits("active")
    many = rng.uniform(lim.lower, lim.upper, size=(600, 24))
    coupled = np.asarray(jaxhand.reconstruct(g, jaxhand.reduced_description("circular-9"), many).q)
    coupled = coupled + rng.normal(0.0, np.radians(1.0), coupled.shape)
    cf = fitting.fit_couplings(coupled, "circular")
    desc = fitting.fit_description(coupled, 9).description
    pairs = sorted(cf.fits)
    return {"fit_calibrate_lengths": np.concatenate([np.asarray(cal.geometry.thumb_lengths),
                                                     np.ravel(cal.geometry.finger_lengths)]),
            "fit_calibrate_stderr_mm": np.array([cal.stderr_mm[k] for k in cal.names]),
            "fit_couplings_ratio": np.array([cf.fits[k].ratio for k in pairs]),
            "fit_couplings_stderr": np.array([cf.fits[k].stderr for k in pairs]),
            "fit_description_9": np.concatenate([np.asarray(desc.matrix), np.asarray(desc.offset)[:, None]], 1)}


def _point_fits(q) -> dict:
    """``fitting.fit_keypoints`` (calibrating the hand) and ``fitting.fit_markers``
    (fitting the offsets) with default options on another person's points, 1 mm of seeded
    noise: angles, their standard errors and the shared parameters with theirs."""
    import fitting

    rng = np.random.default_rng(20261224)
    user = jaxhand.HandGeometry.from_hand_size(0.192, 0.087)
    kp = np.asarray(jaxhand.keypoints(user, q)) + rng.normal(0.0, 0.001, (len(q), 21, 3))
    fk = fitting.fit_keypoints(kp, calibrate=True)
    names = fk.calibration["names"]
    ms, _ignored = fitting.glove_markers(["hand_1", "hand_2", "hand_3"] + [f"{f}_{p}" for f in jaxhand.FINGERS
                                                                          for p in ("middle", "tip")], user)
    placed = np.asarray(ms.offsets) + rng.normal(0.0, 0.003, (len(ms), 3))  # not quite the nominal places
    placed[:3] = [[0.03, 0.0, -0.015], [0.07, 0.02, -0.01], [0.07, -0.02, -0.01]]  # on the back of the palm
    mk_data = np.asarray(jaxhand.marker_positions(user, q, ms.with_offsets(placed)))
    mk_data = mk_data + rng.normal(0.0, 0.001, mk_data.shape)
    fm = fitting.fit_markers(mk_data, ms, geometry=user)
    return {"fit_keypoints_q": fk.q, "fit_keypoints_q_stderr": fk.q_stderr,
            "fit_keypoints_calibration_mm": np.array([fk.calibration["values_mm"][k] for k in names]),
            "fit_keypoints_calibration_stderr_mm": np.array([fk.calibration["stderr_mm"][k] for k in names]),
            "fit_markers_q": fm.q, "fit_markers_q_stderr": fm.q_stderr,
            "fit_markers_offsets": np.asarray(fm.markers.offsets),
            "fit_markers_offsets_stderr_mm": fm.offsets_stderr_mm}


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
    out.update(_fits(right, q))
    out.update(_point_fits(q))
    return out


if __name__ == "__main__":
    # --add: write only the outputs the file lacks (a new check), keeping the values of the
    # version that wrote the others; --replace NAME...: rewrite only those outputs (a change
    # of their values that was meant, named in the commit), keeping the others
    import os

    OUT.parent.mkdir(exist_ok=True)
    args = sys.argv[1:]
    new = outputs()
    if ("--add" in args or "--replace" in args) and OUT.exists():
        replace = set(args[args.index("--replace") + 1:]) if "--replace" in args else set()
        with np.load(OUT) as old:
            unknown = replace - set(old.files)
            if unknown:
                sys.exit(f"no such outputs in {OUT}: {sorted(unknown)}")
            new.update({k: old[k] for k in old.files if k not in replace})
    tmp = OUT.with_name(OUT.stem + ".partial.npz")
    np.savez_compressed(tmp, **new)
    os.replace(tmp, OUT)  # never half a file
    print(f"wrote {OUT}", file=sys.stderr)
