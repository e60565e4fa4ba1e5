"""Checks at the API edge: clear errors instead of NaNs from deep inside XLA.

Checks run on concrete inputs only; inside a user's ``jit`` the values are traced and
the checks are skipped (shape checks still run, since shapes are static).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._names import N_JOINTS


def is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def as_float_array(x, name: str):
    """``x`` as a floating JAX array (integers become the default float dtype)."""
    if not isinstance(x, jax.Array):
        x = np.asarray(x)
        if x.dtype == object or not (np.issubdtype(x.dtype, np.number) or x.dtype == bool):
            raise TypeError(f"{name} must be numeric, got dtype {x.dtype}")
    if jnp.iscomplexobj(x):
        raise TypeError(f"{name} must be real, got complex values (dtype {x.dtype})")
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def check_angles(q, name: str = "q", n: int = N_JOINTS, limit: float = np.pi, allow_missing: bool = False):
    """Validate joint angles ``(..., n)`` in radians and return them as a float array.

    Raises ``ValueError`` for a wrong last axis, NaN or inf, or values beyond
    ``limit`` (default pi), which for a hand means degrees were passed. With
    ``allow_missing``, NaN marks a missing posture (per-element results) and only the
    finite values are checked.
    """
    q = as_float_array(q, name)
    if q.ndim == 0 or q.shape[-1] != n:
        raise ValueError(
            f"{name} must have shape (..., {n}) (one angle per joint, radians), got shape {tuple(q.shape)}"
        )
    if not is_traced(q) and q.size:
        a = np.asarray(q)
        if allow_missing:
            if np.isinf(a).any():
                raise ValueError(f"{name} contains inf (a missing posture is NaN)")
            a = a[np.isfinite(a)]
            if not a.size:
                return q
        lo, hi = a.min(), a.max()  # one pass each, no temporaries; NaN propagates
        if not (-limit <= lo and hi <= limit and np.isfinite(lo) and np.isfinite(hi)):
            if not np.isfinite(a).all():
                bad = np.argwhere(~np.isfinite(a))[0]
                raise ValueError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
            m = float(max(-lo, hi))
            raise ValueError(
                f"{name} has |angle| up to {m:.3g} > pi: angles look like degrees; "
                "the API takes radians (use numpy.radians)"
            )
    return q


def check_finite(x, name: str):
    if not is_traced(x) and np.size(x) and not np.isfinite(np.asarray(x)).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x


def check_last_axes(x, shape: tuple, name: str, what: str):
    x = as_float_array(x, name)
    k = len(shape)
    if x.ndim < k or tuple(x.shape[-k:]) != tuple(shape):
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, shape))}) ({what}), got {tuple(x.shape)}")
    return x


def looks_like_degrees(a) -> bool:
    """Whether angle data are in degrees: the 99th percentile of ``|a|`` (finite values)
    beyond 2 pi. The robust test for recorded data: real glove angles in radians read a
    few joints past pi (calibration errors, wrapped sensors), while a hand recorded in
    degrees moves well past 6.3 of them."""
    a = np.abs(np.asarray(a, float))
    a = a[np.isfinite(a)]
    return bool(a.size) and float(np.percentile(a, 99)) > 2 * np.pi
