"""Recovery planning (thesis §8.4) on synthetic critical states, both platforms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import stability
from common.model import load_model
from services.stabiliser import trees as treelib
from services.stabiliser.plans import ground_roll_pitch
from services.stabiliser.recovery import RecoveryPlanner, support_drag
from services.stabiliser.timing import max_speed, sample_path
from services.stabiliser.trees import CRITICAL, interpolate_edge

PITCHES = [0.0, 10.0]


@pytest.fixture(scope="module", params=["phantomx", "phantomx_long"])
def setup(request):
    model = load_model(request.param)
    trees = treelib.build_trees(
        model, treelib.stability_validity(model),
        [(0.0, math.radians(p)) for p in PITCHES],
        treelib.TreeParams(nodes=400, roots=2), seed=1, progress=False)
    return model, trees, RecoveryPlanner(model, trees)


def critical_states(model, pitch_deg: float, n: int, seed: int) -> np.ndarray:
    """Configurations the stability model calls critical on this inclination."""
    rng = np.random.default_rng(seed)
    centre = treelib.c_init(model, 0.0, math.radians(pitch_deg))
    incl = stability.inclination_matrix(0.0, math.radians(pitch_deg))
    found: list[np.ndarray] = []
    for sigma in (0.05, 0.08, 0.12, 0.16):
        x = centre + rng.normal(0.0, sigma, (3000, 18))
        codes = stability.classify_configurations(model, x, incl).codes
        found.extend(x[codes == CRITICAL])
        if len(found) >= n:
            break
    assert len(found) >= n, "no critical states sampled"
    return np.array(found[:n])


@pytest.mark.parametrize("pitch_deg", PITCHES)
def test_paths_start_at_the_state_and_end_at_a_root(setup, pitch_deg: float) -> None:
    model, trees, planner = setup
    incl = stability.inclination_matrix(0.0, math.radians(pitch_deg))
    fallbacks = 0
    for q in critical_states(model, pitch_deg, 8, seed=int(pitch_deg)):
        plan = planner.plan(q, (0.0, math.radians(pitch_deg)))
        np.testing.assert_allclose(plan.path[0], q)
        assert plan.root in set(trees.roots.tolist())
        np.testing.assert_allclose(plan.path[-1], trees.nodes[plan.root])
        assert not plan.from_unstable
        # The tree part is the stored path s_near → root (eq. 8.3).
        np.testing.assert_allclose(plan.path[plan.connect_len - 1:],
                                   trees.path_states(plan.s_near))
        dense = np.vstack([plan.path[:1]] + [interpolate_edge(a, b, 0.01) for a, b in
                                             zip(plan.path[:-1], plan.path[1:], strict=True)])
        codes = stability.classify_configurations(model, dense, incl).codes
        if plan.fallback:
            fallbacks += 1
        else:
            assert np.all(codes <= CRITICAL), "a configuration on the path is unstable"
        # Executable: within the servos' speed limit when time-parameterised.
        v_max = 0.4 * model.servos.no_load_speed
        times, samples = sample_path(plan.path, v_max, 200.0)
        assert max_speed(times, samples) <= v_max * (1 + 1e-9)
        assert support_drag(model, plan.path, np.ones(6, dtype=bool)) >= 0.0
    assert fallbacks <= 1, f"{fallbacks} of 8 plans fell back to a straight line"


def test_unstable_start_gets_a_recovery(setup) -> None:
    model, trees, planner = setup
    q = trees.c_init[0].copy()
    q[4] += 0.9  # front_right femur far up: the tip leaves its box
    assert stability.classify_configurations(model, q[None]).codes[0] == 2
    plan = planner.plan(q, (0.0, 0.0))
    assert plan.from_unstable
    np.testing.assert_allclose(plan.path[0], q)
    np.testing.assert_allclose(plan.path[-1], trees.nodes[plan.root])


def test_inclination_picks_the_trees(setup) -> None:
    model, trees, planner = setup
    q = critical_states(model, 10.0, 1, seed=3)[0]
    plan = planner.plan(q, (0.0, math.radians(9.0)))
    assert math.degrees(trees.inclinations[plan.inclination][1]) == pytest.approx(10.0)


def test_ground_inclination_estimate() -> None:
    model = load_model("phantomx")
    pitch = math.radians(8.0)
    q = treelib.c_init(model, 0.0, pitch)  # body level on an 8° slope
    from common.kinematics import tips_in_body

    tips = tips_in_body(model, q)
    roll_g, pitch_g = ground_roll_pitch([0.0, 0.0, 0.4], tips.tolist(), [True] * 6)
    assert roll_g == pytest.approx(0.0, abs=1e-9)
    assert pitch_g == pytest.approx(pitch, abs=1e-9)


def test_restep_reaches_the_root_one_leg_at_a_time() -> None:
    from common.kinematics import ik_body, nominal_joints, tips_in_body
    from services.stabiliser.restep import plan_restep

    model = load_model("phantomx_long")
    root = nominal_joints(model)
    tips = tips_in_body(model, root)
    tips[2, 1] -= 0.12  # middle_left slid 12 cm in under the body
    tips[0, 0] += 0.03
    q_now, ok = ik_body(model, tips)
    assert ok.all()
    step = plan_restep(model, q_now, root, np.zeros(3), np.ones(6, dtype=bool), 0.04,
                       4.0, 50.0)
    np.testing.assert_allclose(step.samples[-1], root, atol=1e-9)
    assert step.order[0] == 2 and set(step.order) == {0, 2} and not step.skipped
    # Only one leg moves at a time, and it is lifted while it moves sideways.
    moving = np.abs(np.diff(step.samples, axis=0)).reshape(-1, 6, 3).max(axis=2) > 1e-12
    assert moving.sum(axis=1).max() == 1
    lifted = tips_in_body(model, step.samples)[:, 2, 2]
    assert lifted.max() > tips[2, 2] + 0.01  # off the ground while it moves


def test_restep_does_not_lift_a_leg_the_body_needs() -> None:
    from common.kinematics import nominal_joints
    from services.stabiliser.restep import plan_restep

    model = load_model("phantomx")
    root = nominal_joints(model)
    q_now = root.copy()
    q_now[3 * 2] += 0.3  # middle_left's coxa turned
    support = np.array([True, False, True, False, True, False])  # a tripod only
    step = plan_restep(model, q_now, root, np.zeros(3), support, 0.03, 4.0, 50.0)
    assert step.skipped == [2] and step.order == []


def _tilted_state(model, rpy, swing=(), slip=None):
    """Joints of a robot whose feet stand on flat ground (z = −h in the level frame) while
    the body is tilted by ``rpy``; ``swing`` legs 3 cm up; ``slip`` = (leg, dx, dy)."""
    from common.kinematics import ik_body
    from common.rotations import rpy_to_matrix

    tips_l = np.asarray(model.nominal_tips, dtype=float).copy()
    for leg in swing:
        tips_l[leg, 2] += 0.03
    if slip is not None:
        tips_l[slip[0], :2] += slip[1:]
    r = np.asarray(rpy_to_matrix((rpy[0], rpy[1], 0.0)))
    q, ok = ik_body(model, tips_l @ r)  # p_B = Rᵀ p_L, row-wise
    assert ok.all()
    return q, tips_l


@pytest.mark.parametrize("robot", ["phantomx", "phantomx_long"])
@pytest.mark.parametrize("case", ["tilted", "tripod_in_the_air", "slipped_foot"])
def test_body_recovery_keeps_the_feet_levels_and_puts_feet_down(robot: str, case: str
                                                                 ) -> None:
    from common.kinematics import tips_in_body
    from common.rotations import rpy_to_matrix
    from services.stabiliser.body import plan_body_recovery
    from services.stabiliser.timing import max_speed

    model = load_model(robot)
    rpy = (math.radians(2.5), math.radians(-4.0), 0.3)
    swing = (1, 2, 5) if case != "tilted" else ()
    slip = (0, 0.04, 0.03) if case == "slipped_foot" else None
    q, tips_l = _tilted_state(model, rpy, swing, slip)
    sup = np.ones(6, dtype=bool)
    sup[list(swing)] = False
    before = stability.classify(model, q, rpy, sup)
    assert before.cls in ("critical", "unstable")
    nominal = tips_in_body(model, treelib.c_init(model))
    rec = plan_body_recovery(model, q, rpy, sup, nominal, 4.0, 50.0)
    assert rec is not None
    np.testing.assert_allclose(rec.samples[0], q, atol=1e-9)
    np.testing.assert_allclose(rec.samples[-1], rec.final)
    assert rec.cls == "stable"
    assert max_speed(np.arange(len(rec.samples)) / 50.0, rec.samples) <= 4.0 * 1.05
    # The support feet never move in the world: the body turns level and shifts by
    # rec.shift, so at the end each support tip is at p_L − shift in the level body.
    final = tips_in_body(model, rec.final)
    kept = sup.copy()
    kept[rec.placed] = False
    np.testing.assert_allclose(final[kept], (tips_l - rec.shift)[kept], atol=1e-6)
    # Every foot ends on the ground plane (z = −h in L) and the body at nominal height.
    np.testing.assert_allclose(final[:, 2] + rec.shift[2], tips_l[sup, 2].mean(), atol=1e-6)
    assert set(rec.placed) >= set(swing)
    for leg in rec.placed:  # placed feet go to c_init's x, y
        np.testing.assert_allclose(final[leg, :2], nominal[leg, :2], atol=1e-6)
    # Along the way the support feet stay put too: R_s·p_B + s·shift is constant.
    res = stability.classify(model, rec.final, np.zeros(3), np.ones(6, dtype=bool))
    assert res.cls == "stable" and res.margin > 0.02
    world = tips_in_body(model, rec.samples[0])[kept] @ np.asarray(
        rpy_to_matrix((rpy[0], rpy[1], 0.0))).T
    np.testing.assert_allclose(world, tips_l[kept], atol=1e-6)


def test_body_recovery_refuses_what_it_cannot_hold() -> None:
    from services.stabiliser.body import plan_body_recovery

    model = load_model("phantomx")
    q, _ = _tilted_state(model, (0.0, math.radians(-4.0), 0.0))
    why: list[str] = []
    sup = np.array([True, True, False, False, False, False])
    assert plan_body_recovery(model, q, (0.0, -0.07, 0.0), sup, np.zeros((6, 3)), 4.0, 50.0,
                              why) is None
    assert why == ["fewer than three support legs"]


@pytest.mark.parametrize("pitch_deg", PITCHES)
def test_target_is_where_the_planned_path_ends(setup, pitch_deg: float) -> None:
    """The stabiliser re-steps to planner.target's root before p_s is planned: it must be
    the root p_s ends at."""
    _model, _trees, planner = setup
    incl = (0.0, math.radians(pitch_deg))
    for q in critical_states(_model, pitch_deg, 5, seed=7):
        k, s_near, root = planner.target(q, incl, [True] * 6)
        plan = planner.plan(q, incl, [True] * 6)
        assert (k, s_near) == (plan.inclination, plan.s_near)
        np.testing.assert_array_equal(root, plan.path[-1])


@pytest.mark.parametrize("robot", ["phantomx", "phantomx_long"])
def test_body_recovery_puts_a_foot_that_slid_out_of_its_box_back_first(robot: str) -> None:
    from common.kinematics import ik_body, tips_in_body
    from services.stabiliser.body import plan_body_recovery

    model = load_model(robot)
    tips = np.asarray(model.nominal_tips, dtype=float).copy()
    tips[3, 0] += 1.05 * model.constraints.tip_box[0]  # middle_right slid out of its box
    q, ok = ik_body(model, tips)
    assert ok.all()
    sup = np.ones(6, dtype=bool)
    assert stability.classify(model, q, np.zeros(3), sup).cls == "unstable"
    nominal = tips_in_body(model, treelib.c_init(model))
    rec = plan_body_recovery(model, q, np.zeros(3), sup, nominal, 4.0, 50.0)
    assert rec is not None and rec.placed[0] == 3
    assert rec.cls == "stable"
    np.testing.assert_allclose(tips_in_body(model, rec.final)[3, :2], nominal[3, :2],
                               atol=1e-6)
    # It was lifted while the other five held the body: only leg 3 moves in that phase.
    moving = np.abs(np.diff(rec.samples, axis=0)).reshape(-1, 6, 3).max(axis=2) > 1e-12
    assert moving[:, 3].any() and not moving[moving[:, 3]][:, [0, 1, 2, 4, 5]].any()


@pytest.mark.parametrize("robot", ["phantomx", "phantomx_long"])
def test_unload_puts_the_air_legs_down_lifts_the_slipping_foot_and_re_places_it(
        robot: str) -> None:
    from common.kinematics import tips_in_body
    from common.rotations import rpy_to_matrix
    from services.stabiliser.body import plan_unload

    model = load_model(robot)
    rpy = (math.radians(1.5), math.radians(-2.5), 0.0)
    q, tips_l = _tilted_state(model, rpy, swing=(1, 2, 5), slip=(0, 0.03, 0.02))
    sup = np.array([True, False, False, True, True, False])
    nominal = tips_in_body(model, treelib.c_init(model))
    rec = plan_unload(model, q, rpy, sup, nominal, 4.0, 50.0, [0])
    assert rec is not None and rec.placed == [1, 2, 5, 0]
    np.testing.assert_allclose(rec.samples[0], q, atol=1e-12)
    assert max_speed(np.arange(len(rec.samples)) / 50.0, rec.samples) <= 4.0 * 1.05
    r = np.asarray(rpy_to_matrix(rpy))
    world = tips_in_body(model, rec.samples) @ r.T  # in the level frame of the start
    # The slipping foot stays where it is until the air legs are down (on the ground of
    # the stance feet); then it is lifted, up to a millimetre or two off the vertical (the
    # lift is interpolated in joint space), before the body moves.
    start = int(np.argmax(np.linalg.norm(world[:, 0] - world[0, 0], axis=1) > 1e-6))
    assert start > 0
    np.testing.assert_allclose(world[start - 1, [1, 2, 5], 2], tips_l[sup, 2].mean(),
                               atol=1e-6)
    top = start + int(np.argmax(world[start:, 0, 2] >= world[0, 0, 2] + 0.02))
    assert top > start
    np.testing.assert_allclose(world[start:top + 1, 0, :2],
                               np.repeat(world[:1, 0, :2], top + 1 - start, axis=0), atol=2e-3)
    # Meanwhile the other stance feet stay put.
    for leg in (3, 4):
        assert np.linalg.norm(world[:top + 1, leg] - world[0, leg], axis=1).max() < 1e-6
    final = tips_in_body(model, rec.final)
    np.testing.assert_allclose(final[0, :2], nominal[0, :2], atol=1e-6)
    assert rec.cls == "stable"


@pytest.mark.parametrize("robot", ["phantomx", "phantomx_long"])
def test_a_lost_leg_keeps_its_joints_while_the_others_recover(robot: str) -> None:
    from common.kinematics import tips_in_body
    from services.stabiliser.body import plan_unload

    model = load_model(robot)
    rpy = (math.radians(-2.0), math.radians(3.0), 0.0)
    q, _ = _tilted_state(model, rpy)
    # The middle-right femur gave way under the body's weight (back-driven up, the knee
    # folding): its tip is no longer where the others stand.
    q[10] += 0.3
    q[11] -= 0.3
    nominal = tips_in_body(model, treelib.c_init(model))
    why: list[str] = []
    rec = plan_unload(model, q, rpy, np.ones(6, dtype=bool), nominal, 4.0, 50.0, [], [3], why)
    assert rec is not None, why
    np.testing.assert_array_equal(rec.samples[:, 9:12], np.repeat(q[None, 9:12],
                                                                   len(rec.samples), axis=0))
    five = np.ones(6, dtype=bool)
    five[3] = False
    c = stability.classify(model, rec.final, np.zeros(3), five)
    assert c.cls != "unstable" or all(v.startswith("tip_box.middle_right.")
                                      for v in c.violations)
    assert 3 not in rec.placed
    # Re-armed, it is lifted from where it fell and put down at c_init.
    why = []
    back = plan_unload(model, rec.final, np.zeros(3), np.ones(6, dtype=bool), nominal, 4.0,
                       50.0, [3], [], why)
    assert back is not None, why
    assert back.placed == [3] and back.cls == "stable"
    np.testing.assert_allclose(tips_in_body(model, back.final)[3, :2], nominal[3, :2],
                               atol=1e-6)


def test_on_a_steep_slope_the_body_recovers_to_the_deliberate_tilt_not_level() -> None:
    # 20° up: the gait walks with the body nose-up by the least tilt (7.2°) and the monitor
    # takes the orientation limits about it. Rolled by 3.5° with the feet at the ends of
    # their strides, a level body cannot be reached over those feet; the tilted one can.
    from common.kinematics import tips_in_body
    from common.rotations import rpy_to_matrix
    from services.stabiliser.body import plan_body_recovery
    from tests.slope_states import mid_stride_on_a_slope

    model = load_model("phantomx")
    st = mid_stride_on_a_slope(model, 20.0)
    slope, tilt, rpy, tips_l, q = st.slope, st.tilt, st.rpy, st.tips_l, st.joints
    assert tilt[1] == pytest.approx(math.radians(-7.2))
    sup = np.ones(6, dtype=bool)
    assert stability.classify(model, q, rpy, sup, tilt=tilt).cls == "critical"
    nominal = tips_in_body(model, treelib.c_init(model, -tilt[0], -slope - tilt[1]))
    why: list[str] = []
    assert plan_body_recovery(model, q, rpy, sup, nominal, 4.0, 50.0, why) is None
    assert any("cannot hold" in w or "cannot reach" in w for w in why)
    rec = plan_body_recovery(model, q, rpy, sup, nominal, 4.0, 50.0, tilt=tilt)
    assert rec is not None and rec.cls == "stable"
    # The support feet stay where they stand in the world: at the end they are at
    # R_tᵀ (p_L − shift), the body at the tilt; placed feet end on the slope.
    r_t = np.asarray(rpy_to_matrix((tilt[0], tilt[1], 0.0)))
    final = tips_in_body(model, rec.final)
    kept = np.ones(6, dtype=bool)
    kept[rec.placed] = False
    np.testing.assert_allclose(final[kept], ((tips_l - rec.shift) @ r_t)[kept], atol=1e-6)
    world = final @ r_t.T + rec.shift
    np.testing.assert_allclose(world[:, 2], -0.095 + math.tan(slope) * world[:, 0], atol=2e-3)
    assert stability.classify(model, rec.final, (tilt[0], tilt[1], 0.0), sup,
                              tilt=tilt).cls == "stable"
