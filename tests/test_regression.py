"""Refactors keep outputs: the kinematics and solvers against fixtures written by an
earlier version (tests/make_regression_fixtures.py), float64, to 1e-12."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).parent
spec = importlib.util.spec_from_file_location("make_regression_fixtures", HERE / "make_regression_fixtures.py")
fixtures = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fixtures)

REFERENCE = np.load(HERE / "data" / "regression.npz")


@pytest.mark.slow
def test_outputs_match_the_reference():
    """One test, so the outputs are computed once (not on each xdist worker); every
    mismatching output is named. Closed forms (kinematics, Jacobians, analytic IK,
    reconstruction, coupling and description fits) to 1e-12. Iterative solutions
    (and the geometry calibration's lengths and errors) to 1e-8: the same code on an AVX2
    machine ends the pose-mode LM 2.5e-9 to 3.8e-9 rad from the fixtures, which AVX-512
    machines reproduce exactly (XLA's vector width changes the rounding of its sums, and a
    solver that stops at a tolerance carries such differences to its answer). Standard
    errors count relative to their size above 1: an angle only the solvers' weak prior
    holds (a joint no marker sees) has one of about 100 rad, from a curvature 1e10 below
    the rest, whose last digits are the linear algebra's rounding."""
    current = fixtures.outputs()
    assert sorted(current) == sorted(REFERENCE.files)
    bad = []
    for name in sorted(REFERENCE.files):
        scale = np.maximum(np.abs(REFERENCE[name]), 1.0) if "stderr" in name else 1.0
        err = float(np.max(np.abs(current[name] - REFERENCE[name]) / scale, initial=0.0))
        iterative = name.endswith(("_ik_positions", "_ik_poses")) or "_keypoints_" in name or "_markers_" in name \
            or name.startswith("fit_calibrate_")
        tol = 1e-8 if iterative else 1e-12
        if not err <= tol:  # NaN counts as a mismatch
            bad.append(f"{name}: max |difference| {err:.3g}")
    assert not bad, "outputs differ from the reference: " + "; ".join(bad)
