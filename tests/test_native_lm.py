"""The native kernels of ``solve_ik`` (its closed-form seed for positions and its
block-Jacobi LM steps in both modes, on CPU; float32, and the same code in float64)
against the XLA code they transcribe: values, status, couplings, masks, a left hand,
batching, derivatives, and which path runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand
from jaxhand import HandGeometry, RealTimeHand, coupling_table, fingertip_poses, fingertip_positions, joint_limits, solve_ik
from jaxhand._fk import side_sign
from jaxhand._ik_problems import _coupling_rows
from jaxhand._ik_seed import _default_ratios, _finger_candidates, _seed_from_positions
from jaxhand._ik_solve import _NATIVE_LM, _lm_steps, _native_positions_seed, _solve_ik
from jaxhand._limits import resting_prior

from oracle import random_geometry_arrays
from test_native import N_SMALL, N_THREADED, needs_kernel

pytestmark = needs_kernel

F32 = np.float32
LIMITS = joint_limits("active")
LOWER, UPPER = np.asarray(LIMITS.lower, F32), np.asarray(LIMITS.upper, F32)
_OPTIONS = dict(mask=None, weights=None, q0=None, prior=None, prior_weight=1e-4, couplings=None, coupling_weight=1e-3,
                rotation_weight=0.02, limits=None, iterations=8, tol_mm=0.1)


def _geometry(rng, side):
    return HandGeometry(*random_geometry_arrays(rng), side)


def _reachable_targets(rng, g, n):
    q = rng.uniform(np.asarray(LIMITS.lower), np.asarray(LIMITS.upper), (n, 24))
    return np.asarray(fingertip_positions(g, q)).astype(F32)


def _leaves(g):
    return tuple(np.asarray(x, F32) for x in (g.thumb_lengths, g.finger_lengths, g.bases)) + (side_sign(g.side, F32),)


_XLA_STEPS = jaxhand.jit(_lm_steps)
_NATIVE_STEPS = jax.jit(_NATIVE_LM)


def _lm_arguments(rng, g, n, couplings, prior_weight, coupling_weight=1e-2, poses=False):
    """The kernel's arguments for ``n`` reachable targets, positions or ``poses`` (some
    fingers masked, some weighted), started at the XLA seed for positions."""
    q = rng.uniform(np.asarray(LIMITS.lower), np.asarray(LIMITS.upper), (n, 24))
    tip_poses = np.asarray(fingertip_poses(g, q)).astype(F32)
    pos = np.ascontiguousarray(tip_poses[..., :3, 3])
    rot = np.ascontiguousarray(tip_poses[..., :3, :3]) if poses else np.zeros((n, 0), F32)
    w = rng.uniform(0.5, 2.0, (n, 5)).astype(F32)
    w[rng.uniform(size=(n, 5)) < 0.1] = 0.0  # fingers without a target
    prior = np.broadcast_to(np.asarray(resting_prior(LIMITS), F32), (n, 24)).copy()
    C, off = _coupling_rows(couplings, F32, np)
    # padded with zero rows (that touch no finger) to one shape: one program per mode for all tests
    C, off = np.concatenate([C, np.zeros((24 - len(C), 24), F32)]), np.concatenate([off, np.zeros(24 - len(off), F32)])
    leaves = _leaves(g)
    start = np.asarray(jaxhand.jit(_seed_from_positions, static_argnums=(5,))(
        leaves[:3], pos, LOWER, UPPER, leaves[3], tuple(_default_ratios(couplings)), jnp.asarray(True)))
    cw = coupling_weight if couplings is not None else 0.0
    return (*leaves, pos, rot, w, prior, start, LOWER, UPPER, C, off, np.asarray([prior_weight, cw, 0.02], F32),
            np.int32(8))


@pytest.mark.parametrize("side, grasp, poses", [("right", None, False), ("left", "circular", False),
                                                ("right", "circular", True), ("left", None, True)])
def test_lm_kernel_takes_the_xla_steps(rng, side, grasp, poses):
    """Well conditioned (a prior weight of 1e-2 m/rad, the coupling rows 1e-2), the two
    paths take the same steps: angles as close to the same steps in float64 as the XLA
    steps in float32 are (eight damped steps in float32 drift by up to 5e-4 rad from
    float64 on these random hands, in both paths alike), the same counts and stationary
    fingers."""
    g = _geometry(rng, side)
    args = _lm_arguments(rng, g, N_THREADED, coupling_table(grasp) if grasp else None, prior_weight=1e-2,
                         poses=poses)
    q_x, it_x, st_x, tip_x = (np.asarray(x) for x in _XLA_STEPS(*args))
    q_n, it_n, st_n, tip_n = (np.asarray(x) for x in _NATIVE_STEPS(*args))
    args64 = tuple(x.astype(np.float64) if isinstance(x, np.ndarray) and x.dtype == F32 else x for x in args)
    q_64, it_64, st_64, _ = (np.asarray(x) for x in _XLA_STEPS(*args64))
    assert q_n.dtype == np.float32 and q_n.shape == (N_THREADED, 24)
    assert np.all((q_n >= LOWER) & (q_n <= UPPER))
    err_n, err_x = np.abs(q_n - q_64).max(1), np.abs(q_x - q_64).max(1)
    for level in (0.5, 0.99):
        assert np.quantile(err_n, level) <= 1.3 * np.quantile(err_x, level) + 1e-5, (level, np.quantile(err_n, level),
                                                                                   np.quantile(err_x, level))
    assert np.quantile(err_n, 0.99) < 2e-3
    # the kernel's fingertips are those of its answer
    np.testing.assert_allclose(tip_n, np.asarray(fingertip_positions(g, q_n.astype(np.float64))), atol=2e-6)
    # a last tiny step is accepted or not by rounding: as often against float64 as the XLA steps
    assert np.mean(it_n == it_64) >= np.mean(it_x == it_64) - 0.03, (np.mean(it_n == it_64), np.mean(it_x == it_64))
    assert np.mean(st_n == st_64) >= np.mean(st_x == st_64) - 0.01
    # the kernel moved where it should: from the seed towards the targets
    assert np.mean(it_n) > 1


def test_lm_kernel_with_default_weights_solves_as_the_xla_steps(rng):
    """At the defaults (a prior of 1e-4 m/rad) the redundant directions are float32
    rounding in both paths; the fingertips and the status agree."""
    g = HandGeometry.default()
    pos = _reachable_targets(rng, g, N_THREADED)
    pos[:5, 2] = np.nan  # a missing middle finger
    pos[5] = np.nan  # no target at all: invalid input
    pos[6, 1] += 0.5  # far out of reach
    native = _solve_ik(g, pos, None, **_OPTIONS)
    xla = _solve_ik(g, pos, None, **_OPTIONS, native=False)
    assert np.mean(np.asarray(native.result) == np.asarray(xla.result)) > 0.998
    assert np.mean(native.converged) > 0.998 and np.mean(xla.converged) > 0.998
    r_n, r_x = np.asarray(native.residual_mm), np.asarray(xla.residual_mm)
    assert np.array_equal(np.isnan(r_n), np.isnan(r_x))
    both = np.asarray(native.converged & xla.converged)
    assert np.nanmax(np.abs(r_n - r_x)[both]) < 0.1
    assert int(native.result[5]) == 3 and np.all(np.isnan(native.q[5]))
    assert int(native.result[6]) == 2


def _as_float64(args):
    return tuple(x.astype(np.float64) if isinstance(x, np.ndarray) and x.dtype == F32 else x for x in args)


@pytest.mark.parametrize("side, grasp, poses, prior_weight", [("right", None, False, 1e-4),
                                                              ("left", "circular", False, 1e-2),
                                                              ("right", "circular", True, 1e-4),
                                                              ("left", None, True, 1e-2)])
def test_float64_lm_kernel_takes_the_xla_steps(rng, side, grasp, poses, prior_weight):
    """In float64 the kernel (the float32 source built on double lanes, the C library's
    sines and cosines, which are XLA's) takes the XLA steps: the same step counts and
    stationary fingers, angles apart by rounding (a median of 1e-15..1e-9 rad here; a
    step accepted or not by rounding moves a hand by up to 5e-7), at the default prior
    weight too (whose redundant directions are float32 rounding)."""
    g = _geometry(rng, side)
    args = _as_float64(_lm_arguments(rng, g, N_THREADED, coupling_table(grasp) if grasp else None,
                                     prior_weight=prior_weight, poses=poses))
    q_x, it_x, st_x, tip_x = (np.asarray(x) for x in _XLA_STEPS(*args))
    q_n, it_n, st_n, tip_n = (np.asarray(x) for x in _NATIVE_STEPS(*args))
    assert q_n.dtype == tip_n.dtype == np.float64 and q_n.shape == (N_THREADED, 24)
    err = np.abs(q_n - q_x).max(1)
    assert np.median(err) < 1e-8 and np.quantile(err, 0.99) < 1e-6, (np.median(err), np.quantile(err, 0.99))
    assert np.mean(it_n == it_x) >= 0.99 and np.mean(st_n == st_x) >= 0.99
    assert np.mean(it_n) > 1
    # the kernel's fingertips are those of its answer (on the arguments' geometry, float32's rounding)
    np.testing.assert_allclose(tip_n, np.asarray(fingertip_positions(HandGeometry(*args[:3], side), q_n)), atol=1e-12)


def test_float64_seed_kernel_is_the_xla_seed(rng):
    g = _geometry(rng, "left")
    pos = _reachable_targets(rng, g, N_THREADED).astype(np.float64)
    ratios = tuple(_default_ratios(None))
    leaves = tuple(np.asarray(x, np.float64) for x in (g.thumb_lengths, g.finger_lengths, g.bases))
    leaves += (side_sign(g.side, np.float64),)
    lower, upper = LOWER.astype(np.float64), UPPER.astype(np.float64)
    native = np.asarray(jaxhand.jit(lambda p: _native_positions_seed(ratios)(*leaves, p, lower, upper))(pos))
    xla = np.asarray(jaxhand.jit(lambda p: _seed_from_positions(leaves[:3], p, lower, upper, leaves[3], ratios,
                                                                jnp.asarray(True)))(pos))
    assert native.dtype == np.float64
    # the C library's arctangent is XLA's float64 one to a unit in the last place
    assert np.mean(np.abs(native - xla).max(1) < 1e-10) > 0.999


def test_seed_kernel_picks_a_best_scoring_candidate(rng):
    """The seed's candidates are ties to float32 rounding in places (two ratios both
    reach the target); wherever the paths disagree, the kernel's pick scores within
    rounding of the XLA pick."""
    g = _geometry(rng, "left")
    pos = _reachable_targets(rng, g, N_THREADED)
    ratios = tuple(_default_ratios(None))
    leaves = _leaves(g)
    native = np.asarray(jaxhand.jit(lambda p: _native_positions_seed(ratios)(*leaves, p, LOWER, UPPER))(pos))
    xla = np.asarray(jaxhand.jit(lambda p: _seed_from_positions(leaves[:3], p, LOWER, UPPER, leaves[3], ratios,
                                                                jnp.asarray(True)))(pos))
    assert native.shape == (N_THREADED, 24) and np.all((native >= LOWER) & (native <= UPPER))
    same = np.abs(native - xla).max(1) < 1e-4
    assert np.mean(same) > 0.95
    for f, sl in enumerate([slice(0, 4), slice(4, 9), slice(9, 14), slice(14, 19), slice(19, 24)]):
        rows = np.where(np.abs(native[:, sl] - xla[:, sl]).max(1) >= 1e-4)[0]
        if not len(rows):
            continue
        B = leaves[2][f]
        p = (pos[rows, f] - B[:3, 3]) @ B[:3, :3] * np.asarray([1, 1, -1], F32)  # the base frame, mirrored
        cand, score = jaxhand.jit(_finger_candidates, static_argnums=(0, 1))(
            f, ratios[f], [jnp.asarray(p[:, a])[None] for a in range(3)], leaves[0], leaves[1], LOWER, UPPER)
        cand = np.clip(np.stack([np.asarray(c) for c in cand], -1), LOWER[sl], UPPER[sl])  # (C, rows, joints)
        score = np.asarray(score)
        pick = np.argmin(np.abs(cand - native[None, rows, sl]).max(-1), 0)
        assert np.abs(cand[pick, np.arange(len(rows))] - native[rows, sl]).max() < 1e-3
        assert np.all(score[pick, np.arange(len(rows))] <= score.min(0) + 1e-5)


def test_native_positions_under_jit_and_vmap(rng):
    g = HandGeometry.default()
    pos = _reachable_targets(rng, g, 3 * N_SMALL).reshape(3, N_SMALL, 5, 3)
    opts = {"prior_weight": 1e-2}
    eager = np.asarray(solve_ik(g, pos, **opts).q)
    jitted = np.asarray(jax.jit(lambda p: solve_ik(g, p, **opts).q)(pos))
    np.testing.assert_allclose(jitted, eager, atol=1e-5)
    mapped = np.asarray(jax.vmap(lambda p: solve_ik(g, p, **opts).q)(jnp.asarray(pos)))  # folded into one call
    np.testing.assert_allclose(mapped, eager, atol=1e-5)
    # a vmap over what the batch shares (here the bounds) runs the XLA steps under vmap
    args = list(_lm_arguments(rng, g, N_SMALL, None, prior_weight=1e-2))
    axes = (None,) * 9 + (0,) + (None,) * 5
    lower = np.stack([LOWER, LOWER - 0.1])
    over_bounds = str(jax.make_jaxpr(jax.vmap(_NATIVE_LM, in_axes=axes))(*args[:9], lower, *args[10:]))
    assert "jaxhand_lm_f32" not in over_bounds and "while" in over_bounds
    over_hands = str(jax.make_jaxpr(jax.vmap(_NATIVE_LM, in_axes=(None,) * 4 + (0,) * 5 + (None,) * 6))(
        *args[:4], *(np.stack([x, x]) for x in args[4:9]), *args[9:]))
    assert over_hands.count("jaxhand_lm_f32") == 1 and "while" not in over_hands


def test_native_positions_implicit_derivative(rng):
    """The implicit derivative at the kernel's answer, against central differences of
    warm-started native solves (well conditioned: a prior weight of 1e-2 m/rad)."""
    g = HandGeometry.default()
    opts = {**_OPTIONS, "prior_weight": 1e-2}
    t = _reachable_targets(rng, g, 4)
    v = rng.normal(size=t.shape).astype(F32)
    v /= np.linalg.norm(v)
    select = np.zeros(24, F32)
    select[[2, 7, 11, 20]] = 1.0  # a few flexions

    def value(p, q0=None):
        return _solve_ik(g, p, None, **{**opts, "q0": q0}, native=True).q @ select

    grad = np.asarray(jax.grad(lambda p: jnp.sum(value(p)))(jnp.asarray(t)))
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 1.0
    q_mid = np.asarray(_solve_ik(g, t, None, **{**opts, "iterations": 30}, native=True).q)
    h = 2e-3
    up = np.asarray(_solve_ik(g, t + h * v, None, **{**opts, "q0": q_mid, "iterations": 30}, native=True).q) @ select
    down = np.asarray(_solve_ik(g, t - h * v, None, **{**opts, "q0": q_mid, "iterations": 30}, native=True).q) @ select
    np.testing.assert_allclose(np.sum(grad * v), np.sum(up - down) / (2 * h), rtol=0.05)


def test_which_path_runs():
    g = HandGeometry.default()
    pos = np.zeros((4, 5, 3), F32)
    text = lambda native, p: jax.jit(lambda p: _solve_ik(g, p, None, **_OPTIONS, native=native).q).lower(p).as_text()  # noqa: E731
    assert "jaxhand_lm_f32" in text(True, pos) and "jaxhand_seed_positions_f32" in text(True, pos)
    # a CPU-only process does not trace the XLA steps beside the kernel (their while loop)
    assert " while" not in jax.make_jaxpr(lambda p: _solve_ik(g, p, None, **_OPTIONS).q)(pos).pretty_print()
    poses = np.broadcast_to(np.eye(4, dtype=F32), (4, 5, 4, 4))
    assert "jaxhand_lm_f32" in text(True, poses) and "jaxhand_seed_positions_f32" not in text(True, poses)
    assert "jaxhand_lm_f32" not in text(False, pos)
    pos64 = pos.astype(np.float64)
    assert "jaxhand_lm_f64" in text(True, pos64) and "jaxhand_seed_positions_f64" in text(True, pos64)
    assert "jaxhand_lm_f64" in text(True, poses.astype(np.float64))
    assert "jaxhand_lm_f64" not in text(False, pos64) and "jaxhand_lm_f32" not in text(True, pos64)


def test_realtime_hand_solve_ik_runs_the_kernel(rng):
    g = HandGeometry.default()
    pos = _reachable_targets(rng, g, 1)[0]
    native = RealTimeHand(g)
    a = native.solve_ik(pos)
    assert bool(a.converged)
    np.testing.assert_allclose(np.asarray(fingertip_positions(g, a.q.astype(np.float64))), pos, atol=2e-4)
    warm = native.solve_ik(pos, q0=a.q)
    assert bool(warm.converged) and int(warm.iterations) <= int(a.iterations)


_VARIANT_PROBE = """
import json, jax, numpy as np
jax.config.update("jax_enable_x64", True)  # the float64 references; float32 inputs run the kernel
import jaxhand
g = jaxhand.HandGeometry.default()
rng = np.random.default_rng(3)
lim = jaxhand.joint_limits("active")
q = rng.uniform(lim.lower, lim.upper, (61, 24))  # not a multiple of any block: the tails too
poses = np.asarray(jaxhand.fingertip_poses(g, q)).astype(np.float32)
fk = np.asarray(jaxhand.fingertip_poses(g.astype(np.float32), q.astype(np.float32)))
out = {"variant": jaxhand.native_kernel_status().variant, "fk_err": float(np.abs(fk - poses).max())}
frames = np.asarray(jaxhand.forward_kinematics(g.astype(np.float32), q.astype(np.float32)), float)
out["frames_err"] = float(np.abs(frames - np.asarray(jaxhand.forward_kinematics(g, q))).max())
kp32 = np.asarray(jaxhand.keypoints(g.astype(np.float32), q.astype(np.float32)), float)
out["points_err"] = float(np.abs(kp32 - np.asarray(jaxhand.keypoints(g, q))).max())
a = jaxhand.analytic_ik(g, poses)
out["analytic_err"] = float(np.nanmax(np.abs(np.asarray(jaxhand.fingertip_poses(g, np.asarray(a.q, float))) - poses)))
for mode, t in (("positions", poses[..., :3, 3]), ("poses", poses)):
    r = jaxhand.solve_ik(g, t)
    out[mode] = [bool(np.all(r.converged)), float(np.nanmax(r.residual_mm))]
    r64 = jaxhand.solve_ik(g, t.astype(np.float64))  # the float64 build of the LM (and the positions seed)
    out[mode + "64"] = np.asarray(r64.q).tolist()
k = jaxhand.solve_keypoints(g, np.asarray(jaxhand.keypoints(g, q)).astype(np.float32))
out["keypoints"] = [float(np.mean(np.asarray(k.result) == 0)), float(np.nanmedian(k.residual_mm))]
segments = ["palm"] * 3 + ["thumb_L3", "index_L7", "index_L5", "middle_L7", "ring_L6", "little_L7"]
ms = jaxhand.MarkerSet([f"m{i}" for i in range(9)], segments, np.array(
    [[0.03, -0.02, 0.02], [0.07, -0.02, -0.02], [0.06, -0.02, 0.04]] + [[-0.01, -0.01, 0.0]] * 6))
qm = np.clip(np.asarray(jaxhand.resting_prior(lim)) + rng.normal(0, 0.1, (61, 24)), lim.lower, lim.upper)
m = np.asarray(jaxhand.marker_positions(g, qm, ms)) + rng.normal(0, 2e-4, (61, 9, 3))
k = jaxhand.solve_markers(g, m.astype(np.float32), ms)
out["markers"] = [float(np.mean(np.asarray(k.result) == 0)), float(np.nanmedian(k.residual_mm))]
kp = np.asarray(jaxhand.keypoints(g, qm)) + rng.normal(0, 1e-3, (61, 21, 3))
out["keypoints64"] = np.asarray(jaxhand.solve_keypoints(g, kp).q).tolist()  # the float64 build's point solvers
out["markers64"] = np.asarray(jaxhand.solve_markers(g, m, ms).q).tolist()
e32 = jaxhand.fingertip_error(g.astype(np.float32), q.astype(np.float32), qm.astype(np.float32)).mm
out["error_err"] = float(np.abs(np.asarray(e32, float) - np.asarray(jaxhand.fingertip_error(g, q, qm).mm)).max())
print(json.dumps(out))
"""


def test_the_generic_variant_solves_as_the_widest():
    """Every variant this CPU runs is one source on lanes of another width (4 with SSE2
    or NEON): the generic one, forced, answers as the one in use here."""
    from test_native import _run_python

    generic, _ = _run_python(_VARIANT_PROBE, {"JAXHAND_NATIVE_VARIANT": "generic"})
    widest, _ = _run_python(_VARIANT_PROBE)
    assert generic["variant"] == "generic"
    for r in (generic, widest):
        assert r["fk_err"] < 2e-6 and r["frames_err"] < 2e-6 and r["points_err"] < 2e-6, r
        assert r["analytic_err"] < 1e-3 and r["error_err"] < 5e-4, r
        for mode in ("positions", "poses"):
            assert r[mode][0] and r[mode][1] < 0.1, r
        assert r["keypoints"][0] > 0.9 and r["keypoints"][1] < 0.1, r
        assert r["markers"][0] > 0.8 and r["markers"][1] < 0.5, r
    for mode in ("positions64", "poses64", "keypoints64", "markers64"):  # float64: lanes of another width
        np.testing.assert_allclose(generic[mode], widest[mode], atol=1e-6)


def test_realtime_hand_checks_its_ik_inputs_on_the_host():
    g = HandGeometry.default()
    rt = RealTimeHand(g)
    tips = np.asarray(fingertip_positions(g, np.zeros(24)), F32)
    with pytest.raises(ValueError, match="q0 has angles beyond pi"):
        rt.solve_ik(tips, q0=np.full(24, 40.0, F32))
    with pytest.raises(ValueError, match="q0 contains NaN"):
        rt.solve_ik(tips, q0=np.full(24, np.nan, F32))
    with pytest.raises(ValueError, match="targets contains inf"):
        rt.solve_ik(np.full((5, 3), np.inf, F32))
    with pytest.raises(ValueError, match="prior has angles beyond pi"):
        RealTimeHand(g, prior=np.full(24, 40.0))
    with pytest.raises(ValueError, match="weights must be >= 0"):
        RealTimeHand(g, weights=-np.ones(5))
