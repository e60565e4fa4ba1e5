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


@pytest.fixture(scope="module")
def current():
    return fixtures.outputs()


@pytest.mark.parametrize("name", sorted(REFERENCE.files))
def test_outputs_match_the_reference(current, name):
    # IK solutions: the solver's arithmetic is the reference's, so 1e-12 holds there too
    np.testing.assert_allclose(current[name], REFERENCE[name], rtol=0, atol=1e-12, err_msg=name)
