"""First calls of every public entry point: each in a fresh process, as a user's new
script pays it (import apart, compile included), and the same call again.

Run: python benchmarks/first_calls.py [--json PATH] [--only NAME ...] [--cases float32:1 float64:1000 ...]

The inputs (a person's hand, postures, their fingertips, keypoints and glove markers)
are made here once and handed to each child process as a ``.npz`` file, so that nothing
but the timed call compiles jaxhand's programs in the child. The default cases are the
library's default dtype at one hand and at 1,000, and float64 (``jax_enable_x64``, the
tests' dtype) at 1,000. The issue's target (#16): every first call under 2 s. There is
no peer: the figure is jaxhand's own first call against its own call again.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

# entry point -> what its row says
ENTRY_POINTS = {
    "fingertip_poses": "fingertip_poses",
    "fingertip_positions": "fingertip_positions",
    "forward_kinematics": "forward_kinematics (24 frames)",
    "fingertip_jacobian": "fingertip_jacobian",
    "skeleton_points": "skeleton_points",
    "keypoints": "keypoints (21)",
    "marker_positions": "marker_positions (13 markers)",
    "marker_jacobian": "marker_jacobian (13 markers)",
    "analytic_ik": "analytic_ik",
    "solve_ik_positions": "solve_ik, fingertip positions",
    "solve_ik_poses": "solve_ik, fingertip poses",
    "solve_keypoints": "solve_keypoints (21 keypoints)",
    "solve_markers": "solve_markers (13 markers)",
    "fingertip_error": "fingertip_error",
    "reconstruct": "reconstruct (circular-9)",
    "expand": "expand (circular-9)",
    "project": "project (circular-9)",
    "bone_lengths": "bone_lengths (21 keypoints)",
    "fit_keypoints": "fitting.fit_keypoints (robust, errors)",
    "fit_keypoints_calibrate": "fitting.fit_keypoints, calibrate=True",
    "fit_markers": "fitting.fit_markers (13 markers, offsets)",
}
CASES = ("float32:1", "float32:1000", "float64:1000")


def make_inputs(path: Path, n: int) -> None:
    """``n`` postures of one person and what the entry points take of them, in metres
    and radians, float64 (each child casts to its case's dtype)."""
    import jaxhand
    from keypoints import glove_marker_set

    rng = np.random.default_rng(16)
    lim = jaxhand.joint_limits("active")
    g = jaxhand.HandGeometry.from_hand_size(0.185, 0.084)
    q = np.clip(np.asarray(jaxhand.resting_prior(lim)) + rng.normal(0, 0.25, (n, 24)), lim.lower, lim.upper)
    ms = glove_marker_set(g)  # benchmarks/keypoints.py's 13 glove markers
    np.savez(path, thumb=np.asarray(g.thumb_lengths), fingers=np.asarray(g.finger_lengths), bases=np.asarray(g.bases),
             q=q, q_other=np.clip(q + rng.normal(0, 0.05, q.shape), lim.lower, lim.upper),
             poses=np.asarray(jaxhand.fingertip_poses(g, q)), keypoints=np.asarray(jaxhand.keypoints(g, q)),
             markers=np.asarray(jaxhand.marker_positions(g, q, ms)), marker_names=np.array(ms.names),
             marker_segments=np.array(ms.segments), marker_offsets=np.asarray(ms.offsets))


def _call(name: str, path: Path, dtype: str, batch: int):
    """(the call, its argument-free thunk) of ``name`` on the first ``batch`` inputs."""
    import fitting
    import jaxhand

    d = np.load(path)
    cast = lambda x: np.asarray(x[:batch], dtype)  # noqa: E731
    g = jaxhand.HandGeometry(d["thumb"], d["fingers"], d["bases"]).astype(dtype)
    ms = jaxhand.MarkerSet(d["marker_names"], d["marker_segments"], d["marker_offsets"].astype(dtype))
    q, poses, kp, m = cast(d["q"]), cast(d["poses"]), cast(d["keypoints"]), cast(d["markers"])
    circular = jaxhand.reduced_description("circular-9")
    z = np.asarray(q @ np.asarray(circular.matrix), dtype) if name == "expand" else None
    return {
        "fingertip_poses": lambda: jaxhand.fingertip_poses(g, q),
        "fingertip_positions": lambda: jaxhand.fingertip_positions(g, q),
        "forward_kinematics": lambda: jaxhand.forward_kinematics(g, q),
        "fingertip_jacobian": lambda: jaxhand.fingertip_jacobian(g, q),
        "skeleton_points": lambda: jaxhand.skeleton_points(g, q),
        "keypoints": lambda: jaxhand.keypoints(g, q),
        "marker_positions": lambda: jaxhand.marker_positions(g, q, ms),
        "marker_jacobian": lambda: jaxhand.marker_jacobian(g, q, ms),
        "analytic_ik": lambda: jaxhand.analytic_ik(g, poses),
        "solve_ik_positions": lambda: jaxhand.solve_ik(g, poses[..., :3, 3]),
        "solve_ik_poses": lambda: jaxhand.solve_ik(g, poses),
        "solve_keypoints": lambda: jaxhand.solve_keypoints(g, kp),
        "solve_markers": lambda: jaxhand.solve_markers(g, m, ms),
        "fingertip_error": lambda: jaxhand.fingertip_error(g, q, cast(d["q_other"])),
        "reconstruct": lambda: jaxhand.reconstruct(g, circular, q),
        "expand": lambda: circular.expand(z),
        "project": lambda: circular.project(q),
        "bone_lengths": lambda: jaxhand.bone_lengths(kp),
        # the fits with their defaults (their warnings are about the data, not the timing)
        "fit_keypoints": lambda: fitting.fit_keypoints(kp, geometry=g),
        "fit_keypoints_calibrate": lambda: fitting.fit_keypoints(kp, geometry=g, calibrate=True),
        "fit_markers": lambda: fitting.fit_markers(m, ms, geometry=g),
    }[name]


def child(name: str, path: Path, dtype: str, batch: int) -> None:
    """In a fresh process: the first call and the call again (s), printed."""
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    thunk = _call(name, path, dtype, batch)
    warnings.simplefilter("ignore")  # a fit's identifiability notes on these few frames
    ready = lambda out: jax.block_until_ready(jax.tree_util.tree_leaves(out))  # noqa: E731
    t = time.perf_counter()
    ready(thunk())
    first = time.perf_counter() - t
    again = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        ready(thunk())
        again = min(again, time.perf_counter() - t)
    print(json.dumps({"first": first, "again": again}))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", help="also write the figures here (benchmarks/run.py)")
    ap.add_argument("--only", nargs="+", choices=sorted(ENTRY_POINTS), help="these entry points only")
    ap.add_argument("--cases", nargs="+", default=list(CASES), help="DTYPE:BATCH cases (default: %(default)s)")
    ap.add_argument("--child", nargs=4, metavar=("NAME", "INPUTS", "DTYPE", "BATCH"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        name, path, dtype, batch = args.child
        child(name, Path(path), dtype, int(batch))
        return
    from _timing import figure, write_json

    cases = [(c.split(":")[0], int(c.split(":")[1])) for c in args.cases]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "inputs.npz"
        make_inputs(path, max(b for _d, b in cases))
        print(f"{'entry point':44s} {'dtype':8s} {'batch':>6s} {'first s':>8s} {'again ms':>9s}")
        for name in args.only or ENTRY_POINTS:
            for dtype, batch in cases:
                out = subprocess.run([sys.executable, __file__, "--child", name, str(path), dtype, str(batch)],
                                     capture_output=True, text=True, cwd=HERE)
                if out.returncode:
                    raise RuntimeError(f"{name} {dtype} {batch} failed:\n{out.stderr[-2000:]}")
                t = json.loads(out.stdout.strip().splitlines()[-1])
                print(f"{ENTRY_POINTS[name]:44s} {dtype:8s} {batch:6d} {t['first']:8.2f} {t['again'] * 1e3:9.3g}"
                      + ("  over 2 s" if t["first"] >= 2.0 else ""))
                rows.append(figure(f"first.{name}.{dtype}.{batch}", f"{ENTRY_POINTS[name]}, fresh process",
                                   t["again"] * 1e3, "ms", batch=batch, dtype=dtype, first_s=t["first"]))
    write_json(args.json, rows)


if __name__ == "__main__":
    main()
