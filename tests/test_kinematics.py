"""Leg kinematics (common/kinematics.py, thesis §4.5): FK, analytic IK, the DH chain."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from common.kinematics import (
    Unreachable,
    body_to_leg,
    ik_body,
    ik_body_strict,
    leg_joint_frames,
    leg_to_body,
    nominal_joints,
    tips_in_body,
    tips_in_leg,
)
from common.model import RobotModel, load_model

ROBOTS = ("phantomx", "phantomx_long")
MODELS = {name: load_model(name) for name in ROBOTS}
UM = 1e-6  # 1 µm

# The thesis prints the nominal tips in the order FL, FR, RL, RR, ML, MR (mm);
# this project's order is FL, FR, ML, MR, RL, RR.
THESIS_ORDER_TO_OURS = [0, 1, 4, 5, 2, 3]
THESIS_NOMINAL_MM = {
    "phantomx": [  # eq. 9.1
        (175, 190, -95), (175, -190, -95), (-175, 190, -95), (-175, -190, -95),
        (0, 230, -95), (0, -230, -95),
    ],
    "phantomx_long": [  # eq. 9.5
        (300, 290, -350), (300, -290, -350), (-300, 290, -350), (-300, -290, -350),
        (0, 380, -350), (0, -380, -350),
    ],
}

robot_names = st.sampled_from(ROBOTS)


def _leg_on_branch(model: RobotModel, leg: tuple[float, float, float]) -> bool:
    """The IK recovers these angles only if the tip is well in front of the coxa axis
    (else θc flips by 180°) and the femur→tip direction does not wrap past ±180°."""
    lf, lt, lc = model.links.femur, model.links.tibia, model.links.coxa
    _c, f, t = leg
    reach = lc + lf * math.cos(f) + lt * math.cos(f + t)  # horizontal distance coxa → tip
    heading = f + math.atan2(lt * math.sin(t), lf + lt * math.cos(t))  # femur joint → tip
    return reach > 0.01 and abs(heading) < math.pi - 1e-3


@st.composite
def configs(draw: st.DrawFn) -> tuple[str, np.ndarray]:
    """(robot, q): joint vectors on the IK's branch, within the ±150° limits.

    Branch: tibia angle negative (knee above the foot). Kept away from the stretched
    leg (θt → 0, where acos is ill-conditioned) and from tips over the coxa axis.
    """
    robot = draw(robot_names)
    model = MODELS[robot]
    deg = math.radians
    leg = st.tuples(
        st.floats(-deg(145), deg(145)),
        st.floats(-deg(85), deg(85)),
        st.floats(-deg(150), -deg(3)),
    ).filter(lambda a: _leg_on_branch(model, a))
    legs = draw(st.lists(leg, min_size=6, max_size=6))
    return robot, np.array([a for one in legs for a in one])


# --- forward kinematics ----------------------------------------------------------------


@pytest.mark.parametrize("robot", ROBOTS)
def test_nominal_tips_match_thesis(robot: str) -> None:
    """FK(c_init) equals eq. 9.1 / 9.5 (reordered to this project's leg order) ≤ 0.1 mm."""
    model = MODELS[robot]
    thesis = np.array(THESIS_NOMINAL_MM[robot], dtype=float)[THESIS_ORDER_TO_OURS] * 1e-3
    q = nominal_joints(model)
    assert q.shape == (18,)
    assert np.all(q.reshape(6, 3)[:, 2] < 0)  # knee up
    assert np.abs(tips_in_body(model, q) - thesis).max() <= 1e-4
    assert np.abs(np.asarray(model.nominal_tips) - thesis).max() <= 1e-9


def test_zero_is_stretched_leg() -> None:
    """All angles 0: each leg straight and horizontal along its coxa direction (§3)."""
    model = MODELS["phantomx"]
    tips = tips_in_body(model, np.zeros(18))
    reach = model.links.coxa + model.links.femur + model.links.tibia
    for leg in range(6):
        yaw = model.mount_yaw[leg]
        expected = np.asarray(model.mount_xyz[leg]) + reach * np.array(
            [math.cos(yaw), math.sin(yaw), 0.0])
        assert np.allclose(tips[leg], expected)


def test_positive_femur_lifts() -> None:
    model = MODELS["phantomx"]
    q = np.zeros(18)
    q[1::3] = 0.2
    assert np.all(tips_in_body(model, q)[:, 2] > 0)
    q[1::3] = 0.0
    q[2::3] = -0.2
    assert np.all(tips_in_body(model, q)[:, 2] < 0)


@given(configs())
def test_dh_chain_equals_closed_form(case: tuple[str, np.ndarray]) -> None:
    """T_B^{F_L} · D1 · D2 · D3 (eq. 4.3, 4.5–4.7 with transforms.dh) = tips_in_body."""
    robot, q = case
    model = MODELS[robot]
    tips = tips_in_body(model, q)
    for leg in range(6):
        frames = leg_joint_frames(model, leg, q[3 * leg: 3 * leg + 3])
        assert len(frames) == 4
        assert np.allclose(frames[0][:3, 3], model.mount_xyz[leg])
        assert np.abs(frames[-1][:3, 3] - tips[leg]).max() < 1e-12


# --- inverse kinematics ----------------------------------------------------------------


@given(configs())
def test_ik_of_fk_recovers_joints(case: tuple[str, np.ndarray]) -> None:
    robot, q = case
    model = MODELS[robot]
    q2, ok = ik_body(model, tips_in_body(model, q))
    assert ok.all()
    assert np.abs(q2 - q).max() < 1e-7
    assert np.abs(ik_body_strict(model, tips_in_body(model, q)) - q).max() < 1e-7


@st.composite
def reachable_tips(draw: st.DrawFn) -> tuple[str, np.ndarray]:
    """Tips in B drawn around the nominal stance (a box wider than the §9.1 tip box)."""
    robot = draw(robot_names)
    model = MODELS[robot]
    nominal = np.asarray(model.nominal_tips)
    span = 0.15 if robot == "phantomx" else 0.4
    offs = draw(st.lists(st.tuples(*(st.floats(-span, span),) * 3), min_size=6, max_size=6))
    return robot, nominal + np.asarray(offs)


@given(reachable_tips())
def test_fk_of_ik_recovers_tips(case: tuple[str, np.ndarray]) -> None:
    robot, tips = case
    model = MODELS[robot]
    q, ok = ik_body(model, tips)
    assume(ok.any())
    back = tips_in_body(model, np.nan_to_num(q))
    err = np.linalg.norm(back - tips, axis=-1)
    assert np.all(err[ok] <= UM)
    # Legs reported unreachable have NaN joints, never clipped values.
    assert np.all(np.isnan(q.reshape(6, 3)[~ok]))
    assert not np.isnan(q.reshape(6, 3)[ok]).any()


@given(reachable_tips())
def test_safe_ik_is_the_ik_inside_the_drivers_safe_ranges(case: tuple[str, np.ndarray]) -> None:
    robot, tips = case
    model = MODELS[robot]
    q, ok = ik_body(model, tips)
    qs, oks = ik_body(model, tips, safe=True)
    lo, hi = np.asarray(model.safety.joint_ranges).T
    inside = np.all(((q >= lo - 1e-12) & (q <= hi + 1e-12)).reshape(6, 3), axis=1)
    assert np.array_equal(oks, ok & inside)
    assert np.array_equal(qs[np.repeat(oks, 3)], q[np.repeat(oks, 3)])
    assert np.all(np.isnan(qs.reshape(6, 3)[~oks]))


@pytest.mark.parametrize("robot", ROBOTS)
def test_unreachable_reported_per_leg(robot: str) -> None:
    model = MODELS[robot]
    tips = np.array(model.nominal_tips, dtype=float)
    reach = model.links.coxa + model.links.femur + model.links.tibia
    # Leg 2 far beyond its reach, leg 5 straight behind its coxa joint (coxa angle 180°,
    # outside the ±150° limit) but within reach.
    tips[2] = np.asarray(model.mount_xyz[2]) + [0.0, 2.0 * reach, 0.0]
    behind = body_to_leg(model, tips)  # leg frames
    behind[5] = [-(model.links.coxa + model.links.femur), 0.0, -0.05]
    tips[5] = leg_to_body(model, behind)[5]
    q, ok = ik_body(model, tips)
    assert ok.tolist() == [True, True, False, True, True, False]
    legs = q.reshape(6, 3)
    assert np.isnan(legs[[2, 5]]).all()
    assert np.allclose(legs[[0, 1, 3, 4]], nominal_joints(model).reshape(6, 3)[[0, 1, 3, 4]])
    with pytest.raises(Unreachable, match=r"unreachable: legs \[2, 5\]") as info:
        ik_body_strict(model, tips)
    assert info.value.legs == [2, 5]


def test_unreachable_inside_minimum_reach() -> None:
    """A target closer to the femur joint than |l_f − l_t| cannot be reached either."""
    model = MODELS["phantomx_long"]
    p_leg = body_to_leg(model, np.asarray(model.nominal_tips))
    p_leg[0] = [model.links.coxa + 0.01, 0.0, 0.0]
    q, ok = ik_body(model, leg_to_body(model, p_leg))
    assert not ok[0] and ok[1:].all()
    assert np.isnan(q[:3]).all()


def test_nonfinite_targets_unreachable() -> None:
    model = MODELS["phantomx"]
    tips = np.array(model.nominal_tips, dtype=float)
    tips[4, 1] = np.nan
    tips[1, 0] = np.inf
    _q, ok = ik_body(model, tips)
    assert ok.tolist() == [True, False, True, True, False, True]


# --- batches ----------------------------------------------------------------------------


@pytest.mark.parametrize("robot", ROBOTS)
def test_batched_fk_ik_agree_with_single(robot: str) -> None:
    model = MODELS[robot]
    rng = np.random.default_rng(7)
    q0 = nominal_joints(model)
    batch = q0 + rng.uniform(-0.3, 0.3, size=(200, 18))
    tips = tips_in_body(model, batch)
    assert tips.shape == (200, 6, 3)
    q_back, ok = ik_body(model, tips)
    assert q_back.shape == (200, 18) and ok.shape == (200, 6)
    for i in range(0, 200, 17):
        single = tips_in_body(model, batch[i])
        assert np.array_equal(single, tips[i])
        q_single, ok_single = ik_body(model, tips[i])
        assert np.array_equal(ok_single, ok[i])
        assert np.allclose(q_single, q_back[i], equal_nan=True, atol=0, rtol=0)
    # Leading batch axes of any shape.
    assert tips_in_body(model, batch.reshape(10, 20, 18)).shape == (10, 20, 6, 3)
    assert np.array_equal(tips_in_leg(model, batch).reshape(10, 20, 6, 3),
                          tips_in_leg(model, batch.reshape(10, 20, 18)))


@pytest.mark.parametrize("robot", ROBOTS)
def test_leg_frame_round_trip(robot: str) -> None:
    model = MODELS[robot]
    rng = np.random.default_rng(11)
    p = rng.normal(scale=0.3, size=(50, 6, 3))
    assert np.allclose(leg_to_body(model, body_to_leg(model, p)), p, atol=1e-15)


def test_geometry_cache_not_fooled_by_reused_ids() -> None:
    """Models loaded and dropped in turn (CPython reuses their ids) keep their own geometry."""
    for _ in range(30):
        for robot in ROBOTS:
            model = load_model(robot)
            q = nominal_joints(model)
            assert np.abs(tips_in_body(model, q) - np.asarray(model.nominal_tips)).max() < 1e-12
