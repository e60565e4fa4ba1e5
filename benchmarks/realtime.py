"""One hand per call: jaxhand.RealTimeHand beside the public functions and NumPy.

Run: python benchmarks/realtime.py [--calls 3000] [--json PATH]

A teleoperation or haptics loop asks for one hand at a time, from NumPy. Timed per call
(the median of ``--calls`` calls, after a warm-up): fingertip poses, analytic IK,
``solve_ik`` on fingertip positions and ``solve_keypoints`` on one frame through
``RealTimeHand`` (float32; its programs compiled ahead, the compile time reported
apart), each beside the same public call at batch 1 in the same run (the peer), and the
poses beside tests/oracle.py's NumPy DH chain.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

import jaxhand
from _timing import figure, median_call, write_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from oracle import tip_poses  # noqa: E402


def per_call(fn, arg, calls: int) -> float:
    return median_call(fn, [arg] * calls)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--json", help="also write the figures here (benchmarks/run.py)")
    args = ap.parse_args(argv)
    hand = jaxhand.HandGeometry.default().astype(np.float32)
    lim = jaxhand.joint_limits("active")
    q = np.random.default_rng(0).uniform(lim.lower, lim.upper, 24).astype(np.float32)
    t0 = time.perf_counter()
    rt = jaxhand.RealTimeHand(hand)
    rt.fingertip_poses(q)
    first_fk = time.perf_counter() - t0
    t0 = time.perf_counter()
    rt.warm_up(keypoints=True)
    compile_s = time.perf_counter() - t0
    poses = rt.fingertip_poses(q)
    # a keypoint frame as a tracker gives it: another frame of reference, 1 mm of noise
    rng = np.random.default_rng(1)
    points = (np.asarray(jaxhand.keypoints(hand, q)) @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T
              + [0.1, 0.0, 0.4] + rng.normal(0, 0.001, (21, 3))).astype(np.float32)
    pos = np.ascontiguousarray(poses[:, :3, 3])
    arrs = tuple(np.asarray(x) for x in (hand.thumb_lengths, hand.finger_lengths, hand.bases))
    ik_calls = max(50, args.calls // 10)
    numpy_fk = lambda x: tip_poses(*arrs, x[None])  # noqa: E731
    rows = [  # key, what, RealTimeHand, argument, calls, peer, peer's name, first call, compile
        ("fk.realtime.1", "FK fingertip poses, one hand, RealTimeHand", rt.fingertip_poses, q, args.calls,
         numpy_fk, "NumPy DH chain", first_fk, None),
        ("analytic_ik.realtime.1", "analytic_ik, one hand, RealTimeHand", rt.analytic_ik, poses, args.calls,
         lambda x: jaxhand.analytic_ik(hand, x), "the public function, batch 1", None, compile_s),
        ("solve_ik.positions.realtime.1", "solve_ik positions, one hand, RealTimeHand", rt.solve_ik, pos, ik_calls,
         lambda x: jaxhand.solve_ik(hand, x), "the public function, batch 1", None, compile_s),
        ("keypoints.realtime.1", "solve_keypoints, one frame, RealTimeHand", rt.solve_keypoints, points, ik_calls,
         lambda x: jaxhand.solve_keypoints(hand, x[None]), "the public function, batch 1", None, compile_s),
    ]
    print(f"jaxhand {jaxhand.__version__}, jax {jax.__version__}, {jax.default_backend()}, float32; "
          f"fingertip poses on the {rt.path} path ({rt.status()})")
    print(f"IK and keypoint programs compiled ahead in {compile_s:.2f} s (warm_up)")
    print(f"{'one hand per call':44s} {'RealTimeHand us':>16s} {'peer us':>9s} {'ratio':>6s}  peer")
    figures = []
    for key, what, fast, arg, calls, peer, peer_name, first, comp in rows:
        t_fast = per_call(fast, arg, calls)
        t_peer = per_call(peer, arg, calls)
        note = ""
        if key == "fk.realtime.1":
            t_pub = per_call(lambda x: jaxhand.fingertip_poses(hand, x), q, calls)
            note = f"the public fingertip_poses: {t_pub * 1e6:.1f} us"
        print(f"{what:44s} {t_fast * 1e6:16.1f} {t_peer * 1e6:9.1f} {t_peer / t_fast:6.1f}  {peer_name}"
              + (f"; {note}" if note else ""))
        figures.append(figure(key, what, t_fast * 1e6, "us", batch=1, dtype="float32", first_s=first, compile_s=comp,
                              peer=peer_name, peer_value=t_peer * 1e6, note=note))
    write_json(args.json, figures)


if __name__ == "__main__":
    main()
