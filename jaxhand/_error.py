"""The reconstruction error of Table VI, with the definition the paper leaves out.

For a posture ``q_ref`` and its reconstruction ``q_rec`` on the same hand, the error of
finger ``f`` is the Euclidean distance between its two fingertip positions (wrist frame),
in millimetres, and as a percentage of that finger's length, the sum of its link lengths
(L1+L2+L3 for the thumb, L4+...+L7 for the others, metacarpal included). The Table VI
index of a set of frames is the mean of the percentages over fingers and frames.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._fk import _positions_closed_form
from ._geometry import HandGeometry
from ._validate import check_angles, check_geometry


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


def _error_core(thumb_lengths, finger_lengths, bases, q_ref, q_rec, side):
    p_ref = _positions_closed_form(thumb_lengths, finger_lengths, bases, q_ref, side)
    p_rec = _positions_closed_form(thumb_lengths, finger_lengths, bases, q_rec, side)
    d = jnp.sqrt(jnp.sum((p_ref - p_rec) ** 2, -1)) * 1000.0
    lengths = jnp.concatenate([jnp.sum(thumb_lengths, -1, keepdims=True), jnp.sum(finger_lengths, -1)]).astype(d.dtype)
    lengths = jnp.reshape(lengths, (1,) * (d.ndim - 1) + (5,))
    pct = 100.0 * d / (1000.0 * lengths)
    return FingertipError(d, pct, jnp.mean(d, -1), jnp.mean(pct, -1))


_error_jit = jax.jit(_error_core, static_argnames=("side",))


def fingertip_error(geometry: HandGeometry, q_ref, q_rec) -> FingertipError:
    """Fingertip position error of ``q_rec (*, 24)`` against ``q_ref (*, 24)`` (radians)."""
    check_geometry(geometry)
    q_ref = check_angles(q_ref, "q_ref")
    q_rec = check_angles(q_rec, "q_rec")
    if q_ref.shape != q_rec.shape:
        raise ValueError(f"q_ref and q_rec must have the same shape, got {tuple(q_ref.shape)} and {tuple(q_rec.shape)}")
    dtype = jnp.result_type(q_ref.dtype, q_rec.dtype)
    return _error_jit(geometry.thumb_lengths, geometry.finger_lengths, geometry.bases,
                      q_ref.astype(dtype), q_rec.astype(dtype), geometry.side)
