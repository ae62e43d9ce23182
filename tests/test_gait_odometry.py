"""Leg odometry recovers the body's planar motion from stance tips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.model import load_model
from services.gait.odometry import (
    GOAL_MATCH,
    LegOdometry,
    compose,
    landed,
    planar_body_motion,
    unlifted,
)

TIPS = np.asarray(load_model("phantomx").nominal_tips)


def moved(tips: np.ndarray, dx: float, dy: float, dth: float) -> np.ndarray:
    """Where still feet appear in B after the body moved by (dx, dy, dth)."""
    c, s = math.cos(-dth), math.sin(-dth)
    out = tips.copy()
    x, y = tips[:, 0] - dx, tips[:, 1] - dy
    out[:, 0], out[:, 1] = c * x - s * y, s * x + c * y
    return out


@given(st.floats(-0.02, 0.02), st.floats(-0.02, 0.02), st.floats(-0.1, 0.1))
def test_recovers_motion(dx: float, dy: float, dth: float) -> None:
    stance = np.array([True, False, False, True, True, False])
    est = planar_body_motion(TIPS, moved(TIPS, dx, dy, dth), stance)
    assert est is not None
    np.testing.assert_allclose(est, (dx, dy, dth), atol=1e-9)


def test_slipping_leg_is_dropped() -> None:
    new = moved(TIPS, 0.01, 0.0, 0.0)
    new[2, 0] += 0.02  # a slipping foot
    est = planar_body_motion(TIPS, new, np.ones(6, dtype=bool))
    np.testing.assert_allclose(est, (0.01, 0.0, 0.0), atol=1e-9)


def test_too_few_legs() -> None:
    assert planar_body_motion(TIPS, TIPS, np.array([True] + [False] * 5)) is None


def test_compose() -> None:
    np.testing.assert_allclose(compose(np.array([1.0, 0.0, math.pi / 2]), (1.0, 0.0, 0.0)),
                               [1.0, 1.0, math.pi / 2], atol=1e-12)


TRIPOD_A = np.array([True, False, False, True, True, False])


def test_a_leg_counts_once_landed_and_until_lifted() -> None:
    told, swing = TRIPOD_A, ~TRIPOD_A
    none = np.zeros(6, dtype=bool)
    still, down, up = np.zeros(6), np.full(6, -0.004), np.full(6, 0.004)
    # told to stand while its tip still comes down: not yet landed
    assert not landed(none, told, told, down).any()
    now = landed(none, told, told, still)
    np.testing.assert_array_equal(now, told)
    assert (landed(now, told, told, down) == told).all()  # stays landed while told
    assert not landed(now, swing, told, still)[told].any()  # told to swing: out
    # told to swing: stands until its tip rises, then no more
    lag = unlifted(none, swing, told, still)
    np.testing.assert_array_equal(lag, told)  # tripod A, now told to swing
    assert not unlifted(lag, swing, swing, up).any()
    assert not unlifted(unlifted(lag, swing, swing, up), swing, swing, still).any()


def test_the_stance_told_is_the_sent_command_the_goal_echoes() -> None:
    odo = LegOdometry()
    q1, q2 = np.zeros(18), np.full(18, 0.1)
    odo.on_sent(q1, TRIPOD_A)
    odo.on_sent(q2, ~TRIPOD_A)
    np.testing.assert_array_equal(odo.stance_told(q1 + 0.4 * GOAL_MATCH), TRIPOD_A)
    np.testing.assert_array_equal(odo.stance_told(q2), ~TRIPOD_A)
    assert odo.stance_told(q2 + 2 * GOAL_MATCH) is None  # a hold: nothing the gait sent
    assert odo.stance_told(None) is None


def walk(odo: LegOdometry, achieved: float, ticks: int, speed: float = 0.1,
         period: float = 0.02) -> np.ndarray:
    """Walk straight on, one servo state per tick: tripod A stands with the body moving
    ``achieved`` of the commanded; returns the corrected odometry."""
    pose = np.zeros(3)
    tips = TIPS.copy()
    velocity = np.array([speed, 0.0, 0.0])
    for i in range(ticks):
        q = np.full(18, 0.001 * i)
        odo.on_sent(q, TRIPOD_A)
        odo.on_measured_tips(tips, i * period, i * period, velocity, True, goal=q)
        after = compose(pose, (speed * period, 0.0, 0.0))
        pose = odo.corrected(pose, after, i * period, True)
        tips = moved(tips, achieved * speed * period, 0.0, 0.0)
        tips[~TRIPOD_A] = TIPS[~TRIPOD_A]  # the swing legs move anyhow: ignored
    return pose


def test_the_corrected_travel_is_the_measured_travel() -> None:
    odo = LegOdometry()
    pose = walk(odo, 0.9, 200)
    commanded = 200 * 0.1 * 0.02
    assert odo.achieved_ratio() == pytest.approx(0.9, rel=1e-6)
    # the whole segment is scaled, the ticks before the ratio was known as well
    assert pose[0] == pytest.approx(0.9 * commanded, rel=1e-6)


def test_a_pose_set_from_outside_starts_a_new_segment() -> None:
    odo = LegOdometry()
    walk(odo, 0.9, 100)
    reset = np.array([5.0, 5.0, 0.0])
    after = odo.corrected(reset, reset + [0.002, 0.0, 0.0], 2.0, True)
    np.testing.assert_allclose(after[:2], [5.0 + 0.9 * 0.002, 5.0])


def test_without_a_goal_that_matches_nothing_is_sampled() -> None:
    odo = LegOdometry()
    tips = TIPS.copy()
    for i in range(50):
        odo.on_measured_tips(tips, i * 0.02, i * 0.02, np.array([0.1, 0, 0]), True,
                             goal=np.full(18, 0.5))
        tips = moved(tips, 0.001, 0.0, 0.0)
    assert odo.pairs == 0 and odo.achieved_ratio() == 1.0
