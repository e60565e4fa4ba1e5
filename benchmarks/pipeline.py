"""One glove frame at a time: record bytes -> angles -> 9-DoF description -> fingertips.

Run: python benchmarks/pipeline.py [--frames 2000] [--json PATH]

The real-time loop of a teleoperation or haptics user, timed per frame over a stream of
22-sensor records (JAX's defaults: float32): parse the record (``RecordParser``), raw
counts to joint angles (``SensorCalibration.apply``), project onto circular-9, expand back
to 24 angles, and the fingertip positions: through ``RealTimeHand`` (the figure), and
through the public ``ReducedDescription.project``/``expand`` and ``fingertip_positions``
on one frame each. Baseline in the same run: the same chain in plain NumPy (the parser
shared; matrix products and tests/oracle.py's DH chain).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

import jaxhand
from jaxhand.glove import RecordParser, calibration_from_gains, encode_record
from _timing import figure, median_call, write_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from oracle import tip_poses  # noqa: E402


def _stream(n, seed=0):
    rng = np.random.default_rng(seed)
    raw = rng.integers(40, 220, (n, 22))
    return [encode_record(r, head="S") for r in raw]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--json", help="also write the figures here (benchmarks/run.py)")
    args = ap.parse_args(argv)
    hand = jaxhand.HandGeometry.default()
    desc = jaxhand.reduced_description("circular-9")
    cal = calibration_from_gains(22, np.full(22, 0.5), np.full(22, 128.0))
    records = _stream(args.frames)
    parser = RecordParser(22, heads="S")

    t0 = time.perf_counter()
    rt = jaxhand.RealTimeHand(hand)

    def jaxhand_step(data):
        (rec,) = parser.feed(data)
        q = cal.apply(rec.raw)
        return rt.fingertip_positions(rt.expand(rt.project(q, desc), desc))

    jaxhand_step(records[0])
    first = time.perf_counter() - t0
    t_jax = median_call(jaxhand_step, records)

    def public_step(data):
        (rec,) = parser.feed(data)
        q = cal.apply(rec.raw)
        z = desc.project(q)
        return jax.block_until_ready(jaxhand.fingertip_positions(hand, desc.expand(z)))

    t0 = time.perf_counter()
    public_step(records[0])
    first_public = time.perf_counter() - t0
    t_public = median_call(public_step, records)

    arrs = tuple(np.asarray(x) for x in (hand.thumb_lengths, hand.finger_lengths, hand.bases))
    A, pinv, offset = (np.asarray(x) for x in (desc.matrix, desc.pinv, desc.offset))

    def numpy_step(data):
        (rec,) = parser.feed(data)
        q = cal.apply(rec.raw)
        z = (q - offset) @ pinv.T
        return tip_poses(*arrs, (z @ A.T + offset)[None])[0, :, :3, 3]

    t_np = median_call(numpy_step, records)
    np.testing.assert_allclose(jaxhand_step(records[0]), numpy_step(records[0]), atol=1e-5)  # the same answer
    np.testing.assert_allclose(public_step(records[0]), numpy_step(records[0]), atol=1e-5)
    t_parse = median_call(parser.feed, records)
    print(f"jaxhand {jaxhand.__version__}, jax {jax.__version__}, {jax.default_backend()}, "
          f"{np.dtype(hand.bases.dtype).name}")
    print(f"glove record -> angles -> circular-9 -> 24 angles -> fingertips, one frame at a time, "
          f"median of {args.frames} frames:")
    print(f"  jaxhand RealTimeHand {t_jax * 1e6:8.1f} us/frame (first frame {first:.2f} s, compile included)")
    print(f"  jaxhand public calls {t_public * 1e6:8.1f} us/frame (first frame {first_public:.2f} s)")
    print(f"  numpy                {t_np * 1e6:8.1f} us/frame  (ratio {t_np / t_jax:.2f})")
    print(f"  of which parsing the record: {t_parse * 1e6:.1f} us")
    dtype = np.dtype(hand.bases.dtype).name
    write_json(args.json, [
        figure("pipeline.glove.1", "glove record -> angles -> 9-DoF -> fingertips, per frame, RealTimeHand",
               t_jax * 1e6, "us", batch=1, dtype=dtype, first_s=first, peer="the same steps in NumPy",
               peer_value=t_np * 1e6, note=f"parsing {t_parse * 1e6:.1f} us of it"),
        figure("pipeline.glove.public.1", "the same, public calls (project, expand, fingertip_positions)",
               t_public * 1e6, "us", batch=1, dtype=dtype, first_s=first_public, peer="the same steps in NumPy",
               peer_value=t_np * 1e6)])


if __name__ == "__main__":
    main()
