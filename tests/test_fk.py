import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import jaxhand
from jaxhand import FINGERS, HandGeometry, fingertip_poses, forward_kinematics

import oracle
from oracle import random_geometry_arrays, tip_poses

BATCH = 64  # one compiled shape shared by the property tests


def _random_q(rng, n, scale=np.pi):
    return rng.uniform(-scale, scale, (n, 24))


@pytest.mark.parametrize("side", ["right", "left"])
def test_matches_numpy_oracle_on_random_postures_and_geometries(rng, side):
    q = _random_q(rng, 2000)
    for _ in range(8):
        tl, fl, bs = random_geometry_arrays(rng)
        g = HandGeometry(tl, fl, bs, side)
        got = np.asarray(fingertip_poses(g, q))
        want = tip_poses(tl, fl, bs, q, side)
        np.testing.assert_allclose(got, want, atol=1e-10, rtol=0)


@given(arrays(np.float64, (BATCH, 24), elements=st.floats(-np.pi, np.pi)))
def test_property_oracle_default_geometry(q):
    g = HandGeometry.default()
    np.testing.assert_allclose(
        np.asarray(fingertip_poses(g, q)),
        tip_poses(*(np.asarray(x) for x in (g.thumb_lengths, g.finger_lengths, g.bases)), q),
        atol=1e-10,
    )


@pytest.mark.parametrize("side", ["right", "left"])
def test_zero_posture_tip_is_base_times_summed_lengths(side):
    g = HandGeometry.default(side)
    T = np.asarray(fingertip_poses(g, np.zeros(24)))
    for i, f in enumerate(FINGERS):
        L = float(np.sum(np.asarray(g.lengths(f))))
        want = np.asarray(g.base(f)) @ np.array([L, 0, 0, 1.0])
        np.testing.assert_allclose(T[i, :, 3], want, atol=1e-12)


def test_forward_kinematics_frames_end_at_tips_and_are_rigid(geometry, left_geometry, rng):
    q = _random_q(rng, BATCH)
    for g in (geometry, left_geometry):
        F = np.asarray(forward_kinematics(g, q))
        assert F.shape == (BATCH, 24, 4, 4)
        # every frame of the closed form against the plain DH product
        want = oracle.joint_frames(np.asarray(g.thumb_lengths), np.asarray(g.finger_lengths), np.asarray(g.bases), q,
                                   g.side)
        np.testing.assert_allclose(F, want, atol=1e-12)
        np.testing.assert_allclose(F[:, [3, 8, 13, 18, 23]], np.asarray(fingertip_poses(g, q)), atol=1e-12)
        R = F[..., :3, :3]
        np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_left_hand_is_mirror_image(geometry, left_geometry, rng):
    q = _random_q(rng, BATCH)
    M = np.diag([1.0, 1.0, -1.0, 1.0])
    np.testing.assert_allclose(M @ np.asarray(fingertip_poses(geometry, q)) @ M,
                               np.asarray(fingertip_poses(left_geometry, q)), atol=1e-12)


def test_batched_single_and_vmapped_agree(geometry, rng):
    q = _random_q(rng, 12).reshape(3, 4, 24)
    batched = np.asarray(fingertip_poses(geometry, q))
    assert batched.shape == (3, 4, 5, 4, 4)
    single = np.stack([np.asarray(fingertip_poses(geometry, qi)) for qi in q.reshape(-1, 24)]).reshape(batched.shape)
    vm = np.asarray(jax.vmap(jax.vmap(lambda x: fingertip_poses(geometry, x)))(jnp.asarray(q)))
    np.testing.assert_allclose(batched, single, atol=1e-14)
    np.testing.assert_allclose(batched, vm, atol=1e-14)


def test_vmap_over_geometries(rng):
    geoms = [HandGeometry(*random_geometry_arrays(rng)) for _ in range(3)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *geoms)
    q = _random_q(rng, 3)
    got = jax.vmap(fingertip_poses)(stacked, jnp.asarray(q))
    for i, g in enumerate(geoms):
        np.testing.assert_allclose(np.asarray(got[i]), np.asarray(fingertip_poses(g, q[i])), atol=1e-14)


def test_float32_runs_and_is_accurate(geometry, rng):
    q = _random_q(rng, BATCH)
    t32 = fingertip_poses(geometry.astype(jnp.float32), q.astype(np.float32))
    assert t32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(t32, float), np.asarray(fingertip_poses(geometry, q)), atol=2e-6)


def test_fast_float32_sincos_accuracy():
    from jaxhand._trig import sincos

    x = np.linspace(-30, 30, 200001).astype(np.float32)
    s, c = sincos(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(s, float), np.sin(x.astype(float)), atol=3e-7)
    np.testing.assert_allclose(np.asarray(c, float), np.cos(x.astype(float)), atol=3e-7)


def test_fast_float32_atan2_arccos_wrap():
    from jaxhand._trig import arccos, atan2, wrap_angle

    rng = np.random.default_rng(0)
    y = rng.normal(size=200_000).astype(np.float32)
    x = rng.normal(size=200_000).astype(np.float32)
    # axes, the origin, the diagonal and both sides of the branch cut
    y[:8], x[:8] = [0, 0, 0, 1, -1, 1, -1, 1e-30], [0, 1, -1, 0, 0, 1, -1, -1]
    a = np.asarray(atan2(jnp.asarray(y), jnp.asarray(x)), float)
    b = np.arctan2(y.astype(float), x.astype(float))
    b[0] = 0.0
    np.testing.assert_allclose(np.angle(np.exp(1j * (a - b))), 0.0, atol=4e-7)
    assert np.all(np.abs(a) <= np.pi + 1e-6)
    c = np.linspace(-1, 1, 100_001).astype(np.float32)
    np.testing.assert_allclose(np.asarray(arccos(jnp.asarray(c)), float), np.arccos(c.astype(float)), atol=5e-7)
    w = np.asarray(wrap_angle(jnp.asarray(np.linspace(-20, 20, 10_001))))  # float64 under the test config
    np.testing.assert_allclose(np.angle(np.exp(1j * (w - np.linspace(-20, 20, 10_001)))), 0.0, atol=1e-12)
    assert np.all((w > -np.pi) & (w <= np.pi))
    # exact derivative: d atan2 = (x dy - y dx) / (x^2 + y^2), zero at the origin instead of NaN
    gy, gx = jax.grad(lambda yy, xx: atan2(yy, xx), argnums=(0, 1))(jnp.float32(0.3), jnp.float32(-0.4))
    np.testing.assert_allclose([gy, gx], [-0.4 / 0.25, -0.3 / 0.25], rtol=1e-6)
    assert np.isfinite(jax.grad(lambda v: atan2(v, v))(jnp.float32(0.0)))


# --- gradients: jacfwd, jacrev and central finite differences ------------------------

def _positions_fn(geometry):
    return lambda q: fingertip_poses(geometry, q)[..., :3, 3].reshape(-1)


def _fd_jacobian(f, x, h=1e-6):
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, -1)


@functools.lru_cache
def _jitted_jacobians(side):
    """jacfwd and jacrev of the fingertip positions, jitted: one program each, shared by
    the postures (eagerly, jacrev compiles dozens of small programs: 7 s of its 8)."""
    f = _positions_fn(HandGeometry.default(side))
    return jax.jit(jax.jacfwd(f)), jax.jit(jax.jacrev(f))


@pytest.mark.parametrize("where", ["zero", "random"])
@pytest.mark.parametrize("side", ["right", "left"])
def test_gradient_wrt_q_three_ways(where, side, rng):
    g = HandGeometry.default(side)
    q = np.zeros(24) if where == "zero" else _random_q(rng, 1, 1.5)[0]
    f = _positions_fn(g)
    jac_fwd, jac_rev = _jitted_jacobians(side)
    Jf = np.asarray(jac_fwd(jnp.asarray(q)))
    Jr = np.asarray(jac_rev(jnp.asarray(q)))
    Jd = _fd_jacobian(f, q)
    assert np.all(np.isfinite(Jf))
    np.testing.assert_allclose(Jf, Jr, atol=1e-14)
    np.testing.assert_allclose(Jf, Jd, rtol=1e-6, atol=1e-9)
    Jh = np.asarray(jaxhand.fingertip_jacobian(g, q)).reshape(15, 24)
    np.testing.assert_allclose(Jh, Jf, atol=1e-14)


def test_jacobian_blocks_are_per_finger(geometry, rng):
    J = np.asarray(jaxhand.fingertip_jacobian(geometry, _random_q(rng, 4, 1.0)))
    assert J.shape == (4, 5, 3, 24)
    for i, f in enumerate(FINGERS):
        mask = np.ones(24, bool)
        mask[jaxhand.FINGER_SLICES[f]] = False
        assert np.all(J[:, i][..., mask] == 0)


def test_gradient_wrt_geometry_matches_finite_differences(geometry, rng):
    q = jnp.asarray(_random_q(rng, 8, 1.0))

    def loss(tl, fl, bs):
        g = HandGeometry.tree_unflatten("right", (tl, fl, bs))
        return jnp.sum(jnp.sin(fingertip_poses(g, q)[..., :3, 3] * 20.0))

    tl, fl, bs = (np.asarray(x) for x in (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases))
    grads = jax.grad(loss, argnums=(0, 1, 2))(tl, fl, bs)
    grads_rev = jax.jacfwd(loss, argnums=(0, 1))(tl, fl, bs)
    for k, (x, gx) in enumerate(zip((tl, fl, bs), grads)):
        def f(v, k=k):
            args = [tl, fl, bs]
            args[k] = v
            return np.asarray(loss(*args))[None]
        np.testing.assert_allclose(np.asarray(gx).reshape(-1), _fd_jacobian(f, x, 1e-6)[0], rtol=1e-6, atol=1e-7)
        if k < 2:
            np.testing.assert_allclose(np.asarray(grads_rev[k]), np.asarray(gx), atol=1e-12)


# --- sign conventions -----------------------------------------------------------------

@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("finger", FINGERS[1:])
def test_positive_flexion_curls_towards_palm(side, finger):
    g = HandGeometry.default(side)
    for joint in ("mcp_flex", "pip_flex", "dip_flex"):
        q = np.zeros(24)
        q[jaxhand.joint_index(f"{finger}_{joint}")] = 0.3
        tip = np.asarray(fingertip_poses(g, q))[FINGERS.index(finger), :3, 3]
        flat = np.asarray(fingertip_poses(g, np.zeros(24)))[FINGERS.index(finger), :3, 3]
        assert tip[1] - flat[1] > 1e-3, (joint, tip, flat)  # wrist y is palmar


@pytest.mark.parametrize("side", ["right", "left"])
def test_thumb_flexion_moves_towards_palm_and_flat_hand_is_straight(side):
    g = HandGeometry.default(side)
    flat = np.asarray(fingertip_poses(g, np.zeros(24)))
    for j in ("thumb_tmc_flex", "thumb_mcp_flex", "thumb_ip_flex"):
        q = np.zeros(24)
        q[jaxhand.joint_index(j)] = 0.3
        assert np.asarray(fingertip_poses(g, q))[0, 1, 3] > flat[0, 1, 3] + 1e-3
    # flat hand: every finger's tip lies along its base x axis (straight finger)
    for i, f in enumerate(FINGERS):
        B = np.asarray(g.base(f))
        d = flat[i, :3, 3] - B[:3, 3]
        np.testing.assert_allclose(d / np.linalg.norm(d), B[:3, 0], atol=1e-12)


def test_positive_abduction_is_radial_on_right_hand(geometry):
    q = np.zeros(24)
    q[jaxhand.joint_index("index_mcp_abd")] = 0.2
    assert np.asarray(fingertip_poses(geometry, q))[1, 2, 3] > np.asarray(fingertip_poses(geometry, np.zeros(24)))[1, 2, 3]


# --- bad input ------------------------------------------------------------------------

@pytest.mark.parametrize(
    "q, match",
    [
        (np.zeros(25), r"shape \(\.\.\., 24\)"),
        (np.zeros((3, 23)), r"shape \(\.\.\., 24\)"),
        (np.full(24, np.nan), "NaN"),
        (np.full(24, 45.0), "degrees"),
        (np.array(3.0), "shape"),
    ],
)
def test_bad_angles_raise_clear_errors(geometry, q, match):
    with pytest.raises(ValueError, match=match):
        fingertip_poses(geometry, q)
    with pytest.raises(ValueError, match=match):
        forward_kinematics(geometry, q)


def test_non_numeric_and_wrong_geometry_rejected(geometry):
    with pytest.raises(TypeError):
        fingertip_poses(geometry, ["a"] * 24)
    with pytest.raises(TypeError, match="HandGeometry"):
        fingertip_poses({"thumb": 1}, np.zeros(24))


def test_checks_skip_inside_user_jit_but_shapes_still_checked(geometry):
    f = jax.jit(lambda q: fingertip_poses(geometry, q))
    assert f(jnp.zeros(24)).shape == (5, 4, 4)
    with pytest.raises(ValueError, match="24"):
        f(jnp.zeros(25))


def test_compiles_once_per_shape(geometry, rng):
    from jaxhand._fk import _fingertip_poses_core

    fingertip_poses(geometry, _random_q(rng, 33))
    n = _fingertip_poses_core._cache_size()
    for _ in range(3):
        fingertip_poses(geometry, _random_q(rng, 33))
    assert _fingertip_poses_core._cache_size() == n


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_an_answer_written_into_a_given_buffer_is_the_same_and_takes_its_memory(rng, dtype):
    """``out=``: the answer equals the fresh call's, lies in ``out``'s buffer (donated:
    ``out`` is deleted), and a loop that gives each answer back compiles one program;
    batch shapes of any rank, positions too, and the same outcome under ``jax.jit``."""
    from compile_counter import COMPILES

    g = HandGeometry.from_hand_size(0.2, 0.09, "left").astype(dtype)
    q = jnp.asarray(_random_q(rng, 300, 1.5).astype(dtype))
    for fk, tail in ((jaxhand.fingertip_poses, (5, 4, 4)), (jaxhand.fingertip_positions, (5, 3))):
        ref = np.asarray(fk(g, q))
        out = jnp.zeros((300,) + tail, dtype)
        pointer = out.unsafe_buffer_pointer()
        got = fk(g, q, out=out)
        assert out.is_deleted() and got.unsafe_buffer_pointer() == pointer
        np.testing.assert_array_equal(np.asarray(got), ref)
        with COMPILES as counted:
            for _ in range(3):
                got = fk(g, q, out=got)
        assert counted.count == 0
        np.testing.assert_array_equal(np.asarray(got), ref)
        with pytest.raises(ValueError, match="earlier call"):
            fk(g, q, out=out)  # already given away
        q3 = q[:24].reshape(2, 3, 4, 24)
        np.testing.assert_array_equal(np.asarray(fk(g, q3, out=jnp.zeros((2, 3, 4) + tail, dtype))),
                                      ref[:24].reshape((2, 3, 4) + tail))
        np.testing.assert_array_equal(np.asarray(fk(g, q[0], out=jnp.zeros(tail, dtype))), ref[0])
        jitted = jax.jit(lambda q, o: fk(g, q, out=o))  # the user's program: its own fusion, to rounding
        np.testing.assert_allclose(np.asarray(jitted(q, jnp.zeros((300,) + tail, dtype))), ref, rtol=0,
                                   atol=8 * np.finfo(dtype).eps)
        for bad, error, match in ((jnp.zeros((299,) + tail, dtype), ValueError, "shape"),
                                  (jnp.zeros((300,) + tail, np.float16), ValueError, "dtype"),
                                  (np.zeros((300,) + tail, dtype), TypeError, "NumPy")):
            with pytest.raises(error, match=match):
                fk(g, q, out=bad)
            if error is ValueError:
                with pytest.raises(error, match=match):
                    jitted(q, bad)
