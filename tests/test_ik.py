import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import jaxhand
from jaxhand import HandGeometry, analytic_ik, fingertip_poses, fingertip_positions, joint_limits, solve_ik

from oracle import random_geometry_arrays

BATCH = 64
LO, HI = joint_limits()
ABD = [5, 10, 15, 20]


def _postures(rng, n, margin=0.0, zero_abd=False):
    m = margin * (HI - LO)
    q = rng.uniform(LO + m, HI - m, (n, 24))
    if zero_abd:
        q[:, ABD] = 0.0
    else:  # keep MCP abduction away from zero (the redundant case is tested apart)
        q[:, ABD] = np.where(q[:, ABD] >= 0, 1, -1) * np.maximum(np.abs(q[:, ABD]), 0.02)
    return q


@pytest.fixture(scope="module")
def random_geometries():
    rng = np.random.default_rng(11)
    out = []
    for side in ("right", "left"):
        for _ in range(3):
            tl, fl, bs = random_geometry_arrays(rng)
            out.append(HandGeometry(tl, fl, bs, side))
    return out


# --- analytic IK ----------------------------------------------------------------------

@pytest.mark.parametrize("side", ["right", "left"])
def test_analytic_round_trip_default_hand(rng, side):
    g = HandGeometry.default(side)
    q = _postures(rng, 2000)
    T = fingertip_poses(g, q)
    q2, valid = analytic_ik(g, T)
    assert np.all(np.asarray(valid))
    np.testing.assert_allclose(np.asarray(fingertip_poses(g, q2)), np.asarray(T), atol=1e-8)
    np.testing.assert_allclose(np.asarray(q2), q, atol=1e-8)


@given(seed=st.integers(0, 2**31 - 1))
def test_analytic_round_trip_property_over_geometries(seed):
    rng = np.random.default_rng(seed)
    side = "left" if seed % 2 else "right"
    g = HandGeometry(*random_geometry_arrays(rng), side)
    q = _postures(rng, BATCH)
    T = fingertip_poses(g, q)
    q2, valid = analytic_ik(g, T)
    assert np.all(np.asarray(valid))
    np.testing.assert_allclose(np.asarray(fingertip_poses(g, q2)), np.asarray(T), atol=1e-8)
    np.testing.assert_allclose(np.asarray(q2), q, atol=1e-7)


def test_analytic_zero_abduction_follows_the_documented_rule(random_geometries, rng):
    for g in random_geometries:
        q = _postures(rng, BATCH, zero_abd=True)
        T = fingertip_poses(g, q)
        q2, valid = analytic_ik(g, T)
        q2 = np.asarray(q2)
        assert not np.isnan(q2).any() and np.all(np.asarray(valid))
        np.testing.assert_allclose(np.asarray(fingertip_poses(g, q2)), np.asarray(T), atol=1e-8)
        # rule: the CMC nearest the prior (0) for which the chain is reachable
        prior = np.full(4, 0.05)
        q3, _ = analytic_ik(g, T, cmc_prior=prior)
        np.testing.assert_allclose(np.asarray(fingertip_poses(g, q3)), np.asarray(T), atol=1e-8)
        cmc2, cmc3 = q2[:, [4, 9, 14, 19]], np.asarray(q3)[:, [4, 9, 14, 19]]
        assert np.all(np.abs(cmc3 - 0.05) <= np.abs(cmc2 - 0.05) + 1e-9)


def test_analytic_continuous_across_redundancy(geometry):
    q = jaxhand.named_posture("fist").copy()

    def sweep(n):
        abd = np.linspace(-3e-6, 3e-6, n)
        qq = np.tile(q, (n, 1))
        qq[:, ABD] = abd[:, None]
        T = fingertip_poses(geometry, qq)
        q2, valid = analytic_ik(geometry, T)
        q2 = np.asarray(q2)
        assert np.all(np.asarray(valid)) and not np.isnan(q2).any()
        np.testing.assert_allclose(np.asarray(fingertip_poses(geometry, q2)), np.asarray(T), atol=1e-7)
        np.testing.assert_allclose(q2[0], qq[0], atol=1e-6)  # outside the blend band: the true angles
        return np.abs(np.diff(q2, axis=0)).max()

    # continuous: halving the sampling step halves the largest jump (no discontinuity)
    coarse, fine = sweep(121), sweep(241)
    assert fine < 0.7 * coarse


def test_analytic_flags_unreachable(geometry):
    T = np.array(fingertip_poses(geometry, np.zeros(24)))
    T[1, :3, 3] += [0.05, 0, 0]  # index tip 5 cm beyond full reach
    T[3, :3, :3] = T[3, :3, :3] @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])  # ring: impossible roll
    r = analytic_ik(geometry, T)
    assert np.asarray(r.valid).tolist() == [True, False, True, False, True]
    assert int(r.result) == 2 and np.isfinite(np.asarray(r.q)).all()  # unreachable: finite nearest angles


def test_analytic_derivatives_are_finite_differences_and_finite_at_the_redundancy(geometry, rng):
    q = _postures(rng, 6, margin=0.3)
    q[:, [2, 7, 12, 17, 22]] = np.maximum(q[:, [2, 7, 12, 17, 22]], 0.3)  # no straight two-link joint
    poses = np.asarray(fingertip_poses(geometry, q))
    dp, w = rng.normal(size=poses.shape) * 1e-2, rng.normal(size=(6, 24))
    grad = jaxhand.jit(jax.grad(lambda p: jnp.sum(analytic_ik(geometry, p).q * w)))
    h = 1e-6
    f = lambda t: np.sum(np.asarray(analytic_ik(geometry, poses + t * dp).q) * w)  # noqa: E731
    assert np.sum(np.asarray(grad(poses)) * dp) == pytest.approx((f(h) - f(-h)) / (2 * h), rel=1e-6)
    # MCP abduction exactly 0 (the CMC rule) and targets beyond the redundancy's clip
    # ranges: the unselected branches' square roots at 0 must not turn gradients into NaN
    q[:, [5, 10, 15, 20]] = 0.0
    assert np.all(np.isfinite(np.asarray(grad(np.asarray(fingertip_poses(geometry, q))))))


def test_analytic_bad_input(geometry):
    with pytest.raises(ValueError, match=r"\(\.\.\., 5, 4, 4\)"):
        analytic_ik(geometry, np.zeros((5, 3)))
    # a missing (NaN) fingertip pose is per element: that finger NaN and not valid, the rest solved
    T = np.array(jaxhand.fingertip_poses(geometry, np.zeros((2, 24))))
    T[1, 3] = np.nan
    q, valid = analytic_ik(geometry, T)
    assert np.asarray(valid).tolist() == [[True] * 5, [True, True, True, False, True]]
    assert np.isnan(np.asarray(q)[1, 14:19]).all() and np.isfinite(np.asarray(q)[0]).all()
    r = analytic_ik(geometry, T)
    assert isinstance(r, jaxhand.AnalyticIKResult) and np.asarray(r.result).tolist() == [0, 3]
    assert [jaxhand.RESULT_NAMES[c] for c in np.asarray(r.result).tolist()] == ["converged", "invalid_input"]


# --- solve_ik -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def position_problem():
    rng = np.random.default_rng(12)
    g = HandGeometry.default()
    q = _postures(rng, 10_000)
    return g, q, np.asarray(fingertip_positions(g, q))


@pytest.mark.slow
def test_solve_positions_10000_converge_within_limits(position_problem):
    g, q, t = position_problem
    r = solve_ik(g, t)
    assert r.q.shape == (10_000, 24) and r.residual_mm.shape == (10_000, 5)
    assert np.mean(np.asarray(r.converged)) >= 0.995
    assert np.asarray(r.residual_mm)[np.asarray(r.converged)].max() < 0.1
    lim = joint_limits()
    assert np.count_nonzero(lim.violations(np.asarray(r.q), atol=0.0)) == 0
    np.testing.assert_array_equal(np.asarray(r.result) == 0, np.asarray(r.converged))


def test_solve_float32_and_left_hand(rng):
    g = HandGeometry.default("left").astype(jnp.float32)
    q = _postures(rng, BATCH).astype(np.float32)
    r = solve_ik(g, fingertip_positions(g, q))
    assert r.q.dtype == jnp.float32
    assert np.mean(np.asarray(r.converged)) > 0.98


def test_unreachable_targets_reported_with_nearest_posture(geometry):
    t = np.array(fingertip_positions(geometry, np.zeros((3, 24))))
    t[:, 1] += [0.05, 0.0, 0.0]
    r = solve_ik(geometry, t)
    assert np.all(np.asarray(r.result) == jaxhand._ik_solve.UNREACHABLE)
    assert not np.any(np.asarray(r.converged))
    np.testing.assert_allclose(np.asarray(r.residual_mm)[:, 1], 50.0, atol=1.0)  # nearest: the straight finger
    assert np.all(np.asarray(r.residual_mm)[:, [0, 2, 3, 4]] < 0.1)


def test_mask_weights_and_prior(geometry, rng):
    q = _postures(rng, 8, margin=0.2)
    t = np.asarray(fingertip_positions(geometry, q))
    prior = np.tile(jaxhand.named_posture("fist"), (8, 1))
    mask = np.array([True, True, False, True, True])
    r = solve_ik(geometry, t, mask=mask, prior=prior, iterations=30)
    qs = np.asarray(r.q)
    # the middle finger has no target: it goes to the prior
    np.testing.assert_allclose(qs[:, 9:14], prior[:, 9:14], atol=1e-6)
    assert np.asarray(r.converged).all()


def test_warm_start_tracks_a_recording(geometry, rng):
    base = _postures(rng, 1, margin=0.3)[0]
    traj = base + 0.002 * np.cumsum(rng.standard_normal((50, 24)), 0)
    traj = np.clip(traj, LO, HI)
    t = np.asarray(fingertip_positions(geometry, traj))
    q_prev = solve_ik(geometry, t[:1]).q
    worst = 0.0
    for k in range(1, 50, 7):
        r = solve_ik(geometry, t[k:k + 1], q0=q_prev, iterations=3)
        worst = max(worst, float(np.asarray(r.residual_mm).max()))
        q_prev = r.q
    assert worst < 0.1


def test_couplings_as_soft_terms_give_a_natural_posture(geometry):
    q = jaxhand.reduced_description("circular-9").expand(np.radians([5, 20, 10, 30, 30, 30, 8, -10, 30]))
    t = np.asarray(fingertip_positions(geometry, np.asarray(q)))[None]
    r = solve_ik(geometry, t, couplings="circular", coupling_weight=1e-2, iterations=40)
    res = jaxhand.coupling_table("circular").residuals(np.asarray(r.q))
    assert np.abs(res).max() < np.radians(2.0)  # follows DIP = 2/3 PIP etc.
    assert np.asarray(r.converged).all()


def test_pose_targets(geometry, rng):
    q = _postures(rng, BATCH, margin=0.1)
    r = solve_ik(geometry, fingertip_poses(geometry, q))
    assert np.asarray(r.converged).mean() > 0.98


def test_a_stream_of_batch_sizes_compiles_one_solver_per_bucket(geometry, rng):
    """solve_ik pads the batch to a power of two (copies of its first element): sizes 5-8
    run the one program of the bucket of 8, and padding changes no element's result."""
    from jaxhand._ik_solve import _solve_jit

    t = np.asarray(fingertip_positions(geometry, _postures(rng, 8)))
    full = solve_ik(geometry, t)
    programs = _solve_jit._cache_size()
    for n in (5, 6, 7):
        r = solve_ik(geometry, t[:n])
        assert r.q.shape == (n, 24) and r.result.shape == (n,) and r.residual_mm.shape == (n, 5)
        np.testing.assert_array_equal(np.asarray(r.q), np.asarray(full.q)[:n])
        np.testing.assert_array_equal(np.asarray(r.result), np.asarray(full.result)[:n])
    r = solve_ik(geometry, t[:6].reshape(2, 3, 5, 3))  # two batch axes, flattened into the same bucket
    np.testing.assert_array_equal(np.asarray(r.q).reshape(6, 24), np.asarray(full.q)[:6])
    assert _solve_jit._cache_size() == programs
    # the other hand runs the same program (its side is a traced sign): the mirror image
    # of these targets is that hand in the same postures
    other = solve_ik(geometry.mirrored(), t * np.array([1.0, 1.0, -1.0]))
    assert _solve_jit._cache_size() == programs
    np.testing.assert_allclose(np.asarray(other.q), np.asarray(full.q), atol=1e-9)
    from jaxhand._ik_analytic import _analytic_columns

    S = np.diag([1.0, 1.0, -1.0, 1.0])
    poses = np.asarray(fingertip_poses(geometry, np.asarray(full.q)))
    right = jaxhand.analytic_ik(geometry, poses)
    programs = _analytic_columns._cache_size()
    left = jaxhand.analytic_ik(geometry.mirrored(), S @ poses @ S)
    assert _analytic_columns._cache_size() == programs
    np.testing.assert_allclose(np.asarray(left.q), np.asarray(right.q), atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["positions", "poses"])
def test_implicit_derivative_matches_finite_differences(geometry, rng, mode):
    """Both modes' implicit derivatives (targets and link lengths) against central
    differences of the solver itself. One compiled program per mode: the forward-mode
    derivative along a direction, whose primal part gives the differences too."""
    q = _postures(rng, 2, margin=0.25)
    t0 = np.asarray((fingertip_positions if mode == "positions" else fingertip_poses)(geometry, q))
    L0 = np.asarray(geometry.finger_lengths)

    def solve(t, L):
        g = HandGeometry.tree_unflatten("right", (geometry.thumb_lengths, L, geometry.bases))
        return solve_ik(g, t, iterations=200, prior_weight=1e-2).q

    along = jaxhand.jit(lambda t, L, dt, dL: jax.jvp(solve, (t, L), (dt, dL)))
    zt, zL = np.zeros_like(t0), np.zeros_like(L0)
    q_star = np.asarray(along(t0, L0, zt, zL)[0])
    # at a joint limit the derivative is one-sided (the joint stays put): compare free joints
    free = (q_star > LO + 1e-3) & (q_star < HI - 1e-3)
    # the solver's answer moves by ~1e-9 rad with how XLA rounds (CPU, emitter): a step
    # of 1e-6 m turns that into 1e-3 of difference-quotient noise, 1e-5 m into 1e-4
    eps = 1e-5
    # target directions: fingertip coordinates (positions), or a pose's translation and
    # one rotation entry (poses); then a link length
    where = [(0, 1, 2), (1, 4, 0), (0, 0, 1)] if mode == "positions" else [(0, 1, 2, 3), (1, 4, 0, 3), (0, 2, 1, 0)]
    for i in where + [None]:
        dt, dL = zt.copy(), zL.copy()
        if i is None:
            dL[0, 2] = 1.0
        else:
            dt[i] = 1.0
        dq = np.asarray(along(t0, L0, dt, dL)[1])
        fd = (np.asarray(along(t0 + eps * dt, L0 + eps * dL, zt, zL)[0])
              - np.asarray(along(t0 - eps * dt, L0 - eps * dL, zt, zL)[0])) / (2 * eps)
        assert np.abs(dq[free]).max() > 1e-2, i  # the direction moves the solution
        np.testing.assert_allclose(dq[free], fd[free], rtol=2e-3, atol=1e-3 if i is not None else 1e-2, err_msg=str(i))


@given(st.lists(st.integers(0, 4), min_size=1, max_size=4), st.data())
def test_the_core_short_sums_are_plain_sums(shape, data):
    """``_lm.small_sum`` (unrolled adds) equals ``jnp.sum`` over any axes, empty ones too."""
    from jaxhand._lm import small_sum

    x = np.random.default_rng(len(shape)).normal(size=shape)
    axes = tuple(sorted(data.draw(st.sets(st.integers(0, len(shape) - 1), min_size=1))))
    np.testing.assert_allclose(small_sum(jnp.asarray(x), axes), np.sum(x, axes), rtol=1e-12, atol=1e-12)


def test_computed_once_is_the_function_jitted_and_differentiated():
    """``_lm.computed_once`` (the function as a cond branch on a traced flag) gives the
    function's values and derivatives, pytrees with None leaves included."""
    from jaxhand._lm import computed_once

    x = np.random.default_rng(0).normal(size=(3, 5))

    def fn(a, d):
        return {"s": jnp.sin(a) * d["k"], "t": [a * a, None]}

    def once(a):
        out = computed_once(jnp.max(jnp.abs(a), initial=0.0) >= 0, fn, a, {"k": 2.0})  # traced: a real cond
        return jnp.sum(out["s"]) + jnp.sum(out["t"][0])

    a = jnp.asarray(x)
    np.testing.assert_allclose(jax.jit(once)(a), np.sum(2 * np.sin(x)) + np.sum(x * x), rtol=1e-12)
    np.testing.assert_allclose(jax.jit(jax.grad(once))(a), 2 * np.cos(x) + 2 * x, rtol=1e-12)


@pytest.mark.parametrize("mode", ["positions", "poses"])
@pytest.mark.parametrize("side", ["right", "left"])
def test_the_solver_normal_equations_match_autodiff_of_the_reference_cost(rng, mode, side):
    """The LM core's analytic gradient and Gauss-Newton blocks (``_fingertip_problem``:
    tip velocities, and the rotation rows from the joints' angular velocities) against
    ``jax.grad`` / ``jax.jacfwd`` of the autodiff cost the implicit derivative uses
    (``_hand_cost``, ``_finger_residual``), with couplings, per-finger weights, a prior."""
    from jaxhand._fk import side_sign
    from jaxhand._ik_problems import _SL, _coupling_rows, _finger_residual, _fingertip_problem, _hand_cost
    from jaxhand._lm import hand_blocks

    g = HandGeometry.from_hand_size(0.19, 0.085, side=side)
    n = 3
    q = _postures(rng, n, margin=0.1)
    poses = np.asarray(fingertip_poses(g, _postures(rng, n, margin=0.1)))
    pos, rot = poses[..., :3, 3], poses[..., :3, :3]
    w, prior = rng.uniform(0.5, 2.0, (n, 5)), _postures(rng, n, margin=0.2)
    C, c_off = _coupling_rows(jaxhand.coupling_table("circular"), jnp.float64)
    pw, cw, rw = 0.03, 0.2, (0.05 if mode == "poses" else None)
    sign = side_sign(side, np.float64)
    geo = (jnp.asarray(g.thumb_lengths), jnp.asarray(g.finger_lengths), jnp.asarray(g.bases))
    prob = _fingertip_problem(geo, pw, C, c_off, cw, sign, rw)
    last = lambda x: jnp.moveaxis(jnp.asarray(x), 0, -1)  # noqa: E731
    data = tuple(last(x) for x in ((pos, w, prior, rot) if rw else (pos, w, prior)))
    blocks = tuple(last(b) for b in hand_blocks(jnp.asarray(q)))
    _gs, _A, groups = prob.normal_equations(None, blocks, data)
    grad = np.concatenate([np.moveaxis(np.asarray(groups[0][0]), -1, 0)[:, 0],
                           np.moveaxis(np.asarray(groups[1][0]), -1, 0).reshape(n, 20)], -1)
    pose_mode = rw is not None
    for k in range(n):
        ref = jax.grad(_hand_cost)(jnp.asarray(q[k]), geo, pos[k], rot[k], w[k], prior[k], pw, rw or 0.0, C, c_off, cw,
                                   sign, pose_mode)
        np.testing.assert_allclose(grad[k], ref, rtol=1e-10, atol=1e-13)
        for f in range(5):
            J = jax.jacfwd(lambda x: _finger_residual(f, geo, x, pos[k, f], rot[k, f], sign, w[k, f],
                                                      (rw or 0.0) * w[k, f], pose_mode))(jnp.asarray(q[k, _SL[f]]))
            D = np.asarray(groups[0 if f == 0 else 1][2])[0 if f == 0 else f - 1][..., k]
            Cf = np.asarray(C)[:, _SL[f]]
            expected = np.asarray(J.T @ J) + pw ** 2 * np.eye(J.shape[1]) + cw ** 2 * Cf.T @ Cf
            np.testing.assert_allclose(D, expected, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize(
    "targets, kwargs, match",
    [
        (np.zeros((5, 2)), {}, "positions"),
        (np.full((5, 3), np.inf), {}, "inf"),
        (np.full((5, 3), 120.0), {}, "millimetres"),
        (np.zeros((5, 3)), {"iterations": 0}, "iterations"),
        (np.zeros((5, 3)), {"q0": np.zeros(23)}, "24"),
        (np.zeros((5, 3)), {"weights": -np.ones(5)}, "weights"),
    ],
)
def test_solve_bad_input(geometry, targets, kwargs, match):
    with pytest.raises(ValueError, match=match):
        solve_ik(geometry, targets, **kwargs)


@pytest.mark.slow
def test_solve_per_element_status(geometry):
    """NaN fingertips (occluded) leave that finger untargeted; an element with none is
    invalid input (code 3); a target beyond a finger's reach is unreachable (2) at any
    step count; an empty batch gives an empty result; the same under jit."""
    q = np.zeros((4, 24))
    q[:, 7] = 0.5
    t = np.array(jaxhand.fingertip_positions(geometry, q))
    t[1, 2] = np.nan
    t[2] = np.nan
    t[3, 1] += [0.123, 0.0, 0.0]
    for iterations in (2, 8, 30):
        r = solve_ik(geometry, t, iterations=iterations)
        assert np.asarray(r.result).tolist() == [0, 0, 3, 2]
    assert np.isnan(np.asarray(r.q)[2]).all() and np.isfinite(np.asarray(r.q)[[0, 1, 3]]).all()
    res = np.asarray(r.residual_mm)
    assert np.isnan(res[1, 2]) and np.isfinite(res[1, [0, 1, 3, 4]]).all() and res[1].max(initial=0, where=~np.isnan(res[1])) < 0.1
    jitted = jax.jit(lambda x: solve_ik(geometry, x).result)(t)
    assert np.asarray(jitted).tolist() == [0, 0, 3, 2]
    empty = solve_ik(geometry, np.zeros((0, 5, 3)))
    assert empty.q.shape == (0, 24) and empty.result.shape == (0,) and empty.residual_mm.shape == (0, 5)
    assert jaxhand.RESULT_NAMES[3] == "invalid_input"


@pytest.mark.parametrize("mode", ["positions", "poses"])
def test_a_target_inside_the_reach_but_past_a_limit_is_unreachable_in_both_modes(geometry, mode):
    """The index fingertip where the finger would be with its MCP bent back 40 degrees past
    its limit: within the finger's reach, so only stationarity tells (the LM core's
    gradient cosine, the same test in both modes). The nearest posture holds the limit."""
    lim = joint_limits()
    mcp = jaxhand.joint_index("index_mcp_flex")
    q = np.zeros((2, 24))
    q[:, mcp] = lim.lower[mcp] - np.radians(40.0)
    fk = fingertip_positions if mode == "positions" else fingertip_poses
    r = solve_ik(geometry, np.asarray(fk(geometry, q)), iterations=30)
    assert np.all(np.asarray(r.result) == jaxhand._ik_solve.UNREACHABLE), np.asarray(r.result)
    np.testing.assert_allclose(np.asarray(r.q)[:, mcp], lim.lower[mcp], atol=1e-9)
    assert np.all(np.asarray(r.residual_mm)[:, 1] > 10.0)
