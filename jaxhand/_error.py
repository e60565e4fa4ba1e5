"""The reconstruction error of Table VI, with the definition the paper leaves out.

For a posture ``q_ref`` and its reconstruction ``q_rec`` on the same hand, the error of
finger ``f`` is the Euclidean distance between its two fingertip positions (wrist frame),
in millimetres, and as a percentage of that finger's length, the sum of its link lengths
(L1+L2+L3 for the thumb, L4+...+L7 for the others, metacarpal included). The Table VI
index of a set of frames is the mean of the percentages over fingers and frames.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Real

from ._bucket import call_bucketed
from ._compile import jit
from . import _native_kernel
from ._fk import _tip_positions_from_columns
from ._geometry import HandGeometry, check_geometry
from ._validate import any_traced, check_angles


class FingertipError(NamedTuple):
    """Per-frame, per-finger fingertip errors.

    Attributes:
        mm: ``(*, 5)`` distance per finger, millimetres.
        percent: ``(*, 5)`` the same as a percentage of the finger's length.
        mean_mm: ``(*,)`` mean over the five fingers.
        mean_percent: ``(*,)`` mean over the five fingers (Table VI's index, per frame).
    """

    mm: jax.Array
    percent: jax.Array
    mean_mm: jax.Array
    mean_percent: jax.Array


def _distances_of_columns(L_t, L_f, bases, ref_cols, rec_cols, side):
    """Each finger's fingertip distance (mm), a 5-tuple of ``(N,)``: the chain unrolled on
    24 joint columns ``(N,)`` of each posture (XLA; geometry in their dtype)."""
    p_ref = _tip_positions_from_columns(L_t, L_f, bases, ref_cols, side)
    p_rec = _tip_positions_from_columns(L_t, L_f, bases, rec_cols, side)
    return tuple(jnp.sqrt(sum((a - b) ** 2 for a, b in zip(p_ref[f], p_rec[f]))) * 1000.0 for f in range(5))


def _distances_of_rows(L_t, L_f, bases, ref, rec, side):
    """``(N, 5)`` fingertip distances (mm) of postures given as rows ``(N, 24)``: the native
    kernel's oracle, derivatives and other platforms' path."""
    return jnp.stack(_distances_of_columns(L_t, L_f, bases, list(ref.T), list(rec.T), side), -1)


def _native_distances(side):
    """``_distances_of_rows`` for float32 through the native kernel (``tip_errors_block``:
    both postures' fingertips in registers, only the distances written). A ``vmap`` over
    the postures alone folds into the kernel's batch; derivatives are the XLA chain's.
    Returns ``(that, fallback)``: the kernel's call and the XLA program (other platforms)."""
    fallback = functools.partial(_distances_of_rows, side=side)

    def kernel(L_t, L_f, bases, ref, rec):
        out = jax.ShapeDtypeStruct(ref.shape[:-1] + (5,), ref.dtype)
        return jax.ffi.ffi_call(_native_kernel.TIP_ERRORS_TARGET, out)(L_t, L_f, bases, ref, rec,
                                                                        left=np.int32(side == "left"))

    return _native_kernel.with_rules(kernel, fallback, per_row=slice(3, 5), any_lead=True), fallback


_NATIVE_DISTANCES = {side: _native_distances(side) for side in ("right", "left")}


def native_errors(dtype) -> bool:
    """Whether ``_error_columns`` with ``rows`` runs the native kernel for this dtype."""
    return dtype == jnp.float32 and _native_kernel.available()


def _error_columns(thumb_lengths, finger_lengths, bases, ref_cols, rec_cols, side, rows=None):
    """Per finger, the error in mm and percent, as 5-tuples of ``(N,)`` arrays, of the
    postures given as 24 joint columns ``(N,)`` each. ``rows``: the same postures as
    ``(N, 24)`` rows ``(ref, rec)``; in float32 where the native kernel is in use the
    distances are then its, not the chain unrolled here, whose compile was most of a
    first ``reconstruct`` (1.1 of 1.8 s, docs/benchmarks.md)."""
    dtype = ref_cols[0].dtype
    L_t, L_f, bases = thumb_lengths.astype(dtype), finger_lengths.astype(dtype), bases.astype(dtype)
    lengths = [jnp.sum(L_t)] + [jnp.sum(L_f[k]) for k in range(4)]
    if rows is not None and native_errors(dtype):
        distance = _native_kernel.on_cpu(*_NATIVE_DISTANCES[side], L_t, L_f, bases, *rows)
        mm = tuple(distance[:, f] for f in range(5))
    else:
        mm = _distances_of_columns(L_t, L_f, bases, ref_cols, rec_cols, side)
    pct = tuple(m * (0.1 / lengths[f]) for f, m in enumerate(mm))  # 100 * mm / (1000 * metres)
    return mm, pct


@jit
def _error_assemble(mm, pct):
    """Second compiled step: stacking in the first would fuse the whole chain into one
    scalar concatenate loop (docs/benchmarks.md)."""
    mm, pct = jnp.stack(mm, -1), jnp.stack(pct, -1)
    return FingertipError(mm, pct, jnp.mean(mm, -1), jnp.mean(pct, -1))


@functools.partial(jit, static_argnames=("side",))
def _error_step(thumb_lengths, finger_lengths, bases, q_ref, q_rec, side):
    lead = q_ref.shape[:-1]
    ref, rec = q_ref.reshape(-1, 24), q_rec.reshape(-1, 24)
    a, b = ref.T, rec.T  # rows are contiguous columns
    mm, pct = _error_columns(thumb_lengths, finger_lengths, bases, [a[i] for i in range(24)],
                             [b[i] for i in range(24)], side, rows=(ref, rec))
    return tuple(x.reshape(lead) for x in mm), tuple(x.reshape(lead) for x in pct)


def _error_jit(thumb_lengths, finger_lengths, bases, q_ref, q_rec, side):
    return _error_assemble(*_error_step(thumb_lengths, finger_lengths, bases, q_ref, q_rec, side))


def fingertip_error(geometry: HandGeometry, q_ref: Real[ArrayLike, "*batch 24"],
                    q_rec: Real[ArrayLike, "*batch 24"]) -> FingertipError:
    """Fingertip position error of ``q_rec (*, 24)`` against ``q_ref (*, 24)`` (radians).

    ``q_ref`` gets the API's angle checks (NaN, degrees); ``q_rec`` is usually computed
    (a description's map can take a joint past pi, e.g. PIP = 7 x DIP), so only its
    shape and finiteness are checked: the model is periodic in every angle.

    float32 on CPU runs the native kernel (``native_kernel_status``: both postures'
    fingertips in SIMD lanes, only the distances written; the XLA chain's values to
    float32 rounding, its derivatives).
    """
    check_geometry(geometry)
    # NumPy stays NumPy up to the compiled call (each eager JAX operation of a new shape
    # compiles a program of its own)
    q_ref = check_angles(q_ref, "q_ref", host=True)
    q_rec = check_angles(q_rec, "q_rec", limit=np.inf, host=True)
    if q_ref.shape != q_rec.shape:
        raise ValueError(f"q_ref and q_rec must have the same shape, got {tuple(q_ref.shape)} and {tuple(q_rec.shape)}")
    dtype = jnp.result_type(q_ref.dtype, q_rec.dtype)
    q_ref, q_rec = (q if q.dtype == dtype else q.astype(dtype) for q in (q_ref, q_rec))
    leaves = (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases)
    # a stream of batch sizes compiles one program per bucket (call_bucketed)
    return call_bucketed(lambda a, b: _error_jit(*leaves, a, b, geometry.side), (q_ref, q_rec), ((24,), (24,)),
                         any_traced(q_ref, q_rec, *leaves))
