"""The native float32 layout-points kernel (``keypoints``, ``marker_positions``) and its
Jacobian (``marker_jacobian``) against the XLA program and float64: values on both sides,
marker sets of several shapes, its batching and derivative rules, and which path runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand
from jaxhand import HandGeometry, MarkerSet
from jaxhand._keypoints import _keypoints_core, _keypoints_from_angles
from jaxhand._markers import (_layout_jacobian, _layout_points, _marker_jacobian_core, _marker_layout,
                              _marker_positions_core, _palm_points)

from oracle import random_geometry_arrays
from test_native import N_SMALL, N_THREADED, _args, needs_kernel

pytestmark = needs_kernel


def _marker_set(rng, segments):
    offsets = rng.normal(0.0, 0.01, (len(segments), 3))
    return MarkerSet([f"m{i}" for i in range(len(segments))], segments, offsets)


SETS = {
    "glove-like": ["palm"] * 3 + [f"{f}_L{i}" for f in ("index", "middle", "ring", "little") for i in (5, 7)]
                  + ["thumb_L2", "thumb_L3"],
    "two on a link, no thumb, no palm": ["index_L6", "index_L6", "index_L4", "little_L7"],
    "a finger's eight": ["middle_L5"] * 3 + ["middle_L6"] * 3 + ["middle_L7"] * 2 + ["palm"],
}


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("n", [1, N_SMALL, N_THREADED])
def test_keypoints_are_the_xla_programs_and_float64s(rng, side, n):
    g = HandGeometry(*random_geometry_arrays(rng), side)
    q = rng.uniform(-np.pi, np.pi, (n, 24))
    got = np.asarray(jaxhand.keypoints(g.astype(np.float32), q.astype(np.float32)))
    assert got.shape == (n, 21, 3) and got.dtype == np.float32
    xla = jaxhand.jit(_keypoints_from_angles, static_argnames=("side",))
    g32 = g.astype(np.float32)
    np.testing.assert_allclose(got, np.asarray(xla(*_args(g32), jnp.asarray(q, jnp.float32), side=side)), atol=1e-7)
    np.testing.assert_allclose(got, np.asarray(jaxhand.keypoints(g, q)), atol=1e-6)


@pytest.mark.parametrize("name", sorted(SETS))
@pytest.mark.parametrize("side", ["right", "left"])
def test_marker_positions_are_the_xla_programs_and_float64s(rng, name, side):
    g = HandGeometry(*random_geometry_arrays(rng), side)
    ms = _marker_set(rng, SETS[name])
    q = rng.uniform(-np.pi, np.pi, (N_SMALL, 24))
    got = np.asarray(jaxhand.marker_positions(g.astype(np.float32), q.astype(np.float32), ms))
    assert got.shape == (N_SMALL, len(ms.names), 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, np.asarray(jaxhand.marker_positions(g, q, ms)), atol=1e-6)


@pytest.mark.parametrize("name", sorted(SETS))
@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("n", [N_SMALL, N_THREADED])
def test_marker_jacobians_are_the_xla_programs_and_float64s(rng, name, side, n):
    """The kernel's columns (the marker solvers' velocities, float32 and float64) against
    the XLA program (which ``test_markers`` checks against ``jax.jacfwd`` and finite
    differences): whole SIMD blocks and a last partial one, threads' ranges, a set
    without palm markers."""
    g = HandGeometry(*random_geometry_arrays(rng), side)
    ms = _marker_set(rng, SETS[name])
    q = rng.uniform(-np.pi, np.pi, (n, 24))
    layout, _palm, slots = _marker_layout(ms.segments, ms.offsets)
    xla = jaxhand.jit(_layout_jacobian, static_argnames=("side", "layout"))
    got = {}
    for dtype, tol in ((np.float32, 2e-7), (np.float64, 1e-14)):
        got[dtype] = np.asarray(jaxhand.marker_jacobian(g.astype(dtype), q.astype(dtype), ms))
        assert got[dtype].shape == (n, len(ms.names), 3, 24) and got[dtype].dtype == dtype
        cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        want = xla(*map(cast, _args(g)), cast(q), side=side, layout=layout, offsets=tuple(map(cast, slots)))
        np.testing.assert_allclose(got[dtype], np.asarray(want), rtol=0, atol=tol)
    np.testing.assert_allclose(got[np.float32], got[np.float64], rtol=0, atol=1e-6)
    assert np.abs(got[np.float64]).max() > 0.05


def test_a_set_beyond_the_kernels_sizes_runs_the_xla_program(rng):
    g = HandGeometry.default().astype(np.float32)
    big = _marker_set(rng, ["palm"] * 20 + ["index_L6"] * 9 + ["ring_L7"] * 5)  # 34 markers, 9 on one link
    q = np.zeros((8, 24), np.float32)
    offsets = jnp.asarray(big.offsets, jnp.float32)
    text = _marker_positions_core.lower(*_args(g), offsets, q, "right", big.segments).as_text()
    assert "jaxhand_layout_points_f32" not in text
    text = _marker_jacobian_core.lower(*_args(g), offsets, q, "right", big.segments).as_text()
    assert "jaxhand_layout_jacobian_f32" not in text
    np.testing.assert_allclose(np.asarray(jaxhand.marker_jacobian(g, q, big)),
                               np.asarray(jaxhand.marker_jacobian(HandGeometry.default(), q.astype(float), big)),
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(jaxhand.marker_positions(g, q, big)),
                               np.asarray(jaxhand.marker_positions(HandGeometry.default(), q.astype(float), big)),
                               atol=1e-6)


def test_float32_runs_the_kernel_and_float64_the_xla_program_but_for_the_jacobian(rng):
    ms = _marker_set(rng, SETS["glove-like"])
    for dtype, native in ((np.float32, True), (np.float64, False)):
        g = HandGeometry.default().astype(dtype)
        q = jnp.zeros((8, 24), dtype)
        assert ("jaxhand_layout_points_f32" in _keypoints_core.lower(*_args(g), q, "right").as_text()) == native
        text = _marker_positions_core.lower(*_args(g), jnp.asarray(ms.offsets, dtype), q, "left", ms.segments).as_text()
        assert ("jaxhand_layout_points_f32" in text) == native
        text = _marker_jacobian_core.lower(*_args(g), jnp.asarray(ms.offsets, dtype), q, "left", ms.segments).as_text()
        assert f"jaxhand_layout_jacobian_{'f32' if native else 'f64'}" in text  # the Jacobian: both dtypes


def test_rules_a_vmap_over_postures_folds_and_derivatives_are_the_xla_programs(rng):
    g = HandGeometry.default("left").astype(np.float32)
    ms = _marker_set(rng, SETS["glove-like"])
    q = jnp.asarray(rng.uniform(-1.5, 1.5, (3, N_SMALL, 24)).astype(np.float32))
    offsets = jnp.asarray(ms.offsets, jnp.float32)
    core = lambda o, x: _marker_positions_core(*_args(g), o, x, "left", ms.segments)  # noqa: E731
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda x: core(offsets, x))(q)), np.asarray(core(offsets, q)))
    # over the offsets (a fit's candidates): the XLA program per candidate
    several = offsets[None] + jnp.asarray(rng.normal(0.0, 0.002, (2,) + offsets.shape).astype(np.float32))
    got = jax.vmap(lambda o: core(o, q[0]))(several)
    layout, palm, slots = _marker_layout(ms.segments, np.asarray(several[1]))
    want = _layout_points(*_args(g), q[0], "left", layout, _palm_points(jnp.asarray(palm), "left"),
                          tuple(jnp.asarray(x) for x in slots))
    np.testing.assert_allclose(np.asarray(got[1]), np.asarray(want), atol=1e-7)
    # forward mode in the angles and the offsets, against the XLA program's
    tq, to = (jnp.asarray(rng.normal(size=x.shape).astype(np.float32)) for x in (q[0], offsets))
    native = jaxhand.jit(lambda o, x, a, b: jax.jvp(core, (o, x), (a, b)))(offsets, q[0], to, tq)

    def xla(o, x):
        layout, palm, slots = _marker_layout(ms.segments, o)
        return _layout_points(*_args(g), x, "left", layout, _palm_points(palm, "left"), slots)

    want = jaxhand.jit(lambda o, x, a, b: jax.jvp(xla, (o, x), (a, b)))(offsets, q[0], to, tq)
    for a, b in zip(native, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_the_jacobians_rules_a_vmap_over_postures_folds_and_derivatives_are_the_xla_programs(rng):
    """marker_jacobian's kernel: a vmap over postures is one kernel call; one over the
    offsets and forward mode (second derivatives of the markers) are the XLA program's."""
    g = HandGeometry.default().astype(np.float32)
    ms = _marker_set(rng, SETS["glove-like"])
    q = jnp.asarray(rng.uniform(-1.5, 1.5, (3, N_SMALL, 24)).astype(np.float32))
    offsets = jnp.asarray(ms.offsets, jnp.float32)
    core = lambda o, x: _marker_jacobian_core(*_args(g), o, x, "right", ms.segments)  # noqa: E731
    text = jax.make_jaxpr(jax.vmap(lambda x: core(offsets, x)))(q).pretty_print()
    assert text.count("jaxhand_layout_jacobian_f32") == 1
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda x: core(offsets, x))(q)), np.asarray(core(offsets, q)))

    def xla(o, x):
        layout, _palm, slots = _marker_layout(ms.segments, o)
        return _layout_jacobian(*_args(g), x, "right", layout, slots)

    several = offsets[None] + jnp.asarray(rng.normal(0.0, 0.002, (2,) + offsets.shape).astype(np.float32))
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda o: core(o, q[0]))(several)[1]),
                               np.asarray(jaxhand.jit(xla)(several[1], q[0])), atol=2e-7)
    tq, to = (jnp.asarray(rng.normal(size=x.shape).astype(np.float32)) for x in (q[0], offsets))
    native = jaxhand.jit(lambda o, x, a, b: jax.jvp(core, (o, x), (a, b)))(offsets, q[0], to, tq)
    want = jaxhand.jit(lambda o, x, a, b: jax.jvp(xla, (o, x), (a, b)))(offsets, q[0], to, tq)
    np.testing.assert_allclose(np.asarray(native[0]), np.asarray(want[0]), atol=2e-7)
    np.testing.assert_allclose(np.asarray(native[1]), np.asarray(want[1]), rtol=1e-5, atol=1e-6)


def test_a_vmap_over_single_postures_folds_into_every_closed_form_kernel(rng):
    """A user's ``vmap`` of a one-posture function: each element's ``q`` is ``(24,)``, and
    the kernels' batching rule keeps the mapped axis in front of it (folding it into a
    first axis the rows do not have failed to reshape)."""
    g = HandGeometry.default().astype(np.float32)
    ms = _marker_set(rng, SETS["glove-like"])
    qs = rng.uniform(-1.0, 1.0, (6, 24)).astype(np.float32)
    for f in (lambda q: jaxhand.fingertip_poses(g, q), lambda q: jaxhand.forward_kinematics(g, q),
              lambda q: jaxhand.skeleton_points(g, q), lambda q: jaxhand.keypoints(g, q),
              lambda q: jaxhand.marker_positions(g, q, ms), lambda q: jaxhand.marker_jacobian(g, q, ms),
              lambda q: jaxhand.fingertip_error(g, q, q + 0.1).mm,
              lambda q: jaxhand.reconstruct(g, "circular-9", q).error.mm):
        np.testing.assert_array_equal(np.asarray(jax.vmap(f)(qs)), np.asarray(f(qs)))
