"""IK throughput and success: jaxhand's analytic IK and solve_ik beside established solvers.

Run: python benchmarks/ik.py [--sizes 1 1000 100000] [--baseline-solves 300] [--json PATH]
Baselines in the same run, per index-finger position solve: roboticstoolbox's C++
``ets().ik_LM``, pinocchio's damped-least-squares CLIK loop on the hand exported by
``jaxhand.export.to_urdf`` (both if installed: ``pip install -e ".[bench]"``) and scipy's
``least_squares`` (always). Compile time is reported apart from steady state.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxhand
from _timing import best_of, figure, size_key, write_json


def _scipy_index_solves(hand, targets, q0, n):
    from scipy.optimize import least_squares

    lo, hi = jaxhand.joint_limits()
    sl = slice(4, 9)
    L = np.asarray(hand.finger_lengths)[0]
    B = np.asarray(hand.bases)[1]

    def tip(x):
        c1, s1, c2, s2 = np.cos(x[0]), np.sin(x[0]), np.cos(x[1]), np.sin(x[1])
        a3, a4, a5 = x[2], x[2] + x[3], x[2] + x[3] + x[4]
        px = L[1] * np.cos(a3) + L[2] * np.cos(a4) + L[3] * np.cos(a5)
        py = L[1] * np.sin(a3) + L[2] * np.sin(a4) + L[3] * np.sin(a5)
        v = np.array([L[0] + c2 * px, py, s2 * px])
        p = np.array([c1 * v[0] - s1 * v[1], s1 * v[0] + c1 * v[1], v[2]])
        return B[:3, :3] @ p + B[:3, 3]

    ok = 0
    t = time.perf_counter()
    for k in range(n):
        r = least_squares(lambda x, k=k: tip(x) - targets[k, 1], q0[sl], bounds=(lo[sl], hi[sl]), xtol=1e-12, ftol=1e-12)
        ok += np.linalg.norm(tip(r.x) - targets[k, 1]) < 1e-4
    return (time.perf_counter() - t) / n, ok / n


def _pinocchio_index_solves(hand, targets, n, iters=1000, eps=1e-7, damp=1e-12, dt=1.0):
    """Pinocchio's inverse-kinematics example (CLIK), position only, limits by clipping."""
    try:
        import pinocchio as pin
    except Exception as e:  # noqa: BLE001
        return None, None, f"pinocchio not available ({type(e).__name__})"
    import tempfile

    from jaxhand.export import to_urdf

    with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as fh:
        fh.write(to_urdf(hand))
    model = pin.buildModelFromUrdf(fh.name)
    data = model.createData()
    fid = model.getFrameId("index_tip")
    lo, hi = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
    q0 = np.clip(0.5 * (lo + hi) * 0.3, lo, hi)
    ok = 0
    t = time.perf_counter()
    for k in range(n):
        q = q0.copy()
        for _ in range(iters):
            pin.forwardKinematics(model, data, q)
            pin.updateFramePlacement(model, data, fid)
            err = data.oMf[fid].translation - targets[k, 1]
            if np.linalg.norm(err) < eps:
                ok += 1
                break
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
            v = -J.T @ np.linalg.solve(J @ J.T + damp * np.eye(3), err)
            q = np.clip(pin.integrate(model, q, v * dt), lo, hi)
    return (time.perf_counter() - t) / n, ok / n, f"pinocchio {pin.__version__} CLIK loop"


def _rtb_index_solves(hand, targets, n):
    try:
        import roboticstoolbox as rtb
        from spatialmath import SE3
    except Exception as e:  # noqa: BLE001
        return None, None, f"roboticstoolbox not available ({type(e).__name__})"
    L = np.asarray(hand.finger_lengths)[0]
    B = np.asarray(hand.bases)[1]
    lo, hi = jaxhand.joint_limits()
    links = [rtb.RevoluteDH(a=L[0], alpha=np.pi / 2), rtb.RevoluteDH(a=0.0, alpha=-np.pi / 2), rtb.RevoluteDH(a=L[1]),
             rtb.RevoluteDH(a=L[2]), rtb.RevoluteDH(a=L[3])]
    for lk, a, b in zip(links, lo[4:9], hi[4:9]):
        lk.qlim = [a, b]
    robot = rtb.DHRobot(links, base=SE3(B, check=False))
    ets = robot.ets()
    ok = 0
    t = time.perf_counter()
    for k in range(n):
        T = np.eye(4)
        T[:3, 3] = targets[k, 1]
        sol = ets.ik_LM(T, mask=np.array([1, 1, 1, 0, 0, 0.0]), joint_limits=True, tol=1e-10)
        ok += bool(sol.success if hasattr(sol, "success") else sol[1])
    return (time.perf_counter() - t) / n, ok / n, "roboticstoolbox ets().ik_LM (C++)"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1000, 100_000])
    ap.add_argument("--baseline-solves", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="also write the figures here (benchmarks/run.py)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    hand64 = jaxhand.HandGeometry.default()
    hand = hand64.astype(jnp.float32)
    lo, hi = jaxhand.joint_limits()
    rows = []
    for n in args.sizes:
        q = rng.uniform(lo, hi, (n, 24)).astype(np.float32)
        poses = jaxhand.fingertip_poses(hand, q)
        pos = jaxhand.fingertip_positions(hand, q)
        for label, fn, check in [
            ("analytic_ik (poses)", lambda: jaxhand.analytic_ik(hand, poses), lambda r: np.asarray(r[1]).all(-1).mean()),
            ("solve_ik positions", lambda: jaxhand.solve_ik(hand, pos), lambda r: np.asarray(r.converged).mean()),
            ("solve_ik poses", lambda: jaxhand.solve_ik(hand, poses), lambda r: np.asarray(r.converged).mean()),
        ]:
            t0 = time.perf_counter()
            res = jax.block_until_ready(fn())
            first = time.perf_counter() - t0
            steady = best_of(lambda: jax.block_until_ready(fn()), args.repeats)
            rows.append((label, n, first, n / steady, check(res), steady / n / 5 * 1e3))
    q = rng.uniform(lo, hi, (args.baseline_solves, 24))
    t64 = np.asarray(jaxhand.fingertip_positions(hand64, q))
    q0 = np.clip(0.5 * (lo + hi) * 0.3, lo, hi)
    sp_t, sp_ok = _scipy_index_solves(hand64, t64, q0, args.baseline_solves)
    rtb_t, rtb_ok, rtb_name = _rtb_index_solves(hand64, t64, args.baseline_solves)
    pin_t, pin_ok, pin_name = _pinocchio_index_solves(hand64, t64, args.baseline_solves)
    print(f"jaxhand {jaxhand.__version__}, jax {jax.__version__}, {jax.default_backend()}, float32")
    print(f"{'solver':22s} {'batch':>7s} {'first call s':>12s} {'hands/s':>11s} {'success':>8s} {'ms/finger':>10s}")
    for label, n, first, rate, ok, per in rows:
        print(f"{label:22s} {n:7d} {first:12.2f} {rate:11.0f} {ok:8.4f} {per:10.5f}")
    print("\nbaselines (index finger, position target, one solve at a time):")
    print(f"{'scipy least_squares (bounded)':36s} {sp_t * 1e3:8.3f} ms/finger  success {sp_ok:.3f}")
    for name, t_, ok_ in ((rtb_name, rtb_t, rtb_ok), (pin_name, pin_t, pin_ok)):
        if t_ is not None:
            print(f"{name:36s} {t_ * 1e3:8.3f} ms/finger  success {ok_:.3f}")
        else:
            print(name)
    big = [r for r in rows if r[0] == "solve_ik positions"][-1]
    for name, t in (("scipy", sp_t), ("roboticstoolbox", rtb_t), ("pinocchio CLIK", pin_t)):
        if t is not None:
            print(f"solve_ik positions at batch {big[1]}: {t * 1e3 / big[5]:.1f}x faster per finger than {name}")
    # the peer for position solves: the fastest baseline measured, five fingers a hand
    peers = [(t, name) for t, name in ((rtb_t, rtb_name), (pin_t, pin_name), (sp_t, "scipy least_squares"))
             if t is not None]
    peer_t, peer_name = min(peers)
    figures = []
    keys = {"analytic_ik (poses)": "analytic_ik", "solve_ik positions": "solve_ik.positions",
            "solve_ik poses": "solve_ik.poses"}
    for label, n, first, rate, ok, _per in rows:
        peer = dict(peer=f"{peer_name}, 5 fingers one at a time") if label == "solve_ik positions" else {}
        if n == 1:
            if peer:
                peer["peer_value"] = 5 * peer_t * 1e6
            figures.append(figure(f"{keys[label]}.float32.1", label, 1e6 / rate, "us", batch=1, dtype="float32",
                                  first_s=first, success=ok, **peer))
        else:
            if peer:
                peer["peer_value"] = 1 / (5 * peer_t)
            figures.append(figure(f"{keys[label]}.float32.{size_key(n)}", label, rate, "hands/s", batch=n,
                                  dtype="float32", first_s=first, success=ok, **peer))
    write_json(args.json, figures)


if __name__ == "__main__":
    main()
