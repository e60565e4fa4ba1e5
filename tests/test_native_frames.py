"""The native float32 joint-frames kernel (``forward_kinematics``, ``skeleton_points``)
against the XLA closed form and the NumPy DH chain: values on both sides, its batching
and derivative rules, and which path runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand
from jaxhand import HandGeometry
from jaxhand._fk import _frames_closed_form, _frames_core, _skeleton_core

from oracle import joint_frames, random_geometry_arrays
from test_native import N_SMALL, N_THREADED, _args, needs_kernel

pytestmark = needs_kernel


@pytest.fixture(scope="module")
def closed_form():
    return jaxhand.jit(_frames_closed_form, static_argnames=("side",))


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("n", [1, N_SMALL, N_THREADED])
def test_every_frame_is_the_closed_forms_and_the_dh_chains(rng, closed_form, side, n):
    g = HandGeometry(*random_geometry_arrays(rng), side).astype(jnp.float32)
    q = rng.uniform(-np.pi, np.pi, (n, 24)).astype(np.float32)
    got = np.asarray(jaxhand.forward_kinematics(g, q))
    assert got.shape == (n, 24, 4, 4) and got.dtype == np.float32
    np.testing.assert_allclose(got, np.asarray(closed_form(*_args(g), jnp.asarray(q), side=side)), atol=1e-6)
    want = joint_frames(*(np.asarray(x, float) for x in _args(g)), q.astype(float), side)
    np.testing.assert_allclose(got, want, atol=2e-6)
    np.testing.assert_array_equal(got[..., 3, :], np.broadcast_to([0, 0, 0, 1], (n, 24, 4)))
    # each finger's last frame is its fingertip pose, the skeleton its frames' origins
    tips = np.asarray(jaxhand.fingertip_poses(g, q))
    np.testing.assert_allclose(got[:, [3, 8, 13, 18, 23]], tips, atol=1e-6)
    skeleton = np.asarray(jaxhand.skeleton_points(g, q))
    np.testing.assert_allclose(skeleton[:, 1:, 2:], got[:, 4:, :3, 3].reshape(n, 4, 5, 3)[:, :, 1:], atol=0)


def test_a_vmap_over_postures_folds_into_the_kernel_one_over_the_geometry_maps_the_closed_form(rng, closed_form):
    g = HandGeometry.default().astype(jnp.float32)
    q = jnp.asarray(rng.uniform(-1.5, 1.5, (3, N_SMALL, 24)).astype(np.float32))
    core = lambda *a: _frames_core(*a, "right")  # noqa: E731
    v = jax.vmap(core, in_axes=(None, None, None, 0))(*_args(g), q)
    np.testing.assert_array_equal(np.asarray(v), np.asarray(core(*_args(g), q)))
    scales = jnp.asarray([0.9, 1.2], jnp.float32)
    got = jax.vmap(lambda s: core(g.thumb_lengths * s, g.finger_lengths * s, g.bases, q[0]))(scales)
    for i, s in enumerate(scales):
        want = closed_form(g.thumb_lengths * s, g.finger_lengths * s, g.bases, q[0], side="right")
        np.testing.assert_allclose(np.asarray(got[i]), np.asarray(want), atol=1e-6)


def test_derivatives_are_the_closed_forms(rng):
    g = HandGeometry.default("left").astype(jnp.float32)
    q = jnp.asarray(rng.uniform(-1.5, 1.5, (N_SMALL, 24)).astype(np.float32))
    primals = (*_args(g), q)
    tangents = tuple(jnp.asarray(rng.normal(size=x.shape).astype(np.float32)) for x in primals)
    native = jaxhand.jit(lambda p, t: jax.jvp(lambda *a: _frames_core(*a, "left"), p, t))(primals, tangents)
    xla = jaxhand.jit(lambda p, t: jax.jvp(lambda *a: _frames_closed_form(*a, "left"), p, t))(primals, tangents)
    for a, b in zip(native, xla):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


def test_float32_runs_the_kernel_and_float64_the_closed_form():
    for dtype, native in ((np.float32, True), (np.float64, False)):
        g = HandGeometry.default().astype(dtype)
        q = jnp.zeros((8, 24), dtype)
        for core in (_frames_core, _skeleton_core):
            assert ("jaxhand_joint_frames_f32" in core.lower(*_args(g), q, "right").as_text()) == native
