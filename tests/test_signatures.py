"""The public signatures carry their shapes (jaxtyping) and the functions keep them: each
model function runs under a run-time checker (beartype through ``jaxtyping.jaxtyped``),
which fails when an argument or the result does not have the annotated shape, with the
batch axes the same across them."""

import typing

import beartype
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import jaxtyped

import jaxhand

G = jaxhand.HandGeometry.default()
DESC = jaxhand.reduced_description("circular-9")
MARKERS = jaxhand.MarkerSet(("index_tip", "thumb_mid"), ("index_L7", "thumb_L2"), np.zeros((2, 3)))


def checked(fn):
    return jaxtyped(typechecker=beartype.beartype)(fn)


def _q(rng, batch, dtype=np.float64):
    return rng.uniform(-0.5, 0.5, batch + (24,)).astype(dtype)


CALLS = {  # name -> (function, arguments of a batch shape)
    "fingertip_poses": (jaxhand.fingertip_poses, lambda r, b: (G, _q(r, b))),
    "fingertip_poses f32": (jaxhand.fingertip_poses, lambda r, b: (G.astype(jnp.float32), _q(r, b, np.float32))),
    "fingertip_positions": (jaxhand.fingertip_positions, lambda r, b: (G, _q(r, b))),
    "fingertip_jacobian": (jaxhand.fingertip_jacobian, lambda r, b: (G, _q(r, b))),
    "forward_kinematics": (jaxhand.forward_kinematics, lambda r, b: (G, _q(r, b))),
    "skeleton_points": (jaxhand.skeleton_points, lambda r, b: (G, _q(r, b))),
    "keypoints": (jaxhand.keypoints, lambda r, b: (G, _q(r, b))),
    "marker_positions": (jaxhand.marker_positions, lambda r, b: (G, _q(r, b), MARKERS)),
    "marker_jacobian": (jaxhand.marker_jacobian, lambda r, b: (G, _q(r, b), MARKERS)),
    "bone_lengths": (jaxhand.bone_lengths, lambda r, b: (np.asarray(jaxhand.keypoints(G, _q(r, b))),)),
    "convert_keypoints": (jaxhand.convert_keypoints, lambda r, b: (r.normal(size=b + (21, 3)), "mediapipe", "mano")),
    "expand": (DESC.expand, lambda r, b: (r.uniform(-0.3, 0.3, b + (DESC.k,)),)),
    "project": (DESC.project, lambda r, b: (_q(r, b),)),
    "analytic_ik": (jaxhand.analytic_ik, lambda r, b: (G, jaxhand.fingertip_poses(G, _q(r, b)))),
    "reconstruct": (jaxhand.reconstruct, lambda r, b: (G, DESC, _q(r, b))),
    "fingertip_error": (jaxhand.fingertip_error, lambda r, b: (G, _q(r, b), _q(r, b))),
}


@pytest.mark.parametrize("name", list(CALLS))
def test_model_functions_keep_their_annotated_shapes(name, rng):
    fn, args = CALLS[name]
    for batch in ((), (2, 4)):  # unbatched, and two batch axes
        checked(fn)(*args(rng, batch))


def test_a_result_of_another_shape_fails_the_check():
    """The checker is real: a function annotated like fingertip_positions that returns the
    wrong shape, or is given the wrong batch, fails."""
    hints = typing.get_type_hints(jaxhand.fingertip_positions)

    def wrong(geometry, q):
        return jnp.zeros(q.shape[:-1] + (4, 3))

    wrong.__annotations__ = dict(hints)
    with pytest.raises(Exception, match="shape|Shape|type"):
        checked(wrong)(G, np.zeros((3, 24)))
    with pytest.raises(Exception, match="shape|Shape|type"):
        checked(jaxhand.fingertip_positions)(G, np.zeros((3, 23)))


def _is_jaxtyping(hint):
    return any(hasattr(h, "dim_str") for h in (hint, *typing.get_args(hint)))


# the array arguments of the public functions, each with its shape in the signature
SHAPED = {
    jaxhand.fingertip_poses: ["q", "return"], jaxhand.fingertip_positions: ["q", "return"],
    jaxhand.fingertip_jacobian: ["q", "return"], jaxhand.forward_kinematics: ["q", "return"],
    jaxhand.skeleton_points: ["q", "return"], jaxhand.keypoints: ["q", "return"],
    jaxhand.marker_positions: ["q", "return"], jaxhand.marker_jacobian: ["q", "return"],
    jaxhand.bone_lengths: ["points", "return"],
    jaxhand.convert_keypoints: ["points", "return"], jaxhand.estimate_hand_length: ["points"],
    jaxhand.ReducedDescription.expand: ["z", "return"], jaxhand.ReducedDescription.project: ["q", "return"],
    jaxhand.analytic_ik: ["tip_poses", "cmc_prior"], jaxhand.solve_ik: ["targets", "q0", "prior"],
    jaxhand.solve_keypoints: ["points"], jaxhand.solve_markers: ["markers"], jaxhand.reconstruct: ["q"],
    jaxhand.fingertip_error: ["q_ref", "q_rec"],
}


@pytest.mark.parametrize("fn", list(SHAPED), ids=lambda f: f.__qualname__)
def test_public_signatures_carry_shapes(fn):
    hints = typing.get_type_hints(fn)
    missing = [p for p in SHAPED[fn] if not _is_jaxtyping(hints.get(p))]
    assert not missing, f"{fn.__qualname__}: no jaxtyping shape on {missing}"
