"""RealTimeHand: the one-hand path gives the public functions' answers, their errors, and
holds up under threads (no timings are checked here: benchmarks/realtime.py)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import jaxhand
from jaxhand._realtime import RealTimeHand

LIM = jaxhand.joint_limits("active")


def _postures(n, seed):
    return np.random.default_rng(seed).uniform(LIM.lower, LIM.upper, (n, 24)).astype(np.float32)


@pytest.fixture(scope="module", params=["right", "left"])
def hand(request):
    g = jaxhand.HandGeometry.from_hand_size(0.185, 0.085, side=request.param)
    return g, RealTimeHand(g)


@pytest.fixture(scope="module")
def xla_hand():
    g = jaxhand.HandGeometry.from_hand_size(0.185, 0.085)
    return g, RealTimeHand(g, native=False)


def test_poses_are_the_public_ones(hand):
    g, rt = hand
    q = _postures(7, 1)
    ref = np.asarray(jaxhand.fingertip_poses(g.astype(np.float32), q))
    assert rt.path == ("native" if jaxhand.native_kernel_status().available else "xla")
    batch = rt.fingertip_poses(q)
    assert batch.shape == (7, 5, 4, 4) and batch.dtype == np.float32
    np.testing.assert_allclose(batch, ref, atol=2e-6)
    for k in range(7):  # one hand at a time: this thread's buffers, a fresh array each call
        one = rt.fingertip_poses(q[k].astype(np.float64))
        assert one.shape == (5, 4, 4)
        np.testing.assert_allclose(one, ref[k], atol=2e-6)
    first = rt.fingertip_poses(q[0])
    rt.fingertip_poses(q[1])
    np.testing.assert_allclose(first, ref[0], atol=2e-6)  # not overwritten by the next call
    np.testing.assert_allclose(rt.fingertip_positions(q), ref[..., :3, 3], atol=2e-6)
    assert rt.fingertip_positions(q[0]).shape == (5, 3)


def test_the_xla_path_gives_the_same_poses(xla_hand):
    g, rt = xla_hand
    assert rt.path == "xla"
    q = _postures(3, 2)
    ref = np.asarray(jaxhand.fingertip_poses(g.astype(np.float32), q))
    np.testing.assert_allclose(rt.fingertip_poses(q), ref, atol=2e-6)
    np.testing.assert_allclose(rt.fingertip_poses(q[0]), ref[0], atol=2e-6)


@pytest.mark.parametrize("native", [True, False])
def test_bad_angles_raise_the_public_message(native):
    g = jaxhand.HandGeometry.default()
    rt = RealTimeHand(g, native=native)
    q = _postures(2, 3)
    degrees = q.copy()
    degrees[1, 5] = 40.0
    nan = q.copy()
    nan[0, 2] = np.nan
    for bad, match in ((degrees, "look like degrees"), (degrees[1], "look like degrees"), (nan, "NaN"),
                       (nan[0], "NaN")):
        with pytest.raises(ValueError, match=match):
            jaxhand.fingertip_poses(g, bad)
        with pytest.raises(ValueError, match=match):
            rt.fingertip_poses(bad)
    with jaxhand.value_checks(False):  # off: NaN in, NaN out, as the public function
        assert np.isnan(rt.fingertip_poses(nan[0])).any()
    with pytest.raises(ValueError, match=r"\(24\) or \(n, 24\)"):
        rt.fingertip_poses(np.zeros(23))
    with pytest.raises(ValueError, match=r"\(24\) or \(n, 24\)"):
        rt.fingertip_poses(np.zeros((2, 3, 24)))
    with pytest.raises(TypeError, match="real numbers"):
        rt.fingertip_poses(np.array(["a"] * 24))
    with pytest.raises(TypeError, match="ReducedDescription"):
        rt.project(q[0], "circular-9")


def test_threads_get_their_own_answers():
    g = jaxhand.HandGeometry.default()
    rt = RealTimeHand(g)
    q = _postures(64, 4)
    ref = np.asarray(jaxhand.fingertip_poses(g.astype(np.float32), q))
    errors = []

    def run(offset):
        for rep in range(200):
            k = (offset + rep) % 64
            if not np.allclose(rt.fingertip_poses(q[k]), ref[k], atol=2e-6):
                errors.append(k)

    threads = [threading.Thread(target=run, args=(i * 16,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_descriptions_are_the_public_ones():
    rt = RealTimeHand(jaxhand.HandGeometry.default())
    q = _postures(5, 5)
    for name in ("circular-9", "prismatic-6"):
        d = jaxhand.reduced_description(name)
        z = rt.project(q, d)
        np.testing.assert_allclose(z, np.asarray(d.project(q)), atol=1e-6)
        np.testing.assert_allclose(rt.expand(z, d), np.asarray(d.expand(z)), atol=1e-6)
        assert rt.project(q[0], d).shape == (d.k,) and rt.expand(z[0], d).shape == (24,)
        with pytest.raises(ValueError, match=rf"\({d.k}\) or \(n, {d.k}\)"):
            rt.expand(np.zeros(d.k + 1), d)


def test_ik_programs_give_the_public_answers():
    """One hand per call (the shapes a loop uses; the programs are the public solvers
    traced once, so one side stands for both)."""
    g32 = jaxhand.HandGeometry.from_hand_size(0.185, 0.085).astype(np.float32)
    rt = RealTimeHand(g32)
    q = _postures(1, 6)
    poses = np.asarray(jaxhand.fingertip_poses(g32, q))
    a = rt.analytic_ik(poses[0])
    ref = jaxhand.analytic_ik(g32, poses)
    assert a.q.shape == (24,) and a.valid.shape == (5,)
    np.testing.assert_allclose(a.q, np.asarray(ref.q)[0], atol=1e-5)
    np.testing.assert_array_equal(a.valid, np.asarray(ref.valid)[0])
    assert a.result == ref.result[0] == 0
    pos = poses[0, :, :3, 3]
    s = rt.solve_ik(pos)
    ref = jaxhand.solve_ik(g32, pos[None])
    # five positions leave the 24 angles redundant (a weak prior decides), so float32
    # rounding moves q along the redundant directions: compare what the solve promises
    assert s.q.shape == (24,) and s.result == ref.result[0] == 0 and np.nanmax(s.residual_mm) < 0.1
    np.testing.assert_allclose(np.asarray(jaxhand.fingertip_positions(g32, s.q)), pos, atol=1e-4)
    assert ((s.q >= LIM.lower - 1e-6) & (s.q <= LIM.upper + 1e-6)).all()
    warm = rt.solve_ik(pos, q0=q[0])  # the previous frame's answer: a warm start
    assert warm.q.shape == (24,) and warm.result == 0 and np.nanmax(warm.residual_mm) < 0.1
    # cold and warm calls run one compiled program (whether q0 is the start is traced)
    assert [k for k in rt._compiled if k[0] == "solve_ik"] == [("solve_ik", (5, 3), (24,), ((), np.bool_))]
    cold_again = rt.solve_ik(pos)
    np.testing.assert_array_equal(cold_again.q, s.q)
    with pytest.raises(TypeError, match="not options of solve_ik"):
        RealTimeHand(g32, itrations=4)
    with pytest.raises(ValueError, match="millimetres"):
        rt.solve_ik(pos * 1000.0)
    with pytest.raises(ValueError, match="one posture per hand"):
        rt.solve_ik(pos, q0=q)
    assert rt.warm_up() is rt  # the same shapes: nothing more to compile


def test_keypoint_program_follows_a_frame_cold_and_warm():
    """One frame of keypoints (any frame of reference, 1 mm noise), cold and warm."""
    g = jaxhand.HandGeometry.from_hand_size(0.185, 0.085).astype(np.float32)
    rt = RealTimeHand(g)
    rng = np.random.default_rng(7)
    q = _postures(1, 7)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    y = (np.asarray(jaxhand.keypoints(g, q))[0] @ R.T + [0.1, -0.2, 0.5] + rng.normal(0, 0.001, (21, 3))).astype(np.float32)
    sol = rt.solve_keypoints(y)  # (the traced public solver: test_keypoints checks it against the eager one)
    assert sol.q.shape == (24,) and sol.wrist.shape == (4, 4) and sol.residual_mm.shape == (21,)
    assert sol.result == 0 and np.nanmedian(sol.residual_mm) < 2.0
    assert np.degrees(np.sqrt(np.mean((sol.q - q[0]) ** 2))) < 5.0  # 1 mm noise: a few degrees
    np.testing.assert_allclose(sol.wrist[:3, :3], R, atol=0.05)
    warm = rt.solve_keypoints(y, q0=sol.q, wrist0=sol.wrist)  # the next frame starts from this one
    assert warm.result == 0 and warm.iterations <= 2
    np.testing.assert_allclose(warm.q, sol.q, atol=1e-3)
    with pytest.raises(ValueError, match="both q0 and wrist0"):
        rt.solve_keypoints(y, q0=sol.q)
    with pytest.raises(ValueError, match=r"\(21, 3\) or \(n, 21, 3\)"):
        rt.solve_keypoints(y[:20])
