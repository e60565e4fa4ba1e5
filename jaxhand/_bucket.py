"""Batch sizes padded to buckets: a stream of varying batch sizes (a glove, a chunked
file, a tracker) compiles one program per bucket instead of one per size."""

from __future__ import annotations

import jax
import jax.numpy as jnp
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


@jax.jit
def _first_rows(xs):
    return tuple(x[0] for x in xs)


def shaped_outputs(outputs, n: int, batch: tuple, tails):
    """A solver's outputs ``(m, *tail)`` (device arrays, or NumPy rows after a second
    pass) -> ``(*batch, *tail)`` JAX arrays, the padding dropped. Eagerly each reshape
    of a device array is a dispatch (about 35 us): an output already of its shape is
    returned as it is, and one unbatched element's outputs (``batch == ()``) are taken in
    one small compiled call (one program per output signature)."""
    outputs = [o if isinstance(o, jax.Array) else np.asarray(o) for o in outputs]
    if batch == () and all(isinstance(o, jax.Array) and o.shape[0] == 1 for o in outputs):
        return _first_rows(tuple(outputs))
    out = []
    for o, tail in zip(outputs, tails):
        shape = batch + tuple(tail)
        if isinstance(o, jax.Array):
            o = o if o.shape[0] == n else jnp.asarray(np.asarray(o)[:n])
            out.append(o if o.shape == shape else o.reshape(shape))
        else:
            out.append(jnp.asarray(o[:n].reshape(shape)))
    return tuple(out)
