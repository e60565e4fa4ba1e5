import json

import jax
import numpy as np
import pytest

from jaxhand import FINGERS, HandGeometry


def test_default_is_an_average_adult_hand(geometry):
    mm = {f: np.asarray(geometry.lengths(f)) * 1000 for f in FINGERS}
    assert mm["thumb"].shape == (3,) and mm["index"].shape == (4,)
    # middle finger + CMC row = hand length (within the fractions' rounding)
    tip = np.asarray(geometry.base("middle"))[0, 3] * 1000 + mm["middle"].sum()
    assert abs(tip - 189.3) < 3.0
    # published parameter set (hand-facts.md): same order of magnitude, within 35 %
    ref = {"index": [45, 37, 30, 15], "middle": [48, 40, 35, 17]}
    for f, v in ref.items():
        assert np.all(np.abs(mm[f][1:] - v[1:]) / np.array(v[1:]) < 0.35)


def test_from_hand_size_scales_lengths():
    a = HandGeometry.from_hand_size(0.18, 0.08)
    b = HandGeometry.from_hand_size(0.20, 0.08)
    np.testing.assert_allclose(np.asarray(b.lengths("index"))[1:] / np.asarray(a.lengths("index"))[1:], 0.20 / 0.18)


def test_from_hand_sizes_is_from_hand_size_of_each_hand():
    """The batch builder (a hand-size search's) gives each hand's ``from_hand_size``
    leaves bit for bit, and refuses what ``from_hand_size`` refuses."""
    lengths, breadths = np.array([0.12, 0.1893, 0.2011, 0.26]), np.array([0.06, 0.085, 0.0917, 0.115])
    for side in ("right", "left"):
        batch = HandGeometry.from_hand_sizes(lengths, breadths, side)
        assert batch.side == side and batch.bases.shape == (4, 5, 4, 4) and batch.thumb_lengths.shape == (4, 3)
        for i, (L, B) in enumerate(zip(lengths, breadths)):
            one = HandGeometry.from_hand_size(L, B, side)
            for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(batch)):
                np.testing.assert_array_equal(np.asarray(a), b[i])
    with pytest.raises(ValueError, match="millimetres"):
        HandGeometry.from_hand_sizes([0.19, 189.0], [0.085, 85.0])
    with pytest.raises(ValueError, match="positive"):
        HandGeometry.from_hand_sizes([0.19, np.nan], [0.085, 0.085])
    with pytest.raises(ValueError, match=r"\(C,\)"):
        HandGeometry.from_hand_sizes([0.19, 0.2], [0.085])
    with pytest.raises(ValueError, match="side"):
        HandGeometry.from_hand_sizes([0.19], [0.085], "both")


def test_from_lengths_roundtrip_and_bases():
    lengths = {"thumb": [0.045, 0.015, 0.01], "index": [0.045, 0.037, 0.03, 0.015], "middle": [0.048, 0.04, 0.035, 0.017],
               "ring": [0.045, 0.037, 0.03, 0.015], "little": [0.04, 0.027, 0.025, 0.01]}
    T = np.eye(4)
    T[:3, 3] = [0.01, 0.02, 0.03]
    g = HandGeometry.from_lengths(lengths, bases={"ring": T})
    for f in FINGERS:
        np.testing.assert_allclose(np.asarray(g.lengths(f)), lengths[f])
    np.testing.assert_allclose(np.asarray(g.base("ring")), T)
    np.testing.assert_allclose(np.asarray(g.base("index")), np.asarray(HandGeometry.default().base("index")))


@pytest.mark.parametrize("side", ["right", "left"])
def test_dict_roundtrip_is_json(side):
    g = HandGeometry.from_hand_size(0.2, 0.09, side)
    g2 = HandGeometry.from_dict(json.loads(json.dumps(g.to_dict())))
    assert g2.side == side
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-12)


def test_pytree_roundtrip_keeps_side(left_geometry):
    leaves, tree = jax.tree_util.tree_flatten(left_geometry)
    assert len(leaves) == 3
    g = jax.tree_util.tree_unflatten(tree, leaves)
    assert g.side == "left"


def test_mirrored_twice_is_identity(geometry):
    g = geometry.mirrored().mirrored()
    np.testing.assert_allclose(np.asarray(g.bases), np.asarray(geometry.bases), atol=1e-15)


def _lengths(**over):
    d = {f: [0.03] * (3 if f == "thumb" else 4) for f in FINGERS}
    d.update(over)
    return d


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(lengths=_lengths(index=[0.03, -0.01, 0.02, 0.01])), "positive"),
        (dict(lengths=_lengths(index=[0.03, np.nan, 0.02, 0.01])), "positive and finite"),
        (dict(lengths=_lengths(index=[45.0, 37.0, 30.0, 15.0])), "millimetres"),
        (dict(lengths=_lengths(index=[0.03, 0.02])), "needs 4"),
        (dict(lengths={**_lengths(), "pinky": [0.03] * 4}), "unknown finger 'pinky'"),
        (dict(lengths={f: v for f, v in _lengths().items() if f != "ring"}), "missing"),
        (dict(lengths=_lengths(), bases={"index": np.diag([1.0, 1.0, -1.0, 1.0])}), "proper rigid"),
        (dict(lengths=_lengths(), bases={"index": 2 * np.eye(4)}), "proper rigid"),
        (dict(lengths=_lengths(), bases={"index": np.eye(3)}), "4x4"),
        (dict(lengths=_lengths(), side="both"), "side"),
    ],
)
def test_invalid_geometry_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HandGeometry.from_lengths(**kwargs)


def test_unknown_finger_accessor(geometry):
    with pytest.raises(ValueError, match="unknown finger"):
        geometry.lengths("pinky")


def test_hand_size_validation():
    with pytest.raises(ValueError, match="millimetres"):
        HandGeometry.from_hand_size(190, 85)
    with pytest.raises(ValueError, match="positive"):
        HandGeometry.from_hand_size(-0.1, 0.08)


def test_the_bases_check_at_once_rejects_what_the_single_check_rejects():
    """``_rigid`` (the constructor's five bases at once) against ``_check_rigid`` (one
    transform, the messages), on bases perturbed around both tolerances, NaN and a
    reflection; and the constructor raises the single check's message for a bad one."""
    from jaxhand._geometry import _check_rigid, _rigid

    good = np.asarray(HandGeometry.default().bases)
    rng = np.random.default_rng(5)
    kinds_seen = {True: 0, False: 0}
    for _ in range(600):
        T = good.copy()
        k, kind = rng.integers(5), rng.integers(4)
        if kind == 0:  # the rotation, around the 1e-5 orthonormality tolerance
            T[k, rng.integers(3), rng.integers(3)] += rng.normal(0.0, 10 ** rng.uniform(-8, -3))
        elif kind == 1:  # the bottom row, around its 1e-9
            T[k, 3, rng.integers(4)] += rng.normal(0.0, 10 ** rng.uniform(-11, -7))
        elif kind == 2:
            T[k, rng.integers(4), rng.integers(4)] = np.nan
        else:
            T[k, :3, :3] = T[k, :3, :3] @ np.diag([1.0, 1.0, -1.0])
        single = []
        for t in T:
            try:
                _check_rigid(t, "base")
                single.append(True)
            except ValueError:
                single.append(False)
        assert list(_rigid(T)) == single
        kinds_seen[all(single)] += 1
    assert min(kinds_seen.values()) > 50  # both outcomes were exercised
    bad = good.copy()
    bad[2, 3, 0] = 0.5
    g = HandGeometry.default()
    with pytest.raises(ValueError, match="base transform of the middle must have bottom row"):
        HandGeometry(g.thumb_lengths, g.finger_lengths, bad)
