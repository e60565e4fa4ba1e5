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
    mismatching output is named. IK solutions: the solver's arithmetic is the
    reference's, so 1e-12 holds there too."""
    current = fixtures.outputs()
    assert sorted(current) == sorted(REFERENCE.files)
    bad = []
    for name in sorted(REFERENCE.files):
        err = float(np.max(np.abs(current[name] - REFERENCE[name]), initial=0.0))
        if not err <= 1e-12:  # NaN counts as a mismatch
            bad.append(f"{name}: max |difference| {err:.3g}")
    assert not bad, "outputs differ from the reference: " + "; ".join(bad)
