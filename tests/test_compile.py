"""``jaxhand.jit``: compiler options on the programs jaxhand runs at top level, plain
``jax.jit`` inside a user's trace (JAX refuses options on a nested jit), same values;
and a stream of batch sizes compiles one program per bucket."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import jaxhand
from compile_counter import COMPILES
from jaxhand._compile import COMPILER_OPTIONS, _Jitted


def test_jit_uses_its_options_at_top_level_and_nests_inside_user_traces():
    f = jaxhand.jit(lambda x, k: jnp.sin(x) * k, static_argnames=("k",))
    x = jnp.linspace(0.0, 1.0, 5)
    top = f(x, k=2)
    assert np.array_equal(jax.jit(lambda x: f(x, k=2))(x), top)
    assert np.array_equal(jax.vmap(lambda x: f(x, k=2))(x), top)
    np.testing.assert_allclose(jax.grad(lambda x: f(x, k=2).sum())(x), 2 * np.cos(x), rtol=1e-12)
    if COMPILER_OPTIONS:  # the top-level call compiled the program with the options
        assert isinstance(f, _Jitted) and f._fast._cache_size() == 1 and f._plain._cache_size() == 0


@given(st.one_of(st.integers(1, 10 ** 6), st.integers(8193, 3 * 8192)))
def test_large_batches_pad_their_last_chunk_to_a_bucket_or_a_whole_chunk(n):
    """The eager solvers' padded batch: a bucket up to a chunk; above it whole chunks and
    a last one padded to a whole chunk, or to its own bucket (at least 1/8 chunk) where
    that would pad the batch by more than a quarter. So at most one chunk-sized program
    and one smaller bucket per batch, and bounded padding."""
    from jaxhand._bucket import CHUNK_ROWS, padded_size, tail_size

    m = padded_size(n)
    if n <= CHUNK_ROWS:
        assert m == jaxhand.bucket_size(n)
        return
    last = m - n // CHUNK_ROWS * CHUNK_ROWS
    assert last == tail_size(n) and (last == 0) == (n % CHUNK_ROWS == 0)
    if last:
        assert last in {jaxhand.bucket_size(k) for k in range(CHUNK_ROWS // 8, CHUNK_ROWS + 1, CHUNK_ROWS // 8)}
        own = max(jaxhand.bucket_size(n % CHUNK_ROWS), CHUNK_ROWS // 8)
        assert last == (CHUNK_ROWS if CHUNK_ROWS - n % CHUNK_ROWS <= n / 4 else own) >= n % CHUNK_ROWS
    assert padded_size(10_000) == 8192 + 2048 and padded_size(100_000) == 13 * 8192


def test_library_solvers_run_inside_a_user_jit():
    g = jaxhand.HandGeometry.default()
    q = jnp.asarray(jaxhand.resting_prior(jaxhand.joint_limits("active")))[None]
    tips = jaxhand.fingertip_positions(g, q)
    inside = jax.jit(lambda qq: jaxhand.fingertip_positions(g, jaxhand.analytic_ik(g, jaxhand.fingertip_poses(g, qq)).q))(q)
    np.testing.assert_allclose(inside, tips, atol=1e-9)


@pytest.mark.slow
def test_a_stream_of_200_batch_sizes_compiles_one_program_per_bucket():
    """A stream (a glove, a chunked file, a tracker) sends every batch size: the closed
    forms pad an eager batch to its bucket up to 8,192 (above it, where padding and
    copying out cost more than the computation, a batch runs at its own shape), so 200
    sizes drawn log-uniformly from 1 to 8,192 (every bucket hit) compile one program per
    bucket and entry point, not one per size (each costs 0.15-0.3 s; and eager slices,
    reshapes or ``jnp.asarray`` of new shapes would each compile one too). Outputs keep
    the caller's batch shape."""
    rng = np.random.default_rng(16)
    g = jaxhand.HandGeometry.from_hand_size(0.19, 0.087)
    lim = jaxhand.joint_limits()
    g32 = g.astype(np.float32)
    desc = jaxhand.reduced_description("circular-9")
    markers = jaxhand.MarkerSet(["a", "b"], ["palm", "index_L6"], np.array([[0.03, 0.0, -0.01], [0.0, -0.008, 0.0]]))
    sizes = np.unique(np.exp(rng.uniform(0.0, np.log(8192), 200)).astype(int))
    entries = {  # name: (function of q, programs per bucket, the output's shape after the batch)
        "fingertip_poses": (lambda q: jaxhand.fingertip_poses(g, q), 1, (5, 4, 4)),
        "fingertip_positions": (lambda q: jaxhand.fingertip_positions(g, q), 1, (5, 3)),
        "keypoints": (lambda q: jaxhand.keypoints(g, q), 1, (21, 3)),
        "marker_positions": (lambda q: jaxhand.marker_positions(g, q, markers), 1, (2, 3)),
        "marker_jacobian": (lambda q: jaxhand.marker_jacobian(g32, q.astype(np.float32), markers), 1, (2, 3, 24)),
        "reconstruct": (lambda q: jaxhand.reconstruct(g, desc, q).q, 2, (24,)),
        # float32 (the native kernel: each of float64's chains takes a second to compile)
        "expand": (lambda q: desc.expand(q[:, :9]), 1, (24,)),
        "project": (lambda q: desc.project(q), 1, (9,)),
        "project, select": (lambda q: desc.project(q, "select"), 1, (9,)),
        "fingertip_error": (lambda q: jaxhand.fingertip_error(g32, *(x.astype(np.float32) for x in (q, q[::-1]))).mm,
                            2, (5,)),
    }
    for name, (fun, per_bucket, tail) in entries.items():
        fun(rng.uniform(lim.lower, lim.upper, (3, 24)))  # the one-off programs of a first call
        with COMPILES as counted:
            for n in sizes:
                out = fun(rng.uniform(lim.lower, lim.upper, (n, 24)))
                assert out.shape == (n,) + tail, name
        buckets = {jaxhand.bucket_size(n) for n in sizes} - {jaxhand.bucket_size(3)}
        assert counted.count <= per_bucket * len(buckets), f"{name}: {counted.count} compilations for {len(sizes)} sizes"
    # the solvers' closed-form relative, on a stream of small sizes (each program takes
    # seconds to compile): analytic IK, and the batch shape kept
    sizes = rng.integers(1, 17, 20)
    poses = [np.asarray(jaxhand.fingertip_poses(g, rng.uniform(lim.lower, lim.upper, (n, 24)))) for n in sizes]
    with COMPILES as counted:
        for p in poses:
            assert jaxhand.analytic_ik(g, p).q.shape == (len(p), 24)
    assert counted.count <= 2 * len({jaxhand.bucket_size(n) for n in sizes})
    # and solve_ik (float32: the native kernel's program, quick to compile), whose targets
    # had been made JAX arrays eagerly, a small program per shape
    tips = [np.asarray(p[..., :3, 3], np.float32) for p in poses]
    with COMPILES as counted:
        for t in tips:
            assert jaxhand.solve_ik(g32, t).q.shape == (len(t), 24)
    assert counted.count <= len({jaxhand.bucket_size(n) for n in sizes})
    q = rng.uniform(lim.lower, lim.upper, (2, 3, 24))
    np.testing.assert_allclose(jaxhand.fingertip_positions(g, q), jaxhand.fingertip_poses(g, q)[..., :3, 3], atol=1e-15)
