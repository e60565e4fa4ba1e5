import json

import numpy as np
import pytest

import jaxhand
from jaxhand import FINGERS, JOINT_NAMES, HandGeometry, reduced_description
from jaxhand.cli import main
from jaxhand.export import to_mjcf, to_urdf

mujoco = pytest.importorskip("mujoco")
yourdfpy = pytest.importorskip("yourdfpy")


@pytest.fixture(scope="module", params=["right", "left"])
def hand(request):
    return HandGeometry.from_hand_size(0.195, 0.088, request.param)


def _mj_tips(model, data, q):
    for n, v in zip(JOINT_NAMES, q):
        data.qpos[model.joint(n).qposadr[0]] = v
    mujoco.mj_kinematics(model, data)
    return np.array([data.site(f"{f}_tip").xpos for f in FINGERS]), np.array(
        [data.site(f"{f}_tip").xmat.reshape(3, 3) for f in FINGERS])


def test_mjcf_puts_every_fingertip_where_fingertip_poses_does(hand, rng):
    model = mujoco.MjModel.from_xml_string(to_mjcf(hand))
    data = mujoco.MjData(model)
    lo, hi = jaxhand.joint_limits()
    np.testing.assert_allclose(model.jnt_range[[model.joint(n).id for n in JOINT_NAMES]], np.stack([lo, hi], 1))
    for q in rng.uniform(lo, hi, (25, 24)):
        pos, rot = _mj_tips(model, data, q)
        T = np.asarray(jaxhand.fingertip_poses(hand, q))
        np.testing.assert_allclose(pos, T[:, :3, 3], atol=1e-6)
        np.testing.assert_allclose(rot, T[:, :3, :3], atol=1e-6)


def test_urdf_puts_every_fingertip_where_fingertip_poses_does(hand, rng, tmp_path):
    path = tmp_path / "hand.urdf"
    path.write_text(to_urdf(hand))
    robot = yourdfpy.URDF.load(str(path), load_meshes=False, build_collision_scene_graph=False)
    lo, hi = jaxhand.joint_limits()
    assert robot.joint_map["index_pip_flex"].limit.upper == pytest.approx(hi[JOINT_NAMES.index("index_pip_flex")])
    for q in rng.uniform(lo, hi, (10, 24)):
        robot.update_cfg(dict(zip(JOINT_NAMES, q)))
        T = np.asarray(jaxhand.fingertip_poses(hand, q))
        for i, f in enumerate(FINGERS):
            np.testing.assert_allclose(robot.get_transform(f"{f}_tip", "wrist"), T[i], atol=1e-6)


def test_couplings_become_equalities_and_mimic_joints(tmp_path):
    g = HandGeometry.default()
    d = reduced_description("circular-9")
    model = mujoco.MjModel.from_xml_string(to_mjcf(g, description=d))
    assert model.neq == 24 - 9
    data = mujoco.MjData(model)
    z = np.radians([10, 20, 10, 30, 25, 20, 10, -10, 35])
    q = np.asarray(d.expand(z))
    for n, v in zip(JOINT_NAMES, q):
        data.qpos[model.joint(n).qposadr[0]] = v
    mujoco.mj_forward(model, data)
    assert np.abs(data.efc_pos[: model.neq]).max() < 1e-9  # a coupled posture satisfies every constraint
    path = tmp_path / "hand.urdf"
    path.write_text(to_urdf(g, description=d))
    robot = yourdfpy.URDF.load(str(path), load_meshes=False, build_collision_scene_graph=False)
    assert sorted(robot.actuated_joint_names) == sorted(d.names)
    robot.update_cfg(dict(zip(d.names, z)))
    T = np.asarray(jaxhand.fingertip_poses(g, q))
    np.testing.assert_allclose(robot.get_transform("little_tip", "wrist"), T[4], atol=1e-6)


def test_export_cli(tmp_path):
    hand = tmp_path / "user.json"
    hand.write_text(json.dumps({"geometry": HandGeometry.default("left").to_dict()}))
    out = tmp_path / "hand.xml"
    assert main(["export", str(hand), "--format", "mjcf", "-o", str(out), "--description", "prismatic-6"]) == 0
    m = mujoco.MjModel.from_xml_path(str(out))
    assert m.njnt == 24 and m.neq == 18
    assert main(["export", str(hand), "--format", "urdf", "-o", str(tmp_path / "hand.urdf")]) == 0


def test_a_fitted_description_exports_to_mujoco_as_fixed_tendons(tmp_path, rng, capsys):
    """Rows of a least-squares map follow several joints: MJCF holds them with fixed tendons
    (MuJoCo's equality constraints are satisfied at the description's postures); URDF mimic
    joints cannot, and the error says so."""
    paper = reduced_description("circular-9")
    z = rng.uniform(-0.2, 0.8, (500, 9))
    q = np.asarray(paper.expand(z)) + rng.normal(0, 0.02, (500, 24))
    desc = jaxhand.ReducedDescription.fit(q, paper.names, name="fitted-9")
    desc.save(tmp_path / "d9.json")
    (tmp_path / "hand.json").write_text(json.dumps(HandGeometry.default().to_dict()))
    assert main(["export", str(tmp_path / "hand.json"), "--format", "mjcf", "-o", str(tmp_path / "h.xml"),
                 "--description", str(tmp_path / "d9.json")]) == 0
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "h.xml"))
    data = mujoco.MjData(model)
    assert model.ntendon == 15 and model.neq == 15
    q_on = np.asarray(desc.expand(rng.uniform(-0.2, 0.8, 9)))
    for n, v in zip(JOINT_NAMES, q_on):
        data.qpos[model.joint(n).qposadr[0]] = v
    mujoco.mj_forward(model, data)
    assert data.nefc >= model.neq and np.max(np.abs(data.efc_pos[:model.neq])) < 1e-9
    capsys.readouterr()
    assert main(["export", str(tmp_path / "hand.json"), "--format", "urdf", "-o", str(tmp_path / "h.urdf"),
                 "--description", str(tmp_path / "d9.json")]) == 2
    assert "export it as MJCF" in capsys.readouterr().err
