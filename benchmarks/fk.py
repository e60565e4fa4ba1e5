"""Fingertip poses per second: jaxhand side by side with a vectorised NumPy DH chain.

Run: python benchmarks/fk.py [--sizes 1 1000 100000 1000000] [--repeats 5]
Compile time (first call for a new shape) is reported apart from steady state.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)  # so float64 can be measured too; float32 stays float32

import jaxhand  # noqa: E402
from _timing import best_of  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from oracle import tip_poses  # noqa: E402  (the vectorised NumPy DH chain)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1000, 100_000, 1_000_000])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    g64 = jaxhand.HandGeometry.default()
    rows = []
    for dtype in (np.float32, np.float64):
        g = g64.astype(dtype)
        arrs = tuple(np.asarray(x, dtype) for x in (g.thumb_lengths, g.finger_lengths, g.bases))
        for n in args.sizes:
            q_np = rng.uniform(-1.5, 1.5, (n, 24)).astype(dtype)
            q = jax.device_put(q_np)
            t0 = time.perf_counter()
            jax.block_until_ready(jaxhand.fingertip_poses(g, q))
            compile_s = time.perf_counter() - t0
            t_jax = best_of(lambda: jax.block_until_ready(jaxhand.fingertip_poses(g, q)), args.repeats)
            reps = max(1, min(args.repeats, int(2e6 // max(n, 1))))
            t_np = best_of(lambda: tip_poses(*arrs, q_np), reps if n <= 100_000 else 1)
            rows.append((np.dtype(dtype).name, n, compile_s, n / t_jax, n / t_np, t_np / t_jax))
    print(f"jaxhand {jaxhand.__version__}, jax {jax.__version__}, backend {jax.default_backend()}, "
          f"{jax.device_count()} device(s)")
    print(f"{'dtype':8s} {'batch':>9s} {'compile s':>10s} {'jaxhand /s':>13s} {'numpy /s':>13s} {'ratio':>7s}")
    for d, n, c, a, b, r in rows:
        print(f"{d:8s} {n:9d} {c:10.3f} {a:13.3e} {b:13.3e} {r:7.1f}")


if __name__ == "__main__":
    main()
