"""Shared by the benchmark scripts (run as ``python benchmarks/NAME.py``).

Each script prints its own table and, with ``--json PATH``, also writes its figures as a
list of rows of one schema (``figure``), which ``benchmarks/run.py`` gathers into one
table beside the issues' targets.
"""

from __future__ import annotations

import json
import math
import time

from jaxhand.io import atomic_output


def best_of(fn, repeats: int) -> float:
    """Shortest wall time of ``repeats`` calls of ``fn``, seconds (the steady state)."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def median_call(fn, args) -> float:
    """Median seconds of ``fn(a)`` over the sequence ``args`` (one hand or frame per call),
    its result made ready; the first 50 calls first, untimed (a warm-up)."""
    import jax
    import numpy as np

    for a in args[:50]:
        jax.block_until_ready(fn(a))
    times = np.empty(len(args))
    for k, a in enumerate(args):
        t = time.perf_counter()
        jax.block_until_ready(fn(a))
        times[k] = time.perf_counter() - t
    return float(np.median(times))


def figure(key: str, what: str, value: float, unit: str, *, batch: int | None = None, dtype: str | None = None,
           first_s: float | None = None, compile_s: float | None = None, peer: str | None = None,
           peer_value: float | None = None, success: float | None = None, note: str = "") -> dict:
    """One measured figure.

    ``key`` names the figure for the runner's targets (for example ``"fk.f32.1e5"``);
    ``unit`` ends in ``/s`` for a rate (higher is better) or is a time (``"us"``, ``"ms"``,
    ``"s"``: lower is better). ``ratio`` is how many times better than the peer measured in
    the same run (above 1: jaxhand ahead), ``None`` without one; ``success`` the share of
    the batch a solver answered (converged), where that is part of the figure.
    """
    ratio = None
    if peer_value is not None and value and math.isfinite(peer_value) and math.isfinite(value):
        ratio = value / peer_value if unit.endswith("/s") else peer_value / value
    clean = lambda x: None if x is None or not math.isfinite(x) else float(x)  # noqa: E731  (JSON has no NaN)
    return {"key": key, "what": what, "batch": batch, "dtype": dtype, "value": clean(value), "unit": unit,
            "first_s": clean(first_s), "compile_s": clean(compile_s), "peer": peer, "peer_value": clean(peer_value),
            "ratio": clean(ratio), "success": clean(success), "note": note}


def size_key(n: int) -> str:
    """A batch size as the figures' keys spell it: 1, 1e3, 1e5 ... (other sizes as digits)."""
    k = round(math.log10(n)) if n > 1 else 0
    return f"1e{k}" if n > 1 and 10**k == n else str(n)


def write_json(path: str | None, rows) -> None:
    """Write ``rows`` to ``path`` whole or not at all (``jaxhand.io.atomic_output``)."""
    if not path:
        return
    with atomic_output(path) as fh:
        json.dump(rows, fh, indent=1)
