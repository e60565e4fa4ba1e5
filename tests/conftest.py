"""Tests run in float64 with rank promotion raising; the library itself flips no flags."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("JAXHAND_XLA_CACHE", "0")  # `jaxhand` subprocesses leave the user's cache alone

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

settings.register_profile("ci", max_examples=40, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=25, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def geometry():
    import jaxhand

    return jaxhand.HandGeometry.default()


@pytest.fixture(scope="session")
def left_geometry():
    import jaxhand

    return jaxhand.HandGeometry.default("left")


@pytest.fixture(scope="session")
def limits():
    import jaxhand

    return jaxhand.joint_limits("active")


@pytest.fixture
def rng(request):
    """A seeded generator per test (not shared): values never depend on test order or workers."""
    import zlib

    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))
