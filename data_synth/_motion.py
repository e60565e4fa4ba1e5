"""Pieces every synthetic trajectory shares: the recording record, grasp cycles, smooth noise."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxhand import CouplingTable


@dataclass
class GraspRecording:
    """Ground-truth joint trajectories. ``q (N, 24)`` radians, ``time (N,)`` seconds."""

    q: np.ndarray
    time: np.ndarray
    grasp: str
    rate_hz: float
    seed: int
    table: CouplingTable | None
    deviation_deg: float
    phase: np.ndarray  # (N,) 0 open, 1 closing, 2 hold, 3 releasing
    wrist: np.ndarray  # (N, 2) wrist pitch and yaw, radians (not part of the 24-DoF model)
    pinch_finger: np.ndarray | None = None  # (N,) finger index touched by the thumb, -1 none
    info: dict = field(default_factory=dict)


def _min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _cycle_profile(n, rng):
    """(n,) activation 0..1..0 and phase labels for one grasp cycle of n frames."""
    w = 0.12 + 0.52 * rng.dirichlet([2.0, 3.0, 4.0, 3.0])  # open, close, hold, release; each >= 12 %
    b = np.concatenate([[0], np.cumsum(np.round(w * n).astype(int))])
    b[-1] = n
    t = np.arange(n)
    act = np.zeros(n)
    phase = np.zeros(n, int)
    for k in range(4):
        m = (t >= b[k]) & (t < b[k + 1])
        phase[m] = k
        span = max(b[k + 1] - b[k], 1)
        s = (t[m] - b[k]) / span
        act[m] = [np.zeros_like(s), _min_jerk(s), np.ones_like(s), 1 - _min_jerk(s)][k]
    return act, phase


def _next_cycle(rng, cycle_seconds, rate_hz, remaining):
    """Activation and phase of the next grasp cycle; the last cycle is cut, not compressed."""
    n_full = max(int(rng.uniform(*cycle_seconds) * rate_hz), 4)
    n = min(n_full, remaining)
    act, ph = _cycle_profile(n_full, rng)
    return n, act[:n], ph[:n]


def _smooth_noise(rng, n, dims, sd, corr_frames):
    """Gaussian noise low-passed over ~corr_frames frames, scaled to SD ``sd``."""
    if sd == 0:
        return np.zeros((n, dims))
    x = rng.standard_normal((n + 4 * corr_frames, dims))
    k = np.exp(-0.5 * (np.arange(-2 * corr_frames, 2 * corr_frames + 1) / max(corr_frames, 1)) ** 2)
    k /= np.sqrt(np.sum(k**2))
    y = np.stack([np.convolve(x[:, d], k, mode="valid")[:n] for d in range(dims)], 1)
    return y * sd
