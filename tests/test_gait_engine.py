"""The GaitEngine alone (no Zenoh): one writer, pauses, goals, velocity goals, body pose."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import envelope
from common import messages as msg
from common.compliance import RAMP_S
from common.kinematics import nominal_joints
from common.model import RobotModel, load_model
from common.trajectory import limit_step
from services.gait.engine import (
    OWNER_RENEW_S,
    SENSING_GRACE_S,
    STAND_UP_SPEED,
    STATE_STALE_S,
    STEP_FRACTION,
    VELOCITY_TIMEOUT_S,
    GaitEngine,
    servo_alarms,
)
from services.gait.generator import GaitGenerator

RATE = 50.0
DT = 1.0 / RATE
MODEL = load_model("phantomx")
GRANTED = {"owner": "gait", "granted": True, "reason": "granted to 'gait'"}
RELEASED = {"owner": "", "granted": True, "reason": "released by 'gait'"}


HAND_BACK = {"op": "set_nominal", "owner": "stabiliser"}  # as the stabiliser's shell sends it


def make(model: RobotModel = MODEL) -> GaitEngine:
    e = GaitEngine(model, GaitGenerator(model), RATE)
    e.plan_stand_up(None)
    for name in ("driver", "monitor", "kinematics", "telemetry"):
        e.on_alive(name, True, 0.0)
    return e


def serve(e: GaitEngine, now: float, reply: dict | None = None) -> str | None:
    """Answer the engine's servo/owner request as a driver would (GRANTED / RELEASED)."""
    op = e.owner_request(now)
    if op is not None:
        answer = reply if reply is not None else (GRANTED if op == "acquire" else RELEASED)
        e.on_owner_reply(op, answer, "", now)
    return op


def state(cls: str = "stable", violations: tuple[str, ...] = ()) -> dict:
    return {"class": cls, "violations": list(violations), "rpy": [0.0, 0.0, 0.0],
            "tips": [list(p) for p in MODEL.nominal_tips], "support": [True] * 6}


def run(e: GaitEngine, t0: float, seconds: float, states: bool = True) -> tuple[float, list]:
    """Tick (serving owner requests, feeding stable states) for ``seconds``."""
    out, t = [], t0
    for _ in range(round(seconds * RATE)):
        serve(e, t)
        if states:
            e.on_state(state(), t)
        out.append(e.tick(t))
        t += DT
    return t, out


def walking(e: GaitEngine, t: float = 0.0) -> float:
    e.on_state(state(), t)
    t, _ = run(e, t, 0.1)  # stand up, servos owned
    assert e.on_goal({"x": 2.0, "y": 0.0}, t) == "walking"
    t, _ = run(e, t, 0.5)
    assert e.generator.mode == "walking"
    return t


# --- one writer ---------------------------------------------------------------------------


def test_nothing_moves_until_the_driver_grants_the_servos() -> None:
    e = make()
    assert e.tick(0.0) is None  # not acquired yet
    assert e.status(0.0)["reason"].startswith("waiting for the servos")
    assert e.owner_request(0.0) == "acquire"
    e.on_owner_reply("acquire", None, "no answer from the driver", 0.0)
    assert e.servos == "not_owned" and e.tick(0.01) is None
    e.on_goal({"x": 1.0, "y": 0.0}, 0.02)
    phase = e.generator.phase
    for k in range(20):  # refused: the generator does not advance meanwhile
        serve(e, 0.2 + k * DT, {"owner": "", "granted": False, "reason": "holding until"})
        assert e.tick(0.2 + k * DT) is None
    assert e.generator.phase == phase and e.status(1.0)["servos"] == "not_owned"
    assert serve(e, 1.0) == "acquire" and e.servos == "owned"
    q = e.tick(1.0)
    np.testing.assert_allclose(q, nominal_joints(MODEL))  # the stand-up first
    assert e.status(1.0)["servos"] == "owned" and e.status(1.0)["reason"] == ""


def test_ownership_is_renewed_and_released_at_once_on_pause() -> None:
    e = make()
    assert serve(e, 0.0) == "acquire"
    assert e.owner_request(0.5) is None  # renewed once a second
    assert e.owner_request(OWNER_RENEW_S + 0.01) == "acquire"
    e.on_control({"op": "pause", "owner": "stabiliser"}, 0.6)
    status = e.status(0.6)
    assert status["mode"] == "paused" and status["servos"] == "owned"
    assert status["reason"] == "paused by stabiliser; releasing the servos"
    assert e.tick(0.6) is None  # paused: nothing commanded
    assert e.owner_request(0.6) == "release"  # at once, not at the renewal's time
    e.on_owner_reply("release", RELEASED, "", 0.6)
    status = e.status(0.6)
    assert status["servos"] == "not_owned" and status["owner"] == "stabiliser"
    assert status["reason"] == "paused by stabiliser; servos released"
    assert e.owner_request(0.7) is None
    e.on_control({"op": "resume"}, 0.8)
    assert e.owner_request(0.8) == "acquire"  # at once again
    e.on_owner_reply("acquire", GRANTED, "", 0.8)
    assert e.tick(0.8) is not None


def test_a_release_without_answer_is_reported_and_retried() -> None:
    e = make()
    serve(e, 0.0)
    e.on_control({"op": "pause", "owner": "stabiliser"}, 0.1)
    assert e.owner_request(0.1) == "release"
    e.on_owner_reply("release", None, "no answer from the driver (servo/owner)", 0.1)
    status = e.status(0.1)
    assert status["servos"] == "unconfirmed"
    assert "release not acknowledged: no answer from the driver" in status["reason"]
    assert e.owner_request(0.2) is None and e.owner_request(0.7) == "release"


def test_servos_taken_by_another_stop_the_gait() -> None:
    e = make()
    t = walking(e)
    e.on_owner_reply("acquire", {"owner": "intruder", "granted": False,
                                 "reason": "owned by 'intruder'"}, "", t)
    assert e.generator.mode == "paused"
    assert "taken by 'intruder'" in e.status(t)["reason"]
    assert e.tick(t) is None


# --- pauses --------------------------------------------------------------------------------


def test_hand_over_pause_set_nominal_resume() -> None:
    e = make()
    t = walking(e)
    e.on_control({"op": "pause", "owner": "stabiliser"}, t)
    with pytest.raises(msg.MessageError, match="paused by stabiliser"):
        e.on_goal({"x": 0.0, "y": 0.0}, t)
    q = [float(v) for v in nominal_joints(MODEL)]
    e.on_control({**HAND_BACK, "joints": q, "nominal": q, "level": True}, t)
    with pytest.raises(msg.MessageError, match="not below the body"):
        e.on_control({**HAND_BACK, "joints": [0.0] * 18}, t)
    e.on_control({"op": "resume"}, t)
    assert e.generator.mode == "walking" and e.owner is None


def test_hand_back_with_a_tilt_starts_the_gaits_tilt_there_and_refuses_too_much() -> None:
    e = make()
    t = walking(e)
    e.on_control({"op": "pause", "owner": "stabiliser"}, t)
    q = [float(v) for v in nominal_joints(MODEL)]
    tilt = MODEL.terrain.least_tilt(math.radians(20.0), 0.0)
    e.on_control({**HAND_BACK, "joints": q, "nominal": q, "tilt": list(tilt)}, t)
    assert e.generator.tilt.tolist() == pytest.approx(list(tilt))
    max_pitch, _ = MODEL.terrain.max_tilt
    with pytest.raises(msg.MessageError, match="beyond the model's largest deliberate tilt"):
        e.on_control({**HAND_BACK, "joints": q, "tilt": [0.0, -max_pitch - 0.01]}, t)
    assert e.generator.tilt.tolist() == pytest.approx(list(tilt))  # the refused one: nothing
    e.on_control({**HAND_BACK, "joints": q, "nominal": q}, t)
    assert e.generator.tilt.tolist() == [0.0, 0.0]  # without: the stance stands level


def test_hand_back_with_swing_first_lifts_that_leg_first() -> None:
    e = make()
    t = walking(e)
    e.on_control({"op": "pause", "owner": "stabiliser"}, t)
    q = [float(v) for v in nominal_joints(MODEL)]
    e.on_control({**HAND_BACK, "joints": q, "nominal": q, "swing_first": [3]}, t)
    e.on_control({"op": "resume"}, t)
    run(e, t, DT)
    assert not e.generator.legs[3].stance


def test_after_a_hand_back_the_gait_keeps_the_load_the_servos_carry_until_lift_off() -> None:
    """The stabiliser handed back with its servos 0.05 rad off their goals (the
    compliance carrying the body): the gait's first goals are the ones held, not the
    joints it wants (the body would drop), and each leg lets go of it as it lifts."""
    e = make()
    t = walking(e)
    e.on_control({"op": "pause", "owner": "stabiliser"}, t)
    q = np.asarray(nominal_joints(MODEL), dtype=float)
    load = np.tile([0.0, 0.05, -0.05], 6)
    # the legs sag a little below what the stabiliser's goals hold them to: the gait goes
    # on from those goals (load against the stance handed over), not from the sag
    sagging = q - np.tile([0.0, 0.03, -0.03], 6)
    e.on_servo_state([float(v) for v in sagging], None, t, t,
                     goal=[float(v) for v in q + load])
    e.on_control({**HAND_BACK, "joints": [float(v) for v in q],
                  "nominal": [float(v) for v in q]}, t)
    e.on_control({"op": "resume"}, t)
    _, outs = run(e, t, DT)
    first = np.asarray(outs[0]).reshape(6, 3) - np.asarray(e.generator.commanded_joints
                                                           ).reshape(6, 3)
    stance = e.generator.stance
    assert 0 < stance.sum() < 6  # walking resumed: one tripod lifts, the other carries
    np.testing.assert_allclose(first[stance], load.reshape(6, 3)[stance], atol=1e-9)
    # the lifting legs let go over RAMP_S (one tick of it here)
    np.testing.assert_allclose(first[~stance], (1 - DT / RAMP_S) * load.reshape(6, 3)[~stance],
                               atol=1e-9)
    _, outs = run(e, t + DT, 4.0)  # two cycles: every leg has lifted off since
    assert not np.any(e.carried.applied())


def test_a_leg_past_its_safe_range_stands_up_from_the_nearest_safe_angle() -> None:
    e = GaitEngine(MODEL, GaitGenerator(MODEL), RATE)
    for name in ("driver", "monitor", "kinematics", "telemetry"):
        e.on_alive(name, True, 0.0)
    lo, hi = np.asarray(e.envelope.ranges).T
    q0 = np.asarray(nominal_joints(MODEL), dtype=float)
    q0[1] = hi[1] + 0.1  # front_left's femur 5.7° past its range
    e.plan_stand_up(q0)
    e.on_state(state(), 0.0)
    _, outs = run(e, 0.0, 2.0)
    outs = [q for q in outs if q is not None]
    assert outs and e.safety is None  # it stood up, no safety stop
    assert all(envelope.check_ranges(e.envelope, [float(v) for v in q]) is None for q in outs)
    assert outs[0][1] == pytest.approx(hi[1], abs=STAND_UP_SPEED * DT + 1e-9)


def driver_status(owner: str = "gait", holds: int = 0, **reasons: int) -> dict:
    return {"t": 0.0, "poll_rate": 80.0, "polls": 1, "applied": 1, "accepted": 1,
            "rejected": 0, "refused": 0, "reasons": reasons, "holds": holds,
            "waiting_for": [], "owner": owner, "timeouts": 0, "checksum_errors": 0,
            "retries": 0, "silent_ids": []}


def test_goals_the_driver_does_not_follow_stop_the_gait_and_it_rejoins_from_the_legs() -> None:
    """The driver refused the gait's goals (slew), and held: the gait stops (it would
    dead-reckon a walk the robot does not make), and the next goal moves the legs from
    where they stand back onto its trajectory."""
    e = make()
    t = walking(e)
    assert e.on_driver_status(driver_status(slew=2, holds=1), t) is None  # the baseline
    assert e.on_driver_status(driver_status(owner="stabiliser", slew=9, holds=1), t) is None
    assert e.generator.mode == "walking"
    line = e.on_driver_status(driver_status(slew=12, holds=2), t + 1.0)
    assert line is not None and "did not follow" in line and "slew 3" in line
    assert e.generator.mode == "paused" and e.tick(t + 1.0) is None
    sagged = np.asarray(e.generator.commanded_joints, dtype=float).copy()
    sagged[1::3] -= 0.6  # the femurs held where they sagged to
    e.on_servo_state([float(v) for v in sagged], None, t + 1.01, t + 1.01)
    e.on_goal({"x": 2.0, "y": 0.0}, t + 1.02)
    _, outs = run(e, t + 1.02, 3.0)  # the servos acquired again, then walking
    outs = [q for q in outs if q is not None]
    assert e.generator.mode == "walking" and len(outs) > 100
    assert np.max(np.abs(outs[0] - sagged)) <= STAND_UP_SPEED * DT + 1e-9
    steps = np.abs(np.diff(np.array(outs), axis=0))
    assert steps.max() < envelope.of_model(MODEL).v_max * DT  # no jump back onto it


def test_a_hold_alone_is_left_to_the_gait_s_own_rules() -> None:
    """A hold has a cause the gait sees itself (lost sensing, a lost service): the
    driver's status does not stop it a second time with another reason."""
    e = make()
    t = walking(e)
    e.on_driver_status(driver_status(), t)
    held = {**driver_status(holds=1), "sensing": "IMU silent for 0.12 s"}
    assert e.on_driver_status(held, t + 1.0) is None
    assert e.generator.mode == "walking"


@given(st.lists(st.floats(-3.0, 3.0), min_size=18, max_size=18),
       st.lists(st.floats(-3.0, 3.0), min_size=18, max_size=18), st.floats(0.001, 0.5))
def test_limit_step_moves_toward_the_goal_by_at_most_the_step(prev: list[float],
                                                             goal: list[float],
                                                             step: float) -> None:
    p, g = np.array(prev), np.array(goal)
    out = limit_step(p, g, step)
    assert np.all(np.abs(out - p) <= step + 1e-12)
    near = np.abs(g - p) <= step
    np.testing.assert_allclose(out[near], g[near], atol=1e-9)  # what fits is unchanged
    assert np.all((out - p) * (g - p) >= 0.0)  # towards the goal
    np.testing.assert_array_equal(limit_step(None, g, step), g)


def test_a_jump_of_the_gait_is_spread_over_ticks_the_driver_accepts(monkeypatch) -> None:
    """A leg whose target was out of reach (joints held) comes back in one tick: the
    command catches up at 0.9 v_max instead of jumping past the driver's slew rule."""
    e = make()
    t = walking(e)
    tick = e.generator.tick
    jumped = {"done": False}

    def jumping(dt: float):
        out = tick(dt)
        if not jumped["done"]:
            jumped["done"] = True
            joints = np.array(out.joints, dtype=float)
            joints[13] += 0.3
            return replace(out, joints=joints)
        return out

    monkeypatch.setattr(e.generator, "tick", jumping)
    before = e.sent.copy()
    _, outs = run(e, t, 0.2)
    seq = np.array([before, *[q for q in outs if q is not None]])
    step = STEP_FRACTION * envelope.of_model(MODEL).v_max * DT
    assert np.max(np.abs(np.diff(seq, axis=0))) <= step + 1e-12
    assert e.generator.mode == "walking"


def test_after_a_cut_link_the_new_stream_starts_from_the_goals_the_driver_holds() -> None:
    """The gait walks on for half a second after the link goes (its goals never arrive),
    pauses on the silent monitor, and the driver holds the last goal it received. A new
    goal then streams from that hold at the gait's step, not from the gait's own last
    goal, which a swing leg can be half a radian past (the driver refuses that jump)."""
    e = make()
    t = walking(e)
    t, _ = run(e, t, 0.3)
    held = e.sent.copy()  # the last goal that reached the driver
    t, lost = run(e, t, STATE_STALE_S + 0.1, states=False)  # the goals are lost
    assert e.generator.mode == "paused"
    ahead = np.array([q for q in lost if q is not None])
    assert np.max(np.abs(ahead[-1] - held)) > 0.2  # the gait's own goal ran on
    e.on_servo_state([float(v) for v in held], None, t, t, [float(v) for v in held])
    e.on_state(state(), t)
    assert e.on_goal({"x": 1.0, "y": 0.0}, t) == "walking"
    t, outs = run(e, t, 0.4)
    seq = np.array([held, *[q for q in outs if q is not None]])
    step = STEP_FRACTION * envelope.of_model(MODEL).v_max * DT
    assert len(seq) > 10
    assert np.max(np.abs(np.diff(seq, axis=0))) <= step + 1e-12


def test_unknown_state_pauses_until_a_new_goal_after_sensing_is_back() -> None:
    e = make()
    e.on_state(state("unknown", ("imu_missing",)), 0.0)  # at start-up: no pause
    assert e.generator.mode != "paused"
    t = walking(e)
    assert e.on_state(state("unknown", ("imu_stale",)), t) is None  # one: a blip
    e.on_state(state(), t + 0.01)
    assert e.on_state(state("unknown", ("imu_stale",)), t + 0.02) is None
    t += 0.03 + SENSING_GRACE_S
    line = e.on_state(state("unknown", ("imu_stale",)), t)  # unknown for the grace time
    assert line is not None and "sensing lost: imu_stale" in line
    assert e.generator.mode == "paused" and e.tick(t) is None
    assert "sensing lost" in e.status(t)["reason"]
    with pytest.raises(msg.MessageError, match="sensing lost"):
        e.on_goal({"x": 1.0, "y": 0.0}, t)
    e.on_control({"op": "resume"}, t)  # the cause persists: it stays paused
    assert e.generator.mode == "paused"
    t, outs = run(e, t, 1.0)  # sensing back: still paused, nothing commanded
    assert all(q is None for q in outs) and e.generator.mode == "paused"
    e.on_goal({"x": 1.0, "y": 0.0}, t)
    assert e.generator.mode == "walking"
    t, outs = run(e, t, 0.2)
    assert all(q is not None for q in outs)


def test_a_standing_gait_is_not_stopped_but_takes_no_goal_without_sensing() -> None:
    e = make()
    t, _ = run(e, 0.0, 0.2)  # stood up
    for k in range(10):
        e.on_state(state("unknown", ("imu_stale",)), t + 0.02 * k)
    assert e.generator.mode == "idle" and e.tick(t + 0.2) is not None  # repeats its stance
    with pytest.raises(msg.MessageError, match="sensing lost"):
        e.on_goal({"x": 1.0, "y": 0.0}, t + 0.2)
    e.on_state(state(), t + 0.3)
    e.on_goal({"x": 1.0, "y": 0.0}, t + 0.3)
    assert e.generator.mode == "walking"


def test_silent_monitor_counts_as_sensing_lost() -> None:
    e = make()
    t = walking(e)
    t, outs = run(e, t, STATE_STALE_S + 0.1, states=False)
    assert e.generator.mode == "paused" and outs[-1] is None
    assert "no monitor state" in e.status(t)["reason"]
    assert any("no monitor state" in line for line in e.take_notes())  # for the log
    assert e.take_notes() == []


@pytest.mark.parametrize("stabiliser", ["none", "on", "off"])
def test_servo_alarm_pauses_unless_a_stabiliser_handles_it(stabiliser: str) -> None:
    e = make()
    if stabiliser != "none":
        e.on_alive("stabiliser", True, 0.0)
        e.on_stabiliser_ready(stabiliser)
    t = walking(e)
    e.on_state(state("critical", ("servo.13.overload", "tip_box.front_left.x+")), t)
    if stabiliser == "on":
        assert e.generator.mode == "walking"  # the stabiliser takes over
        return
    assert e.generator.mode == "paused"
    assert "servo alarm: servo.13.overload" in e.status(t)["reason"]
    with pytest.raises(msg.MessageError, match="re-arm"):
        e.on_goal({"x": 0.0, "y": 0.0}, t)
    e.on_state(state(), t)  # re-armed
    e.on_goal({"x": 0.0, "y": 0.0}, t)
    assert e.generator.mode == "walking"


def test_servo_alarms_are_the_ax_alarm_bits_only() -> None:
    assert servo_alarms(["servo.13.overload", "servo.2.overheating", "servo.4.input_voltage",
                         "servo.5.limp", "slip.front_left", "servo.x.overload"]) == [
        "servo.13.overload", "servo.2.overheating", "servo.4.input_voltage"]


def test_liveliness_losses() -> None:
    e = make()
    e.on_state(state(), 0.0)
    run(e, 0.0, 0.1)  # stood up
    e.on_alive("kinematics", False, 0.0)  # standing: nothing to pause
    assert e.generator.mode == "idle"
    e.on_alive("kinematics", True, 0.0)
    t = walking(e)
    e.on_alive("monitor", False, t)
    assert e.generator.mode == "paused" and "monitor vanished" in e.status(t)["reason"]
    with pytest.raises(msg.MessageError, match="monitor lost and not back"):
        e.on_goal({"x": 0.0, "y": 0.0}, t)
    e.on_alive("monitor", True, t)
    e.on_state(state(), t)
    e.on_goal({"x": 0.0, "y": 0.0}, t)
    assert e.generator.mode == "walking"
    # The owner of a pause vanishing: a safety stop (a resume by nobody is needed).
    e.on_alive("stabiliser", True, t)
    e.on_control({"op": "pause", "owner": "stabiliser"}, t)
    e.on_alive("stabiliser", False, t)
    status = e.status(t)
    assert status["owner"] == "" and "stabiliser vanished" in status["reason"]
    e.on_goal({"x": 0.0, "y": 0.0}, t)  # not required to walk: a new goal resumes
    assert e.generator.mode == "walking"


def test_a_command_outside_the_envelope_is_never_returned() -> None:
    e = make()
    t = walking(e)
    q = nominal_joints(MODEL).copy()
    q[0] = 1.3  # front_left coxa beyond its safe ±60°
    e.stand_up = [q]
    assert e.tick(t) is None
    assert e.generator.mode == "paused"
    assert "outside the safety envelope" in e.status(t)["reason"]


# --- goals ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("goal", "text"), [
    ({}, "expected"), ({"x": 1.0}, "both x and y"), ({"x": 1.0, "y": 0.0, "vx": 0.1}, "not both"),
    ({"stop": False}, "expected"),
])
def test_bad_goals_are_refused(goal: dict, text: str) -> None:
    with pytest.raises(msg.MessageError, match=text):
        make().on_goal(goal, 0.0)


def test_velocity_goal_walks_and_stops_by_itself() -> None:
    e = make()
    e.on_state(state(), 0.0)
    t, _ = run(e, 0.0, 0.1)
    result = e.on_goal({"vx": 0.05, "wz": 0.1}, t)
    assert result.startswith("walking at (0.050, 0.000, 0.100)")
    for _ in range(10):  # renewed at 10 Hz for a second and a half
        t, _ = run(e, t, 0.1)
        e.on_goal({"vx": 0.05, "wz": 0.1}, t)
    np.testing.assert_allclose(e.status(t)["velocity"], [0.05, 0.0, 0.1], atol=1e-9)
    start = e.generator.odometry.copy()
    t_last = t
    t, _ = run(e, t, VELOCITY_TIMEOUT_S - 0.05)
    assert e.generator.velocity_command is not None  # still within the timeout
    t, _ = run(e, t, 3.0)
    assert e.generator.mode == "idle" and e.generator.velocity_command is None
    assert t - t_last > VELOCITY_TIMEOUT_S
    assert e.generator.odometry[0] > start[0]


def test_velocity_goal_is_clipped_to_what_the_gait_can_do() -> None:
    e = make()
    v = e.generator.set_velocity(1.0, 0.0, 3.0)
    lim = e.generator.velocity_limit(np.array([1.0, 0.0, 3.0]))
    np.testing.assert_allclose(v, lim)
    assert v[2] / v[0] == pytest.approx(3.0)  # the direction is kept
    assert np.linalg.norm(v) < 0.5


def test_stop_goal_ends_a_velocity_walk() -> None:
    e = make()
    e.on_state(state(), 0.0)
    t, _ = run(e, 0.0, 0.1)
    e.on_goal({"vy": 0.02}, t)
    t, _ = run(e, t, 0.3)
    assert e.on_goal({"stop": True}, t) == "stopping"
    t, _ = run(e, t, 2.0)
    assert e.generator.mode == "idle"


# --- body pose ------------------------------------------------------------------------------


def test_pose_within_the_constraints_is_applied_smoothly() -> None:
    e = make()
    e.on_state(state(), 0.0)
    t, _ = run(e, 0.0, 0.1)
    status = e.on_control({"op": "pose", "height": -0.01, "roll": 0.03}, t)
    assert status["pose"] == [0.0, 0.0, 0.0]  # not yet: approached smoothly
    t, outs = run(e, t, 1.0)
    np.testing.assert_allclose(e.status(t)["pose"], [-0.01, 0.03, 0.0], atol=1e-12)
    q = np.array([o for o in outs if o is not None])
    v_max = envelope.of_model(MODEL).v_max
    assert np.max(np.abs(np.diff(q, axis=0))) / DT < 0.25 * v_max  # gentle
    # fields left out keep their target
    e.on_control({"op": "pose", "pitch": -0.02}, t)
    assert e.generator.pose_target.as_list() == [-0.01, 0.03, -0.02]


@pytest.mark.parametrize(("pose", "text"), [
    ({"roll": 0.2}, "orientation.roll"), ({"height": 0.03}, "body_height"),
    ({"pitch": -0.06}, "orientation.pitch"), ({"height": -0.04}, "body_height"),
    ({"height": -0.06}, "cannot reach"), ({"height": -0.03}, "cannot walk in this pose"),
])
def test_pose_beyond_the_constraints_is_refused_with_the_reason(pose: dict, text: str) -> None:
    e = make()
    with pytest.raises(msg.MessageError, match=text):
        e.on_control({"op": "pose", **pose}, 0.0)
    assert e.generator.pose_target.as_list() == [0.0, 0.0, 0.0]


def test_walking_in_a_pose_stays_inside_the_envelope() -> None:
    e = make()
    e.on_state(state(), 0.0)
    t, _ = run(e, 0.0, 0.1)
    e.on_control({"op": "pose", "height": -0.015, "pitch": 0.03}, t)
    e.on_goal({"x": 0.3, "y": 0.1}, t)
    env = envelope.of_model(MODEL)
    t, outs = run(e, t, 6.0)
    assert e.generator.mode != "paused", e.status(t)["reason"]
    qs = [q for q in outs if q is not None]
    assert len(qs) == len(outs)
    tracker = envelope.SlewTracker(env)
    for k, q in enumerate(qs):
        assert envelope.check_pose(env, list(q)) is None
        assert tracker.check(list(q), k * DT) is None


def test_a_stance_with_no_reachable_stride_is_refused_and_changes_nothing() -> None:
    """A set_nominal whose stance is valid but leaves a leg no stride it reaches (a tibia
    0.56 rad out: the fuzz test's find) is refused with the reason; the gait keeps its
    stance."""
    e = make()
    t = walking(e)
    e.on_control({"op": "pause"}, t)
    before = e.generator.nominal.copy()
    q = nominal_joints(MODEL).copy()
    q[17] -= 0.5625
    with pytest.raises(msg.MessageError, match="no reachable stride"):
        e.on_control({"op": "set_nominal", "joints": [float(v) for v in q]}, t)
    np.testing.assert_array_equal(e.generator.nominal, before)


def test_a_new_grant_streams_from_the_goals_in_the_driver_s_reply() -> None:
    """The acquire reply carries the goals the servos hold, which a hold or a re-arm may
    have rewritten after the last servo state the gait saw: the new stream catches up
    from them at the gait's step."""
    e = make()
    t = walking(e)
    stale = e.sent.copy()
    e.on_control({"op": "pause", "owner": "stabiliser"}, t)
    serve(e, t)  # released
    e.on_servo_state([float(v) for v in stale], None, t, t, [float(v) for v in stale])
    rewritten = stale.copy()
    rewritten[4] += 0.4  # a femur that sank while nobody held it, re-armed where it was
    e.on_control({"op": "resume"}, t + 0.1)
    assert e.owner_request(t + 0.1) == "acquire"
    e.on_owner_reply("acquire", {**GRANTED, "goal": [float(v) for v in rewritten],
                                 "position": [float(v) for v in rewritten]}, "", t + 0.1)
    _, outs = run(e, t + 0.1, 0.3)
    seq = np.array([rewritten, *[q for q in outs if q is not None]])
    step = STEP_FRACTION * envelope.of_model(MODEL).v_max * DT
    assert len(seq) > 5
    assert np.max(np.abs(np.diff(seq, axis=0))) <= step + 1e-12


def test_set_nominal_is_taken_only_from_whoever_paused_the_gait() -> None:
    """A stance handed back moves every foot: only the commander that paused the gait
    may do it; a safety stop is nobody's hand-over."""
    e = make()
    t = walking(e)
    q = [float(v) for v in nominal_joints(MODEL)]
    e.on_control({"op": "pause", "owner": "stabiliser"}, t)
    before = e.generator.nominal.copy()
    with pytest.raises(msg.MessageError, match="paused by stabiliser, not by fuzz"):
        e.on_control({"op": "set_nominal", "joints": q, "owner": "fuzz"}, t)
    with pytest.raises(msg.MessageError, match="paused by stabiliser, not by unknown"):
        e.on_control({"op": "set_nominal", "joints": q}, t)
    np.testing.assert_array_equal(e.generator.nominal, before)
    e.on_control({"op": "set_nominal", "joints": q, "owner": "stabiliser"}, t)
    e.on_control({"op": "resume", "owner": "stabiliser"}, t)
    assert e.generator.mode == "walking"
    # the gait stops itself (a servo alarm, no stabiliser): nobody may hand a stance over
    e.on_state(state("critical", ("servo.5.overload",)), t)
    assert e.generator.mode == "paused" and e.owner is None and e.safety
    with pytest.raises(msg.MessageError, match="nobody paused the gait for a hand-over"):
        e.on_control({"op": "set_nominal", "joints": q, "owner": "stabiliser"}, t)
