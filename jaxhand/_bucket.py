"""Batch sizes padded to buckets: a stream of varying batch sizes (a glove, a chunked
file, a tracker) compiles one program per bucket instead of one per size."""

from __future__ import annotations

import numpy as np


def bucket_size(n: int) -> int:
    """The padded batch size for ``n`` elements: the next power of two (at least 1)."""
    return 1 << max(int(n) - 1, 0).bit_length()


def pad_rows(x, m: int, fill=None, xp=np):
    """``x (n, ...)`` -> ``(m, ...)``, the new rows copies of the first (or ``fill``):
    valid, cheap elements whose results are dropped. ``xp``: NumPy for eager calls (the
    padding then compiles nothing), ``jax.numpy`` under a trace."""
    n = x.shape[0]
    if m == n:
        return x
    extra = xp.broadcast_to(x[:1], (m - n,) + x.shape[1:]) if fill is None else xp.full((m - n,) + x.shape[1:], fill,
                                                                                        x.dtype)
    return xp.concatenate([x, extra])
