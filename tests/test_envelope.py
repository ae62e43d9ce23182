"""The safety envelope (common/envelope.py): ranges, neighbouring legs, slew, speed.

The scalar FK is checked against common.kinematics (numpy), the segment distance
against dense sampling, and the robot models' own stances against the envelope.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import envelope
from common.kinematics import leg_joint_frames, nominal_joints, tips_in_body
from common.model import ROBOTS_DIR, ModelError, load_model, model_from_dict

ROBOTS = ("phantomx", "phantomx_long")
MODELS = {r: load_model(r) for r in ROBOTS}
ENVS = {r: envelope.of_model(m) for r, m in MODELS.items()}
ENV = ENVS["phantomx"]
Q0 = [float(v) for v in nominal_joints(MODELS["phantomx"])]

joints = st.lists(st.floats(-2.6, 2.6), min_size=18, max_size=18)
points = st.tuples(*[st.floats(-1.0, 1.0)] * 3)


@pytest.mark.parametrize("robot", ROBOTS)
@given(q=joints)
def test_scalar_fk_matches_the_kinematics(robot: str, q: list[float]) -> None:
    model, env = MODELS[robot], ENVS[robot]
    tips = tips_in_body(model, np.asarray(q))
    for leg in range(6):
        a, b, c, d = envelope.leg_points(env, leg, q)
        frames = leg_joint_frames(model, leg, np.asarray(q[3 * leg: 3 * leg + 3]))
        for p, frame in zip((a, b, c, d), frames, strict=True):
            assert np.allclose(p, frame[:3, 3], atol=1e-9)
        assert np.allclose(d, tips[leg], atol=1e-9)


@given(p1=points, q1=points, p2=points, q2=points)
def test_segment_distance_is_the_closest_sampled_distance(p1, q1, p2, q2) -> None:
    d = envelope.segment_distance(p1, q1, p2, q2)
    s = np.linspace(0.0, 1.0, 101)[:, None]
    a = np.asarray(p1) + s * (np.asarray(q1) - np.asarray(p1))
    b = np.asarray(p2) + s * (np.asarray(q2) - np.asarray(p2))
    sampled = float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)))
    step = max(math.dist(p1, q1), math.dist(p2, q2)) / 100
    # 1e-7: the closed form's rounding on nearly parallel segments (b² ≈ a·e cancels,
    # leaving ≈ √ε of the lengths: 3.3e-9 over 20 000 random such pairs, 7.4e-9 in a
    # case Hypothesis found); nothing at the collision guard's millimetre scale.
    assert d <= sampled + 1e-7
    assert d >= sampled - step - 1e-7


def test_segment_distance_cases() -> None:
    o = (0.0, 0.0, 0.0)
    assert envelope.segment_distance(o, (1.0, 0, 0), (0.5, -1.0, 1.0), (0.5, 1.0, 1.0)) == 1.0
    assert envelope.segment_distance(o, o, (3.0, 4.0, 0.0), (3.0, 4.0, 0.0)) == 5.0
    parallel = envelope.segment_distance(o, (1.0, 0, 0), (2.0, 0.5, 0.0), (3.0, 0.5, 0.0))
    assert math.isclose(parallel, math.hypot(1.0, 0.5))


@pytest.mark.parametrize("robot", ROBOTS)
def test_the_nominal_stance_is_inside_the_envelope(robot: str) -> None:
    q = [float(v) for v in nominal_joints(MODELS[robot])]
    assert envelope.check_pose(ENVS[robot], q) is None
    d, _ = envelope.closest_neighbours(ENVS[robot], q)
    assert d > 2 * ENVS[robot].clearance


def test_ranges_are_inside_the_servo_limits_and_refuse_crossed_coxas() -> None:
    model = MODELS["phantomx"]
    for (lo, hi), (slo, shi) in zip(ENV.ranges, model.joint_limits, strict=True):
        assert slo <= lo < hi <= shi
    q = list(Q0)
    q[0] = 2.4  # within the servo's ±150°, the leg across its neighbour
    v = envelope.check_pose(ENV, q)
    assert v is not None and v.reason == "range" and "position[0]" in v.text


def test_neighbours_turned_towards_each_other_collide() -> None:
    q = list(Q0)
    q[0], q[6] = math.radians(55), math.radians(-50)  # FL towards ML, ML towards FL
    assert envelope.check_ranges(ENV, q) is None  # each joint alone is in range
    v = envelope.check_collision(ENV, q)
    assert v is not None and v.reason == "collision"
    assert "front_left" in v.text and "middle_left" in v.text
    # The same turn on one leg only is fine.
    q[6] = Q0[6]
    assert envelope.check_collision(ENV, q) is None


def test_crossing_seen_from_above_is_a_collision_even_with_height_between() -> None:
    a = ((0.0, 0.0, 0.0), (0.05, 0.0, 0.0), (0.1, 0.0, 0.1), (0.3, 0.0, 0.1))
    b = ((0.2, -0.2, 0.0), (0.2, -0.15, 0.0), (0.2, -0.1, -0.2), (0.2, 0.2, -0.2))
    assert envelope.segments_cross_in_plan(a[2], a[3], b[2], b[3])
    assert not envelope.segments_cross_in_plan(a[0], a[1], b[2], b[3])


def test_random_poses_agree_with_a_brute_force_guard() -> None:
    """check_collision (with its bounding-sphere shortcut) against every link pair."""
    rng = random.Random(1)
    hits = 0
    for _ in range(3000):
        q = [v + rng.uniform(-0.9, 0.9) for v in Q0]
        legs = [envelope.leg_points(ENV, leg, q) for leg in range(6)]
        close = False
        for la, lb in envelope.NEIGHBOURS:
            for i in range(3):
                for j in range(3):
                    d = envelope.segment_distance(legs[la][i], legs[la][i + 1],
                                                  legs[lb][j], legs[lb][j + 1])
                    close |= d < ENV.clearance
                    if i and j:
                        close |= envelope.segments_cross_in_plan(
                            legs[la][i], legs[la][i + 1], legs[lb][j], legs[lb][j + 1])
        hits += close
        assert (envelope.check_collision(ENV, q) is not None) == close
    assert 50 < hits < 2950  # both kinds of pose were tried


def test_slew_budget_and_tracker() -> None:
    v, cap, tol = ENV.v_max, ENV.dt_cap, ENV.slew_tolerance
    assert envelope.slew_budget(ENV, 0.02) == pytest.approx(v * 0.02 + tol)
    assert envelope.slew_budget(ENV, 10.0) == pytest.approx(v * cap + tol)  # capped
    assert envelope.slew_budget(ENV, None) == pytest.approx(v * cap + tol)  # a new stream
    assert envelope.slew_budget(ENV, -1.0) == pytest.approx(tol)  # time ran backwards
    tracker = envelope.SlewTracker(ENV)
    tracker.restart(Q0)
    far = [q + v * cap + 2 * tol for q in Q0]
    bad = tracker.check(far, 1.0)
    assert bad is not None and bad.reason == "slew" and "present position" in bad.text
    step = [q + 0.9 * v * 0.02 for q in Q0]
    assert tracker.check(step, 1.0) is None  # from the present position, over dt_cap
    assert tracker.check([q + 0.9 * v * 0.02 for q in step], 1.02) is None
    jump = tracker.check([q + 0.3 for q in step], 1.04)
    assert jump is not None and "last goal" in jump.text
    # A refused goal does not move the reference: the stream goes on from the last one.
    assert tracker.check([q + 2 * 0.9 * v * 0.02 for q in step], 1.04) is None


def test_speed_limit() -> None:
    assert envelope.check_speed(ENV, None) is None
    assert envelope.check_speed(ENV, [ENV.v_max] * 18) is None
    v = envelope.check_speed(ENV, [0.0] * 17 + [ENV.v_max + 0.1])
    assert v is not None and v.reason == "speed" and "speed[17]" in v.text


# --- the [safety] section of the robot model -------------------------------------------


def _raw() -> dict:
    import tomllib

    return tomllib.loads((ROBOTS_DIR / "phantomx.toml").read_text())


def test_safety_section_is_loaded_in_si() -> None:
    s = MODELS["phantomx"].safety
    assert s.joint_ranges[0] == pytest.approx((-math.radians(60), math.radians(60)))
    assert s.joint_ranges[2] == pytest.approx((-math.radians(150), 0.0))
    assert s.joint_ranges[3:6] == s.joint_ranges[0:3]  # every leg alike
    assert s.joint_speed_max < MODELS["phantomx"].servos.no_load_speed
    assert s.leg_clearance == pytest.approx(0.04)


@pytest.mark.parametrize(("key", "value", "text"), [
    ("coxa_range_deg", [-170.0, 60.0], "within the joint limits"),
    ("femur_range_deg", [10.0, 10.0], "lo < hi"),
    ("joint_speed_max_rad_s", 11.0, "no-load speed"),
    ("joint_speed_max_rad_s", 0.0, "positive"),
    ("leg_clearance_mm", -1.0, "positive"),
])
def test_bad_safety_values_are_refused(key: str, value, text: str) -> None:
    raw = _raw()
    raw["safety"][key] = value
    with pytest.raises(ModelError, match=text):
        model_from_dict(raw)


def test_a_model_without_safety_gets_the_servo_limits_and_the_default_speed() -> None:
    raw = _raw()
    del raw["safety"]
    m = model_from_dict(raw)
    assert m.safety.joint_ranges == m.joint_limits
    assert m.safety.joint_speed_max == 3.0


def test_small_steps_cannot_add_up_to_more_than_v_max() -> None:
    """Each step within its own tolerance, together far faster than v_max: refused once the
    stream as a whole would exceed v_max · elapsed + one tolerance."""
    tracker = envelope.SlewTracker(ENV)
    tracker.restart(Q0)
    q, t = list(Q0), 10.0
    step = 0.8 * envelope.slew_budget(ENV, 0.001)  # allowed on its own, every time
    refused_at = None
    for k in range(40):
        q2 = [v + step for v in q]
        t2 = t + 0.001
        if tracker.check(q2, t2) is not None:
            refused_at = k
            break
        q, t = q2, t2
    assert refused_at is not None and refused_at >= 1
    moved = q[0] - Q0[0]
    first_t = 10.001
    assert moved <= ENV.v_max * (t - first_t) + ENV.slew_tolerance + step + 1e-12


@given(st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=60),
       st.lists(st.floats(0.0, 0.05), min_size=60, max_size=60))
def test_an_accepted_stream_never_exceeds_v_max_between_any_two_goals(
    moves: list[float], dts: list[float]
) -> None:
    tracker = envelope.SlewTracker(ENV)
    tracker.restart(None)
    accepted: list[tuple[float, float]] = []
    q, t = 0.0, 0.0
    for m, dt in zip(moves, dts, strict=False):
        t += dt
        cand = q + m * (ENV.v_max * dt + 2 * ENV.slew_tolerance)
        if tracker.check([cand] + Q0[1:], t) is None:
            q = cand
            accepted.append((t, q))
    for i, (ti, qi) in enumerate(accepted):
        for tj, qj in accepted[i + 1:]:
            assert abs(qj - qi) <= ENV.v_max * (tj - ti) + ENV.slew_tolerance + 1e-9
