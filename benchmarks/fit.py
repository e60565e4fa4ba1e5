"""Fitting speed: link-length calibration on 10,000 frames of markers, and an emcee run of
32 walkers x 5,000 steps on a 20-relation table with 10,000 frames.

Run: python benchmarks/fit.py [--json PATH]; --fresh VARIANT times one calibration variant alone
(first call, again), as the rows timed in a fresh process do
Baselines in the same run: scipy.optimize.least_squares on the same calibration problem
(NumPy residuals), and emcee with a plain NumPy log-probability over all frames.
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import data_synth  # noqa: E402
import fitting  # noqa: E402
import jaxhand  # noqa: E402
from _timing import figure, write_json  # noqa: E402
from jaxhand import CouplingTable, Relation, coupling_table  # noqa: E402


def table20():
    extra = [Relation("middle_dip_flex", "index_dip_flex", 1.0), Relation("ring_dip_flex", "little_dip_flex", 1.0),
             Relation("little_mcp_abd", "index_mcp_abd", -1.0), Relation("thumb_ip_flex", "index_dip_flex", 0.5),
             Relation("little_cmc_flex", "little_dip_flex", 0.1)]
    return CouplingTable([*coupling_table("circular"), *extra], "circular+5")


def marker_recording():
    """The calibration benchmarks' person and 10,000 frames of fingertip markers."""
    user = data_synth.sample_users(1, 3)[0]
    rec = data_synth.grasp_recording(user.geometry, "free", 10_000, seed=1)
    m, _ = data_synth.marker_positions(user.geometry, rec.q, seed=2)
    return user, rec, m


def starting_hand(user):
    """The benchmarks' starting hand: the person's measured length and breadth."""
    return jaxhand.HandGeometry.from_hand_size(user.hand_length, user.hand_breadth, user.side)


def timed_calibrations(q, markers, **kwargs):
    """``calibrate_geometry`` twice: ``(first s, again s, the second fit)``; ``q`` None
    where ``kwargs`` give raw glove counts."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = time.perf_counter()
        fitting.calibrate_geometry(q, markers=markers, **kwargs)
        first = time.perf_counter() - t
        t = time.perf_counter()
        f = fitting.calibrate_geometry(q, markers=markers, **kwargs)
        return first, time.perf_counter() - t, f


def glove_counts(user, q):
    """The benchmarks' 22-sensor CyberGlove counts of ``q`` and a starting calibration
    known to 5 % (gains) and 3 counts (offsets), as from reference postures."""
    from jaxhand.glove import calibration_from_gains

    glove = data_synth.CyberGloveModel(22, side=user.side, seed=16)
    q = glove.representable(q)
    rng = np.random.default_rng(5)
    start = calibration_from_gains(22, glove.gains * (1 + 0.05 * rng.standard_normal(22)),
                                   glove.offsets + 3 * rng.standard_normal(22), glove.thumb_cross, user.side)
    return q, glove.to_raw(q, seed=8), start


# calibrations timed in a fresh process of their own (this one has compiled the plain
# fit, whose programs they partly share): option -> what its row says
FRESH = {
    "default": "no starting hand, the hand-size search included",
    "fit_bases": "fit_bases, starting hand given",
    "fit_marker_frame": "fit_marker_frame, starting hand given",
    "fit_sensors": "fit_sensors (22 glove sensors' gains and offsets with the lengths, raw counts), "
                   "starting hand given",
}


def _fresh_options(variant, user):
    """``calibrate_geometry``'s options for a ``FRESH`` variant: its defaults, or the
    person's hand size as the start and the variant's option on."""
    if variant == "default":
        return {}
    return {"initial": starting_hand(user), variant: True}


def _calibration_in_a_fresh_process(variant):
    """First call and again (s) of a ``FRESH`` variant, in a new process: this script with
    ``--fresh VARIANT``."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, __file__, "--fresh", variant], capture_output=True, text=True, check=True)
    first, again = map(float, out.stdout.split()[-2:])
    return first, again


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", help="also write the figures here (benchmarks/run.py)")
    ap.add_argument("--fresh", choices=sorted(FRESH),
                    help="only time this calibration variant (first call, again; s) and print both")
    args = ap.parse_args(argv)
    user, rec, m = marker_recording()
    if args.fresh == "fit_sensors":  # the glove's counts of the same postures, markers where they put the hand
        q, raw, start = glove_counts(user, rec.q)
        m, _ = data_synth.marker_positions(user.geometry, q, seed=2)
        first, again, _ = timed_calibrations(None, m, raw=raw, sensors=start, **_fresh_options(args.fresh, user))
        print(first, again)
        return
    if args.fresh:
        first, again, _ = timed_calibrations(rec.q, m, **_fresh_options(args.fresh, user))
        print(first, again)
        return
    init = starting_hand(user)
    first, again, f = timed_calibrations(rec.q, m, initial=init)
    fresh = {variant: _calibration_in_a_fresh_process(variant) for variant in FRESH}
    from scipy.optimize import least_squares
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from oracle import tip_poses

    bases = np.asarray(init.bases)
    ok = np.isfinite(m).all(-1)

    def res(theta):
        p = tip_poses(theta[:3] / 1000, theta[3:].reshape(4, 4) / 1000, bases, rec.q)[..., :3, 3]
        return np.where(ok[..., None], (p - np.nan_to_num(m)) * 1000, 0).ravel()

    x0 = np.concatenate([np.asarray(init.thumb_lengths), np.asarray(init.finger_lengths).ravel()]) * 1000
    t = time.perf_counter()
    least_squares(res, x0, xtol=1e-10)
    t_sp = time.perf_counter() - t
    print(f"calibrate_geometry, 10,000 frames of markers: {first:.1f} s first call (compile included), "
          f"{again:.2f} s again; scipy least_squares (NumPy FK): {t_sp:.1f} s; residual {f.residual_rms_mm['markers']:.2f} mm")
    for variant, (first_v, again_v) in fresh.items():
        print(f"the same, {FRESH[variant]}, a fresh process: {first_v:.1f} s first call, "
              f"{again_v:.2f} s again")

    t20 = table20()
    table = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): 1 / 0.35})
    q = data_synth.grasp_recording(user.geometry, "circular", 10_000, seed=4, couplings=table, deviation_deg=2.0).q
    q = q + np.random.default_rng(0).normal(0, 0.01, q.shape)  # every relation has a residual
    t = time.perf_counter()
    p = fitting.sample_couplings(q, t20)  # the defaults: one small ensemble per relation, until 50 tau
    t_mc = time.perf_counter() - t
    import emcee

    idx = [(jaxhand.joint_index(r.dependent), jaxhand.joint_index(r.independent)) for r in t20]

    def lp_numpy(th):
        return -sum(0.5 * len(q) * np.log(np.sum((q[:, d] - r * q[:, i]) ** 2)) for (d, i), r in zip(idx, th))

    s = emcee.EnsembleSampler(32, len(t20), lp_numpy, moves=emcee.moves.GaussianMove(1e-6))
    t = time.perf_counter()
    s.run_mcmc(p.chain[-1], 100)
    t_np = (time.perf_counter() - t) * 50
    print(f"emcee with its defaults ({p.walkers} walkers x {p.steps} steps per relation), 20 relations, "
          f"10,000 frames: {t_mc:.1f} s, max tau {p.tau.max():.1f} steps ({p.message}); NumPy per-frame "
          f"log-prob baseline (one 20-parameter ensemble): {t_np:.0f} s for 5,000 steps (extrapolated from 100), "
          f"{t_np / t_mc:.0f}x slower")
    write_json(args.json, [
        figure("calibrate_geometry.float64.1e4", "calibrate_geometry, 10,000 frames of markers (again)", again, "s",
               batch=10_000, dtype="float64", first_s=first, peer="scipy least_squares, NumPy FK", peer_value=t_sp,
               note=f"residual {f.residual_rms_mm['markers']:.2f} mm"),
        *(figure(f"calibrate_geometry.{variant}.float64.1e4", f"calibrate_geometry, {what} (again)", fresh[variant][1], "s",
                 batch=10_000, dtype="float64", first_s=fresh[variant][0],
                 **({"peer": "scipy least_squares, NumPy FK", "peer_value": t_sp} if variant == "default" else {}))
          for variant, what in FRESH.items()),
        figure("sample_couplings.20.1e4", "sample_couplings, 20 relations, 10,000 frames (defaults)", t_mc, "s",
               batch=10_000, dtype="float64", peer="emcee, NumPy log-prob, one 20-parameter ensemble (5,000 steps)",
               peer_value=t_np, success=float(p.converged),
               note=f"max tau {p.tau.max():.1f}, {p.steps} steps: {p.message}"),
    ])


if __name__ == "__main__":
    main()
