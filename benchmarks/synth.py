"""Time to generate synthetic data: one million frames of a grasp recording (plus glove bytes).

Run: python benchmarks/synth.py [--frames 1000000]
Baseline in the same run: drawing the same number of frames from the coupling table
with plain NumPy (no cycles, no smoothing, no limits), the floor any generator pays.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import data_synth
import jaxhand


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=1_000_000)
    args = ap.parse_args(argv)
    user = data_synth.sample_users(1, 0)[0]
    glove = data_synth.CyberGloveModel(22, seed=1)
    rows = []
    for grasp in ("circular", "prismatic", "free"):
        t = time.perf_counter()
        rec = data_synth.grasp_recording(user.geometry, grasp, args.frames, seed=1, deviation_deg=2.0)
        t_rec = time.perf_counter() - t
        t = time.perf_counter()
        glove.to_raw(rec.q, rec.wrist)
        t_raw = time.perf_counter() - t
        rows.append((grasp, t_rec, t_raw))
    d = jaxhand.reduced_description("circular-9")
    t = time.perf_counter()
    z = np.random.default_rng(0).uniform(0, 0.5, (args.frames, 9))
    _ = z @ np.asarray(d.matrix).T
    t_base = time.perf_counter() - t
    print(f"{args.frames} frames per recording")
    print(f"{'grasp':10s} {'trajectory s':>13s} {'glove bytes s':>14s} {'total s':>8s} {'vs numpy floor':>15s}")
    for g, a, b in rows:
        print(f"{g:10s} {a:13.2f} {b:14.2f} {a + b:8.2f} {(a + b) / t_base:14.1f}x")
    print(f"numpy floor (random z @ A.T): {t_base:.2f} s")


if __name__ == "__main__":
    main()
