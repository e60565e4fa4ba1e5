"""Markers on segments: positions against the plain DH product, the Qualisys reader, the
marker solver and fit_markers, whose offsets and angles are checked against a known truth
(a synthetic glove with markers off the joint centres, a hand moving in the room, 1 mm noise).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import data_synth
import fitting
import jaxhand
import oracle
from jaxhand.io import read_qualisys_tsv

# the glove markers in the order of the shared Qualisys recording: the same layout, so the
# synthetic fit and the real one (tests/test_real_data.py) share their compiled programs
NAMES = ["hand_top", "hand_left", "hand_right", "thumb_tip", "thumb_middle", "little_tip", "little_middle", "ring_tip",
         "ring_middle", "middle_middle", "middle_tip", "index_tip", "index_middle"]
# each link's DH frame in forward_kinematics' 24 frames
FRAME = {"thumb_L1": 1, "thumb_L2": 2, "thumb_L3": 3}
FRAME.update({f"{f}_L{i}": 4 + 5 * k + j for k, f in enumerate(jaxhand.FINGERS[1:])
              for i, j in ((4, 0), (5, 2), (6, 3), (7, 4))})


def _every_segment(rng):
    segs = list(jaxhand.SEGMENTS)
    return jaxhand.MarkerSet([f"m{i}" for i in range(len(segs))], segs, rng.normal(0, 0.01, (len(segs), 3)))


@pytest.mark.parametrize("side", ["right", "left"])
def test_marker_positions_are_points_fixed_in_the_dh_frames(side):
    rng = np.random.default_rng(3)
    g = jaxhand.HandGeometry.from_hand_size(0.18, 0.08, side=side)
    ms = _every_segment(rng)
    lim = jaxhand.joint_limits("active")
    q = rng.uniform(lim.lower, lim.upper, (16, 24))
    got = np.asarray(jaxhand.marker_positions(g, q, ms))
    F = oracle.joint_frames(np.asarray(g.thumb_lengths), np.asarray(g.finger_lengths), np.asarray(g.bases), q, side)
    S = np.diag([1.0, 1.0, -1.0]) if side == "left" else np.eye(3)
    for i, s in enumerate(ms.segments):
        o = np.asarray(ms.offsets)[i]
        # a left hand's offset is the right hand's mirrored: the same anatomical place
        want = S @ o if s == "palm" else np.einsum("nij,j->ni", F[:, FRAME[s], :3, :3], S @ o) + F[:, FRAME[s], :3, 3]
        np.testing.assert_allclose(got[:, i], np.broadcast_to(want, got[:, i].shape), atol=1e-12, err_msg=s)


def test_markers_at_link_ends_are_the_keypoints():
    g = jaxhand.HandGeometry.default()
    links = ["thumb_L1", "thumb_L2", "thumb_L3"] + [f"{f}_L{i}" for f in jaxhand.FINGERS[1:] for i in (4, 5, 6, 7)]
    ms = jaxhand.MarkerSet(links, links, np.zeros((len(links), 3)))
    q = np.asarray(jaxhand.resting_prior(jaxhand.joint_limits("active")))
    kp = np.asarray(jaxhand.keypoints(g, q))
    np.testing.assert_allclose(np.asarray(jaxhand.marker_positions(g, q, ms)), kp[2:], atol=1e-12)


def test_marker_set_and_solver_reject_bad_input():
    with pytest.raises(ValueError, match="unknown segment"):
        jaxhand.MarkerSet(["a"], ["index_L9"], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        jaxhand.MarkerSet(["a", "b"], ["palm", "palm"], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="unique"):
        jaxhand.MarkerSet(["a", "a"], ["palm", "palm"], np.zeros((2, 3)))
    ms, ignored = fitting.glove_markers(NAMES + ["right_elbow", "pillow_top"])
    assert ignored == ["right_elbow", "pillow_top"]
    assert ms.segments[:3] == ("palm",) * 3 and dict(zip(ms.names, ms.segments))["index_middle"] == "index_L5"
    assert dict(zip(ms.names, ms.segments))["thumb_tip"] == "thumb_L3"
    g = jaxhand.HandGeometry.default()
    with pytest.raises(ValueError, match="finite"):  # the palm offsets are unknown until the data place them
        jaxhand.solve_markers(g, np.zeros((2, len(ms), 3)), ms)
    with pytest.raises(ValueError, match=r"\(\.\.\., 13, 3\)"):
        jaxhand.solve_markers(g, np.zeros((2, 12, 3)), ms.with_offsets(np.zeros((13, 3))))
    with pytest.raises(ValueError, match="millimetres"):
        fitting.fit_markers(np.random.default_rng(0).normal(0, 100, (4, 13, 3)), names=NAMES)
    with pytest.raises(ValueError, match="names"):
        fitting.fit_markers(np.zeros((4, 13, 3)))


def _glove_session(n=600, seed=1):
    """A glove whose markers sit off their nominal places (4 mm sd), a hand moving and
    turning in the room, every joint swept through its range."""
    rng = np.random.default_rng(seed)
    g = jaxhand.HandGeometry.default()
    nominal, _ = fitting.glove_markers(NAMES, g)
    off = np.asarray(nominal.offsets).copy()
    off[:3] = [[0.07, -0.025, 0.0], [0.04, -0.022, 0.025], [0.04, -0.022, -0.03]]
    off[3:] += rng.normal(0, 0.004, off[3:].shape)
    truth = nominal.with_offsets(off)
    lim = jaxhand.joint_limits("active")
    lo, hi = np.asarray(lim.lower), np.asarray(lim.upper)
    t = np.linspace(0, 1, n)[:, None]
    q = lo + (hi - lo) * (0.5 + 0.45 * np.sin(2 * np.pi * rng.uniform(1.5, 9, 24) * t + rng.uniform(0, 6.3, 24)))
    R = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.02, (n, 3)), 0)).as_matrix()
    p = np.array([0.2, 0.1, 0.5]) + np.cumsum(rng.normal(0, 0.002, (n, 3)), 0)
    y, _ = data_synth.marker_positions(g, q, seed=seed, noise_mm=1.0, marker_set=truth, wrist_offset=(R, p),
                                       occlusion_rate=0.02)
    return g, truth, q, y


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("side", ["right", "left"])
def test_marker_jacobian_is_the_derivative_of_marker_positions(side, dtype):
    """``marker_jacobian``'s analytic columns against ``jax.jacfwd`` of ``marker_positions``
    and against central differences of the plain DH product (``oracle``): markers on every
    segment (two on some, so the fingers' slots differ), both sides, unbatched and with two
    batch axes; float32 within its rounding."""
    rng = np.random.default_rng(12)
    g = jaxhand.HandGeometry.from_hand_size(0.185, 0.083, side=side)
    segs = list(jaxhand.SEGMENTS) + ["index_L6", "ring_L7", "thumb_L2", "palm"]
    ms = jaxhand.MarkerSet([f"m{i}" for i in range(len(segs))], segs, rng.normal(0, 0.01, (len(segs), 3)))
    lim = jaxhand.joint_limits("active")
    q = rng.uniform(lim.lower, lim.upper, (2, 3, 24))
    J = np.asarray(jaxhand.marker_jacobian(g.astype(dtype), q.astype(dtype), ms))
    assert J.shape == (2, 3, len(segs), 3, 24) and J.dtype == dtype
    assert jaxhand.marker_jacobian(g, q[0, 0], ms).shape == (len(segs), 3, 24)
    flat = jnp.asarray(q.reshape(-1, 24))
    want = np.asarray(jax.vmap(jax.jacfwd(lambda x: jaxhand.marker_positions(g, x, ms)))(flat)).reshape(J.shape)
    tol = 1e-12 if dtype == np.float64 else 2e-6
    np.testing.assert_allclose(J, want, rtol=0, atol=tol)
    # an independent oracle: central differences of the plain DH product's markers
    F = lambda x: oracle.joint_frames(np.asarray(g.thumb_lengths), np.asarray(g.finger_lengths),  # noqa: E731
                                      np.asarray(g.bases), x, side)
    S = np.diag([1.0, 1.0, -1.0]) if side == "left" else np.eye(3)

    def dh_markers(x):
        frames = F(x)
        return np.stack([np.broadcast_to(S @ o, (len(x), 3)) if s == "palm" else
                         np.einsum("nij,j->ni", frames[:, FRAME[s], :3, :3], S @ o) + frames[:, FRAME[s], :3, 3]
                         for s, o in zip(segs, np.asarray(ms.offsets))], 1)

    h, x0 = 1e-6, q.reshape(-1, 24)
    fd = np.stack([(dh_markers(x0 + h * e) - dh_markers(x0 - h * e)) / (2 * h) for e in np.eye(24)], -1)
    np.testing.assert_allclose(J.reshape(fd.shape), fd, rtol=0, atol=1e-8 if dtype == np.float64 else 2e-6)
    assert np.abs(J[..., :3, :, :]).max() > 0.01 and not np.any(J[..., [0, len(segs) - 1], :, :])  # palm rows zero


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_offset_fits_jacobian_is_its_derivative(side):
    """The offset fit's derivatives of every marker in every offset (mm), read off the
    markers at unit offsets (a marker is its segment's frame applied to its offset), against
    ``jax.jacfwd`` through ``marker_positions``: markers on every segment, the palm's
    mirrored on a left hand."""
    from fitting._marker_fit import _point_model

    rng = np.random.default_rng(11)
    lim = jaxhand.joint_limits("active")
    q = rng.uniform(lim.lower, lim.upper, (5, 24))
    g = jaxhand.HandGeometry.from_hand_size(0.18, 0.08, side=side)
    ms = _every_segment(rng)
    pm = _point_model(g, ms, np.asarray(ms.offsets) * 1000.0)
    J = pm.theta_jacobian(q, np.asarray(pm.positions(q)))
    def at_offsets(th):
        return jaxhand.marker_positions(g, jnp.asarray(q), ms.with_offsets(th.reshape(-1, 3) / 1000.0))

    oracle = jax.jacfwd(at_offsets)(jnp.asarray(pm.theta))
    np.testing.assert_allclose(J, np.asarray(oracle), rtol=0, atol=1e-12)
    assert np.abs(J).max() > 1e-4


@pytest.fixture(scope="module")
def glove_fit():
    """``fit_markers`` of ``_glove_session`` with defaults, and its truth (one fit for the tests that read it)."""
    g, truth, q, y = _glove_session()
    with pytest.warns(fitting.IdentifiabilityWarning, match="on a last phalanx"):
        fit = fitting.fit_markers(y, names=NAMES)
    return truth, q, fit


@pytest.mark.slow
def test_fit_markers_recovers_offsets_and_honest_angle_errors(glove_fit):
    truth, q, fit = glove_fit
    assert fit.markers.names == tuple(NAMES)
    err = np.abs(np.asarray(fit.markers.offsets) - np.asarray(truth.offsets)) * 1000
    assert np.median(err) < 1.5 and np.percentile(err, 90) < 4.0, err.round(1)
    assert np.all(np.isfinite(fit.offsets_stderr_mm))
    assert (fit.status == 0).mean() > 0.75 and (fit.status != 3).all()
    assert np.nanmedian(fit.residual_mm) < 1.5
    assert 0.8 < fit.noise_mm < 1.5  # 1 mm per axis, plus what the fit cannot follow
    # the reported errors are honest: 95 % intervals cover about 95 % of the true angles,
    # and the joints the markers see best (each finger's MCP flexion) are recovered
    z = (fit.q - q) / fit.q_stderr
    assert 0.9 < np.nanmean(np.abs(z) < 1.96) < 0.99
    mcp = [jaxhand.joint_index(f"{f}_mcp_flex") for f in jaxhand.FINGERS[1:]]
    assert np.degrees(np.sqrt(np.nanmean((fit.q - q)[:, mcp] ** 2))) < 10
    lim = jaxhand.joint_limits("active")
    ok = np.isfinite(fit.q).all(-1)
    assert ((fit.q[ok] >= lim.lower - 1e-9) & (fit.q[ok] <= lim.upper + 1e-9)).all()


@pytest.mark.slow
def test_fit_markers_offset_errors_cover_the_true_offsets(glove_fit):
    """The offsets' 95 % intervals cover about 95 % of the true offsets (39 of them): 90-95 %
    for seeds 1-3 in both dtypes (half, 49-56 %, while the errors' system held the frames'
    joints at a limit: they claimed to pin what only the limits bound). The tip markers,
    whose place on the arc about the last joint no motion fixes, are reported as following
    the prior."""
    truth, _q, fit = glove_fit
    z = (np.asarray(fit.markers.offsets) - np.asarray(truth.offsets)) * 1000.0 / fit.offsets_stderr_mm
    assert 0.85 < np.mean(np.abs(z) < 1.96) <= 1.0, np.round(z, 1)
    assert {f"{f}_tip" for f in jaxhand.FINGERS} <= {n.split(".")[0] for n in fit.undetermined}
    # their errors are the prior's, not the data's: above half its variance on the arc
    tips = [NAMES.index(f"{f}_tip") for f in jaxhand.FINGERS]
    assert (fit.offsets_stderr_mm[tips].max(-1) > 3.0 / np.sqrt(2)).all(), fit.offsets_stderr_mm[tips]


@pytest.mark.parametrize("finger", jaxhand.FINGERS)
def test_a_last_phalanx_markers_arc_and_its_joints_angle_trade_exactly(finger):
    """Why the offsets above cannot all be determined: a marker on a finger's last phalanx,
    placed anywhere on the arc about the last joint's axis, gives the same positions in
    every posture once that joint's angle turns back by the same amount (the segment's
    frame after the joint is that joint's turn times a fixed transform), so only the prior
    and the limits tell the two apart. Checked on random postures, both sides."""
    rng = np.random.default_rng(5)
    lim = jaxhand.joint_limits("active")
    last = jaxhand.joint_index(f"{finger}_ip_flex" if finger == "thumb" else f"{finger}_dip_flex")
    seg = "thumb_L3" if finger == "thumb" else f"{finger}_L7"
    for side in ("right", "left"):
        g = jaxhand.HandGeometry.from_hand_size(0.19, 0.086, side=side)
        q = rng.uniform(lim.lower, lim.upper, (50, 24))
        q[:, last] = rng.uniform(lim.lower[last] + 0.3, lim.upper[last] - 0.1, 50)
        ms = jaxhand.MarkerSet(["m"], [seg], np.array([[-0.006, -0.012, 0.001]]))
        turned = q.copy()
        turned[:, last] -= 0.2
        # the offset that puts the marker back in the first posture, from the marker's affine
        # dependence on its offset (p = c + R o)
        c = np.asarray(jaxhand.marker_positions(g, turned[:1], ms.with_offsets(np.zeros((1, 3)))))[0, 0]
        R = np.stack([np.asarray(jaxhand.marker_positions(g, turned[:1], ms.with_offsets(e[None])))[0, 0] - c
                      for e in np.eye(3)], -1)
        placed = np.linalg.solve(R, np.asarray(jaxhand.marker_positions(g, q[:1], ms))[0, 0] - c)
        assert np.linalg.norm(placed - ms.offsets[0]) > 0.002  # a different place: not vacuous
        np.testing.assert_allclose(jaxhand.marker_positions(g, turned, ms.with_offsets(placed[None])),
                                   jaxhand.marker_positions(g, q, ms), rtol=0, atol=1e-12)


def test_the_angle_errors_carry_the_offsets_uncertainty_by_the_answers_derivative():
    """``_angle_stderr``'s share of the offsets' covariance, ``G C G^T`` with ``G`` the frame's
    answer's derivative in the offsets, against that derivative by central differences of
    re-solved frames (each offset component moved +-0.05 mm, the frames solved again from
    their answer): with a unit variance on one component, the added variance is that
    column squared. A fingertip marker's palmar offset moves its last joint's angle most."""
    from fitting._keypoint_fit import _angle_stderr
    from fitting._marker_fit import _point_model

    rng = np.random.default_rng(3)
    g = jaxhand.HandGeometry.default()
    glove, _ = fitting.glove_markers(NAMES, g)
    # the glove's markers and one on each finger's middle phalanx: frames whose PIP and DIP
    # are both seen, where the first-order change is what re-solved answers show (on the
    # glove alone a frame whose PIP and DIP its markers barely separate answers nonlinearly
    # even to 0.005 mm)
    extra = [f"{f}_L6" for f in jaxhand.FINGERS[1:]]
    ms = jaxhand.MarkerSet(list(glove.names) + extra, list(glove.segments) + extra,
                           np.concatenate([np.where(np.isnan(glove.offsets), [[0.07, -0.025, 0.0]], glove.offsets),
                                           np.tile([[-0.01, -0.01, 0.0]], (4, 1))]))
    lim = jaxhand.joint_limits("active")
    lo, hi = np.asarray(lim.lower), np.asarray(lim.upper)
    q = lo + (hi - lo) * rng.uniform(0.3, 0.7, (8, 24))  # away from the limits: every joint free
    # exact markers: at a zero residual the Gauss-Newton curvature the errors use is the cost's own
    y = np.asarray(jaxhand.marker_positions(g, q, ms))
    w = np.ones(y.shape[:2])

    def solve(offsets, start=None):
        kw = {} if start is None else {"q0": start.q, "wrist0": start.wrist}
        return jaxhand.solve_markers(g, y, ms.with_offsets(offsets), limits=lim, max_steps=200, **kw)

    sol = solve(np.asarray(ms.offsets))
    for _ in range(3):  # polished: a stop at the solver's tolerance would pass for a derivative
        sol = solve(np.asarray(ms.offsets), sol)
    assert (np.asarray(sol.result) == 0).all()
    pm = _point_model(g, ms, np.asarray(ms.offsets).ravel() * 1000.0)
    alone, _ = _angle_stderr(pm, sol, y, w, lim, 1.0)
    tip, dip = NAMES.index("index_tip"), jaxhand.joint_index("index_dip_flex")
    shares = {}
    for k in (3 * tip + 1, 3 * NAMES.index("ring_middle"), 3 * NAMES.index("hand_top") + 2):
        C = np.zeros((3 * len(ms), 3 * len(ms)))
        C[k, k] = 1.0  # mm^2
        both, _ = _angle_stderr(pm, sol, y, w, lim, 1.0, C)
        share = np.sqrt(np.maximum(both ** 2 - alone ** 2, 0.0))
        h = np.zeros(3 * len(ms))
        h[k] = 0.05e-3
        plus, minus = (solve(np.asarray(ms.offsets) + s * h.reshape(-1, 3), sol) for s in (1, -1))
        derivative = (np.asarray(plus.q) - np.asarray(minus.q)) / 0.1  # rad per mm
        np.testing.assert_allclose(share, np.abs(derivative), rtol=0.02, atol=2e-4)
        assert share.max() > 0.01  # moves some angle: not vacuous
        shares[k] = share
    # the fingertip marker's place on the arc is its last joint's angle: about 1/r rad per mm
    assert np.median(shares[3 * tip + 1][:, dip]) > 0.03, shares[3 * tip + 1][:, dip]


def test_qualisys_reader(tmp_path):
    head = ("NO_OF_FRAMES\t3\nNO_OF_CAMERAS\t7\nNO_OF_MARKERS\t2\nFREQUENCY\t100\nDATA_INCLUDED\t3D\n"
            "MARKER_NAMES\ta\tb\nTRAJECTORY_TYPES\tMeasured\tMeasured\n"
            "Frame\tTime\ta X\ta Y\ta Z\tb X\tb Y\tb Z\t\n")
    rows = "1\t0.00\t1\t2\t3\t4\t5\t6\n2\t0.01\t\t\t\t4\t5\t6\n3\t0.02\t1\t2\t3\t0\t0\t0\n"
    p = tmp_path / "r.tsv"
    p.write_text(head + rows)
    m = read_qualisys_tsv(p)
    assert m.names == ("a", "b") and m.rate_hz == 100 and m.points.shape == (3, 2, 3)
    np.testing.assert_allclose(m.points[0], [[0.001, 0.002, 0.003], [0.004, 0.005, 0.006]])
    assert np.isnan(m.points[1, 0]).all() and np.isnan(m.points[2, 1]).all()  # empty cells, and 0 0 0
    np.testing.assert_allclose(m.time_s, [0, 0.01, 0.02])
    assert m.select(["b"]).shape == (3, 1, 3)
    with pytest.raises(KeyError, match="no marker"):
        m.select(["c"])
    p.write_text(head + rows.splitlines()[0] + "\n")
    with pytest.raises(ValueError, match="NO_OF_FRAMES says 3"):
        read_qualisys_tsv(p)
    p.write_text("hello\tworld\n")
    with pytest.raises(ValueError, match="header line"):
        read_qualisys_tsv(p)


def _dense_normal_equations(g, s, q, y, w, prior, pw, model_points):
    """Per frame, J^T r, J^T J (30 x 30: rotation increment, translation, 24 angles) and
    the cost of ``sqrt(w) (R P(q) + t - y)`` and ``pw (q - prior)`` by ``jax.jacfwd``
    (``model_points(q) -> (M, 3)`` from the public model; the rotation increment to first
    order, ``(I + [dw]x) R``, which is all a Jacobian at 0 sees)."""
    import jax
    import jax.numpy as jnp

    def residual(x, s1, y1, w1, p1):
        R = s1[:9].reshape(3, 3)
        dw, dt, qq = x[:3], x[3:6], x[6:]
        K = jnp.array([[0.0, -dw[2], dw[1]], [dw[2], 0.0, -dw[0]], [-dw[1], dw[0], 0.0]])
        P = model_points(qq)
        r = jnp.sqrt(w1)[:, None] * (P @ ((jnp.eye(3) + K) @ R).T + (s1[9:] + dt)[None] - y1)
        return jnp.concatenate([r.ravel(), pw * (qq - p1)])

    def one(s1, q1, y1, w1, p1):
        x = jnp.concatenate([jnp.zeros(6), q1])
        r = residual(x, s1, y1, w1, p1)
        J = jax.jacfwd(residual)(x, s1, y1, w1, p1)
        return J.T @ r, J.T @ J, 0.5 * r @ r

    return jaxhand.jit(jax.vmap(one))(s, q, y, w, prior)  # jaxhand's compiler options: half the compile time


@pytest.mark.parametrize("kind", ["keypoints", "markers"])
def test_point_solver_normal_equations_are_the_jacobians(kind):
    """The point solvers assemble J^T J and J^T r from analytic joint velocities (``z x (P
    - o)``) and wrist-frame sums; here they are checked against forward-mode Jacobians of
    the plain residual built on the public model, frame by frame, with missing points,
    weights and a prior, for both hands, and in float32 at a batch of 16 (where XLA 0.10
    miscompiled an earlier, broadcast form of these sums: _lm._member_gram_lower)."""
    programs = {}  # one program for both hands: the side is a traced sign, as in the solvers
    for side in ("right", "left"):
        _check_normal_equations(kind, side, programs, also_float32=side == "right")


def _check_normal_equations(kind, side, programs, also_float32):
    import jax
    import jax.numpy as jnp

    from jaxhand import _ik_points, _keypoints, _markers

    rng = np.random.default_rng(3)
    n = 16
    g = jaxhand.HandGeometry.from_hand_size(0.18, 0.08, side=side)
    lim = jaxhand.joint_limits("active")
    q = rng.uniform(lim.lower, lim.upper, (n, 24))
    prior = rng.uniform(lim.lower, lim.upper, (n, 24))
    R = Rotation.random(n, random_state=1).as_matrix()
    s = np.concatenate([R.reshape(n, 9), rng.normal(0, 0.2, (n, 3))], 1)
    if kind == "keypoints":
        layout, shared, offsets = _keypoints.KEYPOINT_LAYOUT, _keypoints._keypoint_shared_model(jnp.asarray(g.bases)), None
        model_points = lambda qq: jaxhand.keypoints(g, qq)  # noqa: E731
    else:
        ms = _every_segment(rng)
        layout, palm, offsets = _markers._marker_layout(ms.segments, ms.offsets)
        shared = _markers._palm_points(jnp.asarray(palm), side)
        model_points = lambda qq: jaxhand.marker_positions(g, qq, ms)  # noqa: E731
    m = layout.n_points
    y = np.asarray(model_points(q)) + rng.normal(0, 0.01, (n, m, 3))
    w = rng.uniform(0.2, 2.0, (n, m))
    w[rng.uniform(size=(n, m)) < 0.15] = 0.0  # missing points
    pw = 0.03
    leaves = tuple(jnp.asarray(x) for x in (g.thumb_lengths, g.finger_lengths, g.bases))
    data = _ik_points._arrow_data(*leaves, jnp.asarray(y), jnp.asarray(w), jnp.asarray(prior), jnp.asarray(pw), layout,
                                  shared, offsets)
    sign = jnp.asarray(-1.0 if side == "left" else 1.0)
    if not programs:
        programs["ne"] = jaxhand.jit(lambda sg, *a: _ik_points._problem(sg, layout.frames, True).normal_equations(*a))
        programs["cost"] = jaxhand.jit(lambda sg, *a: _ik_points._problem(sg, layout.frames, True).cost(*a))
    ne, cost_of = programs["ne"], programs["cost"]
    last = lambda x: jnp.moveaxis(jnp.asarray(x), 0, -1)  # noqa: E731
    blocks = (last(q[:, None, :4]), last(q[:, 4:].reshape(n, 4, 5)))
    g_s, A, groups = ne(sign, last(s), blocks, jax.tree_util.tree_map(last, data))
    cost = cost_of(sign, last(s), blocks, jax.tree_util.tree_map(last, data))
    grad, H, c_ref = _dense_normal_equations(g, jnp.asarray(s), jnp.asarray(q), jnp.asarray(y), jnp.asarray(w),
                                             jnp.asarray(prior), pw, model_points)
    first = lambda x: np.moveaxis(np.asarray(x), -1, 0)  # noqa: E731
    scale = np.abs(H).max()
    np.testing.assert_allclose(first(cost), c_ref, rtol=1e-10)
    np.testing.assert_allclose(first(g_s), grad[:, :6], atol=1e-12)
    np.testing.assert_allclose(first(A), H[:, :6, :6], atol=1e-12 * scale)
    cols = [np.arange(6, 10)[None], 10 + np.arange(20).reshape(4, 5)]
    for (g_k, B, D), idx in zip(groups, cols):
        np.testing.assert_allclose(first(g_k), grad[:, idx], atol=1e-12)
        np.testing.assert_allclose(first(D), H[:, idx[:, :, None], idx[:, None, :]], atol=1e-12 * scale)
        np.testing.assert_allclose(first(B), np.moveaxis(H[:, :6][:, :, idx], 2, 1), atol=1e-12 * scale)
    if not also_float32:
        return
    # and in float32, at a batch of 16
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    g32 = ne(*jax.tree_util.tree_map(f32, (sign, last(s), blocks, jax.tree_util.tree_map(last, data))))
    for a, b in zip(jax.tree_util.tree_leaves(g32), jax.tree_util.tree_leaves((g_s, A, groups))):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b), atol=2e-5 * max(1.0, float(np.abs(b).max())))
