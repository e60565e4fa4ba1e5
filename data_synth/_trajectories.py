"""Smooth, plausible grasp trajectories with known coupling ratios.

A recording is a sequence of grasp cycles: open hand -> close on an object -> hold ->
release. The independent joints of a coupling table follow minimum-jerk profiles between
an open posture and a grasp posture drawn per cycle (object size varies, so does the
flexion); the dependent joints follow the table's relations exactly, plus optional
smooth per-frame deviations of a chosen size. Everything stays within the active joint
ranges (the feasible range of each independent joint is shrunk so that no dependent
leaves its range).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from jaxhand import JOINT_NAMES, CouplingTable, ReducedDescription, coupling_table, joint_limits

from ._motion import GraspRecording, _min_jerk, _next_cycle, _smooth_noise  # noqa: F401 (GraspRecording re-exported)

GRASP_KINDS = ("circular", "prismatic", "pinch", "free")
GraspKind = Literal["circular", "prismatic", "pinch", "free"]



def feasible_box(desc: ReducedDescription, lower, upper, margin=0.0):
    """Per-independent-joint interval keeping every joint it drives within [lower, upper]."""
    A = np.asarray(desc.matrix)
    b = np.asarray(desc.offset)
    lo = np.full(desc.k, -np.inf)
    hi = np.full(desc.k, np.inf)
    for j in range(A.shape[0]):
        cols = np.flatnonzero(np.abs(A[j]) > 0)
        if len(cols) != 1:
            continue
        c, a = cols[0], A[j, cols[0]]
        m = np.broadcast_to(margin, (A.shape[0],))[j]
        l, u = (lower[j] + m - b[j]) / a, (upper[j] - m - b[j]) / a
        if a < 0:
            l, u = u, l
        lo[c], hi[c] = max(lo[c], l), min(hi[c], u)
    if np.any(lo > hi):
        bad = [desc.names[i] for i in np.flatnonzero(lo > hi)]
        raise ValueError(f"no posture satisfies the coupling table within the joint limits for: {', '.join(bad)}")
    return lo, hi


def grasp_recording(geometry, grasp: GraspKind = "circular", frames: int = 2000, rate_hz: float = 100.0, seed: int = 0,
                    couplings: CouplingTable | None = None, deviation_deg: float = 0.0,
                    cycle_seconds: tuple[float, float] = (2.0, 4.0)) -> GraspRecording:
    """Ground-truth grasp trajectories for one hand.

    Args:
        geometry: the user's ``HandGeometry`` (used by pinch grasps).
        grasp: ``"circular"``, ``"prismatic"`` (Tables IV/V), ``"pinch"`` (thumb tip on a
            fingertip, exact), or ``"free"`` (all 24 joints move independently).
        couplings: the coupling table to generate from (default: the grasp's paper table;
            ratios can be set with ``CouplingTable.with_ratios``).
        deviation_deg: SD of smooth per-frame deviations from the couplings, degrees.
    """
    if grasp not in GRASP_KINDS:
        raise ValueError(f"unknown grasp {grasp!r}; expected one of {', '.join(GRASP_KINDS)}")
    if frames < 1 or rate_hz <= 0:
        raise ValueError("frames must be >= 1 and rate_hz > 0")
    if grasp == "pinch":
        from ._pinch import pinch_recording

        return pinch_recording(geometry, frames, rate_hz, seed, deviation_deg, cycle_seconds)
    rng = np.random.default_rng(seed)
    lim = joint_limits("active")
    lower, upper = lim.lower, lim.upper
    dev = np.radians(deviation_deg)
    if grasp == "free":
        table = None
        desc = ReducedDescription(JOINT_NAMES, np.eye(24), None, "free")
    else:
        table = couplings if couplings is not None else coupling_table(grasp)
        desc = ReducedDescription.from_table(table)
    # deviation per joint: the chosen size, but at most 8 % of the joint's range (a 2-degree
    # wobble is nothing for a PIP and half the range of an index CMC); postures keep 3 SD
    # from the limits so that clipping does not bias the couplings
    dev_j = np.minimum(dev, 0.08 * (upper - lower))
    cmc = [j for j, n in enumerate(JOINT_NAMES) if n.endswith("cmc_flex")]
    dev_j[cmc] = dev_j[cmc].min()  # one deviation size along the palm-arch chain
    lo, hi = feasible_box(desc, lower, upper, margin=3 * dev_j)
    # open posture: near the open end of each range; grasp posture: drawn per cycle
    z_open_c = lo + 0.15 * (hi - lo) * np.where(lo < 0, 1.0, 0.3)
    z_open_c = np.clip(np.where((lo < 0) & (hi > 0), 0.0, z_open_c), lo, hi)
    z = np.zeros((frames, desc.k))
    phase = np.zeros(frames, int)
    t = 0
    n_cycles = 0
    while t < frames:
        n, act, ph = _next_cycle(rng, cycle_seconds, rate_hz, frames - t)
        size = rng.uniform(0.25, 0.95)  # 1 = smallest object (most flexion)
        z_grasp = lo + (hi - lo) * np.clip(size + 0.1 * rng.standard_normal(desc.k), 0.05, 0.95)
        z_open = np.clip(z_open_c + 0.03 * (hi - lo) * rng.standard_normal(desc.k), lo, hi)
        seg = z_open + act[:, None] * (z_grasp - z_open)
        # the open phase eases from where the previous cycle ended (no jump between cycles)
        z_prev = z[t - 1] if t > 0 else z_open
        opening = np.flatnonzero(ph == 0)
        if len(opening):
            s_open = _min_jerk((np.arange(len(opening)) + 1) / len(opening))
            seg[opening] = z_prev + s_open[:, None] * (z_open - z_prev)
        else:
            seg[0] = 0.5 * (seg[0] + z_prev)
        z[t:t + n] = seg
        phase[t:t + n] = ph
        t += n
        n_cycles += 1
    q = z @ np.asarray(desc.matrix).T + np.asarray(desc.offset)[None]
    if dev > 0:
        dep = np.array([j not in set(desc.indices.tolist()) for j in range(24)])
        noise = _smooth_noise(rng, frames, 24, 1.0, max(int(0.05 * rate_hz), 1))
        q = q + noise * (dev_j * dep)[None]
    q = np.clip(q, lower, upper)
    time = np.arange(frames) / rate_hz
    wrist = np.radians(10.0) * np.stack([np.sin(2 * np.pi * 0.13 * time + rng.uniform(0, 6)),
                                         0.5 * np.sin(2 * np.pi * 0.07 * time + rng.uniform(0, 6))], 1)
    return GraspRecording(q, time, grasp, rate_hz, seed, table, deviation_deg, phase, wrist,
                          info={"cycles": n_cycles})
