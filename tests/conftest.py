"""Tests run in float64 with rank promotion raising; the library itself flips no flags."""

import os
import shutil
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")

# One persistent compilation cache per test run, in a fresh folder: the two xdist workers,
# the notebooks' kernels and `jaxhand` subprocesses load what another has compiled instead
# of compiling it again (the suite's time is mostly XLA compiling), and the user's own
# cache is left alone. Removed when the run ends.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
TEST_XLA_CACHE = os.path.join(tempfile.gettempdir(), f"jaxhand-tests-xla-{_RUN}")
os.environ["JAX_COMPILATION_CACHE_DIR"] = TEST_XLA_CACHE
os.environ["JAXHAND_XLA_CACHE"] = TEST_XLA_CACHE
# small programs too (JAX's default keeps only those that took a second or more): the
# fits' eager steps compile dozens of them, the same in test after test
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.05"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

settings.register_profile("ci", max_examples=40, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=25, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_collection_modifyitems(config, items):
    """The slow tests first (a stable sort): xdist hands tests out in this order, so the
    longest start early and the run does not end on one worker with the other idle."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput"):  # the controlling process (or a run without xdist)
        shutil.rmtree(TEST_XLA_CACHE, ignore_errors=True)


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
