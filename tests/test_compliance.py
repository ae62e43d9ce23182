"""The load carried through the AX compliance at a hand-over (common/compliance.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from common import compliance
from common.protocol.ax18a import RAD_PER_TICK

DT = 0.02
BOUND = compliance.full_error(1)
SAG = np.tile([0.0, 0.08, -0.06], 6)  # how far the load holds each joint off its goal


def test_the_bound_is_the_compliance_ramp_at_the_ax_default_slope() -> None:
    assert BOUND == (1 + 32) * RAD_PER_TICK
    assert compliance.full_error(0, slope=64) == 64 * RAD_PER_TICK  # a softer servo


def test_carried_is_goal_minus_position_on_the_loaded_legs_clipped() -> None:
    position = np.zeros(18)
    goal = SAG.copy()
    goal[1] = 1.0  # a blocked femur: no more than the compliance ramp's worth
    goal[3] = 0.05  # a coxa braced sideways: not carried (not the body's weight)
    loaded = np.array([True, True, False, True, True, True])
    off = compliance.carried(goal, position, loaded, BOUND)
    assert off[0, 1] == BOUND
    np.testing.assert_allclose(off[2], 0.0)
    np.testing.assert_allclose(off[1], SAG[3:6])
    np.testing.assert_allclose(off[:, 0], 0.0)


def test_a_hand_over_starts_at_the_goals_held_and_a_lift_off_lets_go_without_a_jump() -> None:
    position = np.linspace(-0.5, 0.5, 18)
    goal = position + SAG
    loaded = np.array([True] * 5 + [False])
    c = compliance.CarriedLoad(BOUND)
    c.start_from(goal, position, loaded)
    cmd = c.command(position, loaded, DT)  # the new writer wants the legs where they are
    np.testing.assert_allclose(cmd.reshape(6, 3)[:5], goal.reshape(6, 3)[:5])
    np.testing.assert_allclose(cmd.reshape(6, 3)[5], position.reshape(6, 3)[5])
    lifted = loaded.copy()
    lifted[0] = False  # front_left lifts off
    steps = []
    for _ in range(int(compliance.RAMP_S / DT) + 2):
        prev, cmd = cmd, c.command(position, lifted, DT)
        steps.append(np.max(np.abs(cmd - prev)))
    np.testing.assert_allclose(cmd.reshape(6, 3)[0], position.reshape(6, 3)[0])
    np.testing.assert_allclose(cmd.reshape(6, 3)[1:5], goal.reshape(6, 3)[1:5])
    assert max(steps) <= np.max(np.abs(SAG)) * DT / compliance.RAMP_S + 1e-12
    # its next stance carries nothing from the hand-over: the gait loads it itself
    np.testing.assert_allclose(c.command(position, loaded, DT).reshape(6, 3)[0],
                               position.reshape(6, 3)[0])
    c.start_from(None, position, loaded)  # nothing known: nothing carried
    np.testing.assert_allclose(c.command(position, loaded, DT), position)


@given(st.lists(st.floats(-3.0, 3.0), min_size=18, max_size=18),
       st.lists(st.floats(-3.0, 3.0), min_size=18, max_size=18),
       st.lists(st.floats(-3.0, 3.0), min_size=18, max_size=18),
       st.lists(st.booleans(), min_size=6, max_size=6), st.integers(1, 30))
def test_a_command_is_never_further_than_the_bound_from_the_joints_wanted(
        goal: list[float], position: list[float], desired: list[float], loaded: list[bool],
        ticks: int) -> None:
    c = compliance.CarriedLoad(BOUND)
    c.start_from(np.asarray(goal), np.asarray(position), np.asarray(loaded))
    for k in range(ticks):
        now_loaded = np.asarray(loaded) & (k % 7 != 3)
        cmd = c.command(np.asarray(desired), now_loaded, DT)
        assert np.max(np.abs(cmd - np.asarray(desired))) <= BOUND + 1e-12


def test_a_carried_offset_never_pushes_a_command_out_of_its_safe_range() -> None:
    """A femur near its limit keeps what of the offset fits: the gait must not stop
    itself (nor the stabiliser fail) for a command the offset alone made unsafe."""
    ranges = np.tile([[-1.0, 1.0]], (18, 1))
    c = compliance.CarriedLoad(BOUND, ranges=ranges)
    position = np.full(18, 0.98)  # every joint 0.02 rad below its upper limit
    position[2] = 1.5  # one already outside: left for the envelope to refuse
    c.start_from(position + 0.1, position, np.ones(6, dtype=bool))
    cmd = c.command(position, np.ones(6, dtype=bool), DT).reshape(6, 3)
    np.testing.assert_allclose(cmd[1:, 1:], 1.0)  # clipped at the limit
    assert cmd[0, 1] == 1.0
    assert cmd[0, 2] == 1.6  # desired outside: the offset as is, for the envelope
    np.testing.assert_allclose(cmd[:, 0], 0.98)  # coxae carry nothing
    q = compliance.apply(np.zeros(18), np.full(18, 0.5), ranges[:, 0], ranges[:, 1])
    np.testing.assert_allclose(q, 0.5)  # inside: untouched


def test_the_load_governor_keeps_a_servo_off_its_torque_limit_by_yielding() -> None:
    """A joint against an outside torque beyond its Torque Limit (a foot sliding away, a
    body too heavy): asked for its goal without the governor it sits at the limit for
    good, so the AX would latch its overload; with it, the joint yields and never stays
    at the limit for more than a few commands in a row."""
    limit, k, ext = 0.96, 12.0, 1.3  # load = k·error up to the limit; outside torque

    def run(governed: bool) -> tuple[int, float]:  # (longest run at the limit, position)
        gov = compliance.LoadGovernor(1)
        goal, pos = np.array([0.1]), np.array([0.0])
        longest = run_ = 0
        for _ in range(100):  # 2 s at 50 Hz
            load = np.clip(k * (goal - pos), -limit, limit)
            run_ = run_ + 1 if abs(load[0]) >= limit - 1e-9 else 0
            longest = max(longest, run_)
            pos = pos - 0.004 * np.sign(ext - abs(load[0]))  # back-driven: it gives less
            goal = gov.apply(np.array([0.1]), goal, pos, load) if governed else goal
        return longest, float(pos[0])

    stuck, _ = run(False)
    assert stuck == 100  # at its limit throughout: an overload
    longest, _ = run(True)
    assert longest <= 3  # it yields: its load falls below the limit within a few commands


def test_the_load_governor_passes_what_is_not_at_its_limit_and_opens_again() -> None:
    gov = compliance.LoadGovernor(3)
    present = np.zeros(3)
    held = np.array([0.1, 0.1, -0.1])
    load = np.array([0.96, 0.5, -0.96])
    out = gov.apply(np.array([0.3, 0.3, 0.2]), held, present, load)
    assert out[0] == 0.1 * compliance.GOVERN_SHRINK  # at its limit: held back
    assert out[1] == 0.3  # below the cap: as asked
    assert out[2] == 0.2  # at its limit, but asked the other way: as asked
    # below the cap from now on: the ceiling grows back, then is gone
    for _ in range(40):
        out = gov.apply(np.array([0.3, 0.3, 0.2]), out, present, np.zeros(3))
    assert out[0] == 0.3 and np.all(np.isinf(gov.ceiling))
