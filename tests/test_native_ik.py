"""The native closed-form IK (``analytic_ik`` on CPU, float32, and float64 from the same
source) against the XLA closed form it transcribes and against float64: values, the
redundancy rule, missing fingers, batching, derivatives, and ``RealTimeHand``'s plain C
call."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxhand
from jaxhand import HandGeometry, analytic_ik, fingertip_poses, joint_limits
from jaxhand._fk import side_sign
from jaxhand._ik_analytic import _analytic_core, _closed_form

from oracle import random_geometry_arrays
from test_native import N_SMALL, N_THREADED, needs_kernel

pytestmark = needs_kernel


def _wrapped(a, b):
    """|a - b| modulo 2 pi (an angle at +-pi may come out on either side)."""
    return np.abs((np.asarray(a, float) - np.asarray(b, float) + np.pi) % (2 * np.pi) - np.pi)


def _postures(rng, n, dtype=np.float64):
    lim = joint_limits("active")
    return rng.uniform(np.asarray(lim.lower), np.asarray(lim.upper), (n, 24)).astype(dtype)


def _geometry(rng, side):
    return HandGeometry(*random_geometry_arrays(rng), side)


_CLOSED_FORM = jaxhand.jit(_closed_form)  # any geometry and side
ORACLE_ROWS = N_THREADED  # the oracle's one batch size: each program takes 6-8 s to compile


def _xla32(g, poses, prior):
    """The XLA closed form in float32 of ``poses (n, 5, 4, 4)`` and ``prior (n, 4)``, n up to
    ``ORACLE_ROWS``, run at that size (rows repeated; elementwise, so each row's answer is
    its own): one program for the module's tests instead of one per batch size."""
    n = len(poses)
    assert 0 < n <= ORACLE_ROWS
    rows = np.arange(ORACLE_ROWS) % n
    poses, prior = (jnp.asarray(np.asarray(x)[rows], jnp.float32) for x in (poses, prior))
    q, valid = _CLOSED_FORM(*(jnp.asarray(x, jnp.float32) for x in (g.thumb_lengths, g.finger_lengths, g.bases)),
                            poses, prior, side_sign(g.side, np.float32))
    return q[:n], valid[:n]


def test_float32_analytic_ik_runs_the_kernel_and_float64_the_closed_form_but_in_solve_iks_seed(geometry):
    g32 = geometry.astype(jnp.float32)
    args = lambda g, dt: (g.thumb_lengths, g.finger_lengths, g.bases, jnp.zeros((8, 5, 4, 4), dt),  # noqa: E731
                          jnp.zeros((8, 4), dt), side_sign("right", dt))

    def text(g, dt, **kw):
        return jax.jit(functools.partial(_analytic_core, **kw)).lower(*args(g, dt)).as_text()
    assert "jaxhand_analytic_ik_f32" in text(g32, jnp.float32)
    assert "jaxhand_analytic_ik" not in text(geometry, jnp.float64)
    assert "jaxhand_analytic_ik_f64" in text(geometry, jnp.float64, float64_kernel=True)
    seed = jax.jit(lambda t: jaxhand.solve_ik(geometry, t).q).lower(jnp.zeros((8, 5, 4, 4))).as_text()
    assert "jaxhand_analytic_ik_f64" in seed and "jaxhand_lm_f64" in seed


@pytest.mark.parametrize("side", ["right", "left"])
def test_float64_kernel_is_the_closed_form_to_rounding(rng, side):
    """float64 (``solve_ik``'s poses seed): the float32 source on double lanes, with the C
    library's arctangent (XLA's float64 one to a unit in the last place): the closed form's
    angles to 1e-12, except where an arccos sits at +-1 (a redundant finger's CMC range
    closing, a straight PIP), whose unit in the last place is 1.5e-8 rad of angle; the same
    validity and missing fingers, here with redundant fingers (MCP abduction 0) and the
    blend beside them."""
    g = _geometry(rng, side)
    q = _postures(rng, ORACLE_ROWS)
    q[:40, [5, 10, 15, 20]] = 0.0
    q[40:80, [5, 10, 15, 20]] = rng.normal(0, 1e-7, (40, 4))
    tips = np.array(fingertip_poses(g, q))
    tips[90, 2, 0, 3] = np.nan
    prior = rng.uniform(-0.2, 0.2, (ORACLE_ROWS, 4))
    args = (g.thumb_lengths, g.finger_lengths, g.bases, tips, prior, side_sign(side, np.float64))
    q_n, v_n = (np.asarray(x) for x in jaxhand.jit(functools.partial(_analytic_core, float64_kernel=True))(*args))
    q_x, v_x = (np.asarray(x) for x in _CLOSED_FORM(*args))
    assert q_n.dtype == np.float64
    assert np.array_equal(np.isnan(q_n), np.isnan(q_x)) and np.isnan(q_n[90, 9:14]).all()
    np.testing.assert_array_equal(v_n, v_x)
    err = np.nan_to_num(_wrapped(q_n, q_x)).max(1)
    assert np.mean(err[80:] <= 1e-12) > 0.99 and err.max() < 1e-7, (np.mean(err[80:] <= 1e-12), err.max())


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("n", [N_SMALL, N_THREADED])
def test_kernel_matches_the_closed_form_and_is_as_accurate(rng, side, n):
    g = _geometry(rng, side)
    q = _postures(rng, n)
    q[: n // 4, [5, 10, 15, 20]] = 0.0  # MCP abduction 0: the redundant case and its CMC rule
    poses = np.asarray(fingertip_poses(g, q))
    prior = rng.uniform(-0.2, 0.2, (n, 4))
    got = analytic_ik(g.astype(jnp.float32), poses.astype(np.float32), prior.astype(np.float32))
    assert got.q.dtype == jnp.float32 and got.valid.shape == (n, 5)
    want = _xla32(g, poses, prior)
    exact = analytic_ik(g, poses, prior)  # float64
    assert np.all(np.asarray(exact.valid))
    # the same operations in another compiler: float32 rounding, amplified where a joint
    # is near straight (arccos), and as far from float64 as the closed form is
    d = _wrapped(got.q, want[0])
    assert d.max() < 5e-3 and np.quantile(d, 0.99) < 1e-4
    err_kernel, err_xla = _wrapped(got.q, exact.q), _wrapped(want[0], exact.q)
    assert np.quantile(err_kernel, 0.999) <= 2 * np.quantile(err_xla, 0.999) + 1e-5
    assert np.mean(np.asarray(got.valid) == np.asarray(want[1])) >= 0.999
    assert np.mean(np.asarray(got.valid)) >= 0.999
    # the answers reproduce the poses (the kernel's own check, in float64 here)
    back = np.asarray(fingertip_poses(g, np.asarray(got.q, float)))
    ok = np.asarray(got.valid)
    assert np.abs(back - poses)[ok][..., :3, 3].max() < 2e-3 * 0.1


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 40))
def test_property_kernel_matches_the_closed_form_for_any_batch_and_geometry(seed, n):
    rng = np.random.default_rng(seed)
    g = _geometry(rng, "left" if seed % 2 else "right")
    poses = np.asarray(fingertip_poses(g, _postures(rng, 40))).astype(np.float32)
    got = analytic_ik(g.astype(jnp.float32), poses[:n])  # blocks of 8 or 16 hands and a partial one
    want = _xla32(g, poses, np.zeros((40, 4)))
    assert _wrapped(got.q, want[0][:n]).max() < 5e-3
    assert np.mean(np.asarray(got.valid) == np.asarray(want[1][:n])) >= 0.95


def test_a_non_finite_finger_pose_gives_that_finger_nan_angles_in_both_paths(rng, geometry):
    poses = np.array(fingertip_poses(geometry, _postures(rng, 4)))
    poses[0, 2] = np.nan  # the whole middle finger missing
    poses[1, 3, 0, 3] = np.nan  # one coordinate of the ring finger
    poses[2, 0, 0, 1] = np.inf  # an entry the closed form does not read
    poses[3, 4, 2, 2] = -np.inf
    bad = {(0, 2), (1, 3), (2, 0), (3, 4)}
    joints = {f: np.arange(4) if f == 0 else 4 + 5 * (f - 1) + np.arange(5) for f in range(5)}
    for r in (analytic_ik(geometry, poses), analytic_ik(geometry.astype(jnp.float32), poses.astype(np.float32))):
        q, valid = np.asarray(r.q), np.asarray(r.valid)
        for i in range(4):
            for f in range(5):
                assert np.all(np.isnan(q[i, joints[f]])) == ((i, f) in bad)
                assert np.all(np.isfinite(q[i, joints[f]])) == ((i, f) not in bad)
                assert valid[i, f] == ((i, f) not in bad)
        assert np.all(np.asarray(r.result) != 0)


def test_kernel_under_jit_and_vmap_over_poses_and_over_geometries(rng):
    g = HandGeometry.default().astype(jnp.float32)
    poses = jnp.asarray(fingertip_poses(g, _postures(rng, 3 * 7, np.float32)).reshape(3, 7, 5, 4, 4))
    eager = analytic_ik(g, poses)
    jitted = jax.jit(lambda p: analytic_ik(g, p))(poses)
    np.testing.assert_array_equal(np.asarray(jitted.q), np.asarray(eager.q))
    # over the poses (folded into one kernel call), with the prior shared or batched
    prior = jnp.asarray(rng.uniform(-0.1, 0.1, (3, 7, 4)).astype(np.float32))
    v = jax.vmap(lambda p, c: analytic_ik(g, p, c).q)(poses, prior)
    np.testing.assert_array_equal(np.asarray(v), np.asarray(analytic_ik(g, poses, prior).q))
    v1 = jax.vmap(lambda p: analytic_ik(g, p, prior[0, 0]).q)(poses)
    np.testing.assert_array_equal(np.asarray(v1), np.asarray(analytic_ik(g, poses, prior[0, 0]).q))
    # over the geometry: the closed form per geometry
    scales = jnp.asarray([0.95, 1.0, 1.05], jnp.float32)

    tl, fl, bs = g.thumb_lengths, g.finger_lengths, g.bases
    core = lambda s, p: _analytic_core(tl * s, fl * s, bs, p, jnp.zeros(p.shape[:-3] + (4,), p.dtype),  # noqa: E731
                                       side_sign("right", np.float32))[0]
    got = jax.vmap(core)(scales, poses)
    for i, s in enumerate(scales):
        want = _xla32(HandGeometry(np.asarray(tl * s, float), np.asarray(fl * s, float), np.asarray(bs, float)),
                      poses[i], np.zeros((7, 4)))[0]
        assert _wrapped(got[i], want).max() < 5e-3


def test_kernel_derivatives_are_finite_differences_of_the_float64_closed_form(rng):
    # the kernel's derivative rule is the closed form's (float32); the oracle: central
    # differences of float64 analytic_ik along random directions of the poses and prior
    g = HandGeometry.default()
    q = _postures(rng, N_SMALL)
    # away from a straight two-link joint (thumb MCP, PIPs), where the derivative of the
    # law of cosines grows without bound and float32's is rounding
    q[:, [2, 7, 12, 17, 22]] = np.maximum(q[:, [2, 7, 12, 17, 22]], 0.3)
    poses = np.asarray(fingertip_poses(g, q))
    prior = rng.uniform(-0.1, 0.1, (N_SMALL, 4))
    dp, dc = rng.normal(size=poses.shape) * 1e-2, rng.normal(size=prior.shape)
    dp[..., 3, :] = 0.0
    w = rng.normal(size=(N_SMALL, 24))
    g32 = g.astype(jnp.float32)
    grad = jaxhand.jit(jax.grad(lambda p, c: jnp.sum(analytic_ik(g32, p, c).q * w.astype(np.float32)), argnums=(0, 1)))
    gp, gc = grad(jnp.asarray(poses, jnp.float32), jnp.asarray(prior, jnp.float32))
    assert np.all(np.isfinite(np.asarray(gp))) and np.all(np.isfinite(np.asarray(gc)))
    along = np.sum(np.asarray(gp, float) * dp) + np.sum(np.asarray(gc, float) * dc)
    h = 1e-6
    f = lambda t: np.sum(np.asarray(analytic_ik(g, poses + t * dp, prior + t * dc).q) * w)  # noqa: E731
    assert along == pytest.approx((f(h) - f(-h)) / (2 * h), rel=1e-3)


def test_realtime_hand_analytic_ik_is_the_kernel_one_hand_and_a_batch(rng):
    g = HandGeometry.default("left")
    rt = jaxhand.RealTimeHand(g)
    assert rt.path == "native" and rt._analytic_kernel is not None
    poses = np.asarray(rt.fingertip_poses(_postures(rng, 9, np.float32)))
    poses[3, 1] = np.nan
    public = analytic_ik(g.astype(jnp.float32), poses)
    one = rt.analytic_ik(poses[0])
    assert one.q.shape == (24,) and one.valid.shape == (5,) and isinstance(one.q, np.ndarray)
    np.testing.assert_array_equal(one.q, np.asarray(public.q[0]))
    many = rt.analytic_ik(poses)
    np.testing.assert_array_equal(many.q, np.asarray(public.q))
    np.testing.assert_array_equal(many.valid, np.asarray(public.valid))
    assert not many.valid[3, 1] and np.isnan(many.q[3, 4:9]).all()
    # the buffers are not shared with the caller's results
    again = rt.analytic_ik(poses[1])
    assert not np.array_equal(one.q, again.q)
    np.testing.assert_array_equal(one.q, np.asarray(public.q[0]))


def test_realtime_hand_without_the_kernel_runs_the_closed_form(rng):
    g = HandGeometry.default()
    rt = jaxhand.RealTimeHand(g, native=False)
    assert rt.path == "xla" and rt._analytic_kernel is None
    poses = np.asarray(fingertip_poses(g, _postures(rng, 5))).astype(np.float32)
    got = rt.analytic_ik(poses)
    want = _xla32(g, poses, np.zeros((5, 4)))
    assert _wrapped(got.q, want[0]).max() < 1e-4  # the same program but for constant folding
    np.testing.assert_array_equal(got.valid, np.asarray(want[1]))
    hlo = jax.jit(rt._closed_form_ik).lower(jnp.zeros((5, 5, 4, 4), jnp.float32)).as_text()
    assert "jaxhand_analytic_ik_f32" not in hlo
