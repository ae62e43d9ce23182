"""Gait schedules, the LegTrajectoryPlanner's stance and swing, the gait generator and the
OMPL body planner."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common.kinematics import ik_body, ik_body_strict, tips_in_body
from common.model import RobotModel, load_model
from services.gait.body_planner import (
    BodyMotionValidator,
    BodyTrajectoryPlanner,
    PathBlocked,
    blocked_rectangles,
    footholds,
)
from services.gait.generator import PROBE_DEPTH, GaitGenerator
from services.gait.params import GaitParams, default_params
from services.gait.schedule import GAITS, gait_schedule
from services.gait.swing import BodyStep, SwingTrajectory

PLATFORMS = ["phantomx", "phantomx_long"]
DT = 0.02  # 50 Hz


@pytest.fixture(scope="module", params=PLATFORMS)
def model(request) -> RobotModel:
    return load_model(request.param)


def _box(model: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """The tip boxes of eq. 6.4 minus the critical band of eq. 6.8."""
    o = np.asarray(model.nominal_tips)
    half = np.asarray(model.constraints.tip_box) - model.critical.tip_margin
    return o - half, o + half


# --- leg trajectories ---------------------------------------------------------------------


def _sample(sw: SwingTrajectory, t: np.ndarray) -> np.ndarray:
    return np.array([sw.position(float(tt)) for tt in t])


def test_swing_ends_and_apex() -> None:
    a, b = np.array([0.1, 0.2, -0.095]), np.array([0.2, 0.15, -0.095])
    sw = SwingTrajectory.lift_off(a, b, 0.0, 0.5, 0.03)
    np.testing.assert_allclose(sw.position(0.0), a, atol=1e-12)
    np.testing.assert_allclose(sw.position(0.5), b, atol=1e-12)
    np.testing.assert_allclose(sw.velocity(0.0), 0.0, atol=1e-12)
    np.testing.assert_allclose(sw.velocity(0.5), 0.0, atol=1e-12)
    t = np.linspace(0, 0.5, 2001)
    p = _sample(sw, t)
    z = p[:, 2]
    assert z.max() == pytest.approx(-0.095 + 0.03, abs=1e-9)
    assert t[np.argmax(z)] == pytest.approx(0.25, abs=1e-3)
    assert z.min() >= -0.095 - 1e-12  # never below the ground
    # horizontally monotone from a to b (zero end velocities: no overshoot)
    xy = p[:, :2]
    s = (xy - a[:2]) @ (b[:2] - a[:2]) / np.sum((b[:2] - a[:2]) ** 2)
    assert np.all(np.diff(s) >= -1e-12) and s.min() >= -1e-12 and s.max() <= 1 + 1e-12


def test_swing_lifted_off_late_goes_straight_to_its_touchdown() -> None:
    """A leg lifting off with less than half its swing time left gets no apex: the cubic
    to the touchdown point, landing on time."""
    a, b = np.array([0.0, 0.0, -0.1]), np.array([0.05, 0.0, -0.09])
    sw = SwingTrajectory.lift_off(a, b, 0.3, 0.5, 0.03)
    np.testing.assert_allclose(sw.position(0.3), a, atol=1e-12)
    np.testing.assert_allclose(sw.position(0.5), b, atol=1e-12)
    z = _sample(sw, np.linspace(0.3, 0.5, 201))[:, 2]
    assert np.all(np.diff(z) >= -1e-12) and z.max() <= -0.09 + 1e-12
    early = SwingTrajectory.lift_off(a, b, 0.1, 0.5, 0.03)
    assert _sample(early, np.linspace(0.1, 0.5, 401))[:, 2].max() == pytest.approx(-0.06, abs=1e-3)


def test_reaimed_swing_is_smooth_and_lands_on_the_new_target() -> None:
    a, b = np.array([0.0, 0.0, -0.1]), np.array([0.06, 0.0, -0.1])
    sw = SwingTrajectory.lift_off(a, b, 0.0, 0.5, 0.03)
    p_before, v_before = sw.position(0.2), sw.velocity(0.2)
    assert sw.reaim([0.08, 0.01, -0.1], 0.2, 0.5)
    np.testing.assert_allclose(sw.position(0.2), p_before, atol=1e-12)  # C¹ at the re-aim
    np.testing.assert_allclose(sw.velocity(0.2)[:2], v_before[:2], atol=1e-12)
    np.testing.assert_allclose(sw.position(0.5), [0.08, 0.01, -0.1], atol=1e-12)
    assert not sw.reaim([0.08, 0.0101, -0.1], 0.3, 0.5)  # moved less than 0.5 mm
    assert not sw.reaim([0.0, 0.0, -0.1], 0.4, 0.5)  # too late: it lands as planned


def test_stance_foot_stays_still_in_the_world() -> None:
    """Under a constant translation the stance tip runs the straight stance line at
    constant speed; under any motion it stays where it stands in W."""
    p0 = np.array([0.2, 0.1, -0.1])
    step = BodyStep(0.004, -0.001, 0.0)
    path = [p0[:2]]
    for _ in range(10):
        path.append(np.array(step.stance_tip(path[-1])))
    path_a = np.array(path)
    np.testing.assert_allclose(np.diff(path_a, axis=0), np.broadcast_to([-0.004, 0.001],
                                                                        (10, 2)), atol=1e-15)
    pose = np.zeros(3)
    turn = BodyStep(0.003, 0.001, 0.02)
    p = p0[:2].copy()
    world = p.copy()
    for _ in range(25):
        p = np.array(turn.stance_tip(p))
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose += [c * turn.dx - s * turn.dy, s * turn.dx + c * turn.dy, turn.dth]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        np.testing.assert_allclose(pose[:2] + [c * p[0] - s * p[1], s * p[0] + c * p[1]],
                                   world, atol=1e-12)


def test_swing_matches_stance_velocity_when_asked() -> None:
    """With the stance velocity as end velocities the tip is C¹ at lift-off/touchdown."""
    u = np.array([-0.2, 0.0])  # stance tip velocity in B
    touch = np.array([0.05, 0.2, -0.095])
    lift = touch + np.array([-0.1, 0.0, 0.0])
    swing = SwingTrajectory.lift_off(lift, touch, 0.0, 0.5, 0.03, v0=u, v1=u)
    np.testing.assert_allclose(swing.velocity(0.0)[:2], u)
    np.testing.assert_allclose(swing.velocity(0.5)[:2], u)
    assert swing.velocity(0.0)[2] == 0.0 == swing.velocity(0.5)[2]


@pytest.mark.parametrize("gait", list(GAITS))
def test_generator_tips_continuous_between_swing_and_stance(model: RobotModel, gait: str
                                                            ) -> None:
    """Walking at a constant velocity with fine ticks: no tip jumps at lift-off or
    touchdown, and a swing leaves and lands vertically at rest."""
    dt = 0.002
    gen = GaitGenerator(model, default_params(model, gait))
    v = gen.set_velocity(0.05, 0.005, 0.05)
    assert np.all(np.abs(v) > 0)
    outs = [gen.tick(dt) for _ in range(int(2.5 * gen.params.cycle_time / dt))]
    tips = np.array([o.tips for o in outs])
    stance = np.array([o.stance for o in outs])
    step = np.linalg.norm(np.diff(tips, axis=0), axis=-1)
    assert step.max() < 0.5 * dt  # m per tick: below 0.5 m/s, nowhere a jump
    changes = np.argwhere(stance[1:] != stance[:-1])
    assert len(changes) > 6
    for k, leg in changes:
        dz = np.abs(tips[k + 1, leg, 2] - tips[k, leg, 2])
        assert dz < 0.02 * dt, (k, leg, dz)  # vertically at rest at contact


def test_generator_solves_the_joints_of_every_target(model: RobotModel) -> None:
    """The LegTrajectoryPlanner's samples become joint angles: every tick's joints put
    the tips where the planner wants them."""
    gen = GaitGenerator(model)
    gen.set_goal(0.3, 0.05)
    for _ in range(150):
        out = gen.tick(DT)
        assert out.ok and np.all(np.isfinite(out.joints))
        np.testing.assert_allclose(tips_in_body(model, out.joints), out.tips, atol=1e-9)


# --- schedules ----------------------------------------------------------------------------


def _phases() -> np.ndarray:
    return np.linspace(0.0, 1.0, 6 * 97, endpoint=False)


def test_tripod_three_down_and_groups_together() -> None:
    t = gait_schedule("tripod")
    assert t.duty_factor == 0.5
    a, b = [0, 3, 4], [1, 2, 5]  # {FL, MR, RL} and {FR, ML, RR}
    for phi in [*_phases(), 0.0, 0.5]:
        st = t.phases(phi).stance
        assert np.count_nonzero(st) >= 3
        assert len(set(st[a])) == 1 and len(set(st[b])) == 1  # the right legs together
        assert st[a[0]] != st[b[0]]
    assert t.min_support() == 3


@pytest.mark.parametrize(("name", "beta", "down"), [("ripple", 2 / 3, 4), ("wave", 5 / 6, 5)])
def test_ripple_and_wave_support(name: str, beta: float, down: int) -> None:
    g = gait_schedule(name)
    assert g.duty_factor == pytest.approx(beta)
    counts = [np.count_nonzero(g.phases(p).stance) for p in _phases()]
    assert min(counts) >= 4 and min(counts) == down == g.min_support()
    # every leg spends exactly β of the cycle in stance
    share = np.mean([g.phases(p).stance for p in _phases()], axis=0)
    np.testing.assert_allclose(share, beta, atol=0.01)
    if name == "ripple":  # never both legs of a segment in the air
        for p in _phases():
            st = g.phases(p).stance
            assert st[0] or st[1]
            assert st[2] or st[3]
            assert st[4] or st[5]


def test_local_phase() -> None:
    lp = gait_schedule("tripod").phases(0.25)
    np.testing.assert_allclose(lp.local, [0.5, 0.5, 0.5, 0.5, 0.5, 0.5])
    np.testing.assert_array_equal(lp.stance, [True, False, False, True, True, False])
    with pytest.raises(ValueError):
        gait_schedule("gallop")


# --- the generator ------------------------------------------------------------------------


def _walk(gen: GaitGenerator, max_ticks: int = 6000) -> list:
    outs = []
    for _ in range(max_ticks):
        out = gen.tick(DT)
        outs.append(out)
        if out.mode == "idle":
            break
    return outs


def _world(pose: np.ndarray, tips: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack(
        [pose[0] + c * tips[:, 0] - s * tips[:, 1], pose[1] + s * tips[:, 0] + c * tips[:, 1]],
        axis=-1,
    )


def _check_walk(model: RobotModel, outs: list, goal: tuple[float, float]) -> None:
    lo, hi = _box(model)
    assert outs[-1].mode == "idle", "did not finish"
    final = outs[-1].odometry
    assert np.hypot(final[0] - goal[0], final[1] - goal[1]) < 0.01
    tips = np.array([o.tips for o in outs])
    assert np.all(tips >= lo - 1e-9) and np.all(tips <= hi + 1e-9)
    assert all(o.ok for o in outs)
    _, ok = ik_body(model, tips)
    assert np.all(ok)
    np.testing.assert_allclose(outs[-1].tips, np.asarray(model.nominal_tips), atol=1e-3)
    # stance feet do not slip: a foot on the ground keeps its world position
    for prev, cur in zip(outs, outs[1:], strict=False):
        both = prev.stance & cur.stance
        wp = _world(prev.odometry, prev.tips[both])
        wc = _world(cur.odometry, cur.tips[both])
        np.testing.assert_allclose(wp, wc, atol=1e-9)
        assert np.count_nonzero(cur.stance) >= 3


def test_generator_walks_1m_tripod(model: RobotModel) -> None:
    gen = GaitGenerator(model)
    assert gen.adjustments == []  # defaults are reachable as they are
    gen.set_goal(1.0, 0.0)
    outs = _walk(gen)
    _check_walk(model, outs, (1.0, 0.0))
    assert max(o.velocity[0] for o in outs) > 0.1  # it really walked, not crept
    # joint speeds stay below the AX-18A's no-load speed
    q = np.array([o.joints for o in outs])
    assert np.max(np.abs(np.diff(q, axis=0))) / DT < model.servos.no_load_speed


@pytest.mark.parametrize("gait", ["ripple", "wave"])
def test_generator_other_gaits(gait: str) -> None:
    model = load_model("phantomx")
    gen = GaitGenerator(model, default_params(model, gait))
    gen.set_goal(0.25, 0.1)
    outs = _walk(gen)
    _check_walk(model, outs, (0.25, 0.1))
    assert min(np.count_nonzero(o.stance) for o in outs) >= 4


def test_generator_turns_and_walks_sideways(model: RobotModel) -> None:
    gen = GaitGenerator(model)
    gen.set_goal(-0.3, 0.4)
    outs = _walk(gen)
    _check_walk(model, outs, (-0.3, 0.4))
    assert abs(outs[-1].odometry[2]) > 1.0  # it turned towards the goal
    gen2 = GaitGenerator(model, replace(default_params(model), face_goal=False))
    gen2.set_goal(0.0, -0.2)
    outs2 = _walk(gen2)
    _check_walk(model, outs2, (0.0, -0.2))
    assert outs2[-1].odometry[2] == pytest.approx(0.0)


def test_pause_holds_and_resume_continues() -> None:
    model = load_model("phantomx")
    gen = GaitGenerator(model)
    gen.set_goal(0.4, 0.0)
    for _ in range(37):
        gen.tick(DT)
    gen.pause()
    held = [gen.tick(DT) for _ in range(20)]
    assert all(o.mode == "paused" for o in held)
    for o in held[1:]:
        np.testing.assert_array_equal(o.tips, held[0].tips)
        np.testing.assert_array_equal(o.joints, held[0].joints)
        np.testing.assert_array_equal(o.odometry, held[0].odometry)
        assert o.phase == held[0].phase
    gen.resume()
    nxt = gen.tick(DT)
    assert nxt.mode == "walking" and nxt.phase != held[0].phase
    assert np.max(np.abs(nxt.tips - held[0].tips)) < 0.01  # continues from where it held
    outs = _walk(gen)
    assert np.hypot(*(outs[-1].odometry[:2] - [0.4, 0.0])) < 0.01


def test_stop_settles_on_nominal() -> None:
    model = load_model("phantomx")
    gen = GaitGenerator(model)
    gen.set_goal(2.0, 0.0)
    for _ in range(150):
        gen.tick(DT)
    gen.stop()
    outs = _walk(gen)
    assert outs[-1].mode == "idle" and outs[-1].goal is None
    assert 0.1 < outs[-1].odometry[0] < 2.0
    np.testing.assert_allclose(outs[-1].tips, np.asarray(model.nominal_tips), atol=1e-3)
    idle = gen.tick(DT)
    np.testing.assert_array_equal(idle.odometry, outs[-1].odometry)


def test_set_nominal_continues_from_new_stance(model: RobotModel) -> None:
    gen = GaitGenerator(model)
    gen.set_goal(0.5, 0.0)
    for _ in range(60):
        gen.tick(DT)
    gen.pause()
    new_tips = np.asarray(model.nominal_tips) + [0.01, 0.0, 0.01]  # body 1 cm lower, shifted
    q = ik_body_strict(model, new_tips)
    gen.set_nominal(q)
    gen.resume()
    outs = _walk(gen)
    assert outs[-1].mode == "idle"
    assert np.hypot(*(outs[-1].odometry[:2] - [0.5, 0.0])) < 0.01
    np.testing.assert_allclose(outs[-1].tips, new_tips, atol=1e-3)
    assert all(o.ok for o in outs)
    lo, hi = _box(model)
    tips = np.array([o.tips for o in outs])
    assert np.all(tips >= lo - 1e-9) and np.all(tips <= hi + 1e-9)


def test_set_nominal_from_a_displaced_stance_steps_onto_the_nominal(model: RobotModel) -> None:
    """After a recovery the robot stands with feet off the nominal (one slipped 4 cm out,
    the body shifted): the gait resumes from there and steps every foot onto the
    nominal it was given within its next swings, with stance feet never sliding."""
    gen = GaitGenerator(model)
    gen.set_goal(0.6, 0.0)
    for _ in range(60):
        gen.tick(DT)
    gen.pause()
    nominal = np.asarray(model.nominal_tips, dtype=float)
    here = nominal + [0.01, -0.01, 0.0]
    here[0, :2] += [0.04, 0.02]  # front_left slipped forward and out
    q_here = ik_body_strict(model, here)
    gen.set_nominal(q_here, ik_body_strict(model, nominal))
    np.testing.assert_allclose(gen.tips, here, atol=1e-9)  # it continues from where it is
    gen.resume()
    outs = _walk(gen)
    assert outs[-1].mode == "idle"
    np.testing.assert_allclose(outs[-1].tips, nominal, atol=1e-3)
    assert all(o.ok for o in outs)
    # The first command after the resume is the stance it stands in (no jump).
    assert np.max(np.abs(outs[0].tips - here)) < 0.01


@pytest.mark.parametrize("gait", GAITS)
@pytest.mark.parametrize("leg", range(6))
def test_set_nominal_swing_first_lifts_that_leg_at_once(model: RobotModel, gait: str,
                                                         leg: int) -> None:
    """A recovery that re-placed a slipped foot hands back with ``swing_first``: the
    first tick after the resume lifts that foot (off the ground it slipped on), and the
    walk goes on to its goal as before."""
    gen = GaitGenerator(model, replace(default_params(model), gait=gait))
    gen.set_goal(0.4, 0.0)
    for _ in range(37):
        gen.tick(DT)
    gen.pause()
    q = ik_body_strict(model, np.asarray(model.nominal_tips, dtype=float))
    gen.set_nominal(q, swing_first=[leg])
    assert all(lg.stance for lg in gen.legs)  # it stands on all six until it walks
    gen.resume()
    first = gen.tick(DT)
    assert not gen.legs[leg].stance, "the slipped leg did not lift first"
    sched = gait_schedule(gait)
    lifted = [i for i in range(6) if not gen.legs[i].stance]
    swinging = np.flatnonzero(~sched.phases(gen.phase).stance)
    assert set(lifted) <= set(swinging.tolist())
    assert first.ok
    outs = _walk(gen)
    assert outs[-1].mode == "idle" and all(o.ok for o in outs)
    assert np.hypot(*(outs[-1].odometry[:2] - [0.4, 0.0])) < 0.01


def test_set_nominal_refuses_a_swing_first_leg_out_of_range(model: RobotModel) -> None:
    gen = GaitGenerator(model)
    q = ik_body_strict(model, np.asarray(model.nominal_tips, dtype=float))
    phase = gen.phase
    with pytest.raises(ValueError, match="swing_first"):
        gen.set_nominal(q, swing_first=[6])
    assert gen.phase == phase


def test_unreachable_stride_is_reduced_and_reported() -> None:
    model = load_model("phantomx_long")
    gen = GaitGenerator(model, GaitParams(stride=0.3, lateral_stride=0.25, step_height=0.1))
    assert gen.adjustments and "reduced" in gen.adjustments[0]
    assert gen.params is not None and gen.params.stride < 0.3
    gen.set_goal(0.3, 0.0)
    outs = _walk(gen)
    _check_walk(model, outs, (0.3, 0.0))


def test_generator_uses_body_planner_detour() -> None:
    model = load_model("phantomx")
    planner = BodyTrajectoryPlanner(
        hook=blocked_rectangles([(0.2, -0.1, 0.3, 0.1)]), detour_time=0.3
    )
    gen = GaitGenerator(model, body_planner=planner)
    gen.set_goal(0.5, 0.0)
    outs = _walk(gen)
    _check_walk(model, outs, (0.5, 0.0))
    xy = np.array([o.odometry[:2] for o in outs])
    # the validator samples every 1 cm and waypoints are captured within 5 mm: the body
    # keeps out of the block shrunk by that much
    m = 0.015
    inside = (xy[:, 0] >= 0.2 + m) & (xy[:, 0] <= 0.3 - m) & (np.abs(xy[:, 1]) <= 0.1 - m)
    assert not inside.any()
    assert np.max(np.abs(xy[:, 1])) > 0.09  # it went around


# --- body planner and MotionValidator ------------------------------------------------------


def test_motion_validator_accepts_free_and_rejects_blocked() -> None:
    hook = blocked_rectangles([(0.4, -0.5, 0.6, 0.5)])
    planner = BodyTrajectoryPlanner(hook=hook)
    assert planner.check_motion((0.0, 1.0, 0.0), (1.0, 1.0, 0.0))  # free straight line
    assert not planner.check_motion((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))  # through the block
    path = planner.plan((0.0, 1.0, 0.3), (1.0, 1.0))
    assert path.straight and path.length == pytest.approx(1.0)
    np.testing.assert_allclose(path.waypoints[:, 2], 0.3)
    with pytest.raises(PathBlocked):
        planner.plan((0.0, 0.0, 0.0), (1.0, 0.0))
    with pytest.raises(PathBlocked):
        planner.plan((0.0, 0.0, 0.0), (0.5, 0.0))  # goal inside the block


def test_motion_validator_is_an_ompl_validator() -> None:
    from ompl import base as ob

    space = ob.SE2StateSpace()
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(-2.0)
    bounds.setHigh(2.0)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    mv = BodyMotionValidator(si, blocked_rectangles([(0.4, -0.5, 0.6, 0.5)]))
    si.setMotionValidator(mv)
    si.setStateValidityChecker(lambda s: True)
    si.setup()
    a, b, c = si.allocState(), si.allocState(), si.allocState()
    for st, (x, y) in ((a, (0.0, 0.0)), (b, (1.0, 0.0)), (c, (0.0, 1.0))):
        st.setX(x)
        st.setY(y)
        st.setYaw(0.0)
    assert not si.checkMotion(a, b)
    assert si.checkMotion(a, c)
    assert mv.checked == 2


def test_detour_around_a_block() -> None:
    hook = blocked_rectangles([(0.4, -0.5, 0.6, 0.5)])
    planner = BodyTrajectoryPlanner(hook=hook, detour_time=0.5)
    path = planner.plan((0.0, 0.0, 0.0), (1.0, 0.0))
    assert not path.straight
    np.testing.assert_allclose(path.waypoints[0, :2], [0, 0])
    np.testing.assert_allclose(path.waypoints[-1, :2], [1, 0])
    s = np.linspace(0, path.length, 400)
    # valid up to the validator's sampling resolution (1 cm): a segment may clip a corner
    # of the block between two samples, never more
    assert np.all(blocked_rectangles([(0.41, -0.49, 0.59, 0.49)])(path.pose_at(s)))
    for a, b in zip(path.waypoints, path.waypoints[1:], strict=False):
        assert planner.check_motion(a, b)


def test_footholds_along_a_straight_path() -> None:
    model = load_model("phantomx")
    nom = np.asarray(model.nominal_tips)
    path = BodyTrajectoryPlanner().plan((0.0, 0.0, 0.0), (1.0, 0.0))
    tripod = gait_schedule("tripod")
    steps = footholds(path, nom, 0.1, tripod.duty_factor, tripod.offsets)
    assert [s.legs for s in steps[:2]] == [(0, 3, 4), (1, 2, 5)]
    for s in steps:
        np.testing.assert_allclose(s.footholds[:, :2], nom[list(s.legs), :2] + s.body[:2])
        np.testing.assert_allclose(s.footholds[:, 2], 0.0)
    # successive footholds of one leg are one cycle (stride / β) apart, the last on the goal
    fl = [s.footholds[s.legs.index(0)] for s in steps if 0 in s.legs]
    gaps = np.diff([f[0] for f in fl])
    np.testing.assert_allclose(gaps[:-1], 0.2)
    assert fl[-1][0] == pytest.approx(1.0 + nom[0, 0])
    assert steps[-1].legs == (0, 1, 2, 3, 4, 5)


def _level_frame_tips(model: RobotModel, slope_deg: float, rpy: tuple[float, float]
                      ) -> np.ndarray:
    """Nominal x, y on a ground inclined by ``slope_deg`` about y (level frame), seen in B
    of a body tilted by ``rpy`` (roll, pitch)."""
    from common.rotations import rpy_to_matrix

    p = np.asarray(model.nominal_tips, dtype=float).copy()
    p[:, 2] += np.tan(np.radians(slope_deg)) * p[:, 0]
    r = np.asarray(rpy_to_matrix((rpy[0], rpy[1], 0.0)))
    return p @ r  # p_B = Rᵀ p_L, row-wise


@pytest.mark.parametrize("slope_deg, rpy, expect", [
    (6.0, (0.0, 0.0), 6.0),  # a level body over a 6° slope: footholds follow it
    (0.0, (0.0, np.radians(4.0)), 0.0),  # a pitched body over flat ground: footholds level
    (5.0, (np.radians(2.0), np.radians(-3.0)), 5.0),  # both
])
def test_level_footholds_follow_the_ground_in_the_level_frame(
        slope_deg: float, rpy: tuple[float, float], expect: float) -> None:
    model = load_model("phantomx")  # the long legs cannot reach a slope's footholds everywhere
    gen = GaitGenerator(model, replace(default_params(model), terrain=True))
    for _ in range(30):  # the estimate is smoothed over observations
        gen.observe_ground(_level_frame_tips(model, slope_deg, rpy), (*rpy, 0.0), [True] * 6)
    assert gen.ground is not None
    np.testing.assert_allclose(gen.ground, [np.tan(np.radians(expect)), 0.0], atol=1e-3)
    gen.set_goal(1.0, 0.0)
    c0 = float(np.mean(np.asarray(model.nominal_tips)[:, 2]))
    a = np.tan(np.radians(expect))
    stepped = np.zeros(6, dtype=bool)
    for _ in range(150):
        out = gen.tick(DT)
        stepped |= ~out.stance
        # A foot that has stepped stands on the ground plane z = c0 + a·x, in stance too:
        # the body climbs with the slope, so stance feet sink in B as they move back. (A
        # swing re-aimed while the body accelerates keeps the height planned at lift-off:
        # a·Δx, a few mm.) Aimed PROBE_DEPTH below it, as no touchdown was sensed here.
        down = stepped & out.stance
        np.testing.assert_allclose(out.tips[down, 2], c0 + a * out.tips[down, 0] - PROBE_DEPTH,
                                   atol=1e-6 + abs(a) * 0.025)
        assert out.ok
    assert stepped.all()


def test_level_footholds_are_off_by_default_and_switched_by_set_nominal(model: RobotModel
                                                                       ) -> None:
    gen = GaitGenerator(model)
    for _ in range(30):
        gen.observe_ground(_level_frame_tips(model, 10.0, (0.0, 0.0)), (0.0, 0.0, 0.0),
                           [True] * 6)
    gen.set_goal(0.3, 0.0)
    outs = [gen.tick(DT) for _ in range(100)]
    z0 = np.asarray(model.nominal_tips)[:, 2]
    assert not all(o.stance.all() for o in outs)
    for o in outs:  # the thesis's gait: every foot down on the nominal plane
        np.testing.assert_allclose(o.tips[o.stance, 2], z0[o.stance], atol=1e-9)
    gen.pause()
    gen.set_nominal(ik_body_strict(model, outs[-1].tips), level=True)
    gen.resume()
    outs = [gen.tick(DT) for _ in range(100)]
    down = outs[-1].stance
    assert np.ptp(outs[-1].tips[down, 2]) > 0.02  # now they follow the 10° slope


def test_level_footholds_stay_reachable_where_the_slope_is_out_of_reach() -> None:
    """The long legs stand near full extension at the rear of their stride: on a 10° slope
    they cannot follow the ground everywhere, and the gait never asks them to."""
    model = load_model("phantomx_long")
    gen = GaitGenerator(model, replace(default_params(model), terrain=True))
    for _ in range(30):
        gen.observe_ground(_level_frame_tips(model, 10.0, (0.0, 0.0)), (0.0, 0.0, 0.0),
                           [True] * 6)
    gen.set_goal(1.0, 0.0)
    outs = [gen.tick(DT) for _ in range(300)]
    assert all(o.ok for o in outs)
    down = outs[-1].stance
    assert np.ptp(outs[-1].tips[down, 2]) > 0.02  # it still follows the slope where it can
