import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import jaxhand
from jaxhand import JOINT_NAMES, reduced_description
from jaxhand import reconstruct_file, solve_ik_file
from jaxhand.io import write_postures_csv


@pytest.fixture(scope="module")
def postures():
    d = reduced_description("circular-9")
    rng = np.random.default_rng(0)
    z = rng.uniform(0.0, 0.4, (3000, 9))
    q = np.asarray(d.expand(z)) + rng.normal(0, 0.02, (3000, 24))
    return np.clip(q, *jaxhand.joint_limits())


def test_stream_matches_in_memory(tmp_path, postures, geometry):
    src = tmp_path / "q.csv"
    write_postures_csv(src, postures)
    out = tmp_path / "out.csv"
    s = reconstruct_file(geometry, "circular-9", src, out, chunk_rows=512)
    r = jaxhand.reconstruct(geometry.astype(np.float32), "circular-9", postures.astype(np.float32))
    assert s.frames == len(postures)
    np.testing.assert_allclose(s.mean_mm, np.asarray(r.error.mm).mean(0), rtol=1e-3)
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert data.shape == (3000, 1 + 24 + 5 + 2)
    np.testing.assert_array_equal(data[:, 0], np.arange(2, 3002))  # the CSV line each row came from
    np.testing.assert_allclose(np.radians(data[:, 1:25]), np.asarray(r.q), atol=1e-5)


def test_malformed_rows_reported_with_line_numbers(tmp_path, postures, geometry):
    src = tmp_path / "q.csv"
    write_postures_csv(src, postures[:100])
    lines = src.read_text().splitlines()
    lines[5] = ",".join(["1"] * 23)  # wrong column count -> file line 6
    lines[7] = lines[7].replace(lines[7].split(",")[3], "abc", 1)  # text -> line 8
    lines[9] = ",".join(["nan"] * 24)  # NaN -> line 10
    src.write_text("\n".join(lines) + "\n")
    s = reconstruct_file(geometry, "prismatic-9", src, tmp_path / "o.csv", chunk_rows=64)
    assert [(b.line, b.reason.split()[0]) for b in s.bad_lines] == [(6, "expected"), (8, "not"), (10, "NaN")]
    assert s.frames == 97
    kept = np.loadtxt(tmp_path / "o.csv", delimiter=",", skiprows=1)[:, 0].astype(int)
    assert list(kept[:8]) == [2, 3, 4, 5, 7, 9, 11, 12]  # skipped rows never misalign the rest
    with pytest.raises(jaxhand.RecordingError, match=r"q\.csv:6"):
        reconstruct_file(geometry, "prismatic-9", src, tmp_path / "o2.csv", on_error="stop")
    assert not (tmp_path / "o2.csv").exists()  # nothing half-written
    assert not list(tmp_path.glob("*.part"))
    lines[5] = lines[6]  # now the first bad row is text (line 8): it stops the run too
    src.write_text("\n".join(lines) + "\n")
    with pytest.raises(jaxhand.RecordingError, match=r"q\.csv:8: not a number"):
        reconstruct_file(geometry, "prismatic-9", src, tmp_path / "o3.csv", on_error="stop")


def test_a_glitch_past_180_degrees_skips_that_row_only(tmp_path, postures, geometry):
    """Real gloves read a joint past 180 deg now and then: the row is reported, not the run."""
    deg = np.degrees(postures[:200])
    deg[17, 3] = 200.0
    np.save(tmp_path / "q.npy", deg)
    s = reconstruct_file(geometry, "circular-9", tmp_path / "q.npy", tmp_path / "o.csv", chunk_rows=64)
    assert s.frames == 199 and [(b.line, b.reason) for b in s.bad_lines] == [(17, "an angle beyond 180 degrees")]
    assert 17 not in np.loadtxt(tmp_path / "o.csv", delimiter=",", skiprows=1)[:, 0]
    with pytest.raises(ValueError, match="row 17: an angle beyond 180 degrees"):
        reconstruct_file(geometry, "circular-9", tmp_path / "q.npy", None, on_error="stop")


def test_npy_input(tmp_path, postures, geometry):
    np.save(tmp_path / "q.npy", np.degrees(postures))
    s = reconstruct_file(geometry, "circular-6", tmp_path / "q.npy", None, chunk_rows=1000)
    assert s.frames == 3000 and s.index_percent > 0


def _peak_rss_mb(script, *args):
    r = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, check=True)
    return float(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_memory_stays_flat_as_the_file_grows(tmp_path, postures):
    small, large = tmp_path / "small.csv", tmp_path / "large.csv"
    write_postures_csv(small, np.tile(postures, (2, 1)))  # 6,000 rows
    write_postures_csv(large, np.tile(postures, (40, 1)))  # 120,000 rows
    script = textwrap.dedent("""
        import resource, sys
        from jaxhand.cli import main
        main(["reconstruct", sys.argv[1], sys.argv[2], "--chunk", "2048", "--no-progress"])
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    """)
    a = _peak_rss_mb(script, str(small), str(tmp_path / "o1.csv"))
    b = _peak_rss_mb(script, str(large), str(tmp_path / "o2.csv"))
    assert b - a < 40, (a, b)  # 20x the rows, flat memory (the large file alone is ~30 MB of text)


def test_sharded_over_two_cpu_devices_matches_one(tmp_path, postures):
    src = tmp_path / "q.csv"
    write_postures_csv(src, postures[:1000])
    script = textwrap.dedent("""
        import sys, json, jax
        import jaxhand
        from jaxhand import reconstruct_file
        s = reconstruct_file(jaxhand.HandGeometry.default(), "circular-9", sys.argv[1], sys.argv[2], chunk_rows=256)
        print(json.dumps({"devices": jax.device_count(), "mm": s.mean_mm.tolist()}))
    """)
    outs = []
    for n in (1, 2):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        r = subprocess.run([sys.executable, "-c", script, str(src), str(tmp_path / f"o{n}.csv")],
                           capture_output=True, text=True, check=True, env=env)
        outs.append(__import__("json").loads(r.stdout.strip().splitlines()[-1]))
    assert [o["devices"] for o in outs] == [1, 2]
    np.testing.assert_allclose(outs[0]["mm"], outs[1]["mm"], rtol=1e-6)
    a = np.loadtxt(tmp_path / "o1.csv", delimiter=",", skiprows=1)
    b = np.loadtxt(tmp_path / "o2.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert a.shape[0] == 1000 and JOINT_NAMES


def _random_walk_tips(path, geometry, frames, seed):
    """Fingertips (mm, a CSV) of a slow random walk over the whole active range: a
    recording whose consecutive frames are close, some of them hard for a cold start."""
    lo, hi = (np.asarray(a) for a in jaxhand.joint_limits("active"))
    rng = np.random.default_rng(seed)
    q = np.empty((frames, 24))
    q[0] = rng.uniform(lo, hi)
    for t in range(1, frames):  # reflected at the limits
        x = q[t - 1] + 0.03 * rng.standard_normal(24)
        q[t] = np.where(x < lo, 2 * lo - x, np.where(x > hi, 2 * hi - x, x))
    tips = np.asarray(jaxhand.fingertip_positions(geometry, q)).reshape(-1, 15) * 1000.0
    cols = [f"{f}_{a}_mm" for f in jaxhand.FINGERS for a in "xyz"]
    np.savetxt(path, tips, delimiter=",", header=",".join(cols), comments="", fmt="%.6f")
    return tips.reshape(-1, 5, 3)


def test_ik_file_answers_every_row_and_retries_stragglers_from_the_previous_frame(tmp_path, geometry):
    tips = _random_walk_tips(tmp_path / "tips.csv", geometry, 3000, seed=1)
    # two LM steps: a cold start leaves some frames unconverged, which a neighbour's answer rescues
    cold = solve_ik_file(geometry, tmp_path / "tips.csv", tmp_path / "cold.csv", chunk_rows=1024, iterations=2,
                         warm_start=False)
    warm = solve_ik_file(geometry, tmp_path / "tips.csv", tmp_path / "warm.csv", chunk_rows=1024, iterations=2)
    assert cold.frames == warm.frames == 3000 and cold.retried == 0
    stragglers = cold.frames - cold.status_counts["converged"]
    assert stragglers > 0 and warm.retried == stragglers  # every straggler had an earlier converged frame
    assert 0 < warm.rescued <= warm.retried
    assert warm.status_counts["converged"] > cold.status_counts["converged"]
    for name, summary in (("cold", cold), ("warm", warm)):
        table = np.loadtxt(tmp_path / f"{name}.csv", delimiter=",", skiprows=1)
        assert table.shape == (3000, 26)
        status = table[:, 24].astype(int)
        for code, label in jaxhand.RESULT_NAMES.items():
            assert np.count_nonzero(status == code) == summary.status_counts[label]
        # the converged rows' angles (degrees) put the fingertips on the targets, as their residual says
        ok = status == 0
        reached = np.asarray(jaxhand.fingertip_positions(geometry, np.radians(table[ok, :24]))) * 1000.0
        error = np.linalg.norm(reached - tips[ok], axis=-1).max(-1)
        assert error.max() < 0.1 + 1e-3
        np.testing.assert_allclose(error, table[ok, 25], atol=2e-3)
    # a retry replaces an answer only where it is better: the converged frames of the cold pass stay as they were
    a = np.loadtxt(tmp_path / "cold.csv", delimiter=",", skiprows=1)
    b = np.loadtxt(tmp_path / "warm.csv", delimiter=",", skiprows=1)
    kept = a[:, 24] == 0
    np.testing.assert_array_equal(a[kept], b[kept])
    assert ((b[~kept, 24] == 0) | (b[~kept, 25] <= a[~kept, 25])).all()  # and the others only got better
