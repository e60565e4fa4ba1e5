"""Checks at the API edge: clear errors instead of NaNs from deep inside XLA.

Shape checks always run (shapes are static). Value checks (NaN, inf, degrees passed as
radians) give the same outcome eagerly and inside a user's ``jax.jit``: eagerly a
``ValueError`` before anything runs (``reconstruct``: before its answer is given back,
from the largest angles its compiled step computes on the way); traced, the same message
raised when the program runs (``equinox.error_if``). They read on the device only what
they need: arrays on the host (NumPy, or JAX on CPU) are looked at in place, others are
reduced where they lie.
``value_checks(False)`` turns them off (``JAXHAND_VALUE_CHECKS=0`` for a whole process).
Batched solvers take NaN as a missing value and report it per element instead.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._compile import jit
from ._names import N_JOINTS

_VALUE_CHECKS = contextvars.ContextVar(
    "jaxhand_value_checks",
    default=os.environ.get("JAXHAND_VALUE_CHECKS", "1").strip().lower() not in ("0", "false", "no", "off"))


@contextlib.contextmanager
def value_checks(enabled: bool = True):
    """Turn jaxhand's value checks (NaN, inf, degrees) on or off inside a ``with`` block.

    Shape checks always run. Under ``jax.jit`` the setting that counts is the one in force
    when the function is traced (a compiled function keeps the checks it was traced with).
    Off, bad values pass through as they are: NaN in, NaN out.
    """
    token = _VALUE_CHECKS.set(bool(enabled))
    try:
        yield
    finally:
        _VALUE_CHECKS.reset(token)


def value_checks_enabled() -> bool:
    return _VALUE_CHECKS.get()


def is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def any_traced(*trees) -> bool:
    """Whether any leaf of ``trees`` is traced (the call is inside a user's transform)."""
    return any(is_traced(x) for x in jax.tree_util.tree_leaves(trees))


def _on_host(x):
    """``x`` as a NumPy array without a copy where it already lies on the host, else None."""
    if isinstance(x, np.ndarray):
        return x
    if isinstance(x, jax.Array) and all(d.platform == "cpu" for d in x.devices()):
        return np.asarray(x)
    return None


@jit
def _value_summary(x, limit):
    finite = jnp.isfinite(x)
    return jnp.all(finite), jnp.any(jnp.isinf(x)), jnp.max(jnp.where(finite, jnp.abs(x), 0.0), initial=0.0) > limit


def _summary(x, limit):
    """(all finite, any inf, any finite |x| beyond limit), reading on the device only 3 flags."""
    a = _on_host(x)
    if a is None:
        return tuple(bool(v) for v in _value_summary(x, limit))
    lo, hi = a.min(), a.max()  # one pass each, no temporaries; NaN propagates
    if -limit <= lo and hi <= limit:  # the usual case: all finite and in range
        return True, False, False
    finite = np.isfinite(a)
    return bool(finite.all()), bool(np.isinf(a).any()), bool(np.any(np.abs(a, where=finite, out=np.zeros(a.shape)) > limit))


def as_float_array(x, name: str, host: bool = False):
    """``x`` as a floating JAX array (integers become the default float dtype). ``host``:
    an input that is not a JAX array stays a NumPy array, in the dtype JAX would give it
    (for callers that only pass it on to a compiled function: converting it here costs a
    one-hand call 40 us)."""
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
        return x  # already one: the conversions below cost a one-hand call ~30 us
    if not isinstance(x, jax.Array):
        x = np.asarray(x)
        if x.dtype == object or not (np.issubdtype(x.dtype, np.number) or x.dtype == bool):
            raise TypeError(f"{name} must be numeric, got dtype {x.dtype}")
        if host and not np.iscomplexobj(x):
            floating = x.dtype if np.issubdtype(x.dtype, np.floating) else np.dtype(jnp.result_type(float))
            return x.astype(jax.dtypes.canonicalize_dtype(floating), copy=False)
    if jnp.iscomplexobj(x):
        raise TypeError(f"{name} must be real, got complex values (dtype {x.dtype})")
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def check_angles(q, name: str = "q", n: int = N_JOINTS, limit: float = np.pi, allow_missing: bool = False,
                 host: bool = False, values: bool = True):
    """Validate joint angles ``(..., n)`` in radians and return them as a float array.

    Raises ``ValueError`` for a wrong last axis, NaN or inf, or values beyond
    ``limit`` (default pi), which for a hand means degrees were passed. With
    ``allow_missing``, NaN marks a missing posture (per-element results) and only the
    finite values are checked. ``host``: as ``as_float_array``'s. ``values=False``: the
    shape checks alone, for a caller whose compiled step also gives each posture's
    largest ``|angle|`` (``check_angle_maxima`` then, with no pass of its own over ``q``).
    """
    q = as_float_array(q, name, host)
    if q.ndim == 0 or q.shape[-1] != n:
        raise ValueError(
            f"{name} must have shape (..., {n}) (one angle per joint, radians), got shape {tuple(q.shape)}"
        )
    return check_angle_values(q, name, limit, allow_missing) if values else q


def _degrees_message(name, limit):
    return f"{name} has angles beyond {'pi' if limit == np.pi else f'{limit:g}'}: they look like degrees; " \
           "the API takes radians (use numpy.radians)"


def check_angle_values(q, name: str = "q", limit: float = np.pi, allow_missing: bool = False):
    """``check_angles``' value checks alone, for a float array (JAX or NumPy: a NumPy
    array stays one)."""
    return _check_values(q, name, limit, allow_missing, "posture", _degrees_message(name, limit), "largest |angle|")


def largest_abs_angle(rows):
    """Each posture's largest ``|angle|`` (NaN, a missing value, counts as 0; inf stays
    inf) from its joints' contiguous rows ``[(N,)] * n``, inside a compiled step: one
    more output of a loop over the same columns, nearly free (``check_angle_maxima``)."""
    return functools.reduce(jnp.maximum, [jnp.where(jnp.isnan(r), jnp.zeros((), r.dtype), jnp.abs(r)) for r in rows])


def check_angle_maxima(abs_max, name: str = "q", limit: float = np.pi):
    """``check_angles(..., allow_missing=True)``'s value checks from ``largest_abs_angle``
    (an eager call's, after its step ran): the same errors, raised before the answer is
    given back, without a pass of their own over the angles."""
    if not abs_max.size or not value_checks_enabled():
        return
    _, any_inf, beyond = _summary(abs_max, limit)
    if any_inf:
        raise ValueError(_inf_message(name, "posture"))
    if beyond:
        raise ValueError(f"{_degrees_message(name, limit)}; largest |angle| {float(np.max(np.asarray(abs_max))):.3g}")


def check_positions(x, name: str, limit_m: float = 1.0):
    """Value checks of positions in metres (``x`` a float array): NaN marks a missing
    point (per-element results), inf is an error, and a coordinate beyond ``limit_m``
    means millimetres were passed."""
    mm_msg = f"{name} more than {limit_m:g} m from the wrist: positions look like millimetres, not metres"
    return _check_values(x, name, limit_m, True, "fingertip", mm_msg, "largest |coordinate|")


def _inf_message(name, missing_what):
    return f"{name} contains inf (a missing {missing_what} is NaN)"


def _check_values(x, name, limit, allow_missing, missing_what, beyond_msg, largest_what):
    """The value checks (see the module): NaN or inf (NaN allowed where it marks a missing
    ``missing_what``), and finite values beyond ``limit`` (``beyond_msg``). Eagerly a
    ``ValueError``; traced, the same message when the program runs."""
    if not x.size or not value_checks_enabled():
        return x
    inf_msg = _inf_message(name, missing_what)
    nan_msg = f"{name} contains NaN or inf"
    if is_traced(x):
        finite = jnp.isfinite(x)
        beyond = jnp.any(jnp.where(finite, jnp.abs(x), 0.0) > limit)
        bad = jnp.any(jnp.isinf(x)) if allow_missing else ~jnp.all(finite)
        return eqx.branched_error_if(x, bad | beyond, jnp.where(bad, 0, 1),
                                     [inf_msg if allow_missing else nan_msg, beyond_msg])
    all_finite, any_inf, beyond = _summary(x, limit)
    if allow_missing and any_inf:
        raise ValueError(inf_msg)
    if not allow_missing and not all_finite:
        first = np.argwhere(~np.isfinite(np.asarray(x)))[0]  # an error: now the copy is worth it
        raise ValueError(f"{nan_msg} (first at index {tuple(int(i) for i in first)})")
    if beyond:
        a = np.asarray(x)
        raise ValueError(f"{beyond_msg}; {largest_what} {float(np.max(np.abs(a[np.isfinite(a)]))):.3g}")
    return x


def check_last_axes(x, shape: tuple, name: str, what: str, host: bool = False):
    x = as_float_array(x, name, host)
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
