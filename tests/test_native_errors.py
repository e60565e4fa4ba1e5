"""The native float32 fingertip-error kernel (``fingertip_error`` and ``reconstruct``)
against the XLA chain and the NumPy oracle: values, missing and infinite angles, its
batching and derivative rules, and which path runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand
from jaxhand import HandGeometry
from jaxhand._error import _NATIVE_DISTANCES, _distances_of_rows, _error_step
from jaxhand._reduced import _map_structure, _reconstruct_step

from oracle import random_geometry_arrays, tip_poses
from test_native import N_SMALL, N_THREADED, _args, needs_kernel

pytestmark = needs_kernel


def _oracle_mm(g, a, b):
    """Each finger's fingertip distance (mm), float64 NumPy DH chain."""
    arrs = [np.asarray(x, float) for x in _args(g)]
    pa, pb = (tip_poses(*arrs, np.asarray(x, float), g.side)[..., :3, 3] for x in (a, b))
    return np.linalg.norm(pa - pb, axis=-1) * 1000.0


@pytest.fixture(scope="module")
def xla_distances():
    return jaxhand.jit(_distances_of_rows, static_argnames=("side",))


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("n", [1, N_SMALL, N_THREADED])
def test_the_kernel_gives_the_chains_distances(rng, xla_distances, side, n):
    g = HandGeometry(*random_geometry_arrays(rng), side).astype(jnp.float32)
    a = rng.uniform(-np.pi, np.pi, (n, 24)).astype(np.float32)
    b = (a + rng.normal(0.0, 0.2, a.shape)).astype(np.float32)
    got = np.asarray(jaxhand.fingertip_error(g, a, b).mm)
    assert got.shape == (n, 5) and got.dtype == np.float32
    np.testing.assert_allclose(got, np.asarray(xla_distances(*_args(g), jnp.asarray(a), jnp.asarray(b), side=side)),
                               atol=2e-4)  # mm: a few roundings of 0.2 m positions
    np.testing.assert_allclose(got, _oracle_mm(g, a, b), atol=3e-4)


def test_missing_and_infinite_angles_give_their_finger_nan(rng, xla_distances):
    """A NaN or infinite angle makes the distance of the finger it belongs to NaN, and no
    other, in either posture (the XLA chain's sine of it is NaN too); every lane of a
    SIMD block and the partial block's are its own."""
    g = HandGeometry.default().astype(jnp.float32)
    a = rng.uniform(-1.0, 1.0, (N_SMALL, 24)).astype(np.float32)
    b = (a + 0.05).astype(np.float32)
    a[0, 0] = np.nan          # thumb
    a[5, 6] = np.inf          # index
    b[9, 12] = -np.inf        # middle
    b[17, 23] = np.nan        # little
    a[36, 14], b[36, 19] = np.inf, np.nan  # ring and little, in the partial block
    b[20] = np.nan            # every finger
    got = np.asarray(_NATIVE_DISTANCES["right"][0](*_args(g), jnp.asarray(a), jnp.asarray(b)))
    want = np.asarray(xla_distances(*_args(g), jnp.asarray(a), jnp.asarray(b), side="right"))
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    expected = np.zeros((N_SMALL, 5), bool)
    expected[0, 0] = expected[5, 1] = expected[9, 2] = expected[17, 4] = True
    expected[36, 3] = expected[36, 4] = True
    expected[20] = True
    np.testing.assert_array_equal(np.isnan(got), expected)
    np.testing.assert_allclose(got[~expected], want[~expected], atol=2e-4)


def test_eager_and_jit_give_the_kernels_distances_and_a_vmap_folds_into_the_kernel(rng):
    g = HandGeometry.default().astype(jnp.float32)
    a = rng.uniform(-1.0, 1.0, (3, N_SMALL, 24)).astype(np.float32)
    b = (a + rng.normal(0.0, 0.1, a.shape)).astype(np.float32)
    eager = jaxhand.fingertip_error(g, a, b)
    traced = jax.jit(lambda x, y: jaxhand.fingertip_error(g, x, y))(a, b)
    for x, y in ((eager.mm, traced.mm), (eager.mean_mm, traced.mean_mm)):  # the kernel's own numbers
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for x, y in ((eager.percent, traced.percent), (eager.mean_percent, traced.mean_percent)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-7)  # a user's program folds its own way
    step = lambda x, y: _NATIVE_DISTANCES["right"][0](*_args(g), x, y)  # noqa: E731
    v = jax.vmap(step)(jnp.asarray(a), jnp.asarray(b))
    np.testing.assert_array_equal(np.asarray(v), np.asarray(eager.mm))
    # a vmap over the geometry maps the XLA chain
    scales = jnp.asarray([0.9, 1.1], jnp.float32)
    got = jax.vmap(lambda s: _NATIVE_DISTANCES["right"][0](g.thumb_lengths * s, g.finger_lengths * s, g.bases,
                                                         jnp.asarray(a[0]), jnp.asarray(b[0])))(scales)
    for i, s in enumerate(np.asarray(scales)):
        scaled = HandGeometry(np.asarray(g.thumb_lengths) * s, np.asarray(g.finger_lengths) * s, g.bases)
        np.testing.assert_allclose(np.asarray(got[i]), _oracle_mm(scaled, a[0], b[0]), atol=3e-4)


def test_derivatives_are_the_chains(rng):
    g = HandGeometry.default().astype(jnp.float32)
    a = jnp.asarray(rng.uniform(-1.0, 1.0, (N_SMALL, 24)).astype(np.float32))
    b = a + 0.1
    primals = (*_args(g), a, b)
    tangents = tuple(jnp.asarray(rng.normal(size=x.shape).astype(np.float32)) for x in primals)
    native = jaxhand.jit(lambda p, t: jax.jvp(_NATIVE_DISTANCES["right"][0], p, t))(primals, tangents)
    xla = jaxhand.jit(lambda p, t: jax.jvp(lambda *x: _distances_of_rows(*x, "right"), p, t))(primals, tangents)
    for gn, gx in zip(native, xla):
        np.testing.assert_allclose(np.asarray(gn), np.asarray(gx), rtol=1e-5, atol=1e-3)
    # and the public function's gradient against central differences in float64
    g64 = HandGeometry.default()
    a64, b64 = np.asarray(a[:2], float), np.asarray(b[:2], float)
    grad = jaxhand.jit(jax.grad(lambda y: jnp.sum(jaxhand.fingertip_error(g, a64.astype(np.float32), y).mm)))(
        jnp.asarray(b64, jnp.float32))
    h = 1e-6
    fd = np.zeros_like(b64)
    for i in range(2):
        for j in range(24):
            up, down = b64.copy(), b64.copy()
            up[i, j] += h
            down[i, j] -= h
            fd[i, j] = (_oracle_mm(g64, a64, up).sum() - _oracle_mm(g64, a64, down).sum()) / (2 * h)
    np.testing.assert_allclose(np.asarray(grad, float), fd, rtol=1e-3, atol=2e-2)


@pytest.mark.parametrize("description", ["circular-9", "prismatic-6"])
def test_float32_reconstruction_runs_the_kernel_and_float64_the_chain(rng, description):
    d = jaxhand.reduced_description(description)
    lim = jaxhand.joint_limits("active")
    for dtype, native in ((np.float32, True), (np.float64, False)):
        g = HandGeometry.default().astype(dtype)
        q = jnp.zeros((8, 24), dtype)
        args = (*_args(g), d, jnp.asarray(lim.lower, dtype), jnp.asarray(lim.upper, dtype), q, "right", "select")
        for structure in (_map_structure(d), None):
            text = _reconstruct_step.lower(*args, structure).as_text()
            assert ("jaxhand_tip_errors_f32" in text) == native
        assert ("jaxhand_tip_errors_f32" in _error_step.lower(*_args(g), q, q, "right").as_text()) == native
    g = HandGeometry.default().astype(jnp.float32)
    q = rng.uniform(lim.lower, lim.upper, (N_THREADED, 24)).astype(np.float32)
    q[3] = np.nan
    q[4, d.indices[0]] = np.nan
    r = jaxhand.reconstruct(g, d, q)
    mm = np.asarray(r.error.mm)
    assert np.isnan(mm[3:5]).all() and np.isfinite(np.delete(mm, [3, 4], 0)).all()
    good = np.isfinite(q).all(1)
    np.testing.assert_allclose(mm[good], _oracle_mm(g, q[good], np.asarray(r.q)[good]), atol=3e-4)
    np.testing.assert_allclose(np.asarray(r.error.percent), mm / (np.asarray(
        [float(np.sum(g.thumb_lengths))] + [float(np.sum(g.finger_lengths[k])) for k in range(4)]) * 10.0),
        rtol=1e-6)
