"""``fingertip_jacobian``: the fingertip positions' derivatives with respect to the angles,
from the solvers' analytic Jacobian columns (``_ik_problems``), which import the chain
(``_fk``): a module of its own, above both."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from ._compile import jit
from ._fk import _per_posture
from ._geometry import HandGeometry, check_geometry
from ._ik_problems import _tip_and_jacobian_group
from ._names import FINGER_SLICES, FINGERS, N_JOINTS
from ._validate import check_angles


@functools.partial(jit, static_argnames=("side",))
def _positions_jacobian_core(thumb_lengths, finger_lengths, bases, q, side):
    """``(..., 24) -> (..., 5, 3, 24)``: the solvers' analytic Jacobian columns
    (``_ik_problems._tip_and_jacobian_group``: ``z_j x (tip - o_j)`` per joint, read off
    the one closed form's frames), the thumb and the four fingers as two groups. Forward
    mode through the chain (``jacfwd``, as before) gave the same numbers to rounding in a
    program that took 2.6-3.5 s to compile in float32 (through the native kernel's JVP)."""
    dtype = q.dtype
    flat = q.reshape(-1, N_JOINTS)
    n = flat.shape[0]
    thumb_lengths, finger_lengths, bases = thumb_lengths.astype(dtype), finger_lengths.astype(dtype), bases.astype(dtype)
    per_finger = []
    for kind, fingers in ((0, (0,)), (1, (1, 2, 3, 4))):
        L = thumb_lengths[None] if kind == 0 else finger_lengths
        starts = [FINGER_SLICES[FINGERS[f]].start for f in fingers]
        nj = FINGER_SLICES[FINGERS[fingers[0]]].stop - starts[0]
        rows = [jnp.stack([flat[:, s + j] for s in starts]) for j in range(nj)]  # each (F, N)
        _tips, J = _tip_and_jacobian_group(kind, L, bases[np.asarray(fingers)], rows, side)  # J[m][j]: (F, N)
        block = jnp.stack([jnp.stack(J[m], -1) for m in range(3)], -2)  # (F, N, 3, nj)
        for k, s in enumerate(starts):
            per_finger.append(jnp.concatenate([jnp.zeros((n, 3, s), dtype), block[k],
                                               jnp.zeros((n, 3, N_JOINTS - s - nj), dtype)], -1))
    return jnp.stack(per_finger, -3).reshape(q.shape[:-1] + (5, 3, N_JOINTS))


def fingertip_jacobian(geometry: HandGeometry, q: Real[ArrayLike, "*batch 24"]) -> Float[Array, "*batch 5 3 24"]:
    """Jacobian of the fingertip positions with respect to ``q``.

    Returns ``(*, 5, 3, 24)`` in metres per radian; each finger's block is non-zero
    only in its own joints' columns.
    """
    check_geometry(geometry)
    q = check_angles(q, host=True)  # NumPy stays NumPy up to the compiled call
    return _per_posture(_positions_jacobian_core, geometry, q)
