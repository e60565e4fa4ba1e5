"""Fingertip poses per second: jaxhand side by side with a vectorised NumPy DH chain.

Run: python benchmarks/fk.py [--sizes 1 1000 100000 1000000] [--repeats 5] [--json PATH]

Compile time (lowering and compiling for a new shape, ahead of time) is reported apart
from the steady state; "first call" is the first public call for that shape, compile and
the first run included. float32 uses the native kernel when it is available (the status
line says); the "xla path" column times the XLA closed form alone in the same run, the
"out=" column the public call writing into a reused buffer (each answer given back as
the next call's ``out``: memory already touched instead of fresh pages). The last rows
time ``forward_kinematics`` (all 24 frames: float32 the native kernel where it is in use,
float64 the XLA closed form) beside the NumPy chain's 24 frames; their "first s" is the
first call of a program this process has not compiled (tracing, compiling and the run).
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)  # so float64 can be measured too; float32 stays float32

import jaxhand  # noqa: E402
from jaxhand import _native_kernel  # noqa: E402
from jaxhand._fk import _fingertip_poses_core, _poses_closed_form  # noqa: E402
from _timing import best_of, figure, size_key, write_json  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from oracle import joint_frames, tip_poses  # noqa: E402  (the vectorised NumPy DH chain)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1000, 100_000, 1_000_000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", help="also write the figures here (benchmarks/run.py)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    status = _native_kernel.native_kernel_status()
    status_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    g64 = jaxhand.HandGeometry.default()
    xla_path = jax.jit(functools.partial(_poses_closed_form, side=g64.side))
    rows = []
    for dtype in (np.float32, np.float64):
        g = g64.astype(dtype)
        arrs = tuple(np.asarray(x, dtype) for x in (g.thumb_lengths, g.finger_lengths, g.bases))
        for n in args.sizes:
            q_np = rng.uniform(-1.5, 1.5, (n, 24)).astype(dtype)
            q = jax.device_put(q_np)
            t0 = time.perf_counter()
            _fingertip_poses_core.lower(*arrs, q, g.side).compile()
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(jaxhand.fingertip_poses(g, q))
            first_s = time.perf_counter() - t0
            t_jax = best_of(lambda: jax.block_until_ready(jaxhand.fingertip_poses(g, q)), args.repeats)
            # the same into a reused buffer: each answer given back as the next call's out
            answer = [jaxhand.fingertip_poses(g, q)]

            def into():
                answer[0] = jax.block_until_ready(jaxhand.fingertip_poses(g, q, out=answer[0]))

            into()  # its program (one per shape)
            t_into = best_of(into, args.repeats)
            del answer
            t_xla = float("nan")
            if dtype == np.float32:
                jax.block_until_ready(xla_path(*arrs, q))
                t_xla = best_of(lambda: jax.block_until_ready(xla_path(*arrs, q)), args.repeats)
            reps = max(1, min(args.repeats, int(2e6 // max(n, 1))))
            t_np = best_of(lambda: tip_poses(*arrs, q_np), reps if n <= 100_000 else 1)
            rows.append((np.dtype(dtype).name, n, compile_s, first_s, n / t_jax, n / t_np, t_np / t_jax, n / t_xla,
                         n / t_into))
    frames = _every_frame(g64, rng, [n for n in args.sizes if n in (1, 100_000)], args.repeats)
    print(f"jaxhand {jaxhand.__version__}, jax {jax.__version__}, backend {jax.default_backend()}, "
          f"{jax.device_count()} device(s)")
    print(f"native float32 kernel: {'in use' if status.available else 'NOT in use'} ({status.reason}; "
          f"{status_s:.2f} s)")
    print(f"{'dtype':8s} {'batch':>9s} {'compile s':>10s} {'first s':>8s} {'jaxhand /s':>11s} {'numpy /s':>10s} "
          f"{'ratio':>6s} {'xla path /s':>12s} {'out= /s':>10s}")
    for d, n, c, f, a, b, r, x, o in rows:
        xs = f"{x:12.3e}" if np.isfinite(x) else f"{'-':>12s}"
        print(f"{d:8s} {n:9d} {c:10.3f} {f:8.3f} {a:11.3e} {b:10.3e} {r:6.1f} {xs} {o:10.3e}")
    figures = []
    kernel = "native kernel" if status.available else "XLA path (no native kernel)"
    for d, n, c, f, a, b, _r, x, o in rows:
        what = f"FK fingertip poses, {kernel if d == 'float32' else 'XLA path'}"
        peer = "NumPy DH chain"
        if n == 1:  # one hand: the time of a call is the figure
            figures.append(figure(f"fk.{d}.1", what, 1e6 / a, "us", batch=1, dtype=d, first_s=f, compile_s=c,
                                  peer=peer, peer_value=1e6 / b))
        else:
            figures.append(figure(f"fk.{d}.{size_key(n)}", what, a, "hands/s", batch=n, dtype=d,
                                  first_s=f, compile_s=c, peer=peer, peer_value=b))
            if d == "float32":  # float64's XLA path is bound by its arithmetic, not by fresh memory
                figures.append(figure(f"fk.into.{d}.{size_key(n)}", f"{what}, into a reused buffer (out=)", o,
                                      "hands/s", batch=n, dtype=d, peer=peer, peer_value=b))
    print(f"\nforward_kinematics, all 24 frames\n{'dtype':8s} {'batch':>9s} {'first s':>8s} {'jaxhand /s':>11s} "
          f"{'numpy /s':>10s} {'ratio':>6s}")
    for d, n, f, a, b in frames:
        print(f"{d:8s} {n:9d} {f:8.3f} {a:11.3e} {b:10.3e} {a / b:6.1f}")
        path = "native kernel" if d == "float32" and jaxhand.native_kernel_status().available else "XLA"
        what, peer = f"forward_kinematics, all 24 frames ({path})", "NumPy DH chain, 24 frames"
        if n == 1:
            figures.append(figure(f"fk.frames.{d}.1", what, 1e6 / a, "us", batch=1, dtype=d, first_s=f, peer=peer,
                                  peer_value=1e6 / b))
        else:
            figures.append(figure(f"fk.frames.{d}.{size_key(n)}", what, a, "hands/s", batch=n, dtype=d, first_s=f,
                                  peer=peer, peer_value=b))
    write_json(args.json, figures)


def _every_frame(g64, rng, sizes, repeats):
    """``forward_kinematics`` rows: ``(dtype, batch, first call s, hands/s, NumPy hands/s)``."""
    rows = []
    for dtype in (np.float32, np.float64):
        g = g64.astype(dtype)
        arrs = tuple(np.asarray(x, dtype) for x in (g.thumb_lengths, g.finger_lengths, g.bases))
        for n in sizes:
            q = jax.device_put(rng.uniform(-1.5, 1.5, (n, 24)).astype(dtype))
            t0 = time.perf_counter()
            jax.block_until_ready(jaxhand.forward_kinematics(g, q))
            first_s = time.perf_counter() - t0
            t_jax = best_of(lambda: jax.block_until_ready(jaxhand.forward_kinematics(g, q)), repeats)
            q_np = np.asarray(q)
            t_np = best_of(lambda: joint_frames(*arrs, q_np), max(1, min(repeats, int(2e5 // n))))
            rows.append((np.dtype(dtype).name, n, first_s, n / t_jax, n / t_np))
    return rows


if __name__ == "__main__":
    main()
