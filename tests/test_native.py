"""The native float32 fingertip-poses kernel against the XLA closed form and the NumPy oracle,
its batching and derivative rules, and the fallback when it cannot be built."""

import importlib.machinery
import importlib.util
import json
import os
import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import jaxhand
from jaxhand import HandGeometry, fingertip_poses, native_kernel_status
from jaxhand._fk import _fingertip_poses_core, _poses_closed_form

from oracle import random_geometry_arrays, tip_poses

HAVE_COMPILER = any(shutil.which(c) for c in ("c++", "g++", "clang++")) or bool(os.environ.get("CXX"))
needs_kernel = pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler on this machine: XLA path only")

# 37 hands: two full SIMD blocks and a partial one; 5000: several chunks, so the thread pool is used
N_SMALL, N_THREADED = 37, 5000


@pytest.fixture(scope="session")
def closed_form():
    return jaxhand.jit(_poses_closed_form, static_argnames=("side",))


def _f32(g):
    return g.astype(jnp.float32)


def _args(g):
    return g.thumb_lengths, g.finger_lengths, g.bases


@needs_kernel
def test_kernel_is_built_and_used_where_a_compiler_exists(geometry):
    status = native_kernel_status()
    assert status.available, status.reason
    assert os.path.isfile(status.library)
    g = _f32(geometry)
    hlo = _fingertip_poses_core.lower(*_args(g), jnp.zeros((8, 24), jnp.float32), "right").as_text()
    assert "jaxhand_fingertip_poses_f32" in hlo
    # float64 keeps the XLA closed form (accurate sin/cos; the 1e-10 oracle test)
    hlo64 = _fingertip_poses_core.lower(*_args(geometry), jnp.zeros((8, 24)), "right").as_text()
    assert "jaxhand_fingertip_poses_f32" not in hlo64


@needs_kernel
@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("n", [N_SMALL, N_THREADED])
def test_kernel_matches_closed_form_and_oracle(rng, closed_form, side, n):
    tl, fl, bs = random_geometry_arrays(rng)
    g = _f32(HandGeometry(tl, fl, bs, side))
    q = rng.uniform(-np.pi, np.pi, (n, 24)).astype(np.float32)
    got = np.asarray(fingertip_poses(g, q))
    np.testing.assert_allclose(got, np.asarray(closed_form(*_args(g), jnp.asarray(q), side=side)), atol=1e-6)
    want = tip_poses(*(np.asarray(x, float) for x in _args(g)), q.astype(float), side)
    np.testing.assert_allclose(got, want, atol=3e-6)
    assert np.all(got[..., 3, :] == np.array([0, 0, 0, 1], np.float32))


@needs_kernel
@given(arrays(np.float32, (N_SMALL, 24), elements=st.floats(-3.0, 3.0, width=32)))
def test_property_kernel_matches_closed_form(closed_form, q):
    g = _f32(HandGeometry.default())
    np.testing.assert_allclose(np.asarray(fingertip_poses(g, q)),
                               np.asarray(closed_form(*_args(g), jnp.asarray(q), side="right")), atol=1e-6)


@needs_kernel
@pytest.mark.parametrize("shape", [(), (0,), (1,), (3, 5)])
def test_kernel_any_leading_shape(closed_form, rng, shape):
    g = _f32(HandGeometry.default("left"))
    q = rng.uniform(-1.5, 1.5, shape + (24,)).astype(np.float32)
    got = fingertip_poses(g, q)
    assert got.shape == shape + (5, 4, 4) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), np.asarray(closed_form(*_args(g), jnp.asarray(q), side="left")),
                               atol=1e-6)


@needs_kernel
def test_kernel_under_vmap_over_postures_and_over_geometries(closed_form, rng):
    g = _f32(HandGeometry.default())
    q = jnp.asarray(rng.uniform(-1.5, 1.5, (4, N_SMALL, 24)).astype(np.float32))
    core = lambda tl, fl, bs, qq: _fingertip_poses_core(tl, fl, bs, qq, "right")  # noqa: E731
    # over q only: folded into one kernel call
    v = jax.vmap(core, in_axes=(None, None, None, 0))(*_args(g), q)
    np.testing.assert_allclose(np.asarray(v), np.asarray(core(*_args(g), q)), atol=0)
    # over the geometry (q shared, then q batched too): the closed form per geometry
    scales = jnp.asarray([0.9, 1.0, 1.1, 1.2], jnp.float32)
    scaled = lambda s: (g.thumb_lengths * s, g.finger_lengths * s, g.bases)  # noqa: E731
    for q_axis, qq in ((None, q[0]), (0, q)):
        got = jax.vmap(lambda s, x: core(*scaled(s), x), in_axes=(0, q_axis))(scales, qq)
        for i, s in enumerate(scales):
            want = closed_form(*scaled(s), qq if q_axis is None else qq[i], side="right")
            np.testing.assert_allclose(np.asarray(got[i]), np.asarray(want), atol=1e-6)


@needs_kernel
def test_kernel_gradients_are_those_of_the_closed_form(closed_form, rng):
    # the primal mirror is checked above; the derivative rule is the same for both sides
    g = _f32(HandGeometry.default())
    q = jnp.asarray(rng.uniform(-1.5, 1.5, (N_SMALL, 24)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(N_SMALL, 5, 4, 4)).astype(np.float32))
    all_args = (0, 1, 2, 3)
    native = jaxhand.jit(jax.grad(lambda *a: jnp.sum(_fingertip_poses_core(*a, "right") * w), argnums=all_args))
    xla = jaxhand.jit(jax.grad(lambda *a: jnp.sum(_poses_closed_form(*a, "right") * w), argnums=all_args))
    for gn, gx in zip(native(*_args(g), q), xla(*_args(g), q)):
        np.testing.assert_allclose(np.asarray(gn), np.asarray(gx), rtol=1e-5, atol=1e-5)
    # forward mode through the kernel's JVP, against float64's analytic Jacobian
    J32 = jax.vmap(jax.jacfwd(lambda qq: _fingertip_poses_core(*_args(g), qq, "right")[..., :3, 3]))(q[:4])
    J64 = jaxhand.fingertip_jacobian(HandGeometry.default(), q[:4].astype(jnp.float64))
    np.testing.assert_allclose(np.asarray(J32, float), np.asarray(J64), atol=2e-6)


@needs_kernel
@pytest.mark.parametrize("side", ["right", "left"])
def test_positions_kernel_matches_the_closed_form_batched_and_differentiated(rng, side):
    from jaxhand._fk import _positions_closed_form, _positions_core

    g = _f32(HandGeometry(*random_geometry_arrays(rng), side))
    assert "jaxhand_fingertip_poses_f32" in _positions_core.lower(*_args(g), jnp.zeros((8, 24), jnp.float32),
                                                                  side).as_text()
    q = rng.uniform(-np.pi, np.pi, (N_THREADED, 24)).astype(np.float32)
    got = np.asarray(jaxhand.fingertip_positions(g, q))
    assert got.shape == (N_THREADED, 5, 3)
    closed = jaxhand.jit(_positions_closed_form, static_argnames=("side",))
    np.testing.assert_allclose(got, np.asarray(closed(*_args(g), jnp.asarray(q), side=side)), atol=1e-6)
    want = tip_poses(*(np.asarray(x, float) for x in _args(g)), q.astype(float), side)[..., :3, 3]
    np.testing.assert_allclose(got, want, atol=3e-6)
    # a vmap over postures folds into the kernel; derivatives are the closed form's
    qb = jnp.asarray(q[: 3 * N_SMALL].reshape(3, N_SMALL, 24))
    v = jax.vmap(lambda x: _positions_core(*_args(g), x, side))(qb)
    np.testing.assert_array_equal(np.asarray(v), np.asarray(_positions_core(*_args(g), qb, side)))
    w = jnp.asarray(rng.normal(size=(N_SMALL, 5, 3)).astype(np.float32))
    native = jaxhand.jit(jax.grad(lambda x: jnp.sum(_positions_core(*_args(g), x, side) * w)))(qb[0])
    xla = jaxhand.jit(jax.grad(lambda x: jnp.sum(_positions_closed_form(*_args(g), x, side) * w)))(qb[0])
    np.testing.assert_allclose(np.asarray(native), np.asarray(xla), rtol=1e-5, atol=1e-6)


@needs_kernel
@pytest.mark.parametrize("positions", [False, True])
@pytest.mark.parametrize("n", [1, N_SMALL, N_THREADED])
def test_an_eager_call_checks_its_angles_in_the_kernel_with_the_checks_own_errors(rng, monkeypatch, positions, n):
    """An eager float32 call reads its value checks from the kernel's own pass over ``q``
    (no NumPy pass before it): valid angles give the unchecked kernel's answer bit for
    bit; NaN, inf or an angle beyond pi in any hand (the first, a middle one, the last of
    a partial block) raises the checks' own error, and nothing with the checks off;
    float32(pi) itself passes, as in NumPy. With ``out`` the angles are checked first, so
    a bad call leaves ``out`` alone."""
    from jaxhand import _fk

    public = jaxhand.fingertip_positions if positions else jaxhand.fingertip_poses
    unchecked = _fk._positions_core if positions else _fk._fingertip_poses_core
    kernel_calls = []
    checked = _fk._CHECKED_CORE[positions]
    monkeypatch.setitem(_fk._CHECKED_CORE, positions, lambda *a: kernel_calls.append(a[3].shape) or checked(*a))
    g = HandGeometry.default()
    q = rng.uniform(-1.5, 1.5, (n, 24)).astype(np.float32)
    got = public(g, q)
    assert kernel_calls, "the checked kernel did not run"
    np.testing.assert_array_equal(np.asarray(got), np.asarray(unchecked(*_args(g), jnp.asarray(q), "right")))
    for row in sorted({0, n // 2, n - 1}):
        for value, message in ((np.nan, "contains NaN"), (np.inf, "contains NaN or inf"), (3.2, "look like degrees"),
                               (-200.0, "look like degrees")):
            bad = q.copy()
            bad[row, (7 * row) % 24] = value
            with pytest.raises(ValueError, match=message):
                public(g, bad)
            with jaxhand.value_checks(False):
                public(g, bad)
            with pytest.raises(ValueError, match=message):
                public(g, bad, out=got)
            assert not got.is_deleted()
    edge = q.copy()
    edge[-1, 5] = -np.float32(np.pi)
    np.testing.assert_array_equal(np.asarray(public(g, edge)),
                                  np.asarray(unchecked(*_args(g), jnp.asarray(edge), "right")))


def assert_same_point_fits(a, b):
    """Two ``KeypointSolution`` of one batch, float64 (the kernel's and the XLA program's):
    frames in the second pass, the same result codes frame for frame, angles and wrist
    poses to 1e-9 (NaN on both where a frame is invalid); the valid frames' step counts the
    same, their residuals and costs to 1e-9. (A frame reported invalid, too few points or
    not a hand's scale, is not solved to an answer: the two paths may stop it at different
    steps.)"""
    from jaxhand._ik_points import FIRST_PASS_STEPS
    from jaxhand._lm import INVALID_INPUT

    assert np.asarray(a.iterations).max() > FIRST_PASS_STEPS  # frames past the restart
    np.testing.assert_array_equal(np.asarray(a.result), np.asarray(b.result))
    for name in ("q", "wrist"):
        np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), rtol=0, atol=1e-9)
    valid = np.asarray(b.result) != INVALID_INPUT
    np.testing.assert_array_equal(np.asarray(a.iterations)[valid], np.asarray(b.iterations)[valid])
    np.testing.assert_allclose(np.asarray(a.residual_mm)[valid], np.asarray(b.residual_mm)[valid], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(a.cost)[valid], np.asarray(b.cost)[valid], rtol=1e-9)

def _vm_flags(address: int) -> list[str]:
    """The kernel's ``VmFlags`` of the mapping of this process that holds ``address``."""
    inside = False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = re.match(r"^([0-9a-f]+)-([0-9a-f]+) ", line)
        if head:
            inside = int(head[1], 16) <= address < int(head[2], 16)
        elif inside and line.startswith("VmFlags:"):
            return line.split()[1:]
    raise AssertionError(f"no mapping holds {address:#x}")


@needs_kernel
@pytest.mark.skipif(not Path("/sys/kernel/mm/transparent_hugepage").is_dir(),
                    reason="no transparent huge pages (Linux)")
@pytest.mark.parametrize("positions", [False, True])
def test_a_large_answer_of_the_kernel_is_given_huge_pages_before_it_is_written(rng, positions):
    """A default call's large answer is a buffer XLA maps anew; its first touch in 4 KiB
    pages took most of the call at 1e6 hands (docs/benchmarks.md), so the kernel advises
    huge pages (MADV_HUGEPAGE: ``hg`` in the mapping's flags) for its whole 2 MiB pages."""
    q = rng.uniform(-1.0, 1.0, (80_000, 24)).astype(np.float32)  # 25.6 MB of poses, 4.8 MB of positions
    g = HandGeometry.default()
    out = (jaxhand.fingertip_positions if positions else jaxhand.fingertip_poses)(g, q)
    huge = 1 << 21
    page = (out.unsafe_buffer_pointer() + huge - 1) // huge * huge
    assert page + huge <= out.unsafe_buffer_pointer() + out.nbytes
    assert "hg" in _vm_flags(page)
    assert np.array_equal(np.asarray(out), np.asarray(fingertip_poses(g, q))[..., :3, 3] if positions else
                          np.asarray(_fingertip_poses_core(*_args(g), jnp.asarray(q), "right")))


def _run_python(code, env_extra=None):
    env = {k: v for k, v in os.environ.items() if k not in ("CXX", "JAXHAND_NATIVE")}
    env.update(env_extra or {})
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


# float32 poses through whichever path the status gives, against float64; LIBRARY (a path
# or None) points the loader at another build, as another install would
_PROBE = """
import json, numpy as np, jax.numpy as jnp, jaxhand
from jaxhand import _native_kernel
from pathlib import Path
library = {library!r}
if library is not None:
    _native_kernel.library_path = lambda: Path(library)
g = jaxhand.HandGeometry.default().astype(jnp.float32)
q = np.random.default_rng(0).uniform(-1.5, 1.5, (40, 24)).astype(np.float32)
t = np.asarray(jaxhand.fingertip_poses(g, q))
ref = np.asarray(jaxhand.fingertip_poses(jaxhand.HandGeometry.default(), q.astype(np.float64)))
s = jaxhand.native_kernel_status()
print(json.dumps({{"available": s.available, "reason": s.reason, "library": s.library, "variant": s.variant,
                   "err": float(np.abs(t - ref).max())}}))
"""


def _build_module():
    spec = importlib.util.spec_from_file_location("native_build", Path(jaxhand.__file__).parent / "_native" / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _include_dir():
    import jaxlib

    return Path(jaxlib.__file__).parent / "include"


def test_turned_off_uses_the_closed_form_and_says_so():
    r, err = _run_python(_PROBE.format(library=None), {"JAXHAND_NATIVE": "0"})
    assert not r["available"] and "turned off by JAXHAND_NATIVE" in r["reason"], r
    assert r["err"] < 2e-6
    assert "XLA path" not in err  # turning it off is not worth a warning


@pytest.mark.parametrize("record, reason", [
    (None, "no build record"),
    ({"built": False, "reason": "no C++ compiler found (install g++ or set CXX)"}, "not built at install: no C++"),
    ({"built": True, "jaxlib": "0.0.1"}, "built against jaxlib 0.0.1"),
])
def test_an_install_without_the_kernel_uses_the_closed_form_says_why_and_warns_once(tmp_path, record, reason):
    library = tmp_path / ("_fingertip_poses" + importlib.machinery.EXTENSION_SUFFIXES[0])
    if record is not None:
        (tmp_path / "_fingertip_poses.json").write_text(json.dumps(record))
    r, err = _run_python(_PROBE.format(library=str(library)))
    assert not r["available"] and reason in r["reason"], r
    assert r["err"] < 2e-6
    assert err.count("float32 fingertip poses use the XLA path") == 1, err


@pytest.mark.parametrize("cxx, reason", [("/nonexistent/c++", "no C++ compiler"), ("false", "false failed")])
def test_a_build_that_cannot_run_says_why_and_leaves_nothing(tmp_path, cxx, reason):
    build = _build_module()
    out = tmp_path / "kernel.so"
    with pytest.raises(build.BuildError, match=re.escape(reason)):
        build.build(out, _include_dir(), compiler=build.find_compiler({"CXX": cxx}) if "/" in cxx else cxx)
    assert list(tmp_path.iterdir()) == []  # nothing half-built left behind


@needs_kernel
@pytest.mark.slow
def test_a_fresh_build_loads_runs_the_widest_variant_and_a_damaged_one_falls_back(tmp_path):
    build = _build_module()
    library = tmp_path / ("_fingertip_poses" + importlib.machinery.EXTENSION_SUFFIXES[0])
    import jaxlib

    record = build.build(library, _include_dir())
    assert record["built"] and sorted(p.name for p in tmp_path.iterdir()) == [library.name]
    build.write_record(build.record_path(library), {**record, "jaxlib": jaxlib.__version__})
    r, _ = _run_python(_PROBE.format(library=str(library)))
    assert r["available"] and r["library"] == str(library), r
    assert r["reason"].startswith("built at install with") and r["err"] < 2e-6
    if platform.machine().lower() in ("x86_64", "amd64"):  # the widest this CPU (and OS) runs
        flags = Path("/proc/cpuinfo").read_text()
        want = "avx512f" if " avx512f" in flags else "avx2" if (" avx2" in flags and " fma" in flags) else "generic"
        assert r["variant"] == want, r
    library.write_bytes(b"not a shared library")
    r, err = _run_python(_PROBE.format(library=str(library)))
    assert not r["available"] and r["reason"].startswith("load failed"), r
    assert r["err"] < 2e-6 and "XLA path" in err
    # a library built from an older source (an editable install not rebuilt): says so
    old_source = tmp_path / "old.cc"
    old_source.write_text('extern "C" const char* JaxhandFingertipPosesVariant() { return "generic"; }\n'
                          'extern "C" int JaxhandFingertipPosesF32() { return 0; }\n')
    subprocess.run([build.find_compiler(), "-shared", "-fPIC", str(old_source), "-o", str(library)], check=True,
                   timeout=120)
    r, err = _run_python(_PROBE.format(library=str(library)))
    assert not r["available"] and "predates this jaxhand" in r["reason"] and "JaxhandAnalyticIKF32" in r["reason"], r
    assert r["err"] < 2e-6 and "XLA path" in err


def test_setup_build_ext_without_a_working_compiler_still_succeeds_and_records_why(tmp_path):
    """The install's build step (setup.py build_ext) with CXX set to a failing compiler:
    it succeeds, builds no library and writes the reason where jaxhand reads it."""
    root = Path(jaxhand.__file__).parents[1]
    env = {**os.environ, "CXX": "false"}
    r = subprocess.run([sys.executable, str(root / "setup.py"), "-q", "build_ext", "--build-lib", str(tmp_path),
                        "--build-temp", str(tmp_path / "tmp")], cwd=root, capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "native FK kernel not built" in r.stderr
    native = tmp_path / "jaxhand" / "_native"
    record = json.loads((native / "_fingertip_poses.json").read_text())
    assert record["built"] is False and "false failed" in record["reason"], record
    assert not list(native.glob("*.so"))
