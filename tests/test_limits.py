import numpy as np
import pytest

import jaxhand
from jaxhand import JOINT_NAMES, JointLimits, joint_limits, named_posture


def test_joint_names_fixed_order():
    assert jaxhand.FINGERS == ("thumb", "index", "middle", "ring", "little")
    assert len(JOINT_NAMES) == 24
    assert JOINT_NAMES[:4] == ("thumb_tmc_abd", "thumb_tmc_flex", "thumb_mcp_flex", "thumb_ip_flex")
    assert JOINT_NAMES[4:9] == ("index_cmc_flex", "index_mcp_abd", "index_mcp_flex", "index_pip_flex", "index_dip_flex")
    assert JOINT_NAMES[-1] == "little_dip_flex"


@pytest.mark.parametrize("kind", ["active", "passive"])
def test_limits_shape_order_and_postures_inside(kind):
    lo, hi = joint_limits(kind)
    assert lo.shape == hi.shape == (24,)
    assert np.all(lo < hi)
    lim = joint_limits(kind)
    for p in ("flat", "fist", "spread", "pinch"):
        assert lim.contains(named_posture(p)), p


def test_values_follow_table_iii():
    lo, hi = joint_limits("active")
    deg = dict(zip(JOINT_NAMES, zip(np.degrees(lo), np.degrees(hi))))
    np.testing.assert_allclose(deg["little_pip_flex"], (0, 135))
    np.testing.assert_allclose(deg["ring_pip_flex"], (0, 120))
    np.testing.assert_allclose(deg["index_mcp_flex"], (-30, 90))
    np.testing.assert_allclose(deg["little_cmc_flex"], (0, 15))
    np.testing.assert_allclose(deg["index_mcp_abd"], (-30, 30))
    np.testing.assert_allclose(deg["thumb_tmc_flex"], (-15, 50))
    np.testing.assert_allclose(deg["thumb_ip_flex"], (-5, 75))
    plo, phi = joint_limits("passive")
    pdeg = dict(zip(JOINT_NAMES, zip(np.degrees(plo), np.degrees(phi))))
    np.testing.assert_allclose(pdeg["thumb_tmc_flex"], (-15, 90))
    np.testing.assert_allclose(pdeg["index_mcp_flex"], (-40, 90))
    assert np.all(plo <= lo) and np.all(phi >= hi)


def test_violations_and_contains():
    lim = joint_limits()
    q = named_posture("fist").copy()
    q[jaxhand.joint_index("index_pip_flex")] = np.radians(130)
    v = lim.violations(q)
    assert v[jaxhand.joint_index("index_pip_flex")] == pytest.approx(np.radians(20))
    assert np.count_nonzero(v) == 1
    assert not lim.contains(q)
    assert lim.contains(np.stack([named_posture("flat"), q])).tolist() == [True, False]


@pytest.mark.parametrize(
    "lo, hi, match",
    [
        (np.zeros(24), np.zeros(24), "lower >= upper for: thumb_tmc_abd"),
        (np.zeros(23), np.ones(23), r"shape \(24,\)"),
        (np.full(24, -10.0), np.full(24, 90.0), "degrees"),
        (np.full(24, np.nan), np.ones(24), "NaN"),
    ],
)
def test_bad_limit_tables_rejected(lo, hi, match):
    with pytest.raises(ValueError, match=match):
        JointLimits.from_arrays(lo, hi)


def test_unknown_kind_and_posture():
    with pytest.raises(ValueError, match="active"):
        joint_limits("relaxed")
    with pytest.raises(ValueError, match="unknown posture"):
        named_posture("wave")
    with pytest.raises(ValueError, match="unknown joint"):
        jaxhand.joint_index("index_mcp")
