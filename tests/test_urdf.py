"""``hexapod model urdf``: a URDF that a URDF library (yourdfpy) loads and validates, whose
forward kinematics is the project's own (common/kinematics.py) to 1e-6 m."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.kinematics import leg_joint_frames, tips_in_body
from common.model import JOINT_NAMES, LEG_NAMES, load_model
from tools import model as model_tool

yourdfpy = pytest.importorskip("yourdfpy")

ROBOTS = ("phantomx", "phantomx_long")
NAMES = [f"{leg}_{joint}" for leg in LEG_NAMES for joint in JOINT_NAMES]
_LOADED: dict[str, object] = {}


def _load(robot: str):
    if robot not in _LOADED:
        text = model_tool.urdf(load_model(robot))
        _LOADED[robot] = yourdfpy.URDF.load(io.StringIO(text), load_meshes=False,
                                            build_collision_scene_graph=False)
    return _LOADED[robot]


def _feet(urdf, q: np.ndarray) -> np.ndarray:
    urdf.update_cfg(dict(zip(NAMES, q.tolist(), strict=True)))
    return np.array([urdf.get_transform(f"{leg}_foot", "base_link")[:3, 3]
                     for leg in LEG_NAMES])


@pytest.mark.parametrize("robot", ROBOTS)
def test_the_urdf_loads_validates_and_carries_the_model(robot: str) -> None:
    m = load_model(robot)
    u = _load(robot)
    assert u.validate()
    assert u.robot.name == robot
    assert list(u.actuated_joint_names) == NAMES
    for i, name in enumerate(NAMES):
        j = u.joint_map[name]
        assert j.type == "revolute" and list(j.axis) == [0, 0, 1]
        assert (j.limit.lower, j.limit.upper) == pytest.approx(m.joint_limits[i], abs=1e-9)
        assert j.limit.effort == pytest.approx(m.servos.stall_torque)
        assert (j.safety_controller.soft_lower_limit, j.safety_controller.soft_upper_limit) \
            == pytest.approx(m.safety.joint_ranges[i], abs=1e-9)
    mass = sum(link.inertial.mass for link in u.robot.links if link.inertial is not None)
    assert mass == pytest.approx(m.masses.total)


@pytest.mark.parametrize("robot", ROBOTS)
def test_urdf_fk_matches_tips_in_body_on_random_joints(robot: str) -> None:
    m = load_model(robot)
    u = _load(robot)
    lo = np.array([a for a, _ in m.joint_limits])
    hi = np.array([b for _, b in m.joint_limits])
    rng = np.random.default_rng(3)
    for q in rng.uniform(lo, hi, size=(40, 18)):
        assert np.abs(_feet(u, q) - tips_in_body(m, q)).max() < 1e-6


@settings(max_examples=30)
@given(st.lists(st.floats(-math.radians(150), math.radians(150)), min_size=18, max_size=18))
def test_every_link_frame_is_its_dh_frame(q: list[float]) -> None:
    """Not only the feet: each joint's child link sits at the DH frame of eq. 4.5–4.7."""
    m = load_model("phantomx")
    u = _load("phantomx")
    u.update_cfg(dict(zip(NAMES, q, strict=True)))
    for leg, name in enumerate(LEG_NAMES):
        frames = leg_joint_frames(m, leg, np.asarray(q[3 * leg: 3 * leg + 3]))
        # frames[k] is the frame before joint k's rotation (k = 0..2), frames[3] the tip.
        for k, link in enumerate(("coxa_link", "femur_link", "tibia_link", "foot")):
            got = u.get_transform(f"{name}_{link}", "base_link")
            if k < 3:  # the link frame has turned with its joint: undo that rotation
                c, s = math.cos(q[3 * leg + k]), math.sin(q[3 * leg + k])
                rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
                got = got @ np.linalg.inv(rz)
            # 1e-8: the URDF's numbers are written to 12 significant digits and chained
            # through three links (a Hypothesis case reached 1.0e-9); the FK match the
            # file promises is 1e-6 m.
            assert np.abs(got - frames[k]).max() < 1e-8, (name, link)


def test_the_command_writes_a_file_and_refuses_an_unknown_robot(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "urdf" / "phantomx.urdf"
    assert model_tool.main(["urdf", "--robot", "phantomx", "--out", str(out)]) == 0
    assert out.read_text() == model_tool.urdf(load_model("phantomx"))
    assert "URDF of phantomx (18 joints)" in capsys.readouterr().out
    assert model_tool.main(["urdf", "--robot", "phantomx_long"]) == 0
    assert capsys.readouterr().out.startswith('<?xml version="1.0"?>')
    assert model_tool.main(["urdf", "--robot", "nonesuch"]) == 2
    assert "unknown robot 'nonesuch'" in capsys.readouterr().err
