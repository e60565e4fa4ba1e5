"""Pinch recordings: the thumb tip touches another fingertip, exactly, in the ground truth."""

from __future__ import annotations

import numpy as np

import jaxhand
from jaxhand import joint_limits

from ._motion import GraspRecording, _next_cycle, _smooth_noise

_PARTNERS = (1, 2)  # index and middle pinches
CONTACT_TOL_M = 1e-7


def _finger_pinch_posture(rng, finger):
    q = np.zeros(24)
    o = 4 + 5 * (finger - 1)
    pip = np.radians(rng.uniform(40, 85))
    q[o + 0] = np.radians(rng.uniform(0, 3))
    q[o + 1] = np.radians(rng.uniform(-5, 10))
    q[o + 2] = np.radians(rng.uniform(40, 75))
    q[o + 3] = pip
    q[o + 4] = pip * rng.uniform(0.3, 0.7)
    return q


def pinch_recording(geometry, frames, rate_hz, seed, deviation_deg=0.0, cycle_seconds=(2.0, 4.0)) -> GraspRecording:
    rng = np.random.default_rng(seed)
    lim = joint_limits("active")
    q = np.zeros((frames, 24))
    phase = np.zeros(frames, int)
    partner = np.full(frames, -1)
    thumb_open = np.radians([5.0, 5.0, 5.0, 5.0])
    t = 0
    cycles = 0
    while t < frames:
        n, act, ph = _next_cycle(rng, cycle_seconds, rate_hz, frames - t)
        f = int(rng.choice(_PARTNERS))
        for _attempt in range(20):
            q_f = _finger_pinch_posture(rng, f)
            tip = np.asarray(jaxhand.fingertip_positions(geometry, q_f))[f]
            targets = np.zeros((1, 5, 3))
            targets[0, 0] = tip
            mask = np.array([True, False, False, False, False])
            prior = q_f.copy()
            prior[:4] = np.radians([20.0, 30.0, 30.0, 20.0])
            r = jaxhand.solve_ik(geometry, targets, mask=mask, prior=prior[None], prior_weight=1e-7, iterations=60,
                                 tol_mm=CONTACT_TOL_M * 1000)
            if bool(np.asarray(r.converged)[0]):
                q_contact = np.asarray(r.q)[0].copy()
                q_contact[4:] = q_f[4:]
                break
        else:
            raise RuntimeError("could not find a reachable pinch for this hand")
        q_open = np.zeros(24)
        q_open[:4] = thumb_open
        q_open[4:] = lim.clip(0.3 * q_f)[4:]
        q[t:t + n] = q_open + act[:, None] * (q_contact - q_open)
        contact = act >= 1.0 - 1e-12
        partner[t:t + n] = np.where(contact, f, -1)
        phase[t:t + n] = ph
        t += n
        cycles += 1
    if deviation_deg > 0:
        q[:, 4:] += _smooth_noise(rng, frames, 20, np.radians(deviation_deg), max(int(0.05 * rate_hz), 1))
        q = lim.clip(q)
    # re-solve the thumb on every contact frame (batched) so the contact stays exact
    idx = np.flatnonzero(partner >= 0)
    if len(idx):
        tips = np.asarray(jaxhand.fingertip_positions(geometry, q[idx]))
        targets = np.zeros((len(idx), 5, 3))
        targets[:, 0] = tips[np.arange(len(idx)), partner[idx]]
        mask = np.array([True, False, False, False, False])
        r = jaxhand.solve_ik(geometry, targets, mask=mask, q0=q[idx], prior=q[idx], prior_weight=1e-7, iterations=40,
                             tol_mm=CONTACT_TOL_M * 1000)
        q[idx, :4] = lim.clip(np.asarray(r.q, dtype=float))[:, :4]  # solved in float32 without x64
        ok = np.asarray(r.converged)
        partner[idx[~ok]] = -1  # a frame whose contact could not be kept exact is not labelled a pinch
    time = np.arange(frames) / rate_hz
    wrist = np.zeros((frames, 2))
    return GraspRecording(q, time, "pinch", rate_hz, seed, None, deviation_deg, phase, wrist, partner,
                          info={"cycles": cycles, "contact_tolerance_m": CONTACT_TOL_M})
