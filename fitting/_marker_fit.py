"""Fit the hand to motion-capture markers that sit on the skin or a glove, not at joint
centres: per-marker offsets on their segments once per session, with the hand, then
per-frame wrist pose and joint angles.

* **the marker set** (``glove_markers``): which segment carries each marker, by the usual
  names (``<finger>_tip`` on the distal phalanx, ``<finger>_middle`` on the proximal
  phalanx, ``hand_*`` / ``palm_*`` on the back of the hand), with nominal offsets on the
  back of each finger; the back-of-hand markers' offsets are unknown (NaN) until the data
  place them;
* **initial palm offsets** from the data: the finger markers of the most open frames
  against the model's open hand (a Kabsch fit), which places the back-of-hand markers in
  the wrist frame; their side of the palm also says whether the hand is the side given;
* **per frame** (``jaxhand.solve_markers``): the wrist pose from the back-of-hand markers,
  then the angles by the LM core; a sequence is solved again from each frame's
  neighbours' solutions (100 Hz frames are close), keeping the better fit;
* **offsets** (``fit_offsets``): every marker's offset is a parameter shared by all
  frames, fitted by the keypoint calibration's Gauss-Newton with the frames eliminated
  (``shared_gauss_newton``), about a Gaussian prior (the nominal placement); standard
  errors from the reduced information, and an identifiability warning for offsets the
  motion does not determine (a session in which the fingers hardly move).
"""

from __future__ import annotations

from typing import Literal

import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from jaxhand import (
    RESULT_NAMES,
    HandGeometry,
    JointLimits,
    KeypointSolution,
    MarkerSet,
    Side,
    joint_limits,
    marker_jacobian,
    marker_positions,
    resting_prior,
    solve_markers,
)

from ._keypoint_fit import (
    PointModel,
    _angle_stderr,
    _huber_weights,
    _warm,
    average_hand,
    check_point_frames,
    shared_errors,
    shared_gauss_newton,
)
from ._warnings import IdentifiabilityWarning

_DORSAL_MM = 12.0  # a glove marker's centre above the bone's axis: half a finger's thickness + the marker's radius
_FINGER_ALIASES = {"pinky": "little", "thumb": "thumb", "index": "index", "middle": "middle", "ring": "ring",
                   "little": "little"}
_NAME = re.compile(r"^(thumb|index|middle|ring|little|pinky)[_ ]?(tip|middle|proximal|distal)$", re.IGNORECASE)
_PALM_NAME = re.compile(r"^(hand|palm|dorsum)[_ ]", re.IGNORECASE)


def glove_markers(names, geometry: HandGeometry | None = None) -> tuple[MarkerSet, list[str]]:
    """The marker set of a glove or skin marker layout, by the markers' names.

    ``<finger>_tip`` (or ``_distal``): the distal phalanx (thumb L3, a finger's L7), 35 %
    of it back from the tip; ``<finger>_middle`` (or ``_proximal``): the middle of the
    proximal phalanx (thumb L2, a finger's L5) -- on the shared Qualisys glove the tip to
    middle marker distances (60-66 mm on index, middle and ring) exceed the middle and
    distal phalanges together, so "middle" names the middle of the finger;
    ``hand_*``, ``palm_*``, ``dorsum_*``: the back of the hand (offsets NaN: placed from
    the data by ``fit_markers``). All on the back of the segment, ``12 mm`` above its axis.

    Returns ``(marker_set, ignored)``: the names no rule matched (an elbow, an object).
    """
    g = geometry or HandGeometry.default()
    kept, segments, offsets, ignored = [], [], [], []
    for name in names:
        m = _NAME.match(name)
        if m:
            finger, where = _FINGER_ALIASES[m.group(1).lower()], m.group(2).lower()
            distal = where in ("tip", "distal")
            if finger == "thumb":
                link = "thumb_L3" if distal else "thumb_L2"
            else:
                link = f"{finger}_L7" if distal else f"{finger}_L5"
            length = float(np.asarray(g.lengths(finger))[-1 if distal else 1])  # thumb L3/L2, a finger's L7/L5
            along = -0.35 * length if distal else -0.5 * length
            kept.append(name)
            segments.append(link)
            offsets.append([along, -_DORSAL_MM / 1000.0, 0.0])
        elif _PALM_NAME.match(name):
            kept.append(name)
            segments.append("palm")
            offsets.append([np.nan] * 3)
        else:
            ignored.append(name)
    if not kept:
        raise ValueError("no marker name follows the glove conventions (<finger>_tip, <finger>_middle, hand_*): "
                         "build a jaxhand.MarkerSet instead")
    return MarkerSet(kept, segments, np.asarray(offsets, float)), ignored


@dataclass
class MarkerFit:
    """Result of ``fit_markers``.

    Attributes:
        q: ``(N, 24)`` radians within the limits (NaN for an invalid frame).
        wrist: ``(N, 4, 4)`` the wrist frame in the capture frame (metres).
        markers: the ``MarkerSet`` with the fitted offsets.
        offsets_stderr_mm: ``(M, 3)`` standard errors of the offsets (NaN if not fitted),
            every frame's posture integrated out; where the markers cannot fix an offset
            (a last phalanx's marker along the arc about its joint) the prior's.
        geometry: the hand used.
        residual_mm: ``(N, M)`` fitted-to-measured distance per marker (NaN where unseen).
        status: ``(N,)`` result codes (``jaxhand.RESULT_NAMES``).
        q_stderr: ``(N, 24)`` standard error of each angle (radians), from the frame's
            Jacobian and ``noise_mm``: a joint the markers do not see has a large one.
        noise_mm: the marker noise used (per axis), estimated from the residuals.
        undetermined: offsets the data barely determine (they follow the prior).
        notes: what the fit decided and why.
    """

    q: np.ndarray
    wrist: np.ndarray
    markers: MarkerSet
    offsets_stderr_mm: np.ndarray
    geometry: HandGeometry
    residual_mm: np.ndarray
    status: np.ndarray
    q_stderr: np.ndarray
    noise_mm: float
    undetermined: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def summary(self) -> str:
        counts = {RESULT_NAMES[c]: int(np.sum(self.status == c)) for c in np.unique(self.status)}
        lines = [f"{len(self.q)} frames: " + ", ".join(f"{v} {k}" for k, v in counts.items()),
                 (f"median marker residual {np.nanmedian(self.residual_mm):.2f} mm; noise {self.noise_mm:.2f} mm "
                  "per axis"), "offsets (mm, segment frame: x along, y palmar, z):"]
        off = np.asarray(self.markers.offsets) * 1000.0
        for i, (n, s) in enumerate(zip(self.markers.names, self.markers.segments)):
            se = self.offsets_stderr_mm[i]
            lines.append(f"  {n:16s} {s:10s} " + " ".join(f"{v:7.1f}" for v in off[i])
                         + "  +- " + " ".join(f"{v:.1f}" for v in se)
                         + f"  median residual {np.nanmedian(self.residual_mm[:, i]):.1f} mm")
        return "\n".join(lines + self.notes)


def marker_theta_jacobian(g: HandGeometry, ms: MarkerSet, q, points):
    """The markers' derivatives in their offsets ``(N, M, 3, 3M)`` (m per mm): a marker is
    its segment's frame applied to its offset, so its derivative is the segment's rotation
    in the wrist frame (mirrored on the palm of a left hand), read off as the markers with
    each offset moved a unit along x, y, z less the markers ``points (N, M, 3)`` of ``ms``."""
    m = len(ms)
    # the marker set's own layout (one compiled program; the three as one layout of 3M
    # markers would exceed the native kernel's sizes)
    rotations = np.stack([np.asarray(marker_positions(g, q, ms.with_offsets(np.asarray(ms.offsets) + e)), float)
                          - points for e in np.eye(3)], -1)  # (N, M, 3, 3): d marker / d its offset (m per m)
    J = np.zeros((len(q), m, 3, m, 3))
    J[:, np.arange(m), :, np.arange(m), :] = np.moveaxis(rotations, 1, 0) / 1000.0  # marker i's block, columns 3i..
    return J.reshape(len(q), m, 3, 3 * m)


# the segments no joint lies beyond: a marker's place on the arc about the last joint's axis
# and that joint's angle trade exactly (turn one way, place the marker back the other way)
_LAST_PHALANGES = ("thumb_L3",) + tuple(f"{f}_L7" for f in ("index", "middle", "ring", "little"))


def _undetermined_why(ms: MarkerSet, undetermined) -> str:
    """The warning's reason for the offsets ``undetermined`` (``"name.axis"``)."""
    markers = {n.split(".")[0] for n in undetermined}
    last = sorted(n for n in markers if ms.segments[ms.names.index(n)] in _LAST_PHALANGES)
    why = []
    if last:
        why.append("on a last phalanx (" + ", ".join(last) + ") where a marker sits on the arc about the last "
                   "joint's axis trades against that joint's angle in every frame, which no motion separates: "
                   "state the placement as well as it is known, and read those joints' angles with it")
    if markers - set(last):
        why.append(", ".join(sorted(markers - set(last))) + ": the fingers moved too little, or the joints between "
                   "the markers take them up")
    return " (they follow the prior; " + "; ".join(why) + ")"


def _point_model(g: HandGeometry, ms: MarkerSet, theta_mm) -> PointModel:
    """The markers of ``ms`` on ``g`` as a ``PointModel`` of their offsets, at ``theta_mm``."""
    theta_mm = np.asarray(theta_mm, float).ravel()
    placed = ms.with_offsets(theta_mm.reshape(-1, 3) / 1000.0)
    return PointModel(lambda q: marker_positions(g, q, placed), lambda q: marker_jacobian(g, q, placed), theta_mm,
                      lambda q, points: marker_theta_jacobian(g, placed, q, points))


def _initial_palm(y, ms: MarkerSet, g: HandGeometry, notes):
    """Offsets for the back-of-hand markers whose offsets are NaN, from the frames in
    which the finger markers are furthest from the palm (the most open hand): a Kabsch
    fit of the finger markers to the model's open hand (and to its resting posture, the
    better kept) gives the wrist pose there, and with it the palm markers' offsets."""
    off = np.asarray(ms.offsets, float).copy()
    palm = [i for i, s in enumerate(ms.segments) if s == "palm"]
    fingers = [i for i, s in enumerate(ms.segments) if s != "palm"]
    unknown = [i for i in palm if not np.isfinite(off[i]).all()]
    if not unknown:
        return off
    known = ms.with_offsets(np.where(np.isfinite(off), off, 0.0))
    full = np.isfinite(y[:, fingers]).all((-1, -2)) & np.isfinite(y[:, palm]).all((-1, -2))
    if len(fingers) < 3 or not full.any():
        raise ValueError("placing the back-of-hand markers needs frames in which they and 3 or more finger markers "
                         "are all seen; give their offsets in the MarkerSet")
    idx = np.flatnonzero(full)
    centre = y[idx][:, palm].mean(1)
    spread = np.linalg.norm(y[idx][:, fingers] - centre[:, None], axis=-1).mean(-1)
    best = idx[np.argsort(-spread)[:20]]
    lim = joint_limits("active")
    candidates = [np.clip(np.zeros(24), lim.lower, lim.upper), np.asarray(resting_prior(lim))]
    models = [np.asarray(marker_positions(g, q, known))[fingers] for q in candidates]
    per_frame, costs = [], []
    for k in best:
        fits = [_kabsch(mdl, y[k, fingers]) for mdl in models]
        errs = [np.sum((mdl @ R.T + t - y[k, fingers]) ** 2) for mdl, (R, t) in zip(models, fits)]
        R, t = fits[int(np.argmin(errs))]
        per_frame.append((y[k, palm] - t) @ R)  # R^T (p - t): the palm markers in the wrist frame
        costs.append(min(errs))
    placed = np.median(np.stack(per_frame), 0)
    if g.side == "left":  # offsets are the right hand's mirrored (jaxhand.MarkerSet)
        placed = placed * [1.0, 1.0, -1.0]
    for j, i in enumerate(palm):
        if i in unknown:
            off[i] = placed[j]
    rms = float(np.sqrt(np.median(costs) / len(fingers)) * 1000.0)
    notes.append(f"back-of-hand markers placed from the {len(best)} most open frames (finger markers against the "
                 f"model's open hand: {rms:.1f} mm rms)")
    if np.median(off[palm, 1]) > 0:
        notes.append("the back-of-hand markers come out on the palm's side: is the hand the other side?")
    return off


def _kabsch(model, y):
    """Rigid fits ``y ~ R model + t`` of point sets ``(..., n, 3)`` (NumPy, batched over
    the leading axes): ``R (..., 3, 3)``, ``t (..., 3)``."""
    model, y = np.broadcast_arrays(model, y)
    mc, yc = model.mean(-2), y.mean(-2)
    U, _s, Vt = np.linalg.svd(np.swapaxes(model - mc[..., None, :], -1, -2) @ (y - yc[..., None, :]))
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    V = V * np.stack([np.ones_like(d), np.ones_like(d), np.where(d == 0, 1.0, d)], -1)[..., None, :]
    R = V @ np.swapaxes(U, -1, -2)
    return R, yc - np.einsum("...ij,...j->...i", R, mc)


def _palm_start(y, ms: MarkerSet, g: HandGeometry, prior):
    """A start ``(q (N, 24), wrist (N, 4, 4))`` for every frame: the wrist pose by Kabsch
    from the back-of-hand markers (a frame with fewer than 3 seen takes the next such
    frame's), the angles at the prior. NumPy, so the solver compiles one program (its
    warm-started one)."""
    palm = [i for i, s in enumerate(ms.segments) if s == "palm"]
    n = len(y)
    W = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    if len(palm) >= 3:
        yp = y[:, palm]
        ok = np.isfinite(yp).all((-1, -2))
        if ok.any():
            model = np.asarray(marker_positions(g, prior, ms))[palm]  # the palm markers in the wrist frame
            R, t = _kabsch(model, np.where(ok[:, None, None], yp, model))
            near = np.flatnonzero(ok)[np.clip(np.searchsorted(np.flatnonzero(ok), np.arange(n)), 0, ok.sum() - 1)]
            W[:, :3, :3], W[:, :3, 3] = R[near], t[near]
    return np.broadcast_to(prior, (n, 24)).copy(), W


def _solve_sequence(g, y, ms, w, limits, max_steps, warm=None, neighbours=True):
    """Every frame (from ``warm = (q, wrist)`` if given), then, with ``neighbours``, again
    from each neighbour's solution (frames of a sequence are close), keeping per frame the
    lower cost. Returns a ``jaxhand.KeypointSolution`` of NumPy arrays."""
    kw = {} if warm is None else {"q0": warm[0], "wrist0": warm[1]}
    sol = KeypointSolution(*(np.array(x) for x in solve_markers(g, y, ms, weights=w, limits=limits,
                                                                 max_steps=max_steps, **kw)))
    n = len(y)
    for shift in ((1, -1, 1) if neighbours else ()):
        ok = np.isfinite(sol.q).all(-1)
        src = np.clip(np.arange(n) - shift, 0, n - 1)
        use = ok[src]
        if not use.any():
            continue
        q0 = np.where(use[:, None], sol.q[src], sol.q)
        W0 = np.where(use[:, None, None], sol.wrist[src], sol.wrist)
        s2 = solve_markers(g, y, ms, weights=w, limits=limits, max_steps=max_steps,
                           q0=np.where(np.isfinite(q0), q0, 0.0), wrist0=np.where(np.isfinite(W0), W0, np.eye(4)))
        better = (np.array(s2.cost) < sol.cost) & (np.array(s2.result) != 3)
        for mine, theirs in zip(sol, s2):
            mine[better] = np.array(theirs)[better]
    return sol


def fit_markers(markers, marker_set: MarkerSet | None = None, *, names=None, geometry: HandGeometry | None = None,
                side: Side = "right", fit_offsets: bool = True, loss: Literal["huber", "l2"] = "huber",
                loss_scale_mm: float = 10.0, limits: JointLimits | None = None, max_steps: int = 40,
                calibration_frames: int = 1000, calibration_steps: int = 12, palm_prior_sd_mm: float = 20.0,
                finger_prior_sd_mm: float = 10.0, finger_side_sd_mm: float = 3.0, hand_length: float | None = None,
                noise_mm: float | None = None) -> MarkerFit:
    """Fit per-marker offsets (once per session) and per-frame poses to motion capture.

    Args:
        markers: ``(N, M, 3)`` metres in the capture frame, NaN where unseen, in the order
            of ``marker_set.names`` (or of ``names``).
        marker_set: which segment carries each marker and a first guess of its offset
            (NaN offsets on the palm are placed from the data); default:
            ``glove_markers(names)``, markers it does not recognise dropped (named in the
            notes).
        names: the markers' names (a ``jaxhand.io.MarkerSequence``'s ``names``), needed
            without a ``marker_set``.
        geometry: the hand (default: the average hand on ``side``; markers on a glove
            cannot separate the link lengths from the offsets, so they are kept).
        fit_offsets: fit the offsets (else use the marker set's).
        loss: ``"huber"`` (markers further than ``loss_scale_mm`` from the fit count
            less: swapped or ghost markers) or ``"l2"``.
        calibration_frames: the offsets are fitted on at most this many frames, evenly
            spread over the session; then every frame is solved with them.
        palm_prior_sd_mm: the back-of-hand offsets' prior sd about their start (mm);
        finger_prior_sd_mm, finger_side_sd_mm: a finger marker's prior sd along its
            segment, and across it (its height above the bone and its side), about the
            nominal placement (mm): a glove's markers sit on the back's midline.
        hand_length: metres, wrist crease to middle fingertip: the average hand scaled to
            it (when no ``geometry`` is given).

    Returns:
        ``MarkerFit``; frames that fail keep their place, with their status.
    """
    notes = []
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    if loss not in ("huber", "l2"):
        raise ValueError(f"loss must be 'huber' or 'l2', got {loss!r}")
    if geometry is None:
        if hand_length is not None:
            geometry = average_hand(float(hand_length), side)
            notes.append(f"geometry: the average hand scaled to {float(hand_length) * 1000:.0f} mm")
        else:
            geometry = HandGeometry.default(side)
            notes.append("geometry: the average hand (markers on a glove do not separate link lengths from offsets; "
                         "state hand_length or a calibrated geometry)")
    elif geometry.side != side:
        geometry = geometry.mirrored()
    y = np.asarray(markers, float)
    if marker_set is None:
        if names is None:
            raise ValueError("give a marker_set, or the markers' names for glove_markers")
        if y.ndim != 3 or y.shape[1] != len(names):
            raise ValueError(f"markers must have shape (N, {len(names)}, 3) for {len(names)} names, got {y.shape}")
        marker_set, ignored = glove_markers(names, geometry)
        if ignored:
            notes.append("markers not on the hand, left out: " + ", ".join(ignored))
        y = y[:, [list(names).index(n) for n in marker_set.names]]
    y = check_point_frames(y, len(marker_set), "markers", "marker", "the marker set's order")
    limits = limits or joint_limits("active")
    n, m = y.shape[:2]
    offsets = _initial_palm(y, marker_set, geometry, notes)
    if not np.isfinite(offsets).all():
        raise ValueError("marker offsets must be finite (NaN only for back-of-hand markers, placed from the data)")
    ms = marker_set.with_offsets(offsets)
    base_w = np.isfinite(y).all(-1).astype(float)

    sol = _solve_sequence(geometry, y, ms, base_w, limits, max_steps, _palm_start(y, ms, geometry, resting_prior(limits)))
    weights = base_w * (_huber_weights(sol.residual_mm, loss_scale_mm) if loss == "huber" else 1.0)
    se_mm = np.full((m, 3), np.nan)
    undetermined, offsets_cov = [], None
    if fit_offsets:
        sub = np.unique(np.linspace(0, n - 1, min(n, calibration_frames)).round().astype(int))
        sub = sub[sol.result[sub] != 3]
        ys, ws = y[sub], weights[sub]
        theta0 = offsets.ravel() * 1000.0
        # a finger marker's place along its segment is uncertain; its height above the bone and
        # its side (on the back's midline) much less so
        sd = np.array([[palm_prior_sd_mm] * 3 if s == "palm" else
                       [finger_prior_sd_mm, finger_side_sd_mm, finger_side_sd_mm] for s in ms.segments])
        P = (1.0 / sd ** 2).ravel()

        def point_model(th):
            return _point_model(geometry, ms, th)

        def solve_at(th, w, warm):  # from the current solution: the offsets move little in a step
            return _solve_sequence(geometry, ys, ms.with_offsets(th.reshape(-1, 3) / 1000.0), w, limits, max_steps,
                                   warm, neighbours=False)

        start = KeypointSolution(*(x[sub] for x in sol))
        theta, sol_sub, steps, converged = shared_gauss_newton(theta0, P, start, point_model, solve_at, ys, ws, limits,
                                                               calibration_steps)
        se, offsets_cov, undetermined_idx, _ok = shared_errors(point_model(theta), sol_sub, ys, ws, limits, P,
                                                               list(range(3 * m)))
        se_mm = se.reshape(m, 3)
        undetermined = sorted({f"{ms.names[i // 3]}.{'xyz'[i % 3]}" for i in undetermined_idx})
        if undetermined:
            warnings.warn("the markers' motion barely determines the offsets " + ", ".join(undetermined)
                          + _undetermined_why(ms, undetermined), IdentifiabilityWarning, stacklevel=2)
        ms = ms.with_offsets(theta.reshape(-1, 3) / 1000.0)
        notes.append(f"offsets fitted on {len(sub)} frames in {steps} steps (converged: {converged})")
        pulled = np.abs(theta - theta0) / np.sqrt(1.0 / P) > 3.0
        pulled = pulled.reshape(m, 3)
        moved = np.abs(theta - theta0).reshape(m, 3)
        far = [f"{ms.names[i]} {moved[i][pulled[i]].max():.0f} mm" for i in np.flatnonzero(pulled.any(-1))
               if ms.segments[i] != "palm"]
        if far:
            notes.append("the data pull these markers more than 3 prior sd from their placement (the hand model's "
                         "palm or lengths differ from this person's, or a marker sits elsewhere): " + ", ".join(far))
        sol = _solve_sequence(geometry, y, ms, weights, limits, max_steps, _warm(sol))
    if loss == "huber":
        weights = base_w * _huber_weights(sol.residual_mm, loss_scale_mm)
        sol = _solve_sequence(geometry, y, ms, weights, limits, max_steps, _warm(sol))
    # the offsets' uncertainty in the angles' errors too: the last joints' angles are read
    # relative to where their markers sit on the arc about them
    stderr, noise = _angle_stderr(_point_model(geometry, ms, np.asarray(ms.offsets) * 1000.0), sol, y, weights,
                                  limits, noise_mm, offsets_cov)
    code = sol.result
    if (code != 0).any():
        notes.append("frames not converged: " + ", ".join(
            f"{int(np.sum(code == c))} {RESULT_NAMES[int(c)]}" for c in np.unique(code) if c != 0))
    return MarkerFit(sol.q, sol.wrist, ms, se_mm, geometry, sol.residual_mm, code, stderr, noise, undetermined, notes)
