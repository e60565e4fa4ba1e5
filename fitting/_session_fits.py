"""Fits of whole sessions, with the files they write: what ``jaxhand calibrate``,
``jaxhand fit-couplings`` and ``jaxhand fit-description`` run.

Each function reads recording or session directories, runs the fit of this package,
writes its outputs atomically (nothing is half written; an existing file is replaced only
with ``force``, and every output is checked before any work starts) and returns a
summary with ``to_dict()`` and ``report()``; the command line only parses and prints.
Files hold millimetres and degrees; the fits' arrays are metres and radians.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxhand import Grasp, HandGeometry, Side
from jaxhand.io import RecordingError, SensorCalibration, atomic_output, load_session, session_postures

from ._couplings_fit import CouplingFit, fit_couplings
from ._description_fit import DescriptionFit, fit_description
from ._geometry_fit import GeometryFit, calibrate_geometry, sized_to_markers
from ._geometry_posterior import GeometryPosterior, sample_geometry
from ._outputs import beside, check_outputs
from ._posterior import DEFAULT_MAX_STEPS, DEFAULT_STEPS, CouplingPosterior, HierarchicalPosterior, sample_couplings
from ._posterior import sample_hierarchical


# --- a hand from a session with fingertip markers -----------------------------------------

@dataclass
class SessionCalibration:
    """What ``calibrate_session`` did: the fit, its check on held-out frames, the
    posterior (if sampled), the warnings the fit raised and the files written."""

    source: str
    fit: GeometryFit
    held_out: dict
    baseline: str
    sensors_fitted: bool = False
    posterior: GeometryPosterior | None = None
    warnings: list = field(default_factory=list)
    written: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """The hand file's content: the geometry (``HandGeometry.to_dict``, mm), the fit
        report and the posterior."""
        fit = self.fit
        out = {"geometry": fit.geometry.to_dict(),
               "fit": {"values_mm": fit.values_mm, "stderr_mm": fit.stderr_mm, "undetermined": fit.undetermined,
                       "residual_rms_mm": fit.residual_rms_mm, "converged": fit.converged, "held_out": self.held_out,
                       "notes": fit.notes},
               "source": self.source}
        if self.sensors_fitted:
            out["fit"]["sensors"] = {"gains_deg_per_count": fit.sensor_gains_deg, "gains_se": fit.sensor_gains_se_deg,
                                     "offsets_counts": fit.sensor_offsets, "offsets_se": fit.sensor_offsets_se,
                                     "calibration_file": beside(self.written[0], ".glove.json").name
                                     if self.written else None}
        if self.posterior is not None:
            out["posterior"] = self.posterior.to_dict()
        return out

    def report(self) -> str:
        ev = self.held_out
        lines = [self.fit.report(), *(f"warning: {w}" for w in self.warnings)]
        if self.posterior is not None:
            lines.append(self.posterior.summary())
        lines.append(f"held-out frames: fingertip error {ev['fitted']:.2f} mm with the fitted hand, "
                     f"{ev['baseline']:.2f} mm with {self.baseline} ({ev['improvement_percent']:.0f} % better)")
        return "\n".join(lines)


def calibrate_session(session, output=None, *, glove_calibration=None, fit_sensors: bool = False,
                      side: Side | None = None, hand_length: float | None = None, hand_breadth: float = 0.085,
                      holdout: float = 0.2, marker_sd_mm: float = 1.0, fit_marker_frame: bool = False,
                      posterior_steps: int = 0, seed: int = 0, progress: bool = False,
                      force: bool = False) -> SessionCalibration:
    """A user's link lengths from a session with fingertip markers; writes the hand file.

    The frames of every recording with markers are pooled in order and the last
    ``holdout`` fraction of them is held out: the fit sees the rest, and the held-out
    frames compare its fingertips with the starting hand's (``held_out``). The angles are
    the recordings' own, or with ``glove_calibration`` (a ``SensorCalibration`` or its
    file) the raw counts read through it; ``fit_sensors`` then refines its gains and
    offsets jointly with the lengths. The starting hand, whose bases (knuckle positions)
    the fit keeps, is the anthropometric hand of ``side`` (default: the side the
    recordings store, else right) of ``hand_length`` and ``hand_breadth`` (metres), or
    without them of the size that fits the training frames' markers best
    (``sized_to_markers``; with ``fit_sensors`` the average hand, from which the joint
    fit of lengths and sensors is steadier).

    Writes (when ``output`` is given): ``output`` (JSON: ``to_dict()``, usable as a hand
    file), ``OUTPUT.glove.json`` with ``fit_sensors`` and ``OUTPUT.chain.npz`` with
    ``posterior_steps`` (an emcee run of that many steps, ``sample_geometry``).
    """
    if not 0.0 < holdout < 1.0:
        raise ValueError(f"holdout must be a fraction between 0 and 1, got {holdout}")
    if fit_sensors and glove_calibration is None:
        raise ValueError("fit_sensors refines a glove calibration: give the starting one (glove_calibration)")
    glove_path = beside(output, ".glove.json") if output is not None and fit_sensors else None
    chain_path = beside(output, ".chain.npz") if output is not None and posterior_steps else None
    calibration_file = glove_calibration if isinstance(glove_calibration, (str, Path)) else None
    check_outputs([output, glove_path, chain_path], force, inputs=[calibration_file])
    recordings = load_session(session)
    if isinstance(glove_calibration, (str, Path)):
        glove_calibration = SensorCalibration.load(glove_calibration)
    if glove_calibration is not None:
        # angles from the raw counts through the glove calibration, not from the angle columns
        use = [r for r in recordings.values() if r.raw is not None and r.markers is not None]
        if not use:
            raise RecordingError(f"{session}: no recording with raw glove counts and fingertip markers")
        data = np.concatenate([r.raw for r in use]).astype(float)
    else:
        use = [r for r in recordings.values() if r.q is not None and r.markers is not None]
        if not use:
            raise RecordingError(f"{session}: no recording with joint angles and fingertip markers")
        data = np.concatenate([r.q for r in use])
    markers = np.concatenate([r.markers for r in use])
    if side is None:  # the side the recordings store (a left-handed user is calibrated as one)
        sides = {r.meta.get("side") or (r.meta.get("ground_truth") or {}).get("user", {}).get("side") for r in use}
        sides.discard(None)
        if len(sides) > 1:
            raise ValueError(f"{session}: recordings of both hands ({', '.join(sorted(sides))}); give the side")
        side = sides.pop() if sides else "right"
    n_hold = max(int(len(data) * holdout), 1)
    if hand_length is not None:
        initial = HandGeometry.from_hand_size(hand_length, hand_breadth, side)
        baseline = "the anthropometric hand of the given size"
    elif fit_sensors:  # the joint sensor fit from a sized start can leave the human range (synthetic sessions)
        initial = HandGeometry.default(side)
        baseline = "the anthropometric default"
    else:  # the size the training frames' markers say (the calibration keeps the start's bases)
        angles = glove_calibration.apply(data[:-n_hold]) if glove_calibration is not None else data[:-n_hold]
        initial = sized_to_markers(angles, markers[:-n_hold], side, rigid=fit_marker_frame)
        baseline = "the anthropometric hand sized to the markers"
    kw = dict(markers=markers[:-n_hold], initial=initial, marker_sd_mm=marker_sd_mm, fit_marker_frame=fit_marker_frame)
    if glove_calibration is not None:
        kw.update(raw=data[:-n_hold], sensors=glove_calibration, fit_sensors=fit_sensors)
    else:
        kw.update(postures=data[:-n_hold])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fit = calibrate_geometry(**kw)
        except ValueError as e:
            raise ValueError(f"{session}: {e}") from None
    if glove_calibration is not None:
        held_out = fit.evaluate(None, markers[-n_hold:], initial, raw=data[-n_hold:], baseline_sensors=glove_calibration)
    else:
        held_out = fit.evaluate(data[-n_hold:], markers[-n_hold:], initial)
    if glove_calibration is not None:
        baseline += " and read through the starting glove calibration"
    result = SessionCalibration(str(session), fit, held_out, baseline, sensors_fitted=fit_sensors,
                                warnings=[str(w.message) for w in caught])
    if output is not None:
        result.written.append(Path(output))
        if glove_path is not None:
            fit.sensors.save(glove_path)
            result.written.append(glove_path)
    if posterior_steps:
        result.posterior = sample_geometry(fit, steps=posterior_steps, seed=seed, chain_path=chain_path,
                                           progress=progress)
        if chain_path is not None:
            result.written.append(chain_path)
    if output is not None:
        with atomic_output(output) as fh:
            json.dump(result.to_dict(), fh, indent=2, default=float)
    return result


# --- coupling ratios of sessions ----------------------------------------------------------

@dataclass
class SessionCouplings:
    """What ``fit_session_couplings`` did: the posterior (one, or hierarchical across
    ``by`` groups), the least-squares fit, the frames used, and the files written."""

    posterior: CouplingPosterior | HierarchicalPosterior
    least_squares: CouplingFit
    table: str
    frames: int
    recordings: list
    sessions: list
    by: str | None
    unmeasured: dict
    tables_text: str
    written: list = field(default_factory=list)

    def to_dict(self) -> dict:
        ls = self.least_squares
        return {**self.posterior.to_dict(),
                "least_squares": {f"{d}/{i}": {"ratio": f.ratio if f.determined else None,
                                               "interval95": list(f.interval) if f.determined else None,
                                               "n_eff": f.n_eff, "paper": f.paper, "determined": f.determined,
                                               "reason": f.reason} for (d, i), f in ls.fits.items()},
                "table": self.posterior.table().to_dict(), "frames": self.frames,
                "recordings": self.recordings, "sessions": self.sessions, "by": self.by,
                "unmeasured_joints": self.unmeasured, "out_of_range_frames": ls.out_of_range}

    def report(self) -> str:
        lines = [f"{self.frames} frames from {len(self.recordings)} recording(s) in {len(self.sessions)} session(s), "
                 f"{self.table} table" + (f", pooled across {self.by} (hierarchical)" if self.by else ""),
                 self.posterior.summary()]
        if self.least_squares.out_of_range:
            lines.append(f"frames outside the active Table III range (of {self.frames}): "
                         + ", ".join(f"{j} {n}" for j, n in self.least_squares.out_of_range.items()))
        return "\n".join(lines)


def fit_session_couplings(sessions, output=None, *, grasp: Grasp = "circular", by: str | None = None,
                          walkers: int = 32, steps: int = DEFAULT_STEPS, max_steps: int | None = DEFAULT_MAX_STEPS,
                          seed: int = 0, offset: bool = False, plots: bool = True, progress: bool = False,
                          force: bool = False) -> SessionCouplings:
    """Coupling ratios of ``grasp``'s table from the joint angles of ``sessions``, with
    emcee uncertainty, beside the published ones.

    Recordings that declare another grasp are left out. With ``by`` (a label the
    recordings carry, e.g. ``"subject"``, or ``"recording"``), each group is fitted and
    the groups are pooled hierarchically (``sample_hierarchical``); otherwise all frames
    are one sample (``sample_couplings``). Joints a recording's layout did not measure
    are left out of the relations they enter.

    Writes (when ``output`` is given): ``output`` (JSON, ``to_dict()``), ``OUT.tables.md``
    (the tables), and unless ``plots`` is false ``OUT.relations.png`` (every relation's
    scatter) and, without ``by``, ``OUT.corner.png``; without ``by`` the chain is kept in
    ``OUT.chain.npz``.
    """
    from . import report as tables

    sessions = [sessions] if isinstance(sessions, (str, Path)) else list(sessions)
    paths = {}
    if output is not None:
        paths = {"tables": beside(output, ".tables.md"),
                 "relations": beside(output, ".relations.png") if plots else None,
                 "corner": beside(output, ".corner.png") if plots and not by else None,
                 "chain": beside(output, ".chain.npz") if not by else None}
    check_outputs([output, *paths.values()], force)
    data = session_postures(sessions, grasp, by)
    q = data.q
    if by:
        least_squares = fit_couplings(q, grasp, offset=offset, unmeasured=data.unmeasured)  # all frames pooled
        by_group = {g: q[data.groups == g] for g in dict.fromkeys(data.groups.tolist())}
        posterior = sample_hierarchical(by_group, grasp, walkers=walkers, steps=steps, max_steps=max_steps, seed=seed,
                                        offset=offset, unmeasured=data.unmeasured)
    else:
        posterior = sample_couplings(q, grasp, walkers=walkers, steps=steps, max_steps=max_steps, seed=seed,
                                     offset=offset, progress=progress, unmeasured=data.unmeasured,
                                     chain_path=paths.get("chain"))
        least_squares = posterior.least_squares  # the fit the walkers started from: not computed twice
    result = SessionCouplings(posterior, least_squares, grasp, int(len(q)), data.used, [str(s) for s in sessions], by,
                              data.unmeasured, tables.coupling_tables(posterior, least_squares, grasp, by=by))
    if output is None:
        return result
    figures = []
    if plots:
        from . import plots as figs

        if paths["corner"] is not None:
            figures.append(figs.corner_plot(posterior, paths["corner"]))
        figures.append(figs.relation_scatter(q, least_squares, paths["relations"], groups=data.groups,
                                             population=posterior if by else None))
    with atomic_output(paths["tables"]) as fh:
        fh.write(result.tables_text)
    with atomic_output(output) as fh:
        json.dump(result.to_dict(), fh, indent=2, default=float)
    result.written = [Path(output), paths["tables"], *figures]
    return result


# --- a reduced description of sessions ----------------------------------------------------

@dataclass
class SessionDescription:
    """What ``fit_session_description`` did: the fit, the recordings it used, the files."""

    fit: DescriptionFit
    recordings: list
    sessions: list
    unmeasured: dict
    frames: int
    written: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {**self.fit.to_dict(), "recordings": self.recordings, "sessions": self.sessions,
                "unmeasured_joints": self.unmeasured}

    def report(self) -> str:
        return f"{self.frames} frames from {len(self.recordings)} recording(s)\n{self.fit.report()}"


def fit_session_description(sessions, k: int, output=None, *, geometry: HandGeometry | None = None,
                            grasp: Grasp = "circular", cross_validate: str | None = None, k_max: int = 12,
                            plots: bool = True, force: bool = False) -> SessionDescription:
    """Choose ``k`` independent joints from the joint angles of ``sessions``, fit the map
    to all 24 and score it on held-out frames beside the paper's ``grasp`` description
    (``fit_description``; ``cross_validate`` names a label to hold out one group of at a
    time, default five contiguous blocks).

    Writes (when ``output`` is given): ``output`` (the description, loadable by
    ``reduced_description``, with the fit report), ``OUT.table-vi.txt`` and unless
    ``plots`` is false ``OUT.error-vs-k.png``.
    """
    sessions = [sessions] if isinstance(sessions, (str, Path)) else list(sessions)
    table = beside(output, ".table-vi.txt") if output is not None else None
    figure = beside(output, ".error-vs-k.png") if output is not None and plots else None
    check_outputs([output, table, figure], force)
    data = session_postures(sessions, None, cross_validate)
    fit = fit_description(data.q, k, data.groups, geometry=geometry, grasp=grasp, by=cross_validate,
                          k_max=max(k_max, k))
    result = SessionDescription(fit, data.used, [str(s) for s in sessions], data.unmeasured, int(len(data.q)))
    if output is None:
        return result
    fit.description.save(output, {"fit": result.to_dict()})
    with atomic_output(table) as fh:
        fh.write(fit.report() + "\n")
    result.written = [Path(output), table]
    if figure is not None:
        from . import plots as figs

        result.written.append(figs.error_versus_k_plot(fit, figure))
    return result
