"""The native keypoint solver (``_native/solve_keypoints.inc``, float32 and float64: the closed-form seed,
the arrow LM and the per-frame result, on CPU) against the XLA program it transcribes:
values and status on hard frames (missing points, weights, both hands, invalid and
unreachable frames), warm starts, batching, derivatives, and which path runs.

The XLA program takes tens of seconds to compile on a 2-core machine: it is compiled
once, at one shape, for every comparison here (side, warm start and step count are
traced arguments); the other checks trace it without compiling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxhand
from jaxhand import HandGeometry, RealTimeHand, joint_limits, keypoints, solve_keypoints
from jaxhand._ik_points import KEYPOINT_LAYOUT, _keypoints_xla, _NATIVE_KEYPOINTS, _native_usable
from jaxhand._ik_points import _solve_keypoints
from jaxhand._limits import resting_prior
from jaxhand._lm import INVALID_INPUT, UNREACHABLE

from test_native import assert_same_point_fits, needs_kernel

pytestmark = needs_kernel

F32 = np.float32
LIMITS = joint_limits("active")
N = 1500  # two of the kernel's 1,024-frame tasks and a tail that is not a whole SIMD block
_xla = jaxhand.jit(_keypoints_xla)


def _frames(rng, g, n):
    """Keypoints of random postures, rigidly placed in a camera's frame with 1 mm noise;
    some points missing, some weighted; a few frames invalid (too few points; a scale of
    millimetres) or unreachable (the other hand's points)."""
    q = rng.uniform(np.asarray(LIMITS.lower), np.asarray(LIMITS.upper), (n, 24))
    kp = np.asarray(keypoints(g, q))
    R = Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()
    y = np.einsum("nij,nkj->nki", R, kp) + rng.normal(0, 0.3, (n, 1, 3)) + rng.normal(0, 0.001, kp.shape)
    y[rng.uniform(size=(n, 21)) < 0.05] = np.nan
    w = rng.uniform(0.5, 1.5, (n, 21))
    y[:8, 5:] = np.nan  # 5 points left
    y[8:16] *= 1000.0  # millimetres
    y[16:24, :, 2] *= -1.0  # mirrored: the other hand
    return y.astype(F32), w.astype(F32)


def _kernel_arguments(g, y, w, q0=None, wrist0=None, steps=40):
    """The kernel's (and ``_keypoints_xla``'s) arguments as ``solve_keypoints`` makes them."""
    n = y.shape[0]
    warm = q0 is not None
    s0 = (np.concatenate([wrist0[:, :3, :3].reshape(n, 9), wrist0[:, :3, 3]], -1) if warm else np.zeros((n, 12)))
    prior = np.broadcast_to(np.asarray(resting_prior(LIMITS)), (n, 24))
    return tuple(jnp.asarray(x, F32) for x in (g.thumb_lengths, g.finger_lengths, g.bases, 1.0 if g.side == "right" else -1.0,
                                               y, w, prior, np.zeros((n, 24)) if q0 is None else q0, s0, LIMITS.lower,
                                               LIMITS.upper, [1e-5, 15.0])) + \
        (jnp.asarray([warm, steps, 12], jnp.int32),)  # warm, steps, the restart's step


@pytest.mark.slow
def test_keypoint_kernel_solves_as_the_xla_program(rng):
    """The same seed, steps and stopping in float32 on both paths: the same result codes
    (converged, invalid, unreachable) but for a rare frame that stops a step apart, the
    same costs and fitted points to float32 rounding (the redundant directions the tiny
    prior leaves open drift most: the angles are compared through the points). Both
    hands in one test: one compilation of the XLA program."""
    for side in ("right", "left"):
        _compare_on(rng, side)


def _compare_on(rng, side):
    g = HandGeometry.from_hand_size(rng.uniform(0.16, 0.2), rng.uniform(0.075, 0.09), side)
    y, w = _frames(rng, g, N)
    args = _kernel_arguments(g, y, w)
    a, b = (tuple(np.asarray(x) for x in fn(*args)) for fn in (_NATIVE_KEYPOINTS, _xla))
    (qa, wrist_a, resid_a, code_a, _, cost_a), (qb, wrist_b, resid_b, code_b, _, cost_b) = a, b
    assert np.all(code_a[:16] == INVALID_INPUT) and np.all(code_b[:16] == INVALID_INPUT)
    # the other hand's points: most fit no posture of this one (a few mirror well enough)
    assert np.mean(code_a[16:24] == UNREACHABLE) >= 0.75
    np.testing.assert_array_equal(code_a[16:24], code_b[16:24])
    assert np.mean(code_a == code_b) > 0.995 and np.mean(code_a == 0) > 0.95
    valid = code_a != INVALID_INPUT
    np.testing.assert_array_equal(np.isnan(qa), np.isnan(qb))
    np.testing.assert_array_equal(np.isnan(resid_a), np.isnan(resid_b))
    ok = (code_a == 0) & (code_b == 0)
    rel = np.abs(cost_a - cost_b)[ok] / cost_b[ok]
    assert np.quantile(rel, 0.99) < 1e-3 and rel.max() < 0.05
    dr = np.abs(resid_a - resid_b)[ok]
    assert np.nanquantile(dr, 0.99) < 0.05 and np.nanmax(dr) < 2.0
    np.testing.assert_allclose(wrist_a[valid][:, 3], wrist_b[valid][:, 3])
    # a warm start from the XLA answer (the same program: warm is a traced flag): both
    # stop within a step or two, at the same cost
    start = np.where(valid[:, None], qb, 0.0), np.where(valid[:, None, None], wrist_b, np.eye(4))
    args = _kernel_arguments(g, y, w, *start)
    (_, _, _, code_a, iters, cost_a), (_, _, _, _, _, cost_b) = (
        tuple(np.asarray(x) for x in fn(*args)) for fn in (_NATIVE_KEYPOINTS, _xla))
    assert np.mean(code_a[ok] == 0) > 0.99 and np.median(iters[ok]) <= 1
    np.testing.assert_allclose(cost_a[ok], cost_b[ok], rtol=1e-3)


def test_native_keypoints_under_jit_vmap_and_jvp(rng):
    g = HandGeometry.default().astype(jnp.float32)
    y, _ = _frames(rng, g, 64)
    y = y[24:]  # valid frames
    eager = solve_keypoints(g, y)
    assert np.mean(np.asarray(eager.result) == 0) > 0.9
    jitted = jax.jit(lambda p: solve_keypoints(g, p))(y)
    for a, b in zip(eager, jitted):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a vmap over the frames folds into the kernel's batch: the same numbers
    mapped = jax.vmap(lambda p: solve_keypoints(g, p))(y.reshape(4, 10, 21, 3))
    np.testing.assert_array_equal(np.asarray(mapped.q).reshape(40, 24), np.asarray(eager.q))
    # one over the geometry runs the XLA program, as does forward mode (traced, not
    # compiled: XLA takes minutes over its derivative on 2 cores)
    lengths = jnp.stack([g.finger_lengths, g.finger_lengths * 1.01])
    per_hand = jax.make_jaxpr(jax.vmap(lambda L: solve_keypoints(HandGeometry(g.thumb_lengths, L, g.bases, g.side), y[:4]).cost))(lengths)
    jvp = jax.make_jaxpr(lambda p, t: jax.jvp(lambda z: solve_keypoints(g, z).q, (p,), (t,)))(y[:4], y[:4])
    for jaxpr in (per_hand, jvp):
        text = jaxpr.pretty_print()
        assert " while" in text and "jaxhand_keypoints_f32" not in text


def test_which_keypoint_path_runs():
    """Keypoints on CPU, float32 and float64: the kernel of that dtype, and a CPU-only
    process does not trace the XLA program beside it (its while loop); markers and
    ``native=False``: XLA."""
    g = HandGeometry.default()
    for dtype, target in ((F32, "jaxhand_keypoints_f32"), (np.float64, "jaxhand_keypoints_f64")):
        y = np.zeros((4, 21, 3), dtype)
        text = jax.make_jaxpr(lambda p: solve_keypoints(g.astype(dtype), p).q)(y).pretty_print()
        assert f"target_name={target}" in text and " while" not in text
        text = jax.make_jaxpr(lambda p: _solve_keypoints(g.astype(dtype), p, native=False).q)(y).pretty_print()
        assert "jaxhand_keypoints_f" not in text and " while" in text
        assert _native_usable(dtype, KEYPOINT_LAYOUT, None)
    assert not _native_usable(jnp.float32, KEYPOINT_LAYOUT, np.zeros((21, 3), F32))  # markers


@pytest.mark.slow
def test_float64_keypoint_kernel_gives_the_xla_programs_answers(rng):
    """float64 through the public call: the kernel's double build, one call whose LM
    restarts its damping after 12 steps, gives the answers of the XLA program's two
    passes (12 steps, then the frames still going, afresh) to rounding, frame for frame:
    the same result codes and step counts, angles and costs to 1e-9 (without the restart
    it ended up to 0.08 rad elsewhere where the points leave a direction nearly free).
    Hard frames, both hands, 100 frames (one XLA program: its second pass runs at the
    first pass's bucket)."""
    for side in ("right", "left"):
        g = HandGeometry.from_hand_size(rng.uniform(0.16, 0.2), rng.uniform(0.075, 0.09), side)
        y, w = (x.astype(np.float64) for x in _frames(rng, g, 100))
        assert_same_point_fits(_solve_keypoints(g, y, weights=w), _solve_keypoints(g, y, weights=w, native=False))


def test_realtime_hand_solve_keypoints_runs_the_kernel():
    """(test_realtime runs ``RealTimeHand(native=False)``'s XLA program.)"""
    g = HandGeometry.default()
    y = np.asarray(keypoints(g, np.asarray(LIMITS.lower) * 0.3), F32)
    rt = RealTimeHand(g)
    sol = rt.solve_keypoints(y)
    assert int(sol.result) == 0 and np.nanmax(sol.residual_mm) < 0.5
    np.testing.assert_allclose(np.asarray(sol.q), np.asarray(solve_keypoints(g.astype(jnp.float32), y).q), atol=1e-5)
    warm = rt.solve_keypoints(y, q0=sol.q, wrist0=sol.wrist)
    assert int(warm.result) == 0 and int(warm.iterations) <= 1
    text = next(iter(p for k, p in rt._compiled.items() if k[0] == "solve_keypoints")).as_text()
    assert "jaxhand_keypoints_f32" in text
