"""``jaxhand.least_squares``: the LM core on dense problems, against scipy's
``least_squares`` (MINPACK's trust-region LM, an independent implementation), on both of
the core's factorisations of the shared step (unrolled up to ``UNROLLED_MAX`` parameters,
a batched Cholesky above)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares as scipy_least_squares

import jaxhand
from jaxhand._least_squares import _dense_from_blocks
from jaxhand._lm import UNROLLED_MAX

T = np.linspace(0.0, 4.0, 200)


def damped_waves(x, t):
    """Residuals of a sum of ``len(x) // 3`` damped cosines ``a exp(-l t) cos(w t)``
    against data ``t = (times, values)``; any array module."""
    times, values = t
    xp = jnp if isinstance(x, jax.Array) or isinstance(times, jax.Array) else np
    a, lam, w = x[0::3], x[1::3], x[2::3]
    model = xp.sum(a[:, None] * xp.exp(-lam[:, None] * times[None]) * xp.cos(w[:, None] * times[None]), 0)
    return model - values


def problem(k, seed):
    rng = np.random.default_rng(seed)
    truth = np.stack([rng.uniform(0.5, 2.0, k), rng.uniform(0.1, 1.0, k), np.arange(1, k + 1) * 1.7], 1).ravel()
    values = damped_waves(truth, (T, np.zeros_like(T))) + rng.normal(0.0, 0.01, T.shape)
    start = truth * (1.0 + rng.uniform(-0.05, 0.05, truth.shape))
    return truth, (T, values), start


@jax.jit
def fit(x0, data):
    return jaxhand.least_squares(damped_waves, x0, data, ftol=0.0, gtol=1e-12, jacobian=True)


@pytest.mark.parametrize("k", [1, 2, 4])  # 3, 6 (unrolled) and 12 (dense) parameters
def test_the_answer_is_scipys_on_both_factorisations(k):
    truth, data, start = problem(k, seed=k)
    assert (3 * k > UNROLLED_MAX) == (k == 4)
    sol = fit(jnp.asarray(start), jax.tree_util.tree_map(jnp.asarray, data))
    ref = scipy_least_squares(damped_waves, start, args=(data,), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert int(sol.result) == 0 and ref.success
    # scipy stops on its step size (xtol) about 1e-9 relative short of the optimum on the
    # 12-parameter problem (its gradient cosine there 2e-9, ours 1e-11): as close as that,
    # and never a higher cost
    np.testing.assert_allclose(np.asarray(sol.value), ref.x, rtol=1e-7, atol=1e-10)
    assert float(sol.cost) <= ref.cost * (1.0 + 1e-13)
    np.testing.assert_allclose(float(sol.cost), ref.cost, rtol=1e-12)
    assert np.all(np.abs(np.asarray(sol.value) - truth) < 0.1 * np.abs(truth))  # near the truth, not elsewhere


@pytest.mark.parametrize("k", [1, 2, 4])
def test_at_the_costs_rounding_the_fit_goes_on_to_stationarity(k):
    """Near the answer a step's predicted decrease is below the cost's rounding, and the
    cost of the trial is as often a unit above as below: such trials are kept when their
    gradient cosine is smaller (``FLAT_PREDICTED_EPS``). Ranked by their costs, these fits
    stopped 4e-12 to 4e-10 from stationarity (a converged code only by the result's 1e3
    leeway), after steps that raised the damping on rounding."""
    _truth, data, start = problem(k, seed=k)
    sol = fit(jnp.asarray(start), jax.tree_util.tree_map(jnp.asarray, data))
    assert int(sol.result) == 0
    assert float(sol.gradient_cosine) <= 1e-12  # fit()'s gtol


def test_residuals_and_jacobian_at_the_answer_are_finite_differences():
    _, data, start = problem(4, seed=7)
    sol = fit(jnp.asarray(start), jax.tree_util.tree_map(jnp.asarray, data))
    x = np.asarray(sol.value)
    np.testing.assert_allclose(np.asarray(sol.residuals), damped_waves(x, data), rtol=0, atol=1e-14)
    h = 1e-6
    fd = np.stack([(damped_waves(x + h * e, data) - damped_waves(x - h * e, data)) / (2 * h) for e in np.eye(len(x))], 1)
    np.testing.assert_allclose(np.asarray(sol.jacobian), fd, rtol=0, atol=1e-7 * np.abs(fd).max())
    assert sol.jacobian.shape == (len(T), 12)


def rosenbrock(x, _args):
    return jnp.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def test_rosenbrock_from_the_classic_start_eagerly_and_jitted():
    x0 = jnp.asarray([-1.2, 1.0])
    eager = jaxhand.least_squares(rosenbrock, x0)
    jitted = jax.jit(lambda x: jaxhand.least_squares(rosenbrock, x))(x0)
    for sol in (eager, jitted):
        assert int(sol.result) == 0
        np.testing.assert_allclose(np.asarray(sol.value), [1.0, 1.0], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(eager.value), np.asarray(jitted.value))
    assert eager.residuals is None and eager.jacobian is None


def test_float32_stays_float32_and_converges():
    sol = jaxhand.least_squares(rosenbrock, jnp.asarray([-1.2, 1.0], jnp.float32))
    assert sol.value.dtype == jnp.float32 and int(sol.result) == 0
    np.testing.assert_allclose(np.asarray(sol.value), [1.0, 1.0], atol=1e-3)


def test_out_of_steps_and_invalid_starts_are_result_codes():
    x0 = jnp.asarray([-1.2, 1.0])
    short = jaxhand.least_squares(rosenbrock, x0, max_steps=2)
    assert int(short.result) == 1 and int(short.steps) <= 2 and np.all(np.isfinite(np.asarray(short.value)))

    def undefined_at_start(x, _args):
        return jnp.stack([jnp.log(x[0]), x[1]])

    for sol in (jaxhand.least_squares(undefined_at_start, jnp.asarray([-1.0, 1.0])),
                jax.jit(lambda x: jaxhand.least_squares(undefined_at_start, x))(jnp.asarray([-1.0, 1.0]))):
        assert jaxhand.RESULT_NAMES[int(sol.result)] == "invalid_input"
    with pytest.raises(ValueError, match="x0 must be a vector"):
        jaxhand.least_squares(rosenbrock, jnp.zeros((1, 2)))


def test_a_jacobian_taken_in_groups_is_the_same_fit():
    """``groups``: the Jacobian's columns block by block, one forward-mode pass each; the
    same Jacobian (to rounding), so the same fit, and bad block sizes are an error. (On
    this flat 12-parameter optimum the two stop a few steps apart, both at the cost's
    rounding floor: the answers agree as closely as scipy's does.)"""
    _, data, start = problem(4, seed=3)
    data = jax.tree_util.tree_map(jnp.asarray, data)
    run = jax.jit(lambda x, d, groups: jaxhand.least_squares(damped_waves, x, d, ftol=0.0, gtol=1e-12, jacobian=True,
                                                           groups=groups), static_argnums=2)
    whole, grouped = run(jnp.asarray(start), data, None), run(jnp.asarray(start), data, (5, 1, 6))
    assert int(grouped.result) == 0
    np.testing.assert_allclose(float(grouped.cost), float(whole.cost), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(grouped.value), np.asarray(whole.value), rtol=1e-7)
    at = grouped.value
    np.testing.assert_allclose(np.asarray(grouped.jacobian), np.asarray(jax.jacfwd(damped_waves)(at, data)), rtol=0,
                               atol=1e-14 * np.abs(np.asarray(whole.jacobian)).max())
    np.testing.assert_allclose(np.asarray(grouped.residuals), np.asarray(damped_waves(at, data)), rtol=0, atol=1e-15)
    for bad in [(5, 6), (12, 0), (6, 7)]:
        with pytest.raises(ValueError, match="groups must be positive block sizes summing to len"):
            jaxhand.least_squares(damped_waves, jnp.asarray(start), data, groups=bad)


def two_waves_and_a_prior(x, t):
    """Two damped cosines sharing an offset ``x[6]``, their residuals interleaved (row
    ``2 i + f`` is wave ``f`` at time ``i``), and a prior row on the offset."""
    times, values = t
    a, lam, w = x[np.array([0, 3])], x[np.array([1, 4])], x[np.array([2, 5])]
    model = a[None] * jnp.exp(-lam[None] * times[:, None]) * jnp.cos(w[None] * times[:, None]) + x[6]
    return jnp.concatenate([(model - values).reshape(-1), x[6:7] / 10.0])


def two_waves_blocks(x, t):
    """``two_waves_and_a_prior`` as row blocks, each wave on its own three parameters and
    the offset, derivatives by forward mode on those columns alone."""
    times, values = t
    out = []
    for f in range(2):
        cols = np.array([3 * f, 3 * f + 1, 3 * f + 2, 6])

        def wave(y, f=f):
            return y[0] * jnp.exp(-y[1] * times) * jnp.cos(y[2] * times) + y[3] - values[:, f]

        out.append((wave(x[cols]), jax.jacfwd(wave)(x[cols]), 2 * np.arange(len(times)) + f, cols))
    out.append((x[6:7] / 10.0, jnp.full((1, 1), 0.1, x.dtype), np.array([2 * len(times)]), np.array([6])))
    return out


def test_a_jacobian_given_in_row_blocks_is_the_same_fit():
    """``blocks``: the residuals in row blocks (rows interleaved, columns shared), each with
    its Jacobian on its own columns; the same fit as the dense Jacobian's, the residuals
    and Jacobian at the answer placed back in the residuals' order (the Jacobian equal to
    ``jacfwd``'s, zeros outside the blocks); blocks that do not partition the rows, or do
    not match their shapes, are an error naming it, eagerly and under ``jit``."""
    rng = np.random.default_rng(11)
    truth = np.array([1.2, 0.4, 1.7, 0.8, 0.2, 3.1, 0.3])
    clean = np.asarray(two_waves_and_a_prior(jnp.asarray(truth), (jnp.asarray(T), jnp.zeros((len(T), 2)))))
    values = clean[:-1].reshape(len(T), 2) + rng.normal(0.0, 0.01, (len(T), 2))
    data = (jnp.asarray(T), jnp.asarray(values))
    start = jnp.asarray(truth * (1.0 + rng.uniform(-0.05, 0.05, 7)))
    run = jaxhand.jit(lambda x, d, blocks: jaxhand.least_squares(two_waves_and_a_prior, x, d, ftol=0.0, gtol=1e-12,
                                                                jacobian=True, blocks=blocks), static_argnums=2)
    whole, blocked = run(start, data, None), run(start, data, two_waves_blocks)
    assert int(blocked.result) == 0
    np.testing.assert_allclose(float(blocked.cost), float(whole.cost), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(blocked.value), np.asarray(whole.value), rtol=1e-8)
    at = blocked.value
    np.testing.assert_allclose(np.asarray(blocked.residuals), np.asarray(two_waves_and_a_prior(at, data)), rtol=0,
                               atol=1e-15)
    np.testing.assert_allclose(np.asarray(blocked.jacobian), np.asarray(jax.jacfwd(two_waves_and_a_prior)(at, data)),
                               rtol=0, atol=1e-14)
    # rows given in another order (the prior's row first, a wave's rows reversed): the same placement
    def shuffled(x, t):
        (r0, J0, rows0, c0), wave1, prior = two_waves_blocks(x, t)
        return [prior, (r0[::-1], J0[::-1], rows0[::-1], c0), wave1]

    for blocks in (two_waves_blocks, shuffled):  # stacked along the interleaving axis, or put in order by a gather
        parts = blocks(at, data)
        r, J = _dense_from_blocks([p[:2] for p in parts], [p[2:] for p in parts], 7)
        np.testing.assert_allclose(np.asarray(r), np.asarray(blocked.residuals), rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(J), np.asarray(blocked.jacobian), rtol=0, atol=1e-15)

    def overlapping(x, t):
        parts = two_waves_blocks(x, t)
        return parts[:2] + [(parts[2][0], parts[2][1], np.array([0]), parts[2][3])]

    def misshapen(x, t):
        parts = two_waves_blocks(x, t)
        return [(parts[0][0], parts[0][1][:, :3], parts[0][2], parts[0][3])] + parts[1:]

    for bad, message in [(overlapping, "partition the residuals' rows"), (misshapen, "must have the shapes")]:
        for call in (jaxhand.least_squares, lambda *a, **k: jax.jit(lambda x: jaxhand.least_squares(*a[:1], x, *a[2:],
                                                                                                  **k))(a[1])):
            with pytest.raises(ValueError, match=message):
                call(two_waves_and_a_prior, start, data, blocks=bad)
    with pytest.raises(ValueError, match="give one"):
        jaxhand.least_squares(two_waves_and_a_prior, start, data, blocks=two_waves_blocks, groups=(6, 1))


def test_the_jacobians_triangular_factor_is_its_qr():
    """``jacobian="qr"``: the residuals as ``jacobian=True`` gives them and, instead of the
    ``(m, n)`` Jacobian, its triangular factor ``R (min(m, n), n)``: upper triangular,
    ``R^T R = J^T J`` and the Jacobian's singular values (NumPy's SVD of ``jacfwd``'s
    Jacobian the oracle), from the dense Jacobian and from row blocks (each block's QR,
    then one of them stacked), with a column no block reaches (a zero column of R), and
    with fewer rows than parameters (a short R); any other value is an error."""
    rng = np.random.default_rng(12)
    truth = np.array([1.2, 0.4, 1.7, 0.8, 0.2, 3.1, 0.3])
    clean = np.asarray(two_waves_and_a_prior(jnp.asarray(truth), (jnp.asarray(T), jnp.zeros((len(T), 2)))))
    data = (jnp.asarray(T), jnp.asarray(clean[:-1].reshape(len(T), 2) + rng.normal(0.0, 0.01, (len(T), 2))))
    start = jnp.asarray(truth * (1.0 + rng.uniform(-0.05, 0.05, 7)))

    def check(R, J):
        J = np.asarray(J)
        assert R.shape == (min(J.shape), J.shape[1])
        np.testing.assert_array_equal(np.tril(R, -1), 0.0)
        scale = np.abs(J.T @ J).max()
        np.testing.assert_allclose(R.T @ R, J.T @ J, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(np.linalg.svd(R, compute_uv=False), np.linalg.svd(J, compute_uv=False), rtol=0,
                                   atol=1e-12 * np.sqrt(scale))

    run = jaxhand.jit(lambda x, d, blocks, jac: jaxhand.least_squares(two_waves_and_a_prior, x, d, ftol=0.0,
                                                                     gtol=1e-12, jacobian=jac, blocks=blocks),
                      static_argnums=(2, 3))
    for blocks in (None, two_waves_blocks):
        dense, factored = run(start, data, blocks, True), run(start, data, blocks, "qr")
        assert factored.jacobian is None and dense.jacobian_r is None
        np.testing.assert_array_equal(np.asarray(factored.value), np.asarray(dense.value))
        np.testing.assert_array_equal(np.asarray(factored.residuals), np.asarray(dense.residuals))
        check(np.asarray(factored.jacobian_r), dense.jacobian)

    # the blocks' factor is taken on the host (a callback): under vmap, each element's own
    starts = jnp.stack([start, start * 1.01])
    each = jax.jit(jax.vmap(lambda x: jaxhand.least_squares(two_waves_and_a_prior, x, data, ftol=0.0, gtol=1e-12,
                                                            jacobian="qr", blocks=two_waves_blocks)))(starts)
    for k in range(2):
        alone = run(starts[k], data, two_waves_blocks, "qr")
        np.testing.assert_allclose(np.asarray(each.jacobian_r[k]), np.asarray(alone.jacobian_r), rtol=0,
                                   atol=1e-12 * np.abs(np.asarray(alone.jacobian_r)).max())
    # an eighth parameter that no block reaches: R's column of it is zero
    x8 = jnp.concatenate([start, jnp.ones(1)])
    sol = jaxhand.least_squares(lambda x, t: two_waves_and_a_prior(x[:7], t), x8, data, max_steps=0, jacobian="qr",
                                blocks=lambda x, t: two_waves_blocks(x[:7], t))
    J8 = np.pad(np.asarray(jax.jacfwd(two_waves_and_a_prior)(start, data)), ((0, 0), (0, 1)))
    check(np.asarray(sol.jacobian_r), J8)
    np.testing.assert_array_equal(np.asarray(sol.jacobian_r)[:, 7], 0.0)
    # fewer rows than parameters: a short R
    short = jaxhand.least_squares(lambda x, d: d - x[0] * x[1] - x[2], start[:3], jnp.ones(2), max_steps=0,
                                  jacobian="qr")
    row = np.asarray(jax.jacfwd(lambda x: -x[0] * x[1] - x[2])(start[:3]))
    check(np.asarray(short.jacobian_r), np.stack([row, row]))
    with pytest.raises(ValueError, match="jacobian must be True, False or 'qr'"):
        jaxhand.least_squares(damped_waves, start[:3], (T, T), jacobian="dense")


def test_fixed_parameters_are_held_and_the_rest_is_the_reduced_fit():
    """``fixed``: the masked parameters stay at their start, exactly, and the others are
    the fit of the problem with those parameters substituted (scipy's, as the full fit's
    is); the mask is a traced argument (one program for every choice), and a mask of the
    wrong shape or dtype is an error."""
    _, data, start = problem(2, seed=5)
    held = np.zeros(6, bool)
    held[[1, 4]] = True
    run = jaxhand.jit(lambda x, d, fixed: jaxhand.least_squares(damped_waves, x, d, ftol=0.0, gtol=1e-12, fixed=fixed))
    sol = run(jnp.asarray(start), jax.tree_util.tree_map(jnp.asarray, data), held)
    assert int(sol.result) == 0
    np.testing.assert_array_equal(np.asarray(sol.value)[held], start[held])

    def reduced(y):
        x = start.copy()
        x[~held] = y
        return damped_waves(x, data)

    ref = scipy_least_squares(reduced, start[~held], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(np.asarray(sol.value)[~held], ref.x, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(float(sol.cost), ref.cost, rtol=1e-10)
    none_held = run(jnp.asarray(start), jax.tree_util.tree_map(jnp.asarray, data), np.zeros(6, bool))
    assert run._cache_size() == 1  # the same program for both masks
    full = scipy_least_squares(damped_waves, start, args=(data,), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(np.asarray(none_held.value), full.x, rtol=1e-7, atol=1e-10)
    for bad in (np.zeros(5, bool), np.zeros(6)):
        with pytest.raises(ValueError, match="fixed must be a boolean mask of shape"):
            jaxhand.least_squares(damped_waves, jnp.asarray(start), data, fixed=bad)
