from fractions import Fraction

import numpy as np
import pytest

import jaxhand
from jaxhand import JOINT_NAMES, CouplingTable, Relation, ReducedDescription, coupling_table, reduced_description

F = Fraction
CIRCULAR = {
    ("thumb_tmc_flex", "thumb_mcp_flex"): F(11, 10), ("thumb_mcp_flex", "thumb_ip_flex"): F(4, 3),
    ("index_cmc_flex", "middle_cmc_flex"): F(4, 3), ("middle_cmc_flex", "ring_cmc_flex"): F(1, 2),
    ("ring_cmc_flex", "little_cmc_flex"): F(2, 3), ("middle_mcp_abd", "index_mcp_abd"): F(1, 2),
    ("ring_mcp_abd", "little_mcp_abd"): F(1, 2),
    **{(f"{f}_mcp_flex", f"{f}_pip_flex"): F(4, 3) for f in ("index", "middle", "ring", "little")},
    **{(f"{f}_pip_flex", f"{f}_dip_flex"): F(3, 2) for f in ("index", "middle", "ring", "little")},
}
PRISMATIC = dict(CIRCULAR)
PRISMATIC.update({("thumb_tmc_flex", "thumb_mcp_flex"): F(10, 11), ("thumb_mcp_flex", "thumb_ip_flex"): F(6, 5)})
PRISMATIC.update({(f"{f}_mcp_flex", f"{f}_pip_flex"): F(3, 2) for f in ("index", "middle", "ring", "little")})
PRISMATIC.update({(f"{f}_pip_flex", f"{f}_dip_flex"): F(2) for f in ("index", "middle", "ring", "little")})

NINE = ["thumb_tmc_abd", "thumb_ip_flex", "index_mcp_abd", "index_dip_flex", "middle_dip_flex", "ring_dip_flex",
        "little_cmc_flex", "little_mcp_abd", "little_dip_flex"]
SIX = ["thumb_tmc_abd", "thumb_ip_flex", "index_mcp_abd", "index_dip_flex", "little_cmc_flex", "little_mcp_abd"]


@pytest.mark.parametrize("grasp, printed", [("circular", CIRCULAR), ("prismatic", PRISMATIC)])
def test_tables_hold_the_printed_fractions(grasp, printed):
    t = coupling_table(grasp)
    assert {r.pair: r.fraction for r in t} == printed
    for r in t:
        assert r.ratio == float(r.fraction) and r.offset == 0.0
        assert r.dependent in JOINT_NAMES and r.independent in JOINT_NAMES


@pytest.mark.parametrize("name, names", [("circular-9", NINE), ("prismatic-9", NINE), ("circular-6", SIX),
                                          ("prismatic-6", SIX)])
def test_presets_keep_exactly_the_papers_joints(name, names):
    d = reduced_description(name)
    assert list(d.names) == names and d.k == len(names)
    assert np.asarray(d.matrix).shape == (24, len(names))


def test_transitive_ratios_and_six_dof_choice():
    d = reduced_description("circular-9")
    A = np.asarray(d.matrix)
    col = {n: i for i, n in enumerate(d.names)}
    assert A[jaxhand.joint_index("thumb_tmc_flex"), col["thumb_ip_flex"]] == pytest.approx(11 / 10 * 4 / 3)
    assert A[jaxhand.joint_index("index_cmc_flex"), col["little_cmc_flex"]] == pytest.approx(4 / 3 * 1 / 2 * 2 / 3)
    assert A[jaxhand.joint_index("middle_mcp_abd"), col["index_mcp_abd"]] == pytest.approx(0.5)
    assert A[jaxhand.joint_index("index_mcp_flex"), col["index_dip_flex"]] == pytest.approx(4 / 3 * 3 / 2)
    # 6 DoF (docs/paper-notes.md): all four DIPs follow the index DIP, the chain continues from there
    d6 = reduced_description("circular-6")
    A6 = np.asarray(d6.matrix)
    c6 = {n: i for i, n in enumerate(d6.names)}
    for f in ("middle", "ring", "little"):
        assert A6[jaxhand.joint_index(f"{f}_dip_flex"), c6["index_dip_flex"]] == 1.0
        assert A6[jaxhand.joint_index(f"{f}_mcp_flex"), c6["index_dip_flex"]] == pytest.approx(2.0)


@pytest.mark.parametrize("name", ["circular-9", "prismatic-9", "circular-6", "prismatic-6"])
def test_expand_then_project_is_exact_and_tables_reconstruct_exactly(name, rng, geometry):
    d = reduced_description(name)
    z = rng.uniform(-0.6, 0.6, (500, d.k))
    q = np.asarray(d.expand(z))
    np.testing.assert_allclose(np.asarray(d.project(q)), z, atol=1e-12)
    np.testing.assert_allclose(np.asarray(d.project(q, "select")), z, atol=0)
    grasp = name.split("-")[0]
    if name.endswith("9"):
        np.testing.assert_allclose(coupling_table(grasp).residuals(q), 0, atol=1e-12)
    r = jaxhand.reconstruct(geometry, d, q)
    np.testing.assert_allclose(np.asarray(r.error.mm), 0, atol=1e-9)


def _structured_and_dense(geometry, d, q, method):
    """``reconstruct``'s step with the map's static structure and with dense products."""
    import jax.numpy as jnp

    from jaxhand._reduced import _map_structure, _reconstruct_jit

    lim = jaxhand.joint_limits("active")
    args = (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases, d, jnp.asarray(lim.lower, q.dtype),
            jnp.asarray(lim.upper, q.dtype), jnp.asarray(q), geometry.side, method)
    structure = _map_structure(d)
    return structure, _reconstruct_jit(*args, structure)[0], _reconstruct_jit(*args, None)[0]


def _equal_to_rounding(a, b):
    """Flags equal; numbers (angles, millimetres) to a few roundings of their largest."""
    a, b = np.asarray(a), np.asarray(b)
    if b.dtype == bool:
        np.testing.assert_array_equal(a, b)
    else:
        np.testing.assert_allclose(a, b, rtol=0, atol=8 * np.finfo(b.dtype).eps * np.max(np.abs(b[np.isfinite(b)])))


@pytest.mark.parametrize("dtype, method", [(np.float32, "select"), (np.float64, "lstsq")])
def test_a_coupling_tables_reconstruction_by_its_structure_is_the_dense_ones_bit_for_bit(dtype, method, rng, geometry):
    """A description whose joints each follow at most one independent joint (every preset,
    a table with offsets, a constant joint) is reconstructed from that structure (one
    scaled column per joint, an independent joint's own input): the dense products'
    numbers exactly (to one rounding where a joint has an offset), NaN and (checks off)
    inf frames included, so a traced map, which takes the dense path, gives the same
    answer; a fitted (dense) map has no structure."""
    import jax

    g = geometry.astype(dtype)
    table = CouplingTable([Relation("index_dip_flex", "index_pip_flex", 0.35, 0.02),
                           Relation("ring_mcp_abd", "middle_mcp_abd", -0.5, 0.01)], "mine")
    A = np.asarray(ReducedDescription.from_table(table).matrix).copy()
    A[JOINT_NAMES.index("index_dip_flex")] = 0.0  # a constant joint: its offset alone
    constant = ReducedDescription(ReducedDescription.from_table(table).names, A,
                                  np.where(np.arange(24) == JOINT_NAMES.index("index_dip_flex"), 0.1, 0.0))
    for d in [reduced_description(n) for n in ("circular-9", "prismatic-9", "circular-6")] + [
            ReducedDescription.from_table(table), constant]:
        q = rng.uniform(-0.3, 1.6, (64, 24)).astype(dtype)
        q[1, d.indices[0]] = np.nan
        q[2, 5] = np.nan
        q[3] = np.nan
        q[4, d.indices[1]] = np.inf
        q[5, d.indices[:2]] = [np.inf, -np.inf]
        q[6, d.indices[2]], q[6, d.indices[0]] = np.nan, np.inf
        structure, got, dense = _structured_and_dense(g, d, q, method)
        assert structure is not None and "unit" in structure
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(dense)):
            if np.any(np.asarray(d.offset)):  # a * z + b may round once (a fused multiply-add), not twice
                _equal_to_rounding(a, b)
            else:
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert np.isfinite(np.asarray(got.error.mm)[7:]).all() and not np.asarray(got.valid)[1:7].any()
    fitted = ReducedDescription.fit(rng.uniform(0, 0.8, (300, 24)), NINE)
    assert _structured_and_dense(g, fitted, q, method)[0] is None
    d = reduced_description("circular-9")
    q = rng.uniform(-0.3, 1.6, (64, 24)).astype(dtype)
    q[3, d.indices[4]] = np.nan
    traced = jax.jit(lambda desc, q: jaxhand.reconstruct(g, desc, q))(d, q)
    for a, b in zip(jax.tree_util.tree_leaves(traced), jax.tree_util.tree_leaves(jaxhand.reconstruct(g, d, q))):
        _equal_to_rounding(a, b)  # the user's program fuses (and contracts) its own way


def test_reconstruction_outside_limits_is_reported(geometry):
    d = reduced_description("circular-9")
    z = np.zeros((2, 9))
    z[1, d.names.index("index_dip_flex")] = np.radians(80)  # PIP = 120 > 110, MCP = 160 > 90
    r = jaxhand.reconstruct(geometry, d, np.asarray(d.expand(np.zeros((2, 9)))).copy())
    assert np.asarray(r.within_limits).all()
    q = np.asarray(d.expand(z))
    r = jaxhand.reconstruct(geometry, d, np.clip(q, -np.pi, np.pi))
    assert np.asarray(r.within_limits).tolist() == [True, False]


def test_custom_table_offsets_and_json_roundtrip():
    t = CouplingTable([Relation("index_dip_flex", "index_pip_flex", 0.35, 0.02)], "mine")
    d = ReducedDescription.from_table(t)
    assert d.k == 23
    q = np.asarray(d.expand(np.full(23, 0.5)))
    assert q[jaxhand.joint_index("index_dip_flex")] == pytest.approx(0.35 * 0.5 + 0.02)
    t2 = CouplingTable.from_dict(t.to_dict())
    assert t2.pairs() == t.pairs() and t2[0].ratio == 0.35 and t2[0].offset == 0.02
    fitted = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): 2.5})
    assert fitted.relation_for("index_pip_flex").ratio == 2.5 and fitted.relation_for("index_pip_flex").fraction is None
    with pytest.raises(ValueError, match="not a relation"):
        coupling_table("circular").with_ratios({("index_dip_flex", "thumb_ip_flex"): 1.0})


@pytest.mark.parametrize(
    "rels, match",
    [
        ([Relation("index_dip_flex", "index_pip_flex", 0.5), Relation("index_dip_flex", "index_mcp_flex", 0.5)], "twice"),
        ([Relation("index_dip_flex", "index_pip_flex", 0.5), Relation("index_pip_flex", "index_dip_flex", 2)], "cycle"),
    ],
)
def test_bad_tables_rejected(rels, match):
    with pytest.raises(ValueError, match=match):
        CouplingTable(rels)


def test_bad_relations_rejected():
    with pytest.raises(ValueError, match="unknown joint"):
        Relation("index_dip", "index_pip_flex", 0.5)
    with pytest.raises(ValueError, match="itself"):
        Relation("index_dip_flex", "index_dip_flex", 0.5)
    with pytest.raises(ValueError, match="unknown grasp"):
        coupling_table("power")
    with pytest.raises(ValueError, match="unknown description"):
        reduced_description("circular-7")


def test_fit_description_recovers_a_linear_map(rng):
    d = reduced_description("prismatic-9")
    z = rng.uniform(-0.5, 0.5, (400, 9))
    q = np.asarray(d.expand(z))
    fit = ReducedDescription.fit(q, d.names)
    np.testing.assert_allclose(np.asarray(fit.matrix), np.asarray(d.matrix), atol=1e-10)
    # a joint that never moves (the glove never measures little_cmc_flex) keeps the rest:
    # it maps to itself, the others are fitted, and a warning names it
    col = d.names.index("little_cmc_flex")
    z2 = z.copy()
    z2[:, col] = 0.1
    still = np.asarray(d.expand(z2))
    with pytest.warns(UserWarning, match="never move in the data: little_cmc_flex"):
        fit2 = ReducedDescription.fit(still, d.names)
    np.testing.assert_allclose(np.asarray(fit2.matrix)[:, col], np.eye(24)[:, jaxhand.joint_index("little_cmc_flex")])
    np.testing.assert_allclose(np.asarray(fit2.expand(z2)), still, atol=1e-9)
    with pytest.raises(ValueError, match="more than"):
        ReducedDescription.fit(q[:5], d.names)
    order = jaxhand.greedy_joint_order(q, 12)
    assert len(order) <= 12 and len(set(order)) == len(order)


def test_fingertip_error_definition(geometry):
    q = np.zeros((1, 24))
    q2 = q.copy()
    q2[0, jaxhand.joint_index("index_dip_flex")] = 0.1
    e = jaxhand.fingertip_error(geometry, q, q2)
    L7 = float(np.asarray(geometry.lengths("index"))[3])
    chord = 2 * L7 * np.sin(0.05) * 1000
    np.testing.assert_allclose(np.asarray(e.mm)[0], [0, chord, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(e.percent)[0, 1], chord / (1000 * float(np.sum(np.asarray(geometry.lengths("index"))))) * 100)
    assert float(e.mean_percent[0]) == pytest.approx(float(np.asarray(e.percent)[0].mean()))
    with pytest.raises(ValueError, match="same shape"):
        jaxhand.fingertip_error(geometry, q, np.zeros((2, 24)))
