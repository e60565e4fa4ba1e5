"""Derivatives of ``solve_ik``'s answer with respect to its targets, geometry, prior
and weights: the implicit function theorem at the optimum (``jax.custom_jvp``), free
joints only (a joint at its limit stays there)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._ik_problems import _hand_cost


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _optimum(pose_mode, solver, theta, q_start, iterations):
    """(q, iterations, stationary, fingertips at q) at the optimum; q differentiable by the
    implicit function theorem (the fingertips, for the status, are not differentiated).
    ``iterations``: the traced step count, and the side's sign (``theta``'s last
    entry), are arguments, not closures: a custom_jvp function must not close over tracers."""
    return solver(theta, q_start, iterations)


@_optimum.defjvp
def _optimum_jvp(pose_mode, solver, primals, tangents):
    theta, q_start, iterations = primals
    dtheta = tangents[0]
    q, iters, stationary, tips = _optimum(pose_mode, solver, theta, q_start, iterations)

    def grad_q(qh, th):
        g_, t_, rt_, w_, pr_, pw_, rw_, C_, co_, cw_, _, _, side = th
        return jax.grad(_hand_cost)(qh, g_, t_, rt_, w_, pr_, pw_, rw_, C_, co_, cw_, side, pose_mode)

    def one(qh, th, dth):
        H = jax.hessian(lambda x: _hand_cost(x, *th[:10], th[12], pose_mode))(qh)
        _, dg = jax.jvp(lambda t: grad_q(qh, t), (th,), (dth,))
        lo, hi = th[10], th[11]
        free = ((qh > lo + 1e-9) & (qh < hi - 1e-9)).astype(qh.dtype)
        Hf = H * free[:, None] * free[None, :] + jnp.diag(1 - free)
        return -jnp.linalg.solve(Hf, dg * free) * free

    # geometry, prior weight etc. are shared by the batch; per-element entries are mapped
    in_axes = ((None, None, None), 0, 0, 0, 0, None, None, None, None, None, None, None, None)
    dq = jax.vmap(one, in_axes=(0, in_axes, in_axes))(q, theta, dtheta)
    zero_i = np.zeros(iters.shape, dtype=jax.dtypes.float0)
    zero_b = np.zeros(stationary.shape, dtype=jax.dtypes.float0)
    return (q, iters, stationary, tips), (dq, zero_i, zero_b, jnp.zeros_like(tips))
