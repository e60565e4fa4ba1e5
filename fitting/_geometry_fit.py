"""Per-user link-length calibration by nonlinear least squares.

Parameters (millimetres internally, for conditioning): the 19 link lengths, optionally
the 15 base-position offsets, the 6 parameters of the rigid transform between the
marker (mocap) frame and the wrist frame, and, from raw glove counts, each sensor's gain
(per cent change) and offset (counts) jointly with the lengths. Data, in any mix:

* fingertip markers ``(N, 5, 3)`` metres (NaN where occluded), noise ``marker_sd_mm``;
* pinch frames, where the thumb tip touches another fingertip (``contact_mm`` apart);
  pinches fix shape but not scale, so they need a scale anchor:
* a measured hand length (wrist crease to middle fingertip) with its uncertainty;
* anthropometric priors from hand length and breadth (Buchholz fractions, ``prior_sd``).

Solved with jaxhand's Levenberg-Marquardt (``jaxhand.least_squares``, on the core of
``solve_ik``), or with ``method="lbfgsb"`` jaxopt's bounded L-BFGS-B, which keeps every
length within ``bounds`` times its start. Standard errors and correlations come from the
Jacobian at the optimum; parameters the data cannot determine are named, not given a
number.
"""

from __future__ import annotations

from typing import Literal

import functools
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand import (FINGERS, LINK_NAMES, HandGeometry, Side, fingertip_positions, forward_kinematics, jit,
                     least_squares, value_checks)
from jaxhand.glove import sensor_to_joint_matrix, with_gains

from ._sensor_fit import postures_from_counts, refined_sensor_maps
from ._warnings import IdentifiabilityWarning

LENGTH_NAMES = list(LINK_NAMES)
BASE_NAMES = [f"{f}_base_{a}" for f in FINGERS for a in "xyz"]
FRAME_NAMES = ["marker_rot_x", "marker_rot_y", "marker_rot_z", "marker_t_x", "marker_t_y", "marker_t_z"]


def _rodrigues(w, xp=jnp):
    th = xp.sqrt(xp.sum(w * w) + 1e-30)
    k = w / th
    K = xp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=w.dtype)
    return xp.eye(3, dtype=w.dtype) + xp.sin(th) * K + (1 - xp.cos(th)) * (K @ K)


def _sensor_param_names(sensors) -> list[str]:
    return [f"{s}_gain_pct" for s in sensors] + [f"{s}_offset_counts" for s in sensors]


@dataclass
class GeometryFit:
    """Result of ``calibrate_geometry``.

    ``values_mm``/``stderr_mm`` hold the geometric parameters (mm; the marker frame's
    rotation in radians), NaN/inf where the data do not determine them. With
    ``fit_sensors``, ``sensors`` is the fitted glove calibration and
    ``sensor_gains_deg``/``sensor_offsets`` (with ``*_se``) give each fitted sensor's
    gain (degrees per count) and offset (counts). ``names`` and ``correlation`` cover
    every fitted parameter.
    """

    geometry: HandGeometry
    names: list[str]
    values_mm: dict[str, float]  # NaN for undetermined parameters
    stderr_mm: dict[str, float]
    correlation: np.ndarray
    undetermined: list[str]
    residual_rms_mm: dict[str, float]
    converged: bool
    steps: int
    marker_frame: tuple[np.ndarray, np.ndarray] | None
    notes: list[str] = field(default_factory=list)
    sensors: object = None  # fitted jaxhand.glove.SensorCalibration (fit_sensors) or the one applied
    sensor_gains_deg: dict = field(default_factory=dict)
    sensor_gains_se_deg: dict = field(default_factory=dict)
    sensor_offsets: dict = field(default_factory=dict)
    sensor_offsets_se: dict = field(default_factory=dict)
    # what sample_geometry needs to evaluate the same model again
    _problem: dict = field(default=None, repr=False)

    def interval_mm(self, name: str, k: float = 2.0) -> tuple[float, float]:
        v, s = self.values_mm[name], self.stderr_mm[name]
        return (v - k * s, v + k * s)

    def report(self, truth: HandGeometry | None = None) -> str:
        rows = [f"{'parameter':16s} {'fitted (mm)':>12s} {'SE (mm)':>8s}" + (f" {'truth (mm)':>11s} {'error':>7s}" if truth else "")]
        tv = truth.link_lengths_mm() if truth is not None else {}
        for n in self.names:
            if n not in self.values_mm:
                continue  # sensor parameters: their own table below
            v, s = self.values_mm[n], self.stderr_mm[n]
            if n in self.undetermined:
                line = f"{n:16s} {'undetermined':>12s} {'-':>8s}"
            else:
                line = f"{n:16s} {v:12.2f} {s:8.2f}"
            if truth is not None and n in tv:
                line += f" {tv[n]:11.2f} {v - tv[n]:7.2f}" if n not in self.undetermined else f" {tv[n]:11.2f}"
            rows.append(line)
        if self.sensor_gains_deg:
            rows.append(f"{'sensor':24s} {'gain (deg/count)':>17s} {'SE':>7s} {'offset (counts)':>16s} {'SE':>6s}")
            for n in self.sensor_gains_deg:
                g, o = self.sensor_gains_deg[n], self.sensor_offsets[n]
                if np.isnan(g) or np.isnan(o):
                    rows.append(f"{n:24s} {'undetermined':>17s}")
                else:
                    rows.append(f"{n:24s} {g:17.4f} {self.sensor_gains_se_deg[n]:7.4f} {o:16.2f} "
                                f"{self.sensor_offsets_se[n]:6.2f}")
        rows.append("residual RMS (mm): " + ", ".join(f"{k} {v:.2f}" for k, v in self.residual_rms_mm.items()))
        if self.undetermined:
            rows.append("not determined by the data: " + ", ".join(self.undetermined))
        rows += self.notes
        return "\n".join(rows)

    def evaluate(self, q, markers, baseline: HandGeometry, raw=None, baseline_sensors=None) -> dict:
        """Fingertip error (mm) on held-out frames: fitted geometry against ``baseline``.

        With ``raw`` counts instead of ``q`` (``q=None``), the fitted hand reads them
        through the fitted sensors and the baseline through ``baseline_sensors``
        (default: the calibration the fit started from).
        """
        out = {}
        if raw is not None:
            base_cal = baseline_sensors or (self._problem or {}).get("initial_sensors") or self.sensors
            qs = {"fitted": self.sensors.apply(raw), "baseline": base_cal.apply(raw)}
        else:
            qs = {"fitted": q, "baseline": q}
        for label, g in (("fitted", self.geometry), ("baseline", baseline)):
            p = np.asarray(_positions(g.thumb_lengths, g.finger_lengths, g.bases, jnp.asarray(qs[label]),
                                                  g.side))
            if self.marker_frame is not None:
                R, t = self.marker_frame
                p = p @ R.T + t
            d = np.linalg.norm(p - markers, axis=-1) * 1000
            out[label] = float(np.nanmean(d))
        out["improvement_mm"] = out["baseline"] - out["fitted"]
        out["improvement_percent"] = 100 * out["improvement_mm"] / out["baseline"] if out["baseline"] else 0.0
        return out


def sized_to_markers(postures, markers, side: Side = "right", *, rigid: bool = False,
                     max_frames: int = 1000) -> HandGeometry:
    """The anthropometric hand (``HandGeometry.from_hand_size``) whose length and breadth
    put the fingertips of ``postures (N, 24)`` (radians) nearest the ``markers (N, 5, 3)``
    (metres, NaN where occluded): the start of a calibration when the person's hand was
    not measured.

    A calibration keeps the bases (the knuckles' positions in the palm, set by the hand's
    length and breadth) of the hand it starts from; started from the average hand, another
    person's lengths take up the bases' error (up to 14 mm on synthetic hands) while their
    standard errors cannot show it. Lengths 120-260 mm and breadths 60-115 mm are searched
    on a 5 mm grid, then in 1 mm steps around the best, on up to ``max_frames`` frames
    spread over the recording; with ``rigid``, the markers are first aligned with the
    fingertips by the best rotation and translation (markers in a mocap frame).
    """
    q = np.asarray(postures, float)
    m = np.asarray(markers, float)
    if q.ndim != 2 or q.shape[1] != 24 or m.shape != (len(q), 5, 3):
        raise ValueError(f"postures must be (N, 24) radians and markers (N, 5, 3) metres, got {q.shape} and {m.shape}")
    if np.count_nonzero(np.all(np.isfinite(m), -1)) < 10:
        raise ValueError("fewer than 10 fingertip marker observations: too few to size a hand")
    pick = _spread_frames(len(q), max_frames)
    return _sized_from_link_vectors(_link_vectors(q[pick], side), m[pick], side, rigid)


def _spread_frames(n, max_frames=1000):
    """The indices of up to ``max_frames`` frames spread over ``n`` (the size search's)."""
    return np.unique(np.linspace(0, n - 1, min(n, max_frames)).astype(int))


def _sized_from_link_vectors(u, m, side, rigid):
    """``sized_to_markers``' search from the link vectors ``u (N, 5, 4, 3)`` of its frames
    (``_link_vectors``) and their markers ``(N, 5, 3)`` (a calibration has them for every
    frame already: its residuals are built from them)."""
    ok = np.all(np.isfinite(m), -1).T  # (5, N): the candidates' fingertips come finger by finger
    target = np.swapaxes(m, 0, 1)[ok]

    def cost(sizes):
        sizes = np.asarray(sizes)
        tips = _candidate_tips(HandGeometry.from_hand_sizes(sizes[:, 0], sizes[:, 1], side), u)[ok]  # (P, C, 3)
        x = target[:, None]
        if rigid:  # Kabsch per candidate: the markers' best rigid map onto the fingertips
            tc, mc = tips.mean(0), target.mean(0)
            U, _, Vt = np.linalg.svd(np.einsum("pi,pcj->cij", target - mc, tips - tc))
            D = np.ones((len(sizes), 3))
            D[:, 2] = np.sign(np.linalg.det(U @ Vt))
            R = np.swapaxes(Vt, 1, 2) @ (D[:, :, None] * np.swapaxes(U, 1, 2))
            x = np.einsum("cij,pj->pci", R, target - mc) + tc
        d = tips - x
        return np.einsum("pci,pci->c", d, d)

    grid = [(L, B) for L in np.arange(0.120, 0.2601, 0.005) for B in np.arange(0.060, 0.1151, 0.005)]
    L0, B0 = grid[int(np.argmin(cost(grid)))]
    fine = [(L0 + i, B0 + j) for i in np.arange(-0.004, 0.0041, 0.001) for j in np.arange(-0.004, 0.0041, 0.001)]
    return HandGeometry.from_hand_size(*fine[int(np.argmin(cost(fine)))], side)


def _link_vectors(q, side):
    """``(N, 5, 4, 3)``: at each posture of ``q (N, 24)``, each finger's fingertip
    displacement per metre of each of its links, the finger's base at the wrist (a left
    hand's mirrored; the thumb's fourth, which it lacks, zero). A fingertip is linear in
    its finger's lengths: ``tip = t + R sum_k L_k u_k`` for a base ``(R, t)``.

    The fingertips of four probe hands with identity bases, in the ``k``-th of which
    every finger's ``k``-th link is 1 m long and the others 0: each gives ``u_k`` itself.
    One compiled program of one hand (``fingertip_positions``), run four times, where
    evaluating hundreds of candidate hands through the kinematics (a vmapped program)
    took 0.45 s to compile, and a calibration's residuals through it 1-1.5 s to trace
    and compile."""
    eye = np.broadcast_to(np.eye(4), (5, 4, 4))
    u = []
    for k in range(4):
        thumb, fingers = np.zeros(3), np.zeros((4, 4))
        thumb[k:k + 1] = 1.0  # none for k = 3: the thumb has three links
        fingers[:, k] = 1.0
        u.append(np.asarray(fingertip_positions(HandGeometry.from_arrays(thumb, fingers, eye, side), q)))
    return np.stack(u, -2)


def _candidate_tips(hands: HandGeometry, u):
    """Fingertips ``(5, N, C, 3)`` (finger, posture, candidate, xyz) of ``C`` candidate
    hands (``HandGeometry.from_hand_sizes``) from the link vectors ``u (N, 5, 4, 3)``
    (``_link_vectors``): per finger one matrix product of ``u``'s rows and the
    candidates' rotated lengths ``L_k R``."""
    thumb, fingers, bases = hands.thumb_lengths, hands.finger_lengths, hands.bases
    c, n = len(bases), len(u)
    lengths = np.concatenate([np.pad(thumb, ((0, 0), (0, 1)))[:, None], fingers], 1)  # (C, 5, 4)
    R, t = bases[:, :, :3, :3], bases[:, :, :3, 3]
    # M[(k, j), (c, i)] = L[c, k] R[c, i, j], so that tips[:, c, i] = sum_kj u[:, k, j] M[(k, j), (c, i)]
    return np.stack([(u[:, f].reshape(n, 12) @ np.einsum("ck,cij->kjci", lengths[:, f], R[:, f]).reshape(12, 3 * c))
                     .reshape(n, c, 3) + t[:, f] for f in range(5)])


def _positions(thumb, fingers, bases, q, side):
    """Fingertip positions ``(..., 5, 3)`` of (possibly traced) link lengths and bases."""
    with value_checks(False):  # traced inside the fit's solvers: no run-time checks in their programs
        return fingertip_positions(HandGeometry.from_arrays(thumb, fingers, bases, side), q)


# forward_kinematics' frames (JOINT_NAMES order): each finger's first joint and its tip,
# and the frames at the distal ends of its links (thumb L1-L3; L4-L7: the MCP, then PIP..tip)
_FIRST_JOINT, _TIP_FRAME = (0, 4, 9, 14, 19), (3, 8, 13, 18, 23)
_LINK_END_FRAMES = ((1, 2, 3),) + tuple((4 + 5 * k, 6 + 5 * k, 7 + 5 * k, 8 + 5 * k) for k in range(4))


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _positions_of_angles(thumb, fingers, bases, q, side):
    """``_positions`` of postures ``q (N, 24)`` that are themselves fitted (the glove's
    sensors), with the derivatives from the joint frames: a revolute joint moves a
    fingertip ``p`` by ``z x (p - o)`` per radian (``z``, ``o``: the axis and origin of the
    frame before it, the finger's base for its first joint; on a mirrored left hand too,
    whose frames' ``z`` flip with it), a link by its frame's ``x`` per metre. Forward mode
    through the kinematics took 7 ms a parameter at 10,000 frames (0.4 s a Jacobian of
    59 columns); this is one frames evaluation, whose products the parameters' tangents
    share. ``bases`` are the starting ones, constants of the fit."""
    return _positions(thumb, fingers, bases, q, side)


def _tip_derivatives(F, bases, f):
    """Finger ``f``'s fingertip from ``forward_kinematics``' frames ``F (N, 24, 4, 4)`` and
    its derivatives, the joint-frame rule of ``_positions_of_angles``: ``(p (N, 3), per
    metre of each link [(N, 3)], per radian of each joint [(N, 3)])``; ``bases`` the
    frames the fingers' first joints turn in."""
    p = F[:, _TIP_FRAME[f], :3, 3]
    per_link = [F[:, fr, :3, 0] for fr in _LINK_END_FRAMES[f]]
    per_joint = []
    for j in range(_FIRST_JOINT[f], _TIP_FRAME[f] + 1):
        z, o = (bases[f, None, :3, 2], bases[f, None, :3, 3]) if j == _FIRST_JOINT[f] else (F[:, j - 1, :3, 2],
                                                                                            F[:, j - 1, :3, 3])
        per_joint.append(jnp.cross(jnp.broadcast_to(z, p.shape), p - o))
    return p, per_link, per_joint


@_positions_of_angles.defjvp
def _positions_of_angles_jvp(side, primals, tangents):
    thumb, fingers, bases, q = primals
    d_thumb, d_fingers, _, dq = tangents
    with value_checks(False):
        F = forward_kinematics(HandGeometry.from_arrays(thumb, fingers, bases, side), q)  # (N, 24, 4, 4)
    d_lengths = [d_thumb] + [d_fingers[k] for k in range(4)]
    tips = []
    for f in range(5):
        # joint by joint and link by link: a tangent's products stay (N, 3) (stacked, the
        # tangents' batch of a Jacobian made them (n, N, 24, 3) and the step 3x slower)
        _p, per_link, per_joint = _tip_derivatives(F, bases, f)
        dp = functools.reduce(jnp.add, [x * d_lengths[f][k] for k, x in enumerate(per_link)])
        for j, dp_dj in zip(range(_FIRST_JOINT[f], _TIP_FRAME[f] + 1), per_joint):
            dp = dp + dp_dj * dq[:, j, None]
        tips.append(dp)
    return _positions_of_angles(thumb, fingers, bases, q, side), jnp.stack(tips, 1)


def _split(theta, fit_bases, fit_marker_frame):
    """theta -> (thumb, fingers, base shifts (5, 3) or None, R, t), metres; sensor
    parameters, if any, follow and are read by ``_postures_from_raw``. NumPy in, NumPy
    out (the report: no small eager programs to compile); else JAX (the residuals)."""
    xp = np if isinstance(theta, np.ndarray) else jnp
    thumb = theta[0:3] / 1000.0
    fingers = theta[3:19].reshape(4, 4) / 1000.0
    shift = theta[19:34].reshape(5, 3) / 1000.0 if fit_bases else None
    k = 19 + 15 * fit_bases
    R, t = xp.eye(3, dtype=theta.dtype), xp.zeros(3, dtype=theta.dtype)
    if fit_marker_frame:
        R = _rodrigues(theta[k:k + 3], xp)
        t = theta[k + 3:k + 6] / 1000.0
    return thumb, fingers, shift, R, t


def _unpack(theta, bases0, fit_bases, fit_marker_frame):
    """theta -> (thumb, fingers, bases, R, t): ``_split``'s, the shifts added to the
    starting bases' translations."""
    thumb, fingers, shift, R, t = _split(theta, fit_bases, fit_marker_frame)
    if isinstance(theta, np.ndarray):
        bases = np.array(bases0)  # a copy
        if shift is not None:
            bases[:, :3, 3] += shift
    else:
        bases = jnp.asarray(bases0) if shift is None else jnp.asarray(bases0).at[:, :3, 3].add(shift)
    return thumb, fingers, bases, R, t


def _n_geometric(fit_bases, fit_frame) -> int:
    return 19 + 15 * fit_bases + 6 * fit_frame


def _sensor_maps(theta, a, k0):
    """The (partly fitted) per-sensor gains (degrees per count) and offsets (counts)."""
    m = a["sensor_idx"].shape[0]
    return refined_sensor_maps(a["gain0"], a["offset0"], a["sensor_idx"], theta[k0:k0 + m], theta[k0 + m:k0 + 2 * m])


def _postures_from_raw(theta, a, k0, raw):
    """Joint angles (N, 24) from raw counts through the (partly fitted) per-sensor map."""
    return postures_from_counts(raw, *_sensor_maps(theta, a, k0), a["W"])


@functools.lru_cache(maxsize=32)
def _residual_function(cfg):
    """One residual function per static configuration, so repeated fits reuse compilations.
    With the glove's sensors fitted it carries ``jacobian_blocks`` (``_sensor_fit_blocks``)."""
    has_markers, has_pinches, has_hl, has_prior, fit_bases, fit_frame, point_contact, side, fit_sensors = cfg[:9]
    k0 = _n_geometric(fit_bases, fit_frame)

    def residuals(theta, a, kinematic=True):
        thumb, fingers, shift, R, t = _split(theta, fit_bases, fit_frame)

        def tips(q, v):
            # postures given (v, their link vectors): linear in the lengths, no kinematics
            # in the program; from the sensors (q): through the kinematics. A base's shift
            # moves its fingertip alike in every posture: added to the fingertips of the
            # starting bases
            if fit_sensors:
                p = _positions_of_angles(thumb, fingers, a["bases0"], q, side)
            else:
                L = jnp.concatenate([jnp.concatenate([thumb, jnp.zeros(1, thumb.dtype)])[None], fingers])  # (5, 4)
                p = functools.reduce(jnp.add, [L[None, :, k, None] * v[:, :, k] for k in range(4)]) + a["t0"][None]
            return p if shift is None else p + shift[None]

        parts = []
        if has_markers and kinematic:
            q = _postures_from_raw(theta, a, k0, a["raw"]) if fit_sensors else None
            p = tips(q, a.get("v"))
            if fit_frame:  # R p + t, written out: as a (N, 5, 3) x (3, 3) product its Jacobian
                # cost twice as much a step (XLA's small matrix products and layouts)
                p = jnp.stack([p[..., 0] * R[i, 0] + p[..., 1] * R[i, 1] + p[..., 2] * R[i, 2] + t[i]
                               for i in range(3)], -1)
            parts.append((((p - a["m"]) * 1000.0 / a["marker_sd"]) * a["valid"][..., None]).reshape(-1))
        if has_pinches and kinematic:
            pin_q = _postures_from_raw(theta, a, k0, a["pin_raw"]) if fit_sensors else None
            p = tips(pin_q, a.get("pin_v"))
            d = p[:, 0] - p[jnp.arange(p.shape[0]), a["pin_f"]]
            if point_contact:
                parts.append((d * 1000.0 / a["contact_sd"]).reshape(-1))
            else:
                parts.append((jnp.sqrt(jnp.sum(d * d, -1)) * 1000.0 - a["contact"]) / a["contact_sd"])
        if has_hl and kinematic:
            tip = tips(jnp.zeros((1, 24), theta.dtype), a.get("v0"))[0, 2]
            parts.append(jnp.atleast_1d((jnp.sqrt(jnp.sum(tip * tip)) - a["hand_length"]) / a["hand_length_sd"]))
        if has_prior:
            parts.append((theta[:19] - a["prior_L"]) / (a["prior_sd"] * a["prior_L"]))
        if fit_sensors:
            # how well the starting calibration is known: a Gaussian prior on each change
            m = a["sensor_idx"].shape[0]
            parts.append(theta[k0:k0 + m] / a["sensor_prior_pct"])
            parts.append(theta[k0 + m:k0 + 2 * m] / a["sensor_prior_counts"])
        return jnp.concatenate(parts) if parts else jnp.zeros((0,), theta.dtype)

    # the marker frame's Jacobian columns apart from the others' (least_squares' groups):
    # taken together, every tangent goes through both the lengths' linear model and the
    # rotation, 43 against 11 ms an evaluation at 10,000 frames (the frame's columns are
    # the last six where the sensors are not fitted)
    residuals.jacobian_groups = (k0 - 6, 6) if fit_frame and not fit_sensors else None
    residuals.jacobian_blocks = _sensor_fit_blocks(residuals, cfg) if fit_sensors and has_markers else None
    return residuals


def _sensor_fit_blocks(residuals, cfg):
    """``least_squares``' ``blocks`` of a calibration that fits the glove's sensors. Each
    finger's markers are one block, on that finger's lengths (and base shift), the marker
    frame and the sensors that move its joints; the pinch contacts one block, and the hand
    length one row, on the columns of the fingers they join; the priors' rows one block on
    every column, by forward mode (no kinematics in them). The fingertips' derivatives
    come from the joint frames (``_positions_of_angles``' rule) through the sensor map's,
    from one ``forward_kinematics`` of every posture (the markers', the pinches' and the
    hand length's zero posture).

    Every fingertip depends on a sixth of the parameters: through ``jacfwd`` each step
    formed the dense ``(15 N, 59)`` Jacobian (0.23 s at 10,000 frames on 2 cores) and its
    ``J^T J`` (0.09 s); block by block the same normal equations take a fraction of that
    (docs/benchmarks.md)."""
    has_markers, has_pinches, has_hl, has_prior, fit_bases, fit_frame, point_contact, side, fit_sensors = cfg[:9]
    sensor_idx, touch = cfg[9]
    k0 = _n_geometric(fit_bases, fit_frame)
    m_s = len(sensor_idx)
    length_cols = [np.arange(3)] + [3 + 4 * k + np.arange(4) for k in range(4)]

    def finger_tips(theta, a, thumb, fingers, shift):
        """Per finger, at every posture (markers', pinches', the zero one): ``(p (M, 3), J
        (M, 3, k), cols (k,))``, the fingertip (its base shifted) and its derivatives."""
        raw, W = a["raw"], a["W"]
        gain, offset = _sensor_maps(theta, a, k0)
        if has_pinches:
            raw = jnp.concatenate([raw, a["pin_raw"]])
        q = postures_from_counts(raw, gain, offset, W)
        zero_rows = int(has_hl)  # the hand length's posture: zero angles, no sensor in them
        if has_hl:
            q = jnp.concatenate([q, jnp.zeros((1, 24), q.dtype)])
        with value_checks(False):
            F = forward_kinematics(HandGeometry.from_arrays(thumb, fingers, a["bases0"], side), q)  # (M, 24, 4, 4)
        # the frames into memory once: fused into each of the fingers' many slices of them,
        # XLA computed the chain again per consumer (an evaluation 34 -> 26 ms at 10,000 frames)
        F = jax.lax.optimization_barrier(F)
        rad = jnp.deg2rad(1.0) * jnp.ones((), theta.dtype)
        out = []
        for f in range(5):
            p, per_link, per_joint = _tip_derivatives(F, a["bases0"], f)
            joints = np.arange(_FIRST_JOINT[f], _TIP_FRAME[f] + 1)
            dp_dq = jnp.stack(per_joint, -1)  # (M, 3, joints), per radian
            # the joints' angles per sensor parameter: gain (per cent) and offset (counts)
            s_f = np.asarray(touch[f], int)  # the fitted sensors (their positions) that move finger f
            i_f = np.asarray(sensor_idx, int)[s_f]  # and their columns in the glove's counts
            Wf = W[joints][:, i_f]  # (joints, sensors)
            d_gain = Wf[None] * ((raw[:, i_f] - offset[None, i_f]) * (rad * a["gain0"][None, i_f] / 100.0))[:, None, :]
            d_offset = jnp.broadcast_to(Wf * (-rad * gain[None, i_f]), (raw.shape[0],) + Wf.shape)
            dq = jnp.concatenate([d_gain, d_offset], -1)  # (rows with counts, joints, 2 sensors)
            dq = jnp.concatenate([dq, jnp.zeros((zero_rows,) + dq.shape[1:], dq.dtype)])
            n = q.shape[0]
            cols = [length_cols[f]]
            J = [jnp.stack(per_link, -1) / 1000.0]  # per mm of each link
            if fit_bases:
                p = p + shift[f][None]
                cols.append(19 + 3 * f + np.arange(3))
                J.append(jnp.broadcast_to(jnp.eye(3, dtype=theta.dtype) / 1000.0, (n, 3, 3)))
            J.append(jnp.einsum("ncj,njs->ncs", dp_dq, dq))
            cols += [k0 + s_f, k0 + m_s + s_f]
            out.append((p, jnp.concatenate(J, -1), np.concatenate(cols)))
        return out

    def blocks(theta, a):
        thumb, fingers, shift, R, t = _split(theta, fit_bases, fit_frame)
        tips = finger_tips(theta, a, thumb, fingers, shift)
        n = a["raw"].shape[0]
        out = []
        if fit_frame:  # the rotation's derivatives at w: (3 w, 3, 3), tiny
            dR = jnp.moveaxis(jax.jacfwd(_rodrigues)(theta[k0 - 6:k0 - 3]), -1, 0)
        for f, (p, J, cols) in enumerate(tips):
            p, J = p[:n], J[:n]
            if fit_frame:  # R p + t: every column rotated; then the frame's own six
                J = jnp.concatenate([jnp.einsum("ic,nck->nik", R, J), jnp.einsum("kic,nc->nik", dR, p),
                                     jnp.broadcast_to(jnp.eye(3, dtype=theta.dtype) / 1000.0, (n, 3, 3))], -1)
                p = p @ R.T + t[None]
                cols = np.concatenate([cols, k0 - 6 + np.arange(6)])
            weight = (1000.0 / a["marker_sd"] * a["valid"][:, f])[:, None]
            out.append(((p - a["m"][:, f]) * weight, J * weight[..., None], 15 * np.arange(n)[:, None] + 3 * f
                        + np.arange(3), cols))
        row = 15 * n
        # the pinches and the hand length join fingers: their columns together
        union = np.unique(np.concatenate([cols for _p, _J, cols in tips]))
        at = {int(c): i for i, c in enumerate(union)}

        def on_union(J, cols):
            where = np.asarray([at[int(c)] for c in cols])
            return jnp.zeros(J.shape[:-1] + (len(union),), J.dtype).at[..., where].set(J, unique_indices=True)

        if has_pinches:  # the thumb tip against the pinched finger's, frame by frame
            n_pin = a["pin_raw"].shape[0]
            rows = slice(n, n + n_pin)
            P = jnp.stack([p[rows] for p, _J, _c in tips], 1)  # (pinches, 5, 3)
            JU = jnp.stack([on_union(J[rows], cols) for _p, J, cols in tips], 1)  # (pinches, 5, 3, union)
            k = jnp.arange(n_pin)
            d, Jd = P[:, 0] - P[k, a["pin_f"]], JU[:, 0] - JU[k, a["pin_f"]]
            if point_contact:
                out.append((d * 1000.0 / a["contact_sd"], Jd * 1000.0 / a["contact_sd"],
                            row + 3 * np.arange(n_pin)[:, None] + np.arange(3), union))
            else:
                dist = jnp.sqrt(jnp.sum(d * d, -1))
                out.append(((dist * 1000.0 - a["contact"]) / a["contact_sd"],
                            jnp.einsum("nc,nck->nk", d / dist[:, None], Jd) * 1000.0 / a["contact_sd"],
                            row + np.arange(n_pin), union))
            row += out[-1][0].size
        if has_hl:  # the middle fingertip at the zero posture, from the wrist
            p, J, cols = tips[2]
            tip, length = p[-1], jnp.sqrt(jnp.sum(p[-1] * p[-1]))
            out.append((((length - a["hand_length"]) / a["hand_length_sd"])[None],
                        ((tip / length) @ J[-1] / a["hand_length_sd"])[None], np.array([row]), cols))
            row += 1
        priors = functools.partial(residuals, a=a, kinematic=False)
        r = priors(theta)
        if r.shape[0]:
            out.append((r, jax.jacfwd(priors)(theta), row + np.arange(r.shape[0]), np.arange(theta.shape[0])))
        return out

    return blocks


def calibrate_geometry(postures=None, markers=None, initial: HandGeometry | None = None, *, pinches=None,
                       hand_length=None, hand_length_sd: float = 0.003, hand_breadth=None,
                       anthropometric_prior: bool = False, prior_sd: float = 0.04, marker_sd_mm: float = 1.0,
                       contact_mm: float = 0.0, contact_sd_mm: float = 0.5, fit_bases: bool = False,
                       fit_marker_frame: bool = False, raw=None, sensors=None, fit_sensors: bool = False,
                       sensor_prior_pct: float = 5.0, sensor_prior_counts: float = 3.0,
                       method: Literal["lm", "lbfgsb"] = "lm",
                       bounds: tuple[float, float] = (0.6, 1.6), max_steps: int = 200) -> GeometryFit:
    """Estimate a user's link lengths (and optionally bases, marker frame and glove sensors).

    Args:
        postures: ``(N, 24)`` joint angles, radians (or give ``raw`` and ``sensors``).
        markers: ``(N, 5, 3)`` fingertip markers, metres (NaN where occluded).
        initial: starting geometry, whose bases (knuckle positions) are kept unless
            ``fit_bases``; default: ``from_hand_size`` of the measured ``hand_length``, else
            the hand size that fits the markers best (``sized_to_markers``; not with
            ``fit_sensors``, whose joint fit is steadier from the average hand), else the average hand.
        pinches: ``(N,)`` finger index (1..4) each frame's thumb tip touches, -1 for none.
        hand_length: measured hand length in metres, with ``hand_length_sd``.
        anthropometric_prior: add priors from hand length and breadth.
        raw: ``(N, n_sensors)`` raw glove counts instead of ``postures``; the angles are
            ``sensors.apply(raw)``.
        sensors: a per-sensor ``jaxhand.glove.SensorCalibration`` (or its file).
        fit_sensors: refine every finger sensor's gain and offset jointly with the
            lengths (the wrist sensors do not move a fingertip in the wrist frame and
            stay as given); ``sensors`` is the starting point, known to within
            ``sensor_prior_pct`` per cent (gain) and ``sensor_prior_counts`` (offset), one
            SD each, as from a reference-posture calibration. Sensors whose uncertainty
            stays near that prior are reported as not determined by the data.

    Returns a ``GeometryFit``; raises ``ValueError`` for degenerate input.
    """
    q, raw_arr, sensors, m, valid, pin, pin_idx, side = _check_inputs(
        postures, markers, initial, pinches, hand_length, anthropometric_prior, raw, sensors, fit_sensors,
        sensor_prior_pct, sensor_prior_counts)
    problem = _build_problem(
        q, raw_arr, sensors, m, valid, pin, pin_idx, side, markers=markers, initial=initial, hand_length=hand_length,
        hand_length_sd=hand_length_sd, hand_breadth=hand_breadth, anthropometric_prior=anthropometric_prior,
        prior_sd=prior_sd, marker_sd_mm=marker_sd_mm, contact_mm=contact_mm, contact_sd_mm=contact_sd_mm,
        fit_bases=fit_bases, fit_marker_frame=fit_marker_frame, fit_sensors=fit_sensors,
        sensor_prior_pct=sensor_prior_pct, sensor_prior_counts=sensor_prior_counts)
    theta, converged, steps, notes = _solve(problem, method, bounds, max_steps)
    cov, se, chi2_red, und, undetermined = _uncertainty(problem, theta, notes)
    theta, steps = _refit_held(problem, theta, und, steps, notes, method, max_steps)
    return _fit_result(problem, theta, cov, se, chi2_red, und, undetermined, converged, steps, notes)


# --- the parts of a calibration: check the data, build the problem, solve, judge, report ---

@dataclass
class _GeometryProblem:
    """A calibration built from the data: the parameters (``names``, start ``theta0``,
    millimetres; ``n_geo`` geometric ones first), the standardised residuals and their
    arguments, and what the report needs to evaluate the fitted hand again."""

    names: list
    n_geo: int
    theta0: np.ndarray
    L0: np.ndarray
    residuals: object
    args: dict
    unpack: object
    side: str
    qj: np.ndarray
    raw_arr: np.ndarray | None
    sensors: object
    sensor_idx: np.ndarray
    m: np.ndarray
    valid: np.ndarray
    pin_idx: np.ndarray
    pin_f: np.ndarray
    pin_q: np.ndarray | None
    prior_L: np.ndarray | None
    has_markers: bool
    fit_sensors: bool
    fit_marker_frame: bool
    marker_sd_mm: float
    contact_mm: float
    contact_sd_mm: float
    prior_sd: float
    sensor_prior_pct: float
    sensor_prior_counts: float
    evaluated: dict = field(default_factory=dict)  # theta's bytes -> (r, R), NumPy

    def residuals_and_jacobian_r(self, theta):
        """``(r (m,), R (min(m, n), n))`` at ``theta``: the residuals and the triangular
        factor of their Jacobian (``least_squares(jacobian="qr")``), the solver's own
        evaluation where it ended there (no second program to compile), else from
        ``_residuals_and_jacobian``'s dense Jacobian."""
        key = np.asarray(theta).tobytes()
        if key not in self.evaluated:
            r, J = (np.asarray(x) for x in _residuals_and_jacobian(self.residuals)(jnp.asarray(theta), self.args))
            self.evaluated[key] = (r, np.linalg.qr(J, mode="r"))
        return self.evaluated[key]

    def residuals_at(self, theta):
        """The residuals at ``theta``: the solver's where it ended there, else the residual
        function's own program (after a refit with parameters held: a Jacobian's program
        would cost seconds to compile for what the report reads of it)."""
        key = np.asarray(theta).tobytes()
        if key in self.evaluated:
            return self.evaluated[key][0]
        return np.asarray(_residuals_program(self.residuals)(jnp.asarray(theta), self.args))


def _check_inputs(postures, markers, initial, pinches, hand_length, anthropometric_prior, raw, sensors, fit_sensors,
                  sensor_prior_pct, sensor_prior_counts):
    """The data as arrays, or a ``ValueError`` naming what is wrong with them. Returns
    ``(q, raw, sensors, markers, valid, pinches, pinch frames, side)``."""
    raw_arr = None
    if raw is not None:
        from jaxhand.glove import SensorCalibration

        if postures is not None:
            raise ValueError("give postures (angles) or raw glove counts, not both")
        if sensors is None:
            raise ValueError("raw glove counts need sensors= (the glove's calibration, or a starting guess to "
                             "refine with fit_sensors=True)")
        if not isinstance(sensors, SensorCalibration):
            sensors = SensorCalibration.load(sensors)
        raw_arr = np.asarray(raw, float)
        if raw_arr.ndim != 2 or raw_arr.shape[1] != sensors.n_sensors:
            raise ValueError(f"raw must be (N, {sensors.n_sensors}) counts for this calibration, got {raw_arr.shape}")
        if not np.all(np.isfinite(raw_arr)):
            raise ValueError("raw glove counts contain NaN or inf")
        if fit_sensors and not (sensor_prior_pct > 0 and sensor_prior_counts > 0):
            raise ValueError("sensor_prior_pct and sensor_prior_counts must be positive (the starting "
                             "calibration's uncertainty, one SD)")
        if fit_sensors and sensors.rules is None:
            raise ValueError("fit_sensors refines per-sensor gains and offsets; this calibration is a general "
                             "affine map (use fit_sensor_calibration(model='per-sensor') or calibration_from_gains)")
        q = sensors.apply(raw_arr)
        if np.max(np.abs(q)) > np.pi:
            raise ValueError("the calibration turns these counts into angles beyond pi: check the calibration")
    elif fit_sensors:
        raise ValueError("fit_sensors needs raw glove counts (raw=) and a starting calibration (sensors=)")
    elif postures is None:
        raise ValueError("give postures (N, 24) radians, or raw glove counts with sensors=")
    else:
        q = np.asarray(postures, float)
        if q.ndim != 2 or q.shape[1] != 24:
            raise ValueError(f"postures must be (N, 24) radians, got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("postures contain NaN or inf")
        if np.max(np.abs(q)) > np.pi:
            raise ValueError("postures beyond pi: angles look like degrees; pass radians")
    if markers is None and pinches is None:
        raise ValueError("give markers, pinches, or both")
    if len(q) < 10:
        raise ValueError(f"{len(q)} frames are too few to calibrate link lengths (need at least 10)")
    side = initial.side if initial is not None else "right"
    N = len(q)
    terms = []
    if markers is not None:
        m = np.asarray(markers, float)
        if m.shape != (N, 5, 3):
            raise ValueError(f"markers must be (N, 5, 3) metres matching postures, got {m.shape}")
        finite = np.abs(m[np.isfinite(m)])
        if finite.size and finite.max() > 1.0:
            raise ValueError("markers more than 1 m away: they look like millimetres, not metres")
        valid = np.all(np.isfinite(m), -1)
        if valid.sum() < 10:
            raise ValueError(f"only {int(valid.sum())} fingertip marker observations: too few to calibrate")
        terms.append("markers")
    else:
        m = np.zeros((N, 5, 3))
        valid = np.zeros((N, 5), bool)
    pin = np.full(N, -1) if pinches is None else np.asarray(pinches, int)
    pin_idx = np.flatnonzero(pin > 0)
    if pinches is not None:
        if len(pin_idx) < 5:
            raise ValueError(f"only {len(pin_idx)} pinch frames: too few")
        terms.append("pinches")
        if hand_length is None and markers is None:
            raise ValueError("pinches fix the hand's shape but not its scale: give hand_length (a measured hand "
                             "length with its uncertainty) or markers")
    if anthropometric_prior and hand_length is None:
        raise ValueError("anthropometric priors need hand_length (and optionally hand_breadth)")
    return q, raw_arr, sensors, m, valid, pin, pin_idx, side


def _build_problem(q, raw_arr, sensors, m, valid, pin, pin_idx, side, *, markers, initial, hand_length, hand_length_sd,
                   hand_breadth, anthropometric_prior, prior_sd, marker_sd_mm, contact_mm, contact_sd_mm, fit_bases,
                   fit_marker_frame, fit_sensors, sensor_prior_pct, sensor_prior_counts) -> _GeometryProblem:
    """The starting hand, the parameters and the residual function of one calibration."""
    # angles given (not fitted with the sensors): every fingertip is linear in the lengths,
    # through the link vectors of its posture (_link_vectors), computed once here; the
    # hand length's is that of the zero posture, one more row
    has_hl = hand_length is not None
    u = None if fit_sensors else _link_vectors(np.concatenate([q, np.zeros((1, 24))]) if has_hl else q, side)
    if initial is None and hand_length:
        initial = HandGeometry.from_hand_size(hand_length, hand_breadth or 0.085, side)
    elif initial is None and markers is not None and not fit_sensors:  # the size the markers say (bases kept)
        pick = _spread_frames(len(q))  # sized_to_markers' search, on the link vectors at hand
        initial = _sized_from_link_vectors(u[pick], np.asarray(markers, float)[pick], side, fit_marker_frame)
    elif initial is None:
        initial = HandGeometry.default(side)
    L0 = np.array(list(initial.link_lengths_mm().values()))
    names = list(LENGTH_NAMES)
    p0 = [L0]
    if fit_bases:
        names += BASE_NAMES
        p0.append(np.zeros(15))
    if fit_marker_frame:
        names += FRAME_NAMES
        p0.append(np.zeros(6))
    n_geo = len(names)
    sensor_idx = np.zeros(0, int)
    if fit_sensors:
        W = sensor_to_joint_matrix(sensors.n_sensors, **sensors.rules)
        sensor_idx = np.flatnonzero(np.any(W != 0, axis=0))  # sensors that move some joint
        fitted_sensors = [sensors.sensor_names[i] for i in sensor_idx]
        names += _sensor_param_names(fitted_sensors)
        p0.append(np.zeros(2 * len(sensor_idx)))
    # NumPy arrays in JAX's dtypes (float32 without x64), handed to the programs as they
    # are: jnp.asarray compiles a copy program per shape in jax 0.10 (0.1-0.2 s of a first
    # calibration went to a dozen of them)
    fdt = jax.dtypes.canonicalize_dtype(np.float64)
    theta0 = np.concatenate(p0).astype(fdt)
    bases0 = np.asarray(initial.bases, fdt)
    prior_L = None
    if anthropometric_prior:
        prior_L = np.array(list(HandGeometry.from_hand_size(hand_length, hand_breadth or 0.085, side)
                                .link_lengths_mm().values()), fdt)
    qj = np.asarray(q, fdt)
    mj = np.where(np.isfinite(m), m, 0.0).astype(fdt)
    vj = valid.astype(fdt)
    pin_q = qj[pin_idx] if len(pin_idx) else None
    pin_f = np.asarray(pin[pin_idx])

    # with the sensors fitted: which of them move each finger's joints (static: the blocks of
    # the Jacobian, _sensor_fit_blocks)
    touch = (tuple(int(i) for i in sensor_idx),
             tuple(tuple(int(s) for s in np.flatnonzero(np.any(W[first:last + 1][:, sensor_idx] != 0, 0)))
                   for first, last in zip(_FIRST_JOINT, _TIP_FRAME))) if fit_sensors else None
    cfg = (markers is not None, pin_q is not None, hand_length is not None, prior_L is not None, fit_bases,
           fit_marker_frame, contact_mm == 0, side, bool(fit_sensors), touch)
    residuals = _residual_function(cfg)
    # the postures themselves are not arguments: the residuals read them as link vectors
    # (v, below) or from the glove's counts (raw)
    args = {"bases0": bases0, "m": mj, "valid": vj, "marker_sd": marker_sd_mm,
            "pin_f": np.asarray(pin_f if len(pin_f) else [1]),
            "contact": contact_mm, "contact_sd": contact_sd_mm, "hand_length": hand_length or 0.0,
            "hand_length_sd": hand_length_sd, "prior_L": prior_L if prior_L is not None else np.zeros(19, fdt),
            "prior_sd": prior_sd}
    if u is not None:
        # the link vectors in the wrist frame, through the starting bases (kept, or shifted
        # alike in every posture with fit_bases): a fingertip is t + sum_k L_k v_k
        v = u @ np.swapaxes(bases0[:, :3, :3], -1, -2)[None]  # v[n, f, k] = R_f u[n, f, k]
        none = np.zeros((1, 5, 4, 3))
        args.update({"t0": bases0[:, :3, 3], "v": v[:len(q)], "pin_v": v[pin_idx] if len(pin_idx) else none,
                     "v0": v[len(q):] if has_hl else none})
    if fit_sensors:
        args.update({"raw": raw_arr, "pin_raw": raw_arr[pin_idx] if len(pin_idx) else np.zeros((1, sensors.n_sensors)),
                     "W": W, "gain0": sensors.gains_deg, "offset0": sensors.offsets, "sensor_idx": sensor_idx,
                     "sensor_prior_pct": float(sensor_prior_pct), "sensor_prior_counts": float(sensor_prior_counts)})
    idt = jax.dtypes.canonicalize_dtype(np.int64)
    args = jax.tree_util.tree_map(lambda x: np.asarray(x, fdt if np.issubdtype(np.asarray(x).dtype, np.floating)
                                                        or np.ndim(x) == 0 else idt), args)
    unpack = functools.partial(_unpack, bases0=bases0, fit_bases=fit_bases, fit_marker_frame=fit_marker_frame)
    return _GeometryProblem(names, n_geo, theta0, L0, residuals, args, unpack, side, qj, raw_arr, sensors, sensor_idx,
                            m, valid, pin_idx, pin_f, pin_q, prior_L, markers is not None, bool(fit_sensors),
                            fit_marker_frame, marker_sd_mm, contact_mm, contact_sd_mm, prior_sd, sensor_prior_pct,
                            sensor_prior_counts)


@functools.lru_cache(maxsize=32)
def _lm_program(residuals, max_steps: int, with_jacobian: bool):
    """jaxhand's Levenberg-Marquardt (``jaxhand.least_squares``: the core ``solve_ik``
    uses, dense) on ``residuals`` as one program, cached per residual function (repeated
    fits reuse it) and compiled with jaxhand's options (``jaxhand.jit``).
    ``with_jacobian``: also the residuals and their Jacobian's triangular factor at the
    answer (the covariance's; ``jacobian="qr"``), in the same program rather than a
    second one compiled after it.
    optimistix's LM, used before, built a program that took 1.5-2.5 s to trace and compile
    for 10,000 frames on 2 cores (its linearise-transpose-materialise step); this one
    takes 0.6-0.8 s and gives the same lengths to 3e-13 relative (docs/benchmarks.md)."""

    def run(start, args, fixed):
        # float64: stop on stationarity to 1e-10 (a cosine), not on the cost's decrease:
        # the lengths then agree with optimistix's answer at 1e-10 mm to 1e-12 relative.
        # float32: the core's defaults (a 50 mm length in float32 is known to 4e-6 mm)
        f64 = start.dtype == jnp.float64
        sol = least_squares(residuals, start, args, max_steps=max_steps, ftol=0.0 if f64 else None,
                            gtol=1e-10 if f64 else None, jacobian="qr" if with_jacobian else False,
                            groups=getattr(residuals, "jacobian_groups", None),
                            blocks=getattr(residuals, "jacobian_blocks", None), fixed=fixed)
        out = (sol.value, sol.result == 0, sol.steps)
        if with_jacobian:
            out += (sol.residuals, sol.jacobian_r)
        return out

    return jit(run)


def _lm_fit(residuals, start, args, max_steps, problem=None, fixed=None):
    """Levenberg-Marquardt from ``start``: ``(value, converged, steps)``; with ``problem``,
    its residuals and their Jacobian's triangular factor at the answer are kept there
    (``_GeometryProblem.residuals_and_jacobian_r``). ``fixed``: parameters held at their
    start (a mask; an argument of the same program)."""
    fixed = np.zeros(len(start), bool) if fixed is None else np.asarray(fixed, bool)
    value, ok, steps, *rj = _lm_program(residuals, int(max_steps), problem is not None)(start, args, fixed)
    if problem is not None:
        problem.evaluated[np.asarray(value).tobytes()] = tuple(np.asarray(x) for x in rj)
    return value, bool(ok), int(steps)


@functools.lru_cache(maxsize=32)
def _residuals_program(residuals):
    """The residuals alone, one program per residual function."""
    return jit(residuals)


@functools.lru_cache(maxsize=32)
def _residuals_and_jacobian(residuals):
    """One program for the residuals and their Jacobian at a point (the covariance's);
    from the residuals' Jacobian blocks where they have them (the LM's own evaluation of
    the point, no step: NaN where the residuals are not finite, as ``jacfwd``'s would be)."""
    blocks = getattr(residuals, "jacobian_blocks", None)
    if blocks is None:
        return jit(lambda theta, a: (residuals(theta, a), jax.jacfwd(residuals)(theta, a)))

    def at(theta, a):
        sol = least_squares(residuals, theta, a, max_steps=0, jacobian=True, blocks=blocks)
        ok = jnp.isfinite(sol.cost)  # else the solver never took the point: no evaluation to give
        return jnp.where(ok, sol.residuals, jnp.nan), jnp.where(ok, sol.jacobian, jnp.nan)

    return jit(at)


def _in_human_range(lengths_mm, L0) -> bool:
    """Every length within 0.25-4 times its start (a fit outside has left the human hand)."""
    ratio = np.asarray(lengths_mm) / L0
    return bool(np.all(np.isfinite(ratio)) and np.all((ratio >= 0.25) & (ratio <= 4.0)))


def _solve(problem: _GeometryProblem, method, bounds, max_steps):
    """Least squares from the start: ``(theta, converged, steps, notes)``."""
    names, theta0, L0, residuals, args = problem.names, problem.theta0, problem.L0, problem.residuals, problem.args
    steps = 0
    notes = []
    if method == "lm":
        theta, converged, steps = _lm_fit(residuals, theta0, args, max_steps, problem)
    elif method == "lbfgsb":
        from ._bounded import minimize_bounded

        lo = np.concatenate([L0 * bounds[0], np.full(len(names) - 19, -np.inf)])
        hi = np.concatenate([L0 * bounds[1], np.full(len(names) - 19, np.inf)])
        res = minimize_bounded(lambda th: 0.5 * jnp.sum(residuals(th, args) ** 2), theta0, lo, hi, maxiter=2000)
        theta = jnp.asarray(res.x)
        converged, steps = res.converged, res.iterations
        if res.at_bound.any():
            notes.append("at a bound (value limited, not determined by the data): "
                         + ", ".join(n for n, a in zip(names, res.at_bound) if a))
    else:
        raise ValueError(f"method must be 'lm' or 'lbfgsb', got {method!r}")
    return theta, converged, steps, notes


def _uncertainty(problem: _GeometryProblem, theta, notes):
    """Covariance from the Jacobian at the optimum and the parameters the data do not
    determine: ``(cov, se, reduced chi-square, undetermined set, undetermined in order)``."""
    names, n_geo, residuals, args = problem.names, problem.n_geo, problem.residuals, problem.args
    fit_sensors, sensor_idx, prior_L = problem.fit_sensors, problem.sensor_idx, problem.prior_L
    sensor_prior_pct, sensor_prior_counts, prior_sd = (problem.sensor_prior_pct, problem.sensor_prior_counts,
                                                        problem.prior_sd)
    # uncertainty from the Jacobian at the optimum, through its triangular factor R (J = Q R:
    # the same column norms, singular values and right singular vectors)
    r, R = problem.residuals_and_jacobian_r(theta)
    dof = max(len(r) - len(names), 1)
    # residuals are standardised by stated uncertainties: inflate only if they scatter more
    # than stated (reduced chi-square > 1), never shrink below the stated uncertainty
    chi2_red = float(r @ r) / dof
    s2 = max(chi2_red, 1.0)
    col = np.sqrt(np.einsum("ij,ij->j", R, R))
    zero_column = col == 0  # a parameter no residual depends on (its column of R is zero too)
    col = np.where(zero_column, 1.0, col)
    # the scaled Jacobian J / col = Q (R / col): its SVD is that of R / col (a tall
    # (150,000 x 19) SVD took 0.16 s; the dense Jacobian's QR 0.13 s at 59 columns)
    _, S, Vt = np.linalg.svd(R / col, full_matrices=False)
    tol = S.max() * 1e-6 if S.size else 0.0
    null = Vt[S <= tol]
    cov_scaled = (Vt[S > tol].T / S[S > tol] ** 2) @ Vt[S > tol]
    cov = s2 * cov_scaled / np.outer(col, col)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    und = set()
    if len(null):
        und |= {names[i] for i in np.flatnonzero(np.max(np.abs(null), 0) > 0.05)}
    und |= {names[i] for i in range(len(names)) if names[i] in LENGTH_NAMES and se[i] > 10.0}
    if fit_sensors:
        # a sensor the data barely inform keeps (nearly) its prior uncertainty
        m_s = len(sensor_idx)
        psd = np.r_[np.full(m_s, sensor_prior_pct), np.full(m_s, sensor_prior_counts)]
        weak = [names[n_geo + i] for i in range(2 * m_s) if names[n_geo + i] not in und and se[n_geo + i] > 0.7 * psd[i]]
        und |= set(weak)
        if weak:
            notes.append("sensor parameters set by their prior alone (the data do not inform them): " + ", ".join(weak))
    und |= {names[i] for i in np.flatnonzero(zero_column)}
    prior_only = []
    if prior_L is not None:
        # a length the data barely inform: its uncertainty is (nearly) the prior's
        psd = np.asarray(prior_sd * prior_L)
        prior_only = [names[i] for i in range(19) if names[i] not in und and se[i] > 0.7 * psd[i]]
        und |= set(prior_only)
        if prior_only:
            notes.append("set by the anthropometric prior alone (the data do not inform them): " + ", ".join(prior_only))
    undetermined = [n for n in names if n in und]
    return cov, se, chi2_red, und, undetermined


def _refit_held(problem: _GeometryProblem, theta, und, steps, notes, method, max_steps):
    """The fit again with the undetermined parameters held at their start: ``(theta, steps)``."""
    names, theta0, L0, residuals, args = problem.names, problem.theta0, problem.L0, problem.residuals, problem.args
    held = np.array([n in und for n in names])
    if method == "lm" and held.any() and not held.all():
        # the undetermined parameters go back to their start; the others are refitted with them
        # held there, so the hand and sensors reported are one optimum, not a fitted set mixed
        # with reset values (on a synthetic glove session: 3.1 mm marker RMS, not 10.4). The
        # standard errors stay those of the full problem, which count the held ones' freedom.
        # a fresh fit from the start, the held ones fixed there: the first fit's program, the
        # held parameters a mask (no second program to compile), its residuals and
        # Jacobian at the answer kept for the report
        value, ok, n_steps = _lm_fit(residuals, theta0, args, max_steps, problem, fixed=held)
        refit = np.array(value)
        if ok and _in_human_range(refit[:19], L0):
            theta = refit
            steps += n_steps
        else:  # e.g. bases held along the finger with L4: the held start is far from the free optimum
            notes.append("the refit with the undetermined parameters held at their start failed; the values "
                         "reported are the full fit's, with the undetermined ones reset to their start")
    return theta, steps


def _fit_result(problem: _GeometryProblem, theta, cov, se, chi2_red, und, undetermined, converged, steps, notes):
    """The report: the fitted hand and sensors (start values where undetermined), values
    and standard errors, residuals, and the warnings the fit deserves."""
    names, n_geo, theta0, L0, residuals, args = (problem.names, problem.n_geo, problem.theta0, problem.L0,
                                                 problem.residuals, problem.args)
    unpack, side, qj, raw_arr, sensors, sensor_idx = (problem.unpack, problem.side, problem.qj, problem.raw_arr,
                                                      problem.sensors, problem.sensor_idx)
    m, valid, pin_idx, pin_f, pin_q = problem.m, problem.valid, problem.pin_idx, problem.pin_f, problem.pin_q
    has_markers, fit_sensors, fit_marker_frame = problem.has_markers, problem.fit_sensors, problem.fit_marker_frame
    marker_sd_mm, contact_mm, contact_sd_mm = problem.marker_sd_mm, problem.contact_mm, problem.contact_sd_mm
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(d, d)
    th = np.asarray(theta)
    vals = {n: (float("nan") if n in und else float(v)) for n, v in zip(names[:n_geo], th)}
    ses = {n: (float("inf") if n in und else float(s)) for n, s in zip(names[:n_geo], se)}
    # geometry: fitted values, initial values where undetermined
    th_safe = np.where([n in und for n in names], np.asarray(theta0), th)
    if not _in_human_range(th_safe[:19], L0):
        bad = [f"{n} {v:.1f} mm" for n, v, r in zip(LENGTH_NAMES, th_safe[:19], th_safe[:19] / L0)
               if not 0.25 <= r <= 4.0]
        raise ValueError("the fit left the range of human link lengths (" + ", ".join(bad) + "): the data "
                         "contradict the model (wrong glove calibration, markers in another frame, or "
                         "mislabelled pinches); method='lbfgsb' keeps lengths within bounds")
    thumb, fingers, bases, R, t = unpack(np.asarray(th_safe))
    geometry = HandGeometry(np.asarray(thumb), np.asarray(fingers), np.asarray(bases), side)
    fitted_cal = sensors
    sg, sgs, so, sos = {}, {}, {}, {}
    q_fit, pin_q_fit = qj, pin_q
    if fit_sensors:
        m_s = len(sensor_idx)
        u, v = th_safe[n_geo:n_geo + m_s], th_safe[n_geo + m_s:]
        gains = np.array(sensors.gains_deg, float)
        offsets = np.array(sensors.offsets, float)
        gains[sensor_idx] *= 1.0 + u / 100.0
        offsets[sensor_idx] += v
        fitted_cal = with_gains(sensors, gains, offsets)
        for k, i in enumerate(sensor_idx):
            nm = sensors.sensor_names[i]
            gname, oname = names[n_geo + k], names[n_geo + m_s + k]
            bad = gname in und or oname in und
            sg[nm] = float("nan") if bad else float(gains[i])
            sgs[nm] = float("inf") if bad else float(abs(sensors.gains_deg[i]) * se[n_geo + k] / 100.0)
            so[nm] = float("nan") if bad else float(offsets[i])
            sos[nm] = float("inf") if bad else float(se[n_geo + m_s + k])
        q_fit = jnp.asarray(fitted_cal.apply(raw_arr))
        notes.append("sensor standard errors count the marker noise only: noise in the raw counts (quantisation) "
                     "is an error in the inputs that biases fitted gains by a few per cent on synthetic data, "
                     "more than these errors say; check the result against reference postures")
        # errors in the raw counts are not modelled: a sensor whose signal spans few counts
        # has its gain pulled towards zero (regression dilution) by at least the rounding's share
        for i in sensor_idx:
            share = (1.0 / 12.0) / max(float(np.var(raw_arr[:, i])), 1e-12)
            if share > 0.01 and sensors.sensor_names[i] in sg and np.isfinite(sg[sensors.sensor_names[i]]):
                notes.append(f"{sensors.sensor_names[i]}: its signal spans only {np.ptp(raw_arr[:, i]):.0f} counts; "
                             f"its gain may be biased low by {100 * share:.0f} % or more (quantisation; record "
                             "postures that move it further)")
        pin_q_fit = q_fit[pin_idx] if len(pin_idx) else None
    rms = {}
    if has_markers:
        # the marker residuals at the reported parameters (the solver's own where it ended
        # there): standardised, zero where a marker is missing
        r_fit = problem.residuals_at(th_safe)
        dd = np.linalg.norm(r_fit[:m.size].reshape(m.shape), axis=-1)[valid] * marker_sd_mm
        rms["markers"] = float(np.sqrt(np.mean(dd**2)))
    if len(pin_idx):
        p = np.asarray(_positions(thumb, fingers, bases, pin_q_fit, side))
        dd = np.linalg.norm(p[:, 0] - p[np.arange(len(pin_f)), pin_f], axis=-1) * 1000
        rms["pinch_contact"] = float(np.sqrt(np.mean((dd - contact_mm) ** 2)))
        if rms["pinch_contact"] > 5 * max(contact_sd_mm, 1.0):
            notes.append(f"pinches contradict the model (contact RMS {rms['pinch_contact']:.1f} mm): check the pinch labels")
            warnings.warn(notes[-1], IdentifiabilityWarning, stacklevel=3)
    if has_markers:
        # the residuals are standardised: far more scatter than stated means the model does not fit
        # (bases taken from the starting hand, markers in another frame, angle errors), a bias the
        # standard errors, scaled up by the same factor, cannot show
        n_obs = 3 * int(valid.sum())
        if chi2_red > 1.0 + max(0.25, 6.0 * np.sqrt(2.0 / max(n_obs, 1))):
            notes.append(f"the markers scatter {np.sqrt(chi2_red):.2f} times the stated marker noise "
                         f"({marker_sd_mm:g} mm) about the fitted hand: the model does not fit these data (the "
                         "bases of the starting hand, the marker frame, or angle errors); the lengths may be biased "
                         "by more than their standard errors (scaled up by that factor) say. Start from the "
                         "person's hand size (or sized_to_markers), fit_marker_frame, or state a larger "
                         "marker_sd_mm if the markers are that noisy")
            warnings.warn(notes[-1], IdentifiabilityWarning, stacklevel=3)
    if undetermined:
        warnings.warn("not determined by the data: " + ", ".join(undetermined), IdentifiabilityWarning, stacklevel=3)
    frame = (np.asarray(R), np.asarray(t)) if fit_marker_frame else None
    saved = {"residuals": residuals, "args": args, "theta": np.asarray(theta), "theta0": np.asarray(theta0),
             "names": names, "cov": cov, "n_lengths": 19, "initial_sensors": sensors, "chi2_red": chi2_red}
    return GeometryFit(geometry, names, vals, ses, corr, undetermined, rms, converged, steps, frame, notes,
                       fitted_cal, sg, sgs, so, sos, saved)
