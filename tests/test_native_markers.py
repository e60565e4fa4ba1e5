"""The native marker solver (``_native/solve_markers.inc``, float32 and float64: the keypoint kernel's arrow
LM and answer on a marker layout read as data, and the palm seed) against the XLA program
it transcribes: values and status on hard frames (occluded markers, weights, several markers
on one segment, a finger without markers, both hands, invalid frames), warm starts,
batching, derivatives, and which path runs.

The XLA program is compiled once, at one shape, for the comparison (side, warm start and
step count are traced arguments); the other checks trace it without compiling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxhand
from jaxhand import HandGeometry, MarkerSet, joint_limits, marker_positions, solve_markers
from jaxhand._ik_points import _native_markers, _native_usable
from jaxhand._limits import resting_prior
from jaxhand._markers import _marker_layout, _palm_points
from jaxhand._lm import INVALID_INPUT

from test_native import assert_same_point_fits, needs_kernel

pytestmark = needs_kernel

F32 = np.float32
LIMITS = joint_limits("active")
N = 1100  # one of the kernel's 1,024-frame tasks and a tail that is not a whole SIMD block
# four on the back of the hand, the thumb's three links, two on the index's distal link,
# one on the middle's metacarpal (frame 0), none on the ring, the little finger's middle link
SEGMENTS = ("palm", "palm", "palm", "palm", "thumb_L1", "thumb_L2", "thumb_L3", "index_L7", "index_L7", "index_L5",
            "middle_L4", "middle_L6", "middle_L7", "little_L6")


def _marker_set(rng):
    offsets = rng.normal(0.0, 0.006, (len(SEGMENTS), 3)) + np.array([0.0, -0.01, 0.0])
    offsets[:4] = [[0.03, -0.02, 0.02], [0.07, -0.02, -0.02], [0.06, -0.02, 0.04], [0.02, -0.015, -0.01]]
    return MarkerSet([f"m{i}" for i in range(len(SEGMENTS))], list(SEGMENTS), offsets)


def _frames(rng, g, ms, n):
    """Markers of random postures, rigidly placed in a capture frame with 1 mm noise; some
    occluded, some weighted; the first frames invalid (too few markers; millimetres)."""
    q = rng.uniform(np.asarray(LIMITS.lower), np.asarray(LIMITS.upper), (n, 24))
    m = np.asarray(marker_positions(g, q, ms))
    R = Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()
    y = np.einsum("nij,nkj->nki", R, m) + rng.normal(0, 0.5, (n, 1, 3)) + rng.normal(0, 0.001, m.shape)
    y[rng.uniform(size=y.shape[:2]) < 0.05] = np.nan
    w = rng.uniform(0.5, 1.5, y.shape[:2])
    y[:8, 5:] = np.nan  # 5 markers left
    y[8:16] *= 1000.0  # millimetres
    return y.astype(F32), w.astype(F32)


def _arguments(g, ms, y, w, q0=None, wrist0=None, steps=40):
    """The kernel's (and its XLA fallback's) arguments as ``solve_markers`` makes them."""
    n = y.shape[0]
    warm = q0 is not None
    s0 = np.concatenate([wrist0[:, :3, :3].reshape(n, 9), wrist0[:, :3, 3]], -1) if warm else np.zeros((n, 12))
    prior = np.broadcast_to(np.asarray(resting_prior(LIMITS)), (n, 24))
    layout, palm, offsets = _marker_layout(ms.segments, ms.offsets)
    args = tuple(jnp.asarray(x, F32) for x in (g.thumb_lengths, g.finger_lengths, g.bases,
                                               1.0 if g.side == "right" else -1.0, y, w, prior,
                                               np.zeros((n, 24)) if q0 is None else q0, s0, LIMITS.lower,
                                               LIMITS.upper, [1e-5, 15.0]))
    args += (jnp.asarray([warm, steps, 12], jnp.int32), _palm_points(jnp.asarray(palm, F32), g.side),
             *(jnp.asarray(o, F32) for o in offsets))
    return layout, args


@pytest.mark.slow
def test_marker_kernel_solves_as_the_xla_program(rng):
    """The same seed, steps and stopping in float32 on both paths: the same result codes
    but for rare frames that stop a step apart, the same costs and fitted markers to
    float32 rounding (the tiny prior leaves directions the markers do not fix, so the
    angles are compared through the markers). Both hands: one compilation."""
    ms = _marker_set(rng)
    fallback = None
    for side in ("right", "left"):
        g = HandGeometry.from_hand_size(rng.uniform(0.16, 0.2), rng.uniform(0.075, 0.09), side)
        y, w = _frames(rng, g, ms, N)
        layout, args = _arguments(g, ms, y, w)
        kernel, xla = _native_markers(layout)
        fallback = fallback or jaxhand.jit(xla)
        a, b = (tuple(np.asarray(x) for x in fn(*args)) for fn in (kernel, fallback))
        (qa, wrist_a, resid_a, code_a, _, cost_a), (qb, wrist_b, resid_b, code_b, _, cost_b) = a, b
        assert resid_a.shape == (N, len(SEGMENTS))
        assert np.all(code_a[:16] == INVALID_INPUT) and np.all(code_b[:16] == INVALID_INPUT)
        assert np.mean(code_a == code_b) > 0.95 and np.mean(code_a == 0) > 0.7
        valid = code_a != INVALID_INPUT
        np.testing.assert_array_equal(np.isnan(qa), np.isnan(qb))
        np.testing.assert_array_equal(np.isnan(resid_a), np.isnan(resid_b))
        ok = (code_a == 0) & (code_b == 0)
        rel = np.abs(cost_a - cost_b)[ok] / cost_b[ok]
        assert np.median(rel) < 1e-4 and np.quantile(rel, 0.9) < 1e-2
        dr = np.abs(resid_a - resid_b)[ok]
        assert np.nanmedian(dr) < 0.01 and np.nanquantile(dr, 0.9) < 0.2
        np.testing.assert_allclose(wrist_a[valid][:, 3], wrist_b[valid][:, 3])
        # a warm start from the XLA answer: both stop within a step or two, at the same cost
        start = np.where(valid[:, None], qb, 0.0), np.where(valid[:, None, None], wrist_b, np.eye(4))
        _, args = _arguments(g, ms, y, w, *start)
        (_, _, _, code_a, iters, cost_a), (_, _, _, _, _, cost_b) = (
            tuple(np.asarray(x) for x in fn(*args)) for fn in (kernel, fallback))
        assert np.mean(code_a[ok] == 0) > 0.99 and np.median(iters[ok]) <= 1
        np.testing.assert_allclose(cost_a[ok], cost_b[ok], rtol=1e-3)


def test_native_markers_fit_clean_markers_under_jit_and_vmap(rng):
    """Markers of one hand with 0.3 mm noise: the frames converge onto them; eager, jitted
    and a vmap over the frames (folded into the kernel's batch) give the same bits."""
    ms = _marker_set(rng)
    g = HandGeometry.default().astype(jnp.float32)
    q = np.clip(np.asarray(resting_prior(LIMITS)) + rng.normal(0, 0.15, (40, 24)), LIMITS.lower, LIMITS.upper)
    y = np.asarray(marker_positions(g, q.astype(F32), ms)) + rng.normal(0.2, 0.0003, (40, len(SEGMENTS), 3)).astype(F32)
    eager = solve_markers(g, y, ms)
    assert np.asarray(eager.q).dtype == F32 and np.asarray(eager.residual_mm).shape == (40, len(SEGMENTS))
    assert np.mean(np.asarray(eager.result) == 0) > 0.9 and np.nanmedian(np.asarray(eager.residual_mm)) < 0.5
    jitted = jax.jit(lambda p: solve_markers(g, p, ms))(y)
    mapped = jax.vmap(lambda p: solve_markers(g, p, ms))(y.reshape(4, 10, len(SEGMENTS), 3))
    for a, b, c in zip(eager, jitted, mapped):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c).reshape(np.asarray(a).shape))


def test_which_marker_path_runs(rng):
    """Markers on CPU, float32 and float64: the kernel alone (no XLA while loop beside it);
    a vmap over the geometry, forward mode and sets beyond the kernel's sizes: XLA (traced,
    not compiled)."""
    ms = _marker_set(rng)
    g = HandGeometry.default()
    y = np.zeros((4, len(SEGMENTS), 3), F32)
    text = jax.make_jaxpr(lambda p: solve_markers(g, p, ms).q)(y).pretty_print()
    assert "target_name=jaxhand_markers_f32" in text and " while" not in text
    lengths = jnp.stack([g.finger_lengths, g.finger_lengths * 1.01]).astype(F32)
    per_hand = jax.make_jaxpr(jax.vmap(lambda L: solve_markers(HandGeometry(g.thumb_lengths, L, g.bases, g.side),
                                                               y, ms).cost))(lengths)
    jvp = jax.make_jaxpr(lambda p, t: jax.jvp(lambda z: solve_markers(g, z, ms).q, (p,), (t,)))(y, y)
    for jaxpr in (per_hand, jvp):
        text = jaxpr.pretty_print()
        assert " while" in text and "jaxhand_markers_f32" not in text
    layout = _marker_layout(ms.segments, ms.offsets)[0]
    assert _native_usable(jnp.float32, layout, ()) and _native_usable(jnp.float64, layout, ())
    text = jax.make_jaxpr(lambda p: solve_markers(g, p, ms).q)(y.astype(np.float64)).pretty_print()
    assert "target_name=jaxhand_markers_f64" in text and " while" not in text
    many = _marker_layout(("palm",) * 3 + ("index_L7",) * 30, np.zeros((33, 3)))[0]  # over 32 markers
    crowded = _marker_layout(("palm",) * 3 + ("index_L7",) * 9, np.zeros((12, 3)))[0]  # 9 on one finger
    assert not _native_usable(jnp.float32, many, ()) and not _native_usable(jnp.float32, crowded, ())


@pytest.mark.slow
def test_float64_marker_kernel_gives_the_xla_programs_answers(rng, monkeypatch):
    """float64 through the public call: the kernel's double build (one call, its LM
    restarting its damping after 12 steps) gives the XLA program's two passes' answers
    frame for frame (the same result codes and step counts, angles and costs to 1e-9).
    Both hands, 100 frames: one XLA program."""
    from jaxhand import _ik_points

    ms = _marker_set(rng)
    native_usable = _ik_points._native_usable
    for side in ("right", "left"):
        g = HandGeometry.from_hand_size(rng.uniform(0.16, 0.2), rng.uniform(0.075, 0.09), side)
        y, w = (x.astype(np.float64) for x in _frames(rng, g, ms, 100))
        monkeypatch.setattr(_ik_points, "_native_usable", native_usable)
        a = solve_markers(g, y, ms, weights=w)
        monkeypatch.setattr(_ik_points, "_native_usable", lambda *args: False)
        b = solve_markers(g, y, ms, weights=w)
        assert_same_point_fits(a, b)
