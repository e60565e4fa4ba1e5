"""Batch sizes padded to buckets: a stream of varying batch sizes (a glove, a chunked
file, a tracker) compiles one program per bucket instead of one per size."""

from __future__ import annotations

import jax
import numpy as np


# eager batches above CHUNK_ROWS run in chunks of it: bounded memory, a working set that
# stays in the CPU's caches (solve_ik positions: 117 k hands/s at 8,192, 73 k/s at
# 131,072); the last chunk is padded to a whole chunk or, where that would pad the batch
# by more than a quarter, to its own bucket (tail_size), one that small batches use too
CHUNK_ROWS = 8192


def bucket_size(n: int) -> int:
    """The padded batch size for ``n`` elements: the next power of two (at least 1)."""
    return 1 << max(int(n) - 1, 0).bit_length()


def tail_size(n: int, chunk: int = CHUNK_ROWS) -> int:
    """The padded size of the last of an eager batch's chunks (``n % chunk`` rows of
    ``n > chunk``; 0 where chunks divide ``n``): a whole chunk where that pads the batch
    by less than a quarter (one program for the batch: 1e5 elements are 106,496 of
    work), else its own bucket, at least ``chunk // 8`` (1e4: 8,192 + 2,048 instead of
    16,384, at the price of a second program to compile)."""
    tail = int(n) % chunk
    if not tail:
        return 0
    return chunk if 4 * (chunk - tail) <= n else max(bucket_size(tail), chunk // 8)


def padded_size(n: int) -> int:
    """The padded size of an eager batch of ``n``: ``bucket_size(n)`` up to
    ``CHUNK_ROWS``; above it whole chunks of ``CHUNK_ROWS`` and the rest padded to
    ``tail_size`` (1e4 elements: 8,192 + 2,048; 1e5: 13 x 8,192)."""
    if n <= CHUNK_ROWS:
        return bucket_size(n)
    return int(n) // CHUNK_ROWS * CHUNK_ROWS + tail_size(n)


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


def in_chunks(call, m: int, size: int = CHUNK_ROWS):
    """``call(rows)`` for each ``slice`` of ``size`` rows of an eager batch of ``m`` (the
    last one shorter where ``m`` is not a multiple: ``padded_size`` makes it a bucket),
    its outputs (a tuple) concatenated in NumPy."""
    parts = [call(slice(i, i + size)) for i in range(0, m, size)]
    return tuple(np.concatenate([np.asarray(p[k]) for p in parts]) for k in range(len(parts[0])))


def _trimmed(o, n: int, shape: tuple):
    """An eager output ``(m, *tail)`` as a JAX array of ``shape`` (its first ``n`` rows):
    as it is where it already has that shape, else through NumPy and ``device_put`` (an
    eager slice or reshape of a device array, or ``jnp.asarray`` of a NumPy one, compiles
    a small program per shape)."""
    if isinstance(o, jax.Array) and o.shape == shape:
        return o
    return jax.device_put(np.asarray(o)[:n].reshape(shape))


@jax.jit
def _first_rows(xs):
    return tuple(x[0] for x in xs)


def shaped_outputs(outputs, n: int, batch: tuple, tails):
    """A solver's outputs ``(m, *tail)`` (device arrays, or NumPy rows after a second
    pass) -> ``(*batch, *tail)`` JAX arrays, the padding dropped. Eagerly each reshape
    of a device array is a dispatch (about 35 us): an output already of its shape is
    returned as it is, and one unbatched element's outputs (``batch == ()``) are taken in
    one small compiled call (one program per output signature)."""
    if batch == () and all(isinstance(o, jax.Array) and o.shape[0] == 1 for o in outputs):
        return _first_rows(tuple(outputs))
    return tuple(_trimmed(o, n, batch + tuple(tail)) for o, tail in zip(outputs, tails))


def call_bucketed(fn, rows, tails, traced: bool):
    """``fn(*rows)`` with the rows' common batch padded to ``bucket_size`` eagerly, up to
    ``CHUNK_ROWS``, so that a stream of batch sizes compiles one program per bucket (a
    closed form's program per shape costs 0.15-0.3 s to compile; a glove or tracker sends
    every size). ``rows``: arrays ``(*batch, *tail)`` (``tails``: each one's trailing
    shape); ``fn`` takes any leading batch and returns a pytree of arrays with it
    leading. Under a trace (``traced``), for one unbatched element, and for batches above
    ``CHUNK_ROWS``, it is ``fn(*rows)``: padding a large batch and copying the answer
    out of the padded one costs more than the closed form itself (fingertip poses of 1e5
    hands: 3.5 ms exact, 30 ms padded), and large batches are mostly a file's fixed-size
    chunks, one shape."""
    first = rows[0]
    batch = tuple(first.shape[:first.ndim - len(tails[0])])
    n = int(np.prod(batch))
    if traced or batch == () or n > CHUNK_ROWS:
        return fn(*rows)
    m = bucket_size(n) if n else 0
    flat = [r.reshape((n,) + tuple(t)) for r, t in zip(rows, tails)]
    if m != n:
        flat = [pad_rows(np.asarray(r), m) for r in flat]
    return jax.tree_util.tree_map(lambda o: _trimmed(o, n, batch + tuple(o.shape[1:])), fn(*flat))
