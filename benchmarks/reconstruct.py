"""Reconstruction plus fingertip error, frames per second, beside a NumPy baseline.

Run: python benchmarks/reconstruct.py [--sizes 1000 100000 1000000] [--repeats 10] [--json PATH]
     python benchmarks/reconstruct.py --file-frames 10000000   # streams a 10M-frame CSV
The in-memory table compares jaxhand.reconstruct (float32, jitted) with the same
computation in NumPy (expand, then a vectorised DH chain for both postures). The file
run writes a CSV of that many frames, then times `jaxhand reconstruct` on it and reports
peak memory.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxhand

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from oracle import tip_poses  # noqa: E402
from _timing import best_of, figure, size_key, write_json  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 100_000, 1_000_000])
    ap.add_argument("--file-frames", type=int, default=0, help="also stream a CSV with this many frames")
    ap.add_argument("--repeats", type=int, default=10,
                    help="timed calls after the first, the best kept (the first few after a compile run "
                         "1.5-2.5x slower on this host: fresh pages, a cold allocator)")
    ap.add_argument("--json", help="also write the figures here (benchmarks/run.py)")
    args = ap.parse_args(argv)
    hand = jaxhand.HandGeometry.default().astype(jnp.float32)
    d = jaxhand.reduced_description("circular-9")
    arrs = tuple(np.asarray(x, np.float32) for x in (hand.thumb_lengths, hand.finger_lengths, hand.bases))
    rng = np.random.default_rng(0)
    print(f"{'batch':>9s} {'first s':>8s} {'jaxhand frames/s':>17s} {'numpy frames/s':>15s} {'ratio':>6s}")
    figures = []
    for n in args.sizes:
        q = np.clip(np.asarray(d.expand(rng.uniform(0, 0.5, (n, 9)))) + rng.normal(0, 0.03, (n, 24)),
                    *jaxhand.joint_limits()).astype(np.float32)
        qj = jax.device_put(q)
        t0 = time.perf_counter()
        jax.block_until_ready(jaxhand.reconstruct(hand, d, qj))
        first = time.perf_counter() - t0
        best = best_of(lambda: jax.block_until_ready(jaxhand.reconstruct(hand, d, qj)), args.repeats)
        m = min(n, 100_000)
        t0 = time.perf_counter()
        z = q[:m, d.indices]
        q_rec = z @ np.asarray(d.matrix, np.float32).T
        _err = np.linalg.norm(tip_poses(*arrs, q[:m])[..., :3, 3] - tip_poses(*arrs, q_rec)[..., :3, 3], axis=-1)
        t_np = (time.perf_counter() - t0) / m
        print(f"{n:9d} {first:8.2f} {n / best:17.3e} {1 / t_np:15.3e} {(1 / t_np and (n / best) * t_np):6.1f}")
        figures.append(figure(f"reconstruct.float32.{size_key(n)}", "reconstruct circular-9 + fingertip errors",
                              n / best, "frames/s", batch=n, dtype="float32", first_s=first, peer="NumPy",
                              peer_value=1 / t_np))
    write_json(args.json, figures)
    if args.file_frames:
        from jaxhand.io import write_postures_csv

        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / "big.csv"
            t0 = time.perf_counter()
            with open(src, "w") as fh:
                fh.write(",".join(jaxhand.JOINT_NAMES) + "\n")
                for start in range(0, args.file_frames, 1_000_000):
                    k = min(1_000_000, args.file_frames - start)
                    block = np.degrees(np.asarray(d.expand(rng.uniform(0, 0.5, (k, 9)))))
                    np.savetxt(fh, block, delimiter=",", fmt="%.3f")
            print(f"\nwrote {args.file_frames} frames ({src.stat().st_size / 1e9:.2f} GB) in {time.perf_counter() - t0:.0f} s")
            from jaxhand.cli import main as cli

            t0 = time.perf_counter()
            cli(["reconstruct", str(src), str(Path(tmp) / "out.csv"), "--no-progress", "--chunk", "131072"])
            dt = time.perf_counter() - t0
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"streamed in {dt:.0f} s ({args.file_frames / dt:.0f} frames/s, CSV parsing and writing included); "
                  f"peak RSS {peak:.0f} MB")
            del write_postures_csv
            os.sync()


if __name__ == "__main__":
    main()
