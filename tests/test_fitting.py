import os
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import data_synth as ds
import fitting
import jaxhand
from jaxhand import LINK_NAMES, CouplingTable, HandGeometry, Relation, coupling_table, joint_index

LENGTH_NAMES = list(LINK_NAMES)

FRAMES = 1500


def _marker_data(seed, frames=FRAMES):
    u = ds.sample_users(1, seed)[0]
    rec = ds.grasp_recording(u.geometry, "free", frames, seed=seed)
    m, _ = ds.marker_positions(u.geometry, rec.q, seed=seed + 1, noise_mm=1.0, occlusion_rate=0.02)
    return u, rec.q, m


@pytest.mark.slow
def test_link_lengths_recovered_for_20_users_within_1mm_and_calibrated_intervals():
    inside, total, worst = 0, 0, 0.0
    for seed in range(20):
        u, q, m = _marker_data(100 + seed)
        init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
        with warnings.catch_warnings():
            warnings.simplefilter("error", fitting.IdentifiabilityWarning)
            f = fitting.calibrate_geometry(q, markers=m, initial=init)
        assert f.converged and not f.undetermined
        truth = u.geometry.link_lengths_mm()
        for n in LENGTH_NAMES:
            err = abs(f.values_mm[n] - truth[n])
            worst = max(worst, err)
            lo, hi = f.interval_mm(n, 2.0)
            inside += lo <= truth[n] <= hi
            total += 1
    assert worst < 1.0
    # 2-sigma intervals should hold the truth ~95 % of the time (380 lengths)
    assert 0.90 <= inside / total <= 0.995, inside / total


def test_fitted_geometry_beats_the_anthropometric_default_on_held_out_frames():
    u, q, m = _marker_data(7, 2000)
    init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
    f = fitting.calibrate_geometry(q[:1500], markers=m[:1500], initial=init)
    ev = f.evaluate(q[1500:], m[1500:], init)
    assert ev["fitted"] < ev["baseline"] and ev["improvement_mm"] > 0.3
    assert "fitted (mm)" in f.report(u.geometry)


def test_marker_frame_and_bases_options():
    u = ds.sample_users(1, 9)[0]
    rec = ds.grasp_recording(u.geometry, "free", FRAMES, seed=9)
    R = np.array([[np.cos(0.1), -np.sin(0.1), 0], [np.sin(0.1), np.cos(0.1), 0], [0, 0, 1.0]])
    t = np.array([0.01, -0.02, 0.005])
    m, _ = ds.marker_positions(u.geometry, rec.q, seed=1, noise_mm=0.5, wrist_offset=(R, t))
    f = fitting.calibrate_geometry(rec.q, markers=m, initial=HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side),
                                   fit_marker_frame=True)
    Rf, tf = f.marker_frame
    np.testing.assert_allclose(Rf, R, atol=2e-3)
    np.testing.assert_allclose(tf, t, atol=1e-3)
    # base positions along each finger trade off with L4 when the CMC barely moves: named, not guessed
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        fb = fitting.calibrate_geometry(rec.q, markers=m, initial=u.geometry, fit_bases=True, fit_marker_frame=True)
    assert fb.undetermined and all(np.isnan(fb.values_mm[n]) for n in fb.undetermined)


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_residual_model_is_the_public_kinematics_of_the_fitted_hand(side):
    """The calibration's residuals, fingertips linear in the lengths through their
    postures' link vectors, each base's shift added to the fingertips of the starting
    bases, mapped into the marker frame, are those of the hand with the shifted bases
    through ``fingertip_positions``: markers, pinch contacts and the hand length, at a
    parameter vector away from the start, on both sides."""
    from fitting._geometry_fit import _build_problem, _check_inputs, _unpack

    u = ds.sample_users(1, 5)[0]
    start = HandGeometry(u.geometry.thumb_lengths, u.geometry.finger_lengths, u.geometry.bases, side)
    rec = ds.grasp_recording(start, "free", 300, seed=5)
    m, _ = ds.marker_positions(start, rec.q, seed=6)
    pinches = np.where(np.arange(300) % 5 == 0, 1 + np.arange(300) % 4, -1)  # labels only: the model's contacts
    data = _check_inputs(rec.q, m, start, pinches, u.hand_length, False, None, None, False, 5.0, 3.0)
    problem = _build_problem(*data, markers=m, initial=start, hand_length=u.hand_length, hand_length_sd=0.003,
                             hand_breadth=None, anthropometric_prior=False, prior_sd=0.04, marker_sd_mm=1.0,
                             contact_mm=15.0, contact_sd_mm=0.5, fit_bases=True, fit_marker_frame=True,
                             fit_sensors=False, sensor_prior_pct=5.0, sensor_prior_counts=3.0)
    theta = problem.theta0 + np.random.default_rng(0).normal(0, 1.0, len(problem.theta0))  # mm; the rotation in rad
    r = np.asarray(jax.jit(problem.residuals)(theta, problem.args))
    thumb, fingers, bases, R, t = _unpack(theta, np.asarray(start.bases), True, True)
    hand = HandGeometry(thumb, fingers, bases, side)
    tips = np.asarray(jaxhand.fingertip_positions(hand, rec.q)) @ R.T + t
    valid = np.all(np.isfinite(m), -1)
    expect = np.where(valid[..., None], (tips - np.nan_to_num(m)) * 1000.0, 0.0).ravel()  # marker_sd 1 mm
    np.testing.assert_allclose(r[:expect.size], expect, rtol=0, atol=1e-9)
    pin = pinches >= 0
    p = np.asarray(jaxhand.fingertip_positions(hand, rec.q[pin]))
    gap = np.linalg.norm(p[:, 0] - p[np.arange(pin.sum()), pinches[pin]], axis=-1) * 1000.0
    np.testing.assert_allclose(r[expect.size:expect.size + pin.sum()], (gap - 15.0) / 0.5, rtol=0, atol=1e-9)
    tip = np.asarray(jaxhand.fingertip_positions(hand, np.zeros(24)))[2]
    np.testing.assert_allclose(r[expect.size + pin.sum()], (np.linalg.norm(tip) - u.hand_length) / 0.003, atol=1e-9)


def test_pinches_with_measured_hand_length_within_3mm():
    u = ds.sample_users(1, 4)[0]
    rec = ds.grasp_recording(u.geometry, "pinch", 1500, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        f = fitting.calibrate_geometry(rec.q, pinches=rec.pinch_finger, hand_length=u.hand_length + 0.002,
                                       hand_breadth=u.hand_breadth, anthropometric_prior=True,
                                       initial=HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side))
    truth = u.geometry.link_lengths_mm()
    determined = [n for n in LENGTH_NAMES if n not in f.undetermined]
    assert {"thumb_L1", "thumb_L2", "index_L5", "middle_L5"} <= set(determined)
    assert all(abs(f.values_mm[n] - truth[n]) < 3.0 for n in determined)
    assert any(n.startswith("ring") for n in f.undetermined)  # ring lengths: not in any pinch


def test_bounded_variant_through_jaxopt():
    u, q, m = _marker_data(12, 400)
    init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
    f_lm = fitting.calibrate_geometry(q, markers=m, initial=init)
    f_b = fitting.calibrate_geometry(q, markers=m, initial=init, method="lbfgsb")
    for n in LENGTH_NAMES:
        assert abs(f_lm.values_mm[n] - f_b.values_mm[n]) < 0.05
    # tight bounds: the solution stays inside and says so
    f_t = fitting.calibrate_geometry(q, markers=m, initial=init.astype(jnp.float64), method="lbfgsb", bounds=(0.999, 1.001))
    L0 = init.link_lengths_mm()
    assert all(0.999 * L0[n] - 1e-6 <= f_t.values_mm[n] <= 1.001 * L0[n] + 1e-6 for n in LENGTH_NAMES)
    assert any("at a bound" in note for note in f_t.notes)


def test_minimize_bounded_adapter():
    fun = lambda x: jnp.sum((x - jnp.array([2.0, -3.0])) ** 2)  # noqa: E731
    r = fitting.minimize_bounded(fun, np.zeros(2), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(r.x, [1.0, -1.0], atol=1e-6)
    assert r.at_bound.all()
    r = fitting.minimize_bounded(fun, np.zeros(2), np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
    np.testing.assert_allclose(r.x, [2.0, -3.0], atol=1e-6)
    assert not r.at_bound.any()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(postures=np.zeros((5, 24)), markers=np.zeros((5, 5, 3))), "too few"),
        (dict(postures=np.zeros((50, 24)), markers=np.full((50, 5, 3), np.nan)), "too few"),
        (dict(postures=np.full((50, 24), 40.0), markers=np.zeros((50, 5, 3))), "degrees"),
        (dict(postures=np.zeros((50, 24)), markers=np.full((50, 5, 3), 100.0)), "millimetres"),
        (dict(postures=np.zeros((50, 24)), pinches=np.ones(50, int)), "scale"),
        (dict(postures=np.zeros((50, 24))), "markers, pinches"),
    ],
)
def test_degenerate_calibration_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        fitting.calibrate_geometry(**kwargs)


def test_joint_that_never_moves_is_reported_not_guessed():
    u = ds.sample_users(1, 2)[0]
    q = ds.grasp_recording(u.geometry, "free", 600, seed=2).q
    q[:, joint_index("index_dip_flex")] = 0.0
    q[:, joint_index("index_pip_flex")] = 0.0  # index PIP and DIP never move: L5, L6, L7 of the index trade off
    m, _ = ds.marker_positions(u.geometry, q, seed=1)
    with pytest.warns(fitting.IdentifiabilityWarning, match="index_L"):
        f = fitting.calibrate_geometry(q, markers=m, initial=u.geometry)
    assert {"index_L6", "index_L7"} & set(f.undetermined)
    assert all(np.isnan(f.values_mm[n]) for n in f.undetermined)


def test_contradictory_pinches_warn():
    u = ds.sample_users(1, 4)[0]
    rec = ds.grasp_recording(u.geometry, "pinch", 800, seed=5)
    wrong = np.where(rec.pinch_finger > 0, 4, -1)  # claims the little finger was touched
    with pytest.warns(fitting.IdentifiabilityWarning, match="contradict"):
        fitting.calibrate_geometry(rec.q, pinches=wrong, hand_length=u.hand_length, hand_breadth=u.hand_breadth,
                                   anthropometric_prior=True)


# --- sensors ------------------------------------------------------------------------------

@pytest.mark.parametrize("n", [18, 22])
def test_sensor_calibration_recovers_gains_and_offsets(n):
    u = ds.sample_users(1, 3)[0]
    q = np.concatenate([ds.grasp_recording(u.geometry, g, 600, seed=k).q for k, g in enumerate(("free", "circular"))])
    wrist = np.zeros((len(q), 2))
    wrist[:, 0] = np.radians(20) * np.sin(np.arange(len(q)) / 50)
    wrist[:, 1] = np.radians(10) * np.cos(np.arange(len(q)) / 70)
    model = ds.CyberGloveModel(n, seed=6, side=u.side)
    raw = model.to_raw(q, wrist)
    fit = fitting.fit_sensor_calibration(raw, q, wrist, side=u.side)
    np.testing.assert_array_less(np.abs(fit.gains_deg / model.gains - 1), 0.02)
    np.testing.assert_array_less(np.abs(fit.offsets - model.offsets), 1.0)
    assert abs(fit.thumb_cross - model.thumb_cross) < 0.05
    # the calibration turns raw values back into angles
    qq = fit.calibration.apply(raw)
    for j in model.measured_joints():
        assert np.degrees(np.abs(qq[:, joint_index(j)] - q[:, joint_index(j)])).mean() < 1.5
    aff = fitting.fit_sensor_calibration(raw, q, wrist, model="affine")
    assert np.degrees(np.abs(aff.calibration.apply(raw) - q)).mean() < 2.0
    with pytest.raises(ValueError, match="moves less than"):
        fitting.fit_sensor_calibration(raw, np.zeros_like(q))


# --- couplings ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dip_035():
    u = ds.sample_users(1, 2)[0]
    table = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): 1 / 0.35})
    rec = ds.grasp_recording(u.geometry, "circular", 3000, seed=1, couplings=table, deviation_deg=2.0)
    return rec.q


def test_regression_finds_ratios_that_differ_from_the_paper(dip_035):
    fit = fitting.fit_couplings(dip_035, "circular")
    pair = ("index_pip_flex", "index_dip_flex")
    lo, hi = fit.interval[pair]
    assert lo <= 1 / 0.35 <= hi and not lo <= 1.5 <= hi
    assert abs(fit.ratio[("middle_pip_flex", "middle_dip_flex")] - 1.5) < 0.05
    table = fit.table()
    assert table.relation_for("index_pip_flex").ratio == pytest.approx(fit.ratio[pair])
    d = jaxhand.ReducedDescription.from_table(table)
    assert d.names == jaxhand.reduced_description("circular-9").names
    # errors in variables: mid-chain relations have noise in both joints
    eiv = fitting.fit_couplings(dip_035, "circular", method="deming")
    assert abs(eiv.ratio[("index_mcp_flex", "index_pip_flex")] - 4 / 3) < 0.05
    assert "paper" in fit.summary()


def test_per_user_and_pooled():
    users = ds.sample_users(3, 21)
    qs, labels = [], []
    for k, u in enumerate(users):
        q = ds.grasp_recording(u.geometry, "prismatic", 800, seed=k, deviation_deg=2.0).q
        qs.append(q)
        labels += [k] * len(q)
    res = fitting.fit_grouped_couplings(np.concatenate(qs), np.array(labels), "prismatic")
    assert set(res) == {0, 1, 2, "pooled"}
    assert abs(res["pooled"].ratio[("index_pip_flex", "index_dip_flex")] - 2.0) < 0.05


@pytest.mark.parametrize(
    "q, match",
    [
        (np.zeros((10, 24)), "too few"),
        (np.zeros((200, 24)), "never moves"),
        (np.full((200, 24), np.nan), "all NaN"),
        (np.full((200, 24), 30.0), "degrees"),
    ],
)
def test_degenerate_coupling_input(q, match):
    with pytest.raises(ValueError, match=match):
        fitting.fit_couplings(q, "circular")


# --- emcee ---------------------------------------------------------------------------------

@pytest.mark.slow
def test_emcee_posterior_reports_convergence_and_saves_chains(dip_035, tmp_path):
    path = tmp_path / "chain.npz"
    p = fitting.sample_couplings(dip_035, "circular", walkers=40, steps=1500, max_steps=6000, seed=3, chain_path=path)
    pair = ("index_pip_flex", "index_dip_flex")
    lo, hi = p.interval[pair]
    assert lo < 1 / 0.35 < hi and p.contradicts_paper()[pair]
    assert 0.15 < p.acceptance < 0.7 and p.ess.min() > 100
    assert ("converged" in p.message) and (p.converged == ("NOT" not in p.message))
    saved = np.load(path, allow_pickle=False)
    assert saved["chain"].shape == (p.steps, 40, 15)
    p2 = fitting.sample_couplings(dip_035, "circular", walkers=40, steps=1500, max_steps=6000, seed=3)
    np.testing.assert_array_equal(p.chain, p2.chain)  # seeded, reproducible
    assert "data contradict it" in p.summary()


def test_groups_get_their_own_posteriors_from_one_run():
    """A mapping of recordings: one posterior per group, each as the group's own run
    would give it (to Monte Carlo error), converged or not on its own."""
    u = ds.sample_users(1, 6)[0]
    ratios = {"a": 1.5, "b": 2.5, "c": 3.5}
    groups = {}
    for k, (g, r) in enumerate(ratios.items()):
        t = coupling_table("circular").with_ratios({PIP_DIP: r})
        groups[g] = ds.grasp_recording(u.geometry, "circular", 1500, seed=40 + k, couplings=t, deviation_deg=2.0).q
    posts = fitting.sample_grouped_couplings(groups, "circular", seed=5)
    assert list(posts) == ["a", "b", "c"]
    alone = fitting.sample_couplings(groups["b"], "circular", seed=6)
    for g, p in posts.items():
        assert p.converged and len(p.pairs) == 15 and p.chain.shape == (p.steps, 32, 15)
        assert abs(p.mean[PIP_DIP] - ratios[g]) < 4 * p.sd[PIP_DIP]
    for pair in alone.pairs:  # the same posterior as alone
        assert abs(posts["b"].mean[pair] - alone.mean[pair]) < 0.2 * alone.sd[pair], pair
        assert abs(posts["b"].sd[pair] / alone.sd[pair] - 1) < 0.1, pair
    with pytest.raises(ValueError, match="empty mapping"):
        fitting.sample_grouped_couplings({}, "circular")
    with pytest.raises(TypeError, match="sample_grouped_couplings"):  # one return type per function
        fitting.sample_couplings(groups, "circular")


def test_lockstep_blocks_sample_each_posterior_as_its_own_ensemble():
    """Three independent Gaussians (1-D, a correlated 2-D one, a narrow 1-D one) sampled
    in lockstep: each block's mean, sd and correlation are its own target's."""
    from fitting._lockstep import BlockDEMove, run_ensembles

    cov = np.array([[1.0, 1.8], [1.8, 4.0]])  # sd 1 and 2, correlation 0.9
    prec = np.linalg.inv(cov)

    def block_log_prob(x):
        d2 = x[:, 1:3] - [0.0, 5.0]
        return np.column_stack([-0.5 * ((x[:, 0] - 1.0) / 0.5) ** 2, -0.5 * np.einsum("ni,ij,nj->n", d2, prec, d2),
                                np.where(np.abs(x[:, 3] + 3.0) < 0.05, -0.5 * ((x[:, 3] + 3.0) / 0.01) ** 2, -np.inf)])

    rng = np.random.default_rng(0)
    p0s = [1.0 + 0.1 * rng.standard_normal((24, 1)), [0.0, 5.0] + 0.1 * rng.standard_normal((24, 2)),
           -3.0 + 0.001 * rng.standard_normal((24, 1))]
    sampler, done, tau, converged, flats, ess, acceptance, msg = run_ensembles(
        block_log_prob, p0s, 1, 3000, 3000, 1000, None, {}, False, 50.0)
    assert converged and sampler.get_chain().shape == (done, 24, 4) and np.all(tau < 20)
    assert np.all((acceptance > 0.2) & (acceptance < 0.9)), acceptance
    for flat, mean, sd in zip(flats, ([1.0], [0.0, 5.0], [-3.0]), ([0.5], [1.0, 2.0], [0.01])):
        np.testing.assert_allclose(flat.mean(0), mean, atol=0.08 * np.max(sd))
        np.testing.assert_allclose(flat.std(0), sd, rtol=0.08)
    assert abs(np.corrcoef(flats[1].T)[0, 1] - 0.9) < 0.02
    with pytest.raises(ValueError, match="partition"):
        BlockDEMove(block_log_prob, [[0], [2, 3]])


def test_log_posterior_is_minus_inf_outside_the_support_never_nan(dip_035):
    from fitting._posterior import _sufficient_stats, make_log_posterior

    table = coupling_table("circular")
    stats, taus, _ = _sufficient_stats(dip_035, table, False)
    lp = make_log_posterior(stats, taus, False, ratio_bounds=(-5, 5))
    th = np.ones((4, len(table)))
    th[1, 0] = 7.0
    th[2, 3] = np.inf
    th[3, 2] = -6.0
    out = lp(th)
    assert np.isfinite(out[0]) and np.all(out[1:] == -np.inf) and not np.isnan(out).any()


@pytest.mark.slow
def test_emcee_intervals_cover_the_true_ratio_90_to_99_percent():
    u = ds.sample_users(1, 2)[0]
    true = 1 / 0.35
    table = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): true})
    sub = CouplingTable([Relation("index_pip_flex", "index_dip_flex", true)], "pip")
    recordings = {k: ds.grasp_recording(u.geometry, "circular", 1200, seed=1000 + k, couplings=table,
                                        deviation_deg=2.0).q for k in range(200)}
    # each recording its own posterior: the first ten one by one, the rest in one lockstep run
    posts = {k: fitting.sample_couplings(recordings[k], sub, walkers=16, steps=600, chunk=600, seed=k) for k in range(10)}
    posts.update(fitting.sample_grouped_couplings({k: recordings[k] for k in range(10, 200)}, sub, walkers=16,
                                                  steps=600, chunk=600, seed=10))
    pair = ("index_pip_flex", "index_dip_flex")
    assert all(p.converged for p in posts.values())
    hits = sum(p.interval[pair][0] <= true <= p.interval[pair][1] for p in posts.values())
    assert 180 <= hits <= 198, hits


def test_hierarchical_population_ratio():
    users = ds.sample_users(4, 31)
    by_user = {}
    for k, u in enumerate(users):
        r = 1 / (0.3 + 0.03 * k)
        t = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): r})
        by_user[k] = ds.grasp_recording(u.geometry, "circular", 800, seed=k, couplings=t, deviation_deg=1.0).q
    out = fitting.sample_hierarchical(by_user, "circular", pairs=[("index_pip_flex", "index_dip_flex")], walkers=24,
                                      steps=1500, seed=1)
    res = out[("index_pip_flex", "index_dip_flex")]
    lo, hi = res["mu"][1]
    truths = [1 / (0.3 + 0.03 * k) for k in range(4)]
    assert lo < np.mean(truths) < hi
    assert all(abs(res["users"][k] - truths[k]) < 0.1 for k in range(4))


# --- glove sensors fitted with the lengths, and pinches refining a sensor calibration ------

@pytest.mark.slow
def test_sensor_gains_fitted_jointly_with_link_lengths():
    from jaxhand.glove import calibration_from_gains

    u = ds.sample_users(1, 5)[0]
    rec = ds.grasp_recording(u.geometry, "free", 3600, seed=5)
    glove = ds.CyberGloveModel(22, side=u.side, seed=16)
    q = glove.representable(rec.q)
    raw = glove.to_raw(q, seed=8)
    m, _ = ds.marker_positions(u.geometry, q, seed=11, noise_mm=1.0)
    rng = np.random.default_rng(5)
    # the starting calibration is known to ~5 % (gain) and ~3 counts (offset)
    start = calibration_from_gains(22, glove.gains * (1 + 0.05 * rng.standard_normal(22)),
                                   glove.offsets + 3 * rng.standard_normal(22), glove.thumb_cross, u.side)
    init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
    fit_n, hold = slice(0, 3000), slice(3000, None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        f = fitting.calibrate_geometry(raw=raw[fit_n], sensors=start, markers=m[fit_n], initial=init, fit_sensors=True)
        fixed = fitting.calibrate_geometry(raw=raw[fit_n], sensors=start, markers=m[fit_n], initial=init, method="lbfgsb")
    assert f.converged
    truth = u.geometry.link_lengths_mm()
    assert max(abs(f.values_mm[n] - truth[n]) for n in LENGTH_NAMES) < 2.0
    # the well-exercised sensors come back within 2 % and 2 counts, from 5 % and 3 counts
    names = glove.sensor_names
    flex = [s for s in names if s.endswith(("_mcp", "_pip", "_rotation"))]
    start_err = [abs(start.gains_deg[names.index(s)] / glove.gains[names.index(s)] - 1) for s in flex]
    err = [abs(f.sensor_gains_deg[s] / glove.gains[names.index(s)] - 1) for s in flex]
    assert max(err) < 0.02 and np.mean(err) < 0.5 * np.mean(start_err)
    assert max(abs(f.sensor_offsets[s] - glove.offsets[names.index(s)]) for s in flex) < 2.0
    assert all(not n.startswith("wrist") for n in f.sensor_gains_deg)  # the wrist never moves a fingertip
    # small-range sensors are flagged for their quantisation bias
    assert any("spans only" in note and "abduction" in note for note in f.notes)
    assert any("marker noise only" in note for note in f.notes)
    # held-out frames: the fitted hand and glove beat the fitted hand with the starting glove
    ev = f.evaluate(None, m[hold], fixed.geometry, raw=raw[hold])
    assert ev["fitted"] < ev["baseline"]
    assert "gain (deg/count)" in f.report()
    back = fitting.calibrate_geometry(raw=raw[fit_n], sensors=f.sensors, markers=m[fit_n], initial=f.geometry)
    assert back.residual_rms_mm["markers"] == pytest.approx(f.residual_rms_mm["markers"], rel=1e-3)


def test_glove_input_errors():
    from jaxhand.glove import SensorCalibration, calibration_from_gains

    glove = ds.CyberGloveModel(22, seed=1)
    cal = calibration_from_gains(22, glove.gains, glove.offsets)
    raw = glove.to_raw(np.zeros((20, 24)))
    m = np.zeros((20, 5, 3))
    with pytest.raises(ValueError, match="sensors="):
        fitting.calibrate_geometry(raw=raw, markers=m)
    with pytest.raises(ValueError, match="not both"):
        fitting.calibrate_geometry(np.zeros((20, 24)), markers=m, raw=raw, sensors=cal)
    with pytest.raises(ValueError, match=r"\(N, 22\)"):
        fitting.calibrate_geometry(raw=raw[:, :18], sensors=cal, markers=m)
    with pytest.raises(ValueError, match="raw glove counts"):
        fitting.calibrate_geometry(np.zeros((20, 24)), markers=m, fit_sensors=True)
    with pytest.raises(ValueError, match="affine"):
        fitting.calibrate_geometry(raw=raw, sensors=SensorCalibration(cal.K, cal.b, cal.sensor_names), markers=m,
                                   fit_sensors=True)
    with pytest.raises(ValueError, match="positive"):
        fitting.calibrate_geometry(raw=raw, sensors=cal, markers=m, fit_sensors=True, sensor_prior_pct=0.0)


@pytest.mark.slow
def test_pinches_refine_a_sensor_calibration_from_imprecise_references():
    from data_synth._trajectories import _smooth_noise

    u = ds.sample_users(1, 3)[0]
    model = ds.CyberGloveModel(22, seed=6, side=u.side)
    pin = ds.grasp_recording(u.geometry, "pinch", 2000, seed=8)
    qp = model.representable(pin.q)
    idx = np.flatnonzero(pin.pinch_finger > 0)
    # keep the contacts exact for the postures the glove can report (its thumb is measured exactly)
    tips = np.asarray(jaxhand.fingertip_positions(u.geometry, qp[idx]))
    targets = np.zeros((len(idx), 5, 3))
    targets[:, 0] = tips[np.arange(len(idx)), pin.pinch_finger[idx]]
    r = jaxhand.solve_ik(u.geometry, targets, mask=np.array([1, 0, 0, 0, 0], bool), q0=qp[idx], prior=qp[idx],
                         prior_weight=1e-7, iterations=40, tol_mm=1e-4)
    assert np.asarray(r.converged).all()
    qp[idx, :4] = np.asarray(r.q)[:, :4]
    q = np.concatenate([ds.grasp_recording(u.geometry, "free", 600, seed=0).q, qp[:1000]])
    raw = model.to_raw(q)
    told = q.copy()  # the thumb's instructed postures are held to ~3 degrees
    told[:, :4] += _smooth_noise(np.random.default_rng(4), len(q), 4, np.radians(3.0), 100)
    train, test = idx[idx < 1000 + 600], idx[idx >= 1600]
    f0 = fitting.fit_sensor_calibration(raw, told, side=u.side)
    f1 = fitting.fit_sensor_calibration(raw, told, side=u.side, pinch_raw=model.to_raw(qp[train], seed=9),
                                        pinch_finger=pin.pinch_finger[train], geometry=u.geometry)
    assert f1.pinch_rms_mm["after"] < 0.6 * f1.pinch_rms_mm["before"]

    def gap_mm(cal):  # on held-out pinches
        p = np.asarray(jaxhand.fingertip_positions(u.geometry, cal.apply(model.to_raw(qp[test], seed=10))))
        return np.sqrt(np.mean(np.sum((p[:, 0] - p[np.arange(len(test)), pin.pinch_finger[test]]) ** 2, -1))) * 1000

    floor = gap_mm(fitting.fit_sensor_calibration(raw, q, side=u.side).calibration)  # exact references
    assert gap_mm(f1.calibration) < 0.6 * gap_mm(f0.calibration) and gap_mm(f1.calibration) < 1.5 * floor
    # the finger flexion sensors, well referenced, stay where they were
    fingers = [i for i, s in enumerate(model.sensor_names) if s.startswith(("index", "middle")) and "abd" not in s]
    np.testing.assert_allclose(f1.gains_deg[fingers], f0.gains_deg[fingers], rtol=0.02)
    with pytest.warns(fitting.IdentifiabilityWarning, match="contradict"):  # every pinch labelled 'little'
        fitting.fit_sensor_calibration(raw, told, side=u.side, pinch_raw=model.to_raw(qp[train], seed=9),
                                       pinch_finger=np.full(len(train), 4), geometry=u.geometry)
    with pytest.raises(ValueError, match="geometry"):
        fitting.fit_sensor_calibration(raw, told, side=u.side, pinch_raw=raw[:10], pinch_finger=np.ones(10, int))
    with pytest.raises(ValueError, match="1..4"):
        fitting.fit_sensor_calibration(raw, told, side=u.side, pinch_raw=raw[:10], pinch_finger=np.zeros(10, int),
                                       geometry=u.geometry)


@pytest.fixture(scope="module")
def small_fit():
    u = ds.sample_users(1, 7)[0]
    rec = ds.grasp_recording(u.geometry, "free", 400, seed=7)
    m, _ = ds.marker_positions(u.geometry, rec.q, seed=8, noise_mm=1.0)
    init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
    return u, fitting.calibrate_geometry(rec.q, markers=m, initial=init)


def test_a_repeated_calibration_compiles_nothing_and_its_errors_are_the_jacobians(small_fit):
    """The LM and the residuals and Jacobian at its answer are one cached program per
    residual function and side (each compilation costs a first call seconds): a second
    calibration, another user's recording of the same shape and side (``small_fit``'s
    left hand), compiles nothing. The standard errors,
    from that program's Jacobian, match a central-difference Jacobian at the answer."""
    from compile_counter import COMPILES

    u = ds.sample_users(1, 11)[0]
    assert u.side == small_fit[0].side
    rec = ds.grasp_recording(u.geometry, "free", 400, seed=9)
    m, _ = ds.marker_positions(u.geometry, rec.q, seed=10, noise_mm=1.0)
    init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
    with COMPILES as counted:
        f = fitting.calibrate_geometry(rec.q, markers=m, initial=init)
    assert counted.count == 0 and f.converged and not f.undetermined
    saved = f._problem
    theta, h = np.asarray(saved["theta"]), 1e-3  # mm: the residuals are near-linear in the lengths
    cols = []
    for k in range(theta.size):
        e = np.zeros_like(theta)
        e[k] = h
        cols.append((np.asarray(saved["residuals"](jnp.asarray(theta + e), saved["args"]))
                     - np.asarray(saved["residuals"](jnp.asarray(theta - e), saved["args"]))) / (2 * h))
    J = np.stack(cols, 1)
    se = np.sqrt(np.diag(np.linalg.inv(J.T @ J)) * max(saved["chi2_red"], 1.0))
    np.testing.assert_allclose([f.stderr_mm[n] for n in f.names], se, rtol=1e-6)
    assert f.residual_rms_mm["markers"] == pytest.approx(1.0 * np.sqrt(3), rel=0.1)  # 1 mm noise on each axis


def test_a_float32_calibration_converges_to_the_float64_lengths():
    """Without ``jax_enable_x64`` (the CLI, the demo, a user's script) the fit runs in
    float32, whose steps cannot meet float64's tolerance: at 1e-6 mm this recording (a
    marker in seven missing) took all 200 steps and was reported not converged. In a fresh
    process, float32, both fits converge in a few steps to the float64 lengths."""
    script = textwrap.dedent("""
        import warnings, numpy as np, data_synth as ds, fitting, jaxhand
        u = ds.sample_users(1, 3)[0]
        rec = ds.grasp_recording(u.geometry, "free", 10_000, seed=1)
        m, _ = ds.marker_positions(u.geometry, rec.q, seed=2)
        m[::7, 2] = np.nan
        init = jaxhand.HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
        warnings.simplefilter("ignore")
        for kw in ({}, {"fit_marker_frame": True}):
            f = fitting.calibrate_geometry(rec.q, markers=m, initial=init, **kw)
            print(np.asarray(f.geometry.finger_lengths).dtype, f.converged, f.steps,
                  *np.r_[np.ravel(f.geometry.thumb_lengths), np.ravel(f.geometry.finger_lengths)])
    """)
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, env=env).stdout
    u = ds.sample_users(1, 3)[0]
    rec = ds.grasp_recording(u.geometry, "free", 10_000, seed=1)
    m, _ = ds.marker_positions(u.geometry, rec.q, seed=2)
    m[::7, 2] = np.nan
    init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
    for line, kw in zip(out.strip().splitlines(), ({}, {"fit_marker_frame": True})):
        dtype, converged, steps, *lengths = line.split()
        assert dtype == "float32" and converged == "True" and int(steps) <= 40, line[:60]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f = fitting.calibrate_geometry(rec.q, markers=m, initial=init, **kw)
        truth = np.r_[np.ravel(f.geometry.thumb_lengths), np.ravel(f.geometry.finger_lengths)]
        np.testing.assert_allclose(np.array(lengths, float), truth, atol=2e-6)  # metres: 2 um


def test_geometry_posterior_matches_the_jacobian_and_saves_its_chain(small_fit, tmp_path):
    _, f = small_fit
    post = fitting.sample_geometry(f, steps=2500, seed=1, chain_path=tmp_path / "chain.npz")
    assert post.names == LENGTH_NAMES and post.walkers == 2 * 19 + 2
    # near-linear model: the posterior is the Laplace approximation (mean at the optimum,
    # spread = the Jacobian's standard errors); ~1,000+ effective samples per parameter
    for n in LENGTH_NAMES:
        assert abs(post.mean[n] - f.values_mm[n]) < 0.15 * f.stderr_mm[n]
        assert 0.88 < post.sd[n] / f.stderr_mm[n] < 1.12, (n, post.sd[n], f.stderr_mm[n])
        lo, hi = post.interval[n]
        assert lo < f.values_mm[n] < hi
    assert np.min(post.ess) > 500 and 0.1 < post.acceptance < 0.6
    assert post.converged == bool(np.all(post.steps >= 50 * post.tau))
    with np.load(tmp_path / "chain.npz", allow_pickle=False) as z:
        assert z["chain"].shape == (post.steps, post.walkers, 19)
    assert "Jacobian SE" in post.summary() and post.to_dict()["parameters"][0]["name"] == "thumb_L1"


def test_geometry_posterior_is_seeded_and_finite(small_fit):
    _, f = small_fit
    a = fitting.sample_geometry(f, steps=60, seed=3, chunk=30)
    b = fitting.sample_geometry(f, steps=60, seed=3, chunk=30)
    np.testing.assert_array_equal(a.chain, b.chain)
    assert np.all(np.isfinite(a.chain)) and not a.converged and "NOT converged" in a.message
    with pytest.raises(ValueError, match="too few"):
        fitting.sample_geometry(f, walkers=10, steps=10)


# --- real-data behaviour on synthetic truth: undetermined relations, bounds, AR(1) intervals ---

def _ar1_relation(seed, n=3000, phi=0.95, ratio=1 / 0.35, sd_deg=2.0):
    """DIP moving slowly, PIP = ratio * DIP + AR(1) deviations (lag-1 autocorrelation phi)."""
    from scipy.signal import lfilter

    r = np.random.default_rng(seed)
    x = 0.4 + 0.25 * np.sqrt(1 - 0.995**2) * lfilter([1], [1, -0.995], r.standard_normal(n))
    e = np.radians(sd_deg) * np.sqrt(1 - phi**2) * lfilter([1], [1, -phi], r.standard_normal(n))
    q = np.zeros((n, 24))
    q[:, jaxhand.joint_index("index_dip_flex")] = np.clip(x, 0.0, 1.2)
    q[:, jaxhand.joint_index("index_pip_flex")] = ratio * q[:, jaxhand.joint_index("index_dip_flex")] + e
    return q


PIP_DIP = ("index_pip_flex", "index_dip_flex")


def test_least_squares_intervals_cover_under_ar1_deviations():
    """phi = 0.95: 3000 frames carry the information of about 75; intervals that treated them
    as independent would cover about 30 %. Coverage over 1000 seeded data sets: 90-99 %."""
    sub = CouplingTable([Relation(*PIP_DIP, 1 / 0.35)], "pip")
    hits, n_eff, naive = 0, [], 0
    for k in range(1000):
        f = fitting.fit_couplings(_ar1_relation(k), sub).fits[PIP_DIP]
        hits += f.interval[0] <= 1 / 0.35 <= f.interval[1]
        n_eff.append(f.n_eff)
        naive += abs(f.ratio - 1 / 0.35) < 1.96 * f.stderr * np.sqrt(f.n_eff / f.n)
    assert 900 <= hits <= 990, hits
    assert naive < 500  # what ignoring the autocorrelation would give
    assert 40 < np.median(n_eff) < 120


@pytest.mark.slow
def test_posterior_intervals_cover_under_ar1_deviations():
    sub = CouplingTable([Relation(*PIP_DIP, 1 / 0.35)], "pip")
    # 200 independent recordings, each its own posterior, sampled in lockstep in one run
    posts = fitting.sample_grouped_couplings({k: _ar1_relation(10_000 + k) for k in range(200)}, sub, walkers=16,
                                             steps=400, max_steps=400, seed=0)
    hits = sum(p.interval[PIP_DIP][0] <= 1 / 0.35 <= p.interval[PIP_DIP][1] for p in posts.values())
    assert 180 <= hits <= 198, hits


def test_each_relation_is_fitted_or_reported_undetermined():
    u = ds.sample_users(1, 3)[0]
    q = ds.grasp_recording(u.geometry, "circular", 1500, seed=2, deviation_deg=2.0).q.copy()
    for f in ("index", "middle", "ring", "little"):
        q[:, jaxhand.joint_index(f"{f}_cmc_flex")] = 0.0  # a glove that never measures the CMC joints
    q[:, jaxhand.joint_index("thumb_mcp_flex")] = 0.5 * q[:, jaxhand.joint_index("thumb_ip_flex")]  # a rule
    fit = fitting.fit_couplings(q, "circular", unmeasured=["middle_mcp_abd"])
    und = fit.undetermined
    assert "never moves" in und[("ring_cmc_flex", "little_cmc_flex")]
    assert "never moves" in und[("index_cmc_flex", "middle_cmc_flex")]
    assert "exactly" in und[("thumb_mcp_flex", "thumb_ip_flex")]
    assert "not measured" in und[("middle_mcp_abd", "index_mcp_abd")]
    assert abs(fit.ratio[("index_pip_flex", "index_dip_flex")] - 1.5) < 0.05  # the others are fitted
    assert fit.table().relation_for("ring_cmc_flex").ratio == pytest.approx(2 / 3)  # undetermined keep the paper's
    assert "undetermined" in fit.summary()
    p = fitting.sample_couplings(q, "circular", unmeasured=["middle_mcp_abd"], seed=1)
    assert p.converged and set(p.undetermined) == set(und) and len(p.pairs) == 15 - len(und)
    d = p.to_dict()
    assert [r["determined"] for r in d["relations"]].count(False) == len(und)


def test_prior_bounds_follow_the_data_and_name_the_relation():
    """A little finger with PIP = 7 DIP (real gloves read 3-8): the default prior holds it;
    bounds that exclude it are named with the least-squares value."""
    u = ds.sample_users(1, 4)[0]
    pair = ("little_pip_flex", "little_dip_flex")
    table = coupling_table("circular").with_ratios({pair: 7.0})
    q = ds.grasp_recording(u.geometry, "circular", 2000, seed=3, couplings=table, deviation_deg=1.0).q
    p = fitting.sample_couplings(q, "circular", seed=2)
    assert p.converged and abs(p.mean[pair] - 7.0) < 0.3
    with pytest.raises(ValueError, match=r"little_pip_flex = r \* little_dip_flex: its least-squares ratio [67]\.\d+ "
                                         r"lies outside the prior bounds \(-5, 5\)"):
        fitting.sample_couplings(q, "circular", ratio_bounds=(-5, 5))


def test_out_of_range_frames_are_counted_not_fatal():
    u = ds.sample_users(1, 5)[0]
    q = ds.grasp_recording(u.geometry, "circular", 800, seed=4, deviation_deg=2.0).q.copy()
    q[:40, jaxhand.joint_index("index_mcp_flex")] = np.radians(120)  # past Table III's 90 deg
    q[:3, jaxhand.joint_index("ring_pip_flex")] = 3.3  # past pi in a few frames: a glove glitch, not degrees
    fit = fitting.fit_couplings(q, "circular")
    assert fit.out_of_range["index_mcp_flex"] >= 40 and "index_mcp_flex" in fit.summary()


def test_hierarchical_pooling_converges_by_default_and_shrinks_towards_the_population():
    users = ds.sample_users(5, 41)
    by_user = {}
    truths = [1 / (0.3 + 0.03 * k) for k in range(5)]
    for k, u in enumerate(users):
        t = coupling_table("circular").with_ratios({PIP_DIP: truths[k]})
        by_user[f"s{k}"] = ds.grasp_recording(u.geometry, "circular", 800, seed=k, couplings=t, deviation_deg=1.0).q
    h = fitting.sample_hierarchical(by_user, "circular", seed=3)
    assert h.converged
    res = h[PIP_DIP]
    lo, hi = res["mu"][1]
    assert lo < np.mean(truths) < hi and res["tau"][0] > 0.1  # the users differ
    for k in range(5):
        own = res["users_least_squares"][f"s{k}"]["ratio"]
        assert abs(res["users"][f"s{k}"] - truths[k]) < 0.15
        # shrinkage, up to Monte Carlo error: with 800 frames a user's own fit is sharp and
        # moves by ~1e-4 towards the mean, the size of the sampling noise (a run on another
        # CPU missed by 4e-5); 1 % of the user's 95 % interval is about one MC standard error
        lo_k, hi_k = res["users_interval"][f"s{k}"]
        assert abs(res["users"][f"s{k}"] - res["mu"][0]) <= abs(own - res["mu"][0]) + 0.01 * (hi_k - lo_k)
    d = h.to_dict()
    assert d["pooling"] == "hierarchical" and d["converged"]
    with pytest.raises(ValueError, match="at least 2 groups"):
        fitting.sample_hierarchical({"a": by_user["s0"]}, "circular")


def test_fit_description_chooses_joints_that_beat_a_wrong_paper_map():
    """Users whose DIP follows PIP at 0.3 (not the paper's 2/3): the paper's 9-DoF map,
    read as the paper reads it, errs; nine joints chosen from the data do not."""
    users = ds.sample_users(3, 51)
    table = coupling_table("circular").with_ratios(
        {(f"{f}_pip_flex", f"{f}_dip_flex"): 1 / 0.3 for f in ("index", "middle", "ring", "little")})
    qs, groups = [], []
    for k, u in enumerate(users):
        q = ds.grasp_recording(u.geometry, "circular", 1500, seed=60 + k, couplings=table, deviation_deg=1.0).q
        qs.append(q)
        groups += [k] * len(q)
    fit = fitting.fit_description(np.concatenate(qs), 9, np.array(groups), by="user", k_max=10)
    assert len(fit.folds) == 3 and len(fit.names) == 9
    assert fit.fitted_percent < 0.5 * fit.paper_percent
    assert fit.curve[-1]["error_percent"] < fit.curve[0]["error_percent"]
    assert "circular-9" in fit.report() and fit.to_dict()["paper_table_vi_percent"] == 7.67
    blocks = fitting.fit_description(qs[0], 6)
    assert blocks.cross_validated_by.startswith("5 contiguous") and blocks.paper_description == "circular-6"
    with pytest.raises(ValueError, match="k must be"):
        fitting.fit_description(qs[0], 0)


def test_a_session_calibration_checks_its_outputs_first_and_recovers_the_user(tmp_path):
    """``calibrate_session`` (what ``jaxhand calibrate`` runs) on a synthetic session: the
    recordings' side is used, the start is sized to the markers, the fitted lengths hold
    the truth, the held-out frames are better with them, and an output that exists stops
    it before any fitting."""
    import json

    import data_synth as ds

    sess = ds.synthesize_session(tmp_path / "s", user_seed=5, grasps=("free",), frames=600)
    user = json.loads((sess / "session.json").read_text())["ground_truth"]["user"]
    r = fitting.calibrate_session(sess)  # no output: nothing written
    assert r.written == [] and r.fit.geometry.side == user["side"]
    truth = jaxhand.HandGeometry.from_dict(user["geometry"])
    fitted = np.asarray(r.fit.geometry.finger_lengths)[:, 1:] * 1000  # L5-L7 of the four fingers, mm
    se = np.array([[r.fit.stderr_mm[f"{f}_L{k}"] for k in (5, 6, 7)] for f in jaxhand.FINGERS[1:]])
    z = (fitted - np.asarray(truth.finger_lengths)[:, 1:] * 1000) / se
    assert np.abs(z).max() < 5, z
    assert r.held_out["fitted"] < r.held_out["baseline"]
    assert "held-out frames" in r.report() and r.to_dict()["fit"]["held_out"] == r.held_out
    # from the average hand instead, the kept bases misfit the markers: said, not hidden in the errors
    rec = jaxhand.load_recording(sess / "free")
    with pytest.warns(fitting.IdentifiabilityWarning, match="scatter 1.[3-9]. times the stated marker noise"):
        fitting.calibrate_geometry(rec.q, markers=rec.markers, initial=HandGeometry.default(user["side"]))
    # the start's size is found in a mocap frame too (markers rotated and moved)
    c, s_ = np.cos(0.4), np.sin(0.4)
    moved = rec.markers @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]]).T + np.array([0.3, -0.1, 0.8])
    a = fitting.sized_to_markers(rec.q, rec.markers, user["side"])
    b = fitting.sized_to_markers(rec.q, moved, user["side"], rigid=True)
    np.testing.assert_allclose(np.asarray(a.finger_lengths), np.asarray(b.finger_lengths), atol=1e-3)
    assert abs(np.asarray(a.finger_lengths).sum() - np.asarray(truth.finger_lengths).sum()) < 0.01
    (tmp_path / "hand.json").write_text("{}")
    with pytest.raises(jaxhand.io.OutputError, match="exists"):
        fitting.calibrate_session(tmp_path / "nowhere", tmp_path / "hand.json")  # before reading the session


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_fingertips_derivatives_from_the_joint_frames_are_forward_mode_through_the_kinematics(side):
    """With the sensors fitted, the fingertips' derivatives in the lengths and angles come
    from the joint frames (z x (p - o) per radian, a link's x per metre): the same
    Jacobian as forward mode through ``fingertip_positions``, on both sides, for the
    lengths and every joint, and the same positions."""
    from fitting._geometry_fit import _positions, _positions_of_angles

    g = HandGeometry.from_hand_size(0.19, 0.085, side)
    q = np.random.default_rng(4).uniform(-0.4, 1.2, (6, 24))
    args = (jnp.asarray(g.thumb_lengths), jnp.asarray(g.finger_lengths))
    for f in (_positions_of_angles, _positions):
        assert f(*args, g.bases, q, side).shape == (6, 5, 3)
    frames = jax.jacfwd(lambda t, F, x: _positions_of_angles(t, F, g.bases, x, side), argnums=(0, 1, 2))(*args, q)
    kinematics = jax.jacfwd(lambda t, F, x: _positions(t, F, g.bases, x, side), argnums=(0, 1, 2))(*args, q)
    for a, b in zip(frames, kinematics):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(_positions_of_angles(*args, g.bases, q, side)),
                                  np.asarray(_positions(*args, g.bases, q, side)))


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_sensor_fits_jacobian_blocks_are_forward_mode_through_its_residuals(side):
    """With the glove's sensors fitted, the LM takes the Jacobian in row blocks (each
    finger's markers on its own lengths, base shift, the marker frame and the sensors that
    move it; the pinches and the hand length on the fingers they join; the priors on every
    column): the residuals and Jacobian they place are ``jacfwd``'s of the residuals, with
    the bases and marker frame fitted too, pinches at a distance and the hand length
    (right) or pinches in point contact (left); at a point where they are not finite, NaN."""
    from fitting._geometry_fit import _build_problem, _check_inputs, _residuals_and_jacobian
    from jaxhand.glove import calibration_from_gains

    u = ds.sample_users(1, 5)[0]
    start = HandGeometry(u.geometry.thumb_lengths, u.geometry.finger_lengths, u.geometry.bases, side)
    rec = ds.grasp_recording(start, "free", 40, seed=5)
    glove = ds.CyberGloveModel(22, side=side, seed=16)
    q = glove.representable(rec.q)
    raw = glove.to_raw(q, seed=8)
    m, _ = ds.marker_positions(start, q, seed=6)
    m[3, 2] = np.nan  # an occluded marker: its rows are zero
    cal = calibration_from_gains(22, glove.gains * 1.03, glove.offsets + 2.0, glove.thumb_cross, side)
    pinches = np.where(np.arange(40) % 5 == 0, 1 + np.arange(40) % 4, -1)
    hand_length, contact_mm = (u.hand_length, 15.0) if side == "right" else (None, 0.0)
    data = _check_inputs(None, m, start, pinches, hand_length, False, raw, cal, True, 5.0, 3.0)
    problem = _build_problem(*data, markers=m, initial=start, hand_length=hand_length, hand_length_sd=0.003,
                             hand_breadth=None, anthropometric_prior=False, prior_sd=0.04, marker_sd_mm=1.0,
                             contact_mm=contact_mm, contact_sd_mm=0.5, fit_bases=True, fit_marker_frame=True,
                             fit_sensors=True, sensor_prior_pct=5.0, sensor_prior_counts=3.0)
    residuals, args = problem.residuals, problem.args
    assert residuals.jacobian_blocks is not None
    theta = problem.theta0 + np.random.default_rng(0).normal(0, 0.5, len(problem.theta0))
    r_ref, J_ref = jaxhand.jit(lambda x, a: (residuals(x, a), jax.jacfwd(residuals)(x, a)))(theta, args)
    r, J = _residuals_and_jacobian(residuals)(theta, args)
    assert r.shape == r_ref.shape and J.shape == J_ref.shape
    np.testing.assert_allclose(np.asarray(r), np.asarray(r_ref), rtol=0, atol=1e-9 * np.abs(r_ref).max())
    np.testing.assert_allclose(np.asarray(J), np.asarray(J_ref), rtol=0, atol=1e-9 * np.abs(J_ref).max())
    assert np.all(np.asarray(J)[15 * 3 + 6:15 * 3 + 9] == 0)  # the occluded marker's rows
    # residuals that are not finite come back NaN (as jacfwd's), never as the zeros of no evaluation
    r, J = _residuals_and_jacobian(residuals)(np.where(np.arange(len(theta)) == 4, np.nan, theta), args)
    assert np.isnan(np.asarray(r)).all() and np.isnan(np.asarray(J)).all()


def test_the_hand_size_search_evaluates_each_candidate_as_fingertip_positions():
    """``sized_to_markers`` evaluates its candidate hands from the fingertips being linear
    in the link lengths (link vectors from four probe hands, then one matrix product per
    finger): each candidate's fingertips are its ``fingertip_positions``, on both sides,
    and a second search compiles nothing."""
    from compile_counter import COMPILES
    from fitting._geometry_fit import _candidate_tips, _link_vectors

    lengths, breadths = 0.15 + 0.0005 * np.arange(130), 0.07 + 0.0002 * np.arange(130)
    q = np.random.default_rng(2).uniform(-0.2, 0.8, (40, 24))
    for side in ("left", "right"):
        tips = _candidate_tips(HandGeometry.from_hand_sizes(lengths, breadths, side), _link_vectors(q, side))
        assert tips.shape == (5, 40, 130, 3)  # finger, posture, candidate, xyz
        for i in (0, 77, 129):
            ref = jaxhand.fingertip_positions(HandGeometry.from_hand_size(lengths[i], breadths[i], side), q)
            np.testing.assert_allclose(tips[:, :, i].transpose(1, 0, 2), np.asarray(ref), rtol=0, atol=1e-15)
    rec = ds.grasp_recording(HandGeometry.from_hand_size(0.2, 0.09, "left"), "free", 300, seed=3)
    m, _ = ds.marker_positions(HandGeometry.from_hand_size(0.2, 0.09, "left"), rec.q, seed=4)
    first = fitting.sized_to_markers(rec.q, m, "left")
    with COMPILES as counted:
        again = fitting.sized_to_markers(rec.q, m, "left")
    assert counted.count == 0
    np.testing.assert_array_equal(np.asarray(first.bases), np.asarray(again.bases))
