"""The driver's pure policy (services/driver/policy.py), without zenoh or a bus.

Owner protocol, the order of the command checks and their reasons, replays and the
seq memory, liveliness, sensing, the watchdog, the port and the stop.
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import envelope
from common.keys import Keys
from common.kinematics import nominal_joints
from common.model import load_model
from services.driver.policy import (
    ENVELOPE_REASONS,
    REFUSAL_REASONS,
    Accepted,
    DriverPolicy,
    Refused,
)

MODEL = load_model("phantomx")
ENV = envelope.of_model(MODEL)
Q0 = [float(v) for v in nominal_joints(MODEL)]
KEYS = Keys("phantomx")


def _is_name(name: str) -> bool:
    try:
        KEYS.alive(name)
    except ValueError:
        return False
    return True


def _encode(position, speeds) -> dict[int, bytes]:
    if any(abs(q) > 2.6 for q in position):
        raise ValueError("beyond the servo")
    return {i: b"\x00\x00\x00\x00" for i in MODEL.servos.ids}


class World:
    """A policy with a clock, live sensing and services to name."""

    def __init__(self, has_imu: bool = True) -> None:
        self.now = 100.0
        self.p = DriverPolicy(ENV, MODEL.servos.ids, _encode, has_imu=has_imu,
                              is_service_name=_is_name)
        self.seq: dict[str, int] = {}
        self.poll()
        self.p.tick(self.now)  # the bus cycle finds sensing live

    def poll(self, position: list[float] | None = None, valid: list[bool] | None = None) -> None:
        if self.p.has_imu:
            self.p.on_imu(self.now)
        self.p.on_poll(position or Q0, valid or [True] * 18, self.now)

    def advance(self, dt: float, sensing: bool = True) -> None:
        self.now += dt
        if sensing:
            self.poll()

    def alive(self, *names: str) -> None:
        for n in names:
            self.p.on_alive(n, True, self.now)

    def gone(self, name: str) -> str | None:
        return self.p.on_alive(name, False, self.now)

    def owner(self, op: str, owner: str | None = None) -> dict[str, Any]:
        return self.p.owner_request(op, owner, self.now)

    def cmd(self, position: list[float], source: str = "gait", seq: int | None = None,
            t: float | None = None, **extra: Any) -> Accepted | Refused:
        if seq is None:
            seq = self.seq.get(source, 0) + 1
        self.seq[source] = max(seq, self.seq.get(source, 0))
        m = {"v": 1, "position": position, "t": self.now if t is None else t, "seq": seq,
             "source": source, **extra}
        return self.p.on_command(m, self.now)


def _reason(d: Accepted | Refused) -> str:
    return d.reason if isinstance(d, Refused) else "accepted"


# --- ownership ---------------------------------------------------------------------------


def test_acquire_release_status() -> None:
    w = World()
    w.alive("gait", "stabiliser", "monitor")
    assert w.owner("status") == {"owner": "", "granted": False,
                                 "reason": "nobody owns the servos"}
    r = w.owner("acquire", "gait")
    assert r["granted"] and r["owner"] == "gait"
    assert w.owner("acquire", "gait")["granted"]  # the same owner again: granted
    r = w.owner("acquire", "stabiliser")
    assert not r["granted"] and r["owner"] == "gait" and "owned by 'gait'" in r["reason"]
    r = w.owner("release", "stabiliser")  # only the owner releases
    assert not r["granted"] and r["owner"] == "gait"
    assert w.owner("status", "gait")["granted"] and not w.owner("status", "x")["granted"]
    r = w.owner("release", "gait")
    assert r["granted"] and r["owner"] == ""
    assert w.owner("acquire", "stabiliser")["granted"]


def test_hold_is_granted_to_anyone_clears_the_owner_and_holds_even_when_still() -> None:
    w = World()
    w.alive("gait", "stabiliser", "monitor")
    w.owner("acquire", "gait")
    w.cmd(Q0)
    r = w.owner("hold", "stabiliser")
    assert r["granted"] and r["owner"] == "" and "'gait' owned them" in r["reason"]
    assert w.p.pending is None  # the gait's accepted goal does not follow the hold
    assert w.p.status()["hold_requests"] == 1
    reason, _ = w.p.tick(w.now)
    assert reason is not None and "asked by 'stabiliser'" in reason
    assert w.p.should_hold()  # nothing was written since the last hold: it holds anyway
    w.p.held(True)
    assert not w.p.should_hold() and w.p.counters.holds == 1
    assert _reason(w.cmd(Q0, "gait")) == "not_owner"  # the gait must acquire again
    # Without a name too (the zenoh CLI), but not with a name that is no service's.
    assert w.owner("hold")["granted"] and w.p.status()["hold_requests"] == 2
    with pytest.raises(ValueError, match="service name"):
        w.owner("hold", "a/b")


def test_a_goal_of_the_previous_owner_never_follows_the_hand_over() -> None:
    """Accepted from the gait, not yet written when it releases: dropped, so the bus sees
    nothing of the gait's after the stabiliser took over."""
    w = World()
    w.alive("gait", "stabiliser", "monitor")
    w.owner("acquire", "gait")
    assert _reason(w.cmd(Q0)) == "accepted"
    assert w.owner("release", "gait")["granted"]
    assert w.p.take_pending(w.now) is None
    assert _reason(w.cmd(Q0)) == "not_owner"
    assert w.owner("acquire", "stabiliser")["granted"]
    assert _reason(w.cmd(Q0, "stabiliser")) == "accepted"
    pending = w.p.take_pending(w.now)
    assert pending is not None and pending.source == "stabiliser"


def test_acquire_needs_a_liveliness_token_and_a_service_name() -> None:
    w = World()
    r = w.owner("acquire", "gait")
    assert not r["granted"] and "liveliness token" in r["reason"]
    with pytest.raises(ValueError, match="owner"):
        w.owner("acquire", None)
    with pytest.raises(ValueError, match="service name"):
        w.owner("acquire", "a/b")
    with pytest.raises(ValueError, match="owner"):
        w.owner("release", "")


def test_the_owners_loss_clears_the_ownership_and_holds() -> None:
    w = World()
    w.alive("gait", "monitor")
    w.owner("acquire", "gait")
    note = w.gone("gait")
    assert note is not None and "nobody does now" in note
    assert w.p.owner == "" and w.p.hold_reason == "liveliness of 'gait' lost"
    # Waiting for the lost gait: nobody may acquire until it is back.
    r = w.owner("acquire", "stabiliser")
    assert not r["granted"] and "'gait'" in r["reason"] and "back" in r["reason"]
    w.alive("gait", "stabiliser")
    assert w.owner("acquire", "stabiliser")["granted"]


def test_an_owner_of_another_name_is_watched_but_not_waited_for() -> None:
    w = World()
    w.alive("test", "monitor")
    w.owner("acquire", "test")
    w.gone("test")
    assert w.p.owner == "" and w.p.hold_reason is not None and not w.p.lost


# --- commands ----------------------------------------------------------------------------


def test_only_the_owner_is_followed() -> None:
    w = World()
    w.alive("gait", "stabiliser")
    assert _reason(w.cmd(Q0, "gait")) == "not_owner"  # nobody owns the servos yet
    w.owner("acquire", "gait")
    assert _reason(w.cmd(Q0, "gait")) == "accepted"
    assert _reason(w.cmd(Q0, "stabiliser")) == "not_owner"
    assert w.p.counters.reasons == {"not_owner": 2}
    assert w.p.counters.refused == 2 and w.p.counters.accepted == 1


def test_replays_are_refused_and_a_restarted_source_is_accepted() -> None:
    w = World()
    w.alive("gait")
    w.owner("acquire", "gait")
    assert _reason(w.cmd(Q0, seq=10)) == "accepted"
    w.advance(0.02)
    assert _reason(w.cmd(Q0, seq=10)) == "replay"
    assert _reason(w.cmd(Q0, seq=3)) == "replay"
    assert _reason(w.cmd(Q0, seq=11)) == "accepted"
    w.gone("gait")
    w.alive("gait")  # restarted: counts from 1 again
    w.owner("acquire", "gait")
    w.advance(0.02)
    assert _reason(w.cmd(Q0, seq=1)) == "accepted"


def test_the_envelope_reasons() -> None:
    w = World()
    w.alive("gait")
    w.owner("acquire", "gait")
    coxa = list(Q0)
    coxa[0] = 2.4
    crossed = list(Q0)
    crossed[0], crossed[6] = math.radians(55), math.radians(-50)
    jump = list(Q0)
    jump[2] += 0.7
    assert _reason(w.cmd(coxa)) == "range"
    assert _reason(w.cmd(crossed)) == "collision"
    assert _reason(w.cmd(jump)) == "slew"  # from the present position, more than v_max·dt_cap
    assert _reason(w.cmd(Q0, speed=[ENV.v_max + 1.0] * 18)) == "speed"
    assert _reason(w.cmd(Q0, speed=[1.0] * 18)) == "accepted"
    assert w.p.counters.rejected == 4 and w.p.counters.refused == 0
    assert set(w.p.counters.reasons) <= set(ENVELOPE_REASONS)


def test_slew_follows_the_commands_own_stamps() -> None:
    """A stream at 0.8 v_max is followed however late its commands arrive (dt comes from
    their t stamps); the same steps stamped closer together are refused."""
    w = World()
    w.alive("gait")
    w.owner("acquire", "gait")
    q, t = list(Q0), 0.0
    step = 0.8 * ENV.v_max * 0.02
    for k in range(20):
        q = [v + (step if k % 2 == 0 else -step) for v in q]
        t += 0.02
        w.advance(0.001 if k % 3 else 0.05)  # bunched and delayed arrivals
        assert _reason(w.cmd(q, t=t)) == "accepted", k
    q2 = [v + 3 * step for v in q]
    assert _reason(w.cmd(q2, t=t + 0.02)) == "slew"
    assert _reason(w.cmd(q2, t=t + 0.06)) == "accepted"  # the time it needs


def test_a_hold_starts_the_next_stream_from_the_present_position() -> None:
    w = World()
    w.alive("gait", "stabiliser")
    w.owner("acquire", "gait")
    # The legs stay at Q0 (the present position) while the goals run ahead of them.
    assert _reason(w.cmd([v + 0.3 for v in Q0], t=1.0)) == "accepted"  # 0.3 from present
    assert _reason(w.cmd([v + 0.5 for v in Q0], t=1.05)) == "accepted"  # 0.2 from the goal
    w.p.take_pending(w.now)
    ahead = [v + 0.55 for v in Q0]  # 0.05 from the last goal, 0.55 from the present one
    w.p.request_hold("test")
    w.p.tick(w.now)
    w.p.held(True)
    assert _reason(w.cmd(ahead, t=1.07)) == "slew"
    assert _reason(w.cmd([v + 0.1 for v in Q0], t=1.09)) == "accepted"
    # A new owner: from the present position as well.
    w.owner("release", "gait")
    w.owner("acquire", "stabiliser")
    assert _reason(w.cmd([v + 0.6 for v in Q0], "stabiliser", t=5.0)) == "slew"
    assert _reason(w.cmd([v - 0.2 for v in Q0], "stabiliser", t=5.02)) == "accepted"


def test_a_hand_over_continues_from_the_goals_the_servos_hold() -> None:
    """The servos lag their goals (a sagging femur, a fast swing): the new owner's first
    goal is compared with the goals written last, not with where the legs are, so a
    hand-over does not refuse every goal of the new owner; after a hold, the goals the
    hold wrote (the present positions then)."""
    w = World()
    w.alive("gait", "stabiliser")
    w.owner("acquire", "stabiliser")
    t = 1.0
    for k in range(1, 11):  # a stream to Q0 + 0.5; the legs stay at Q0 (present)
        t += 0.02
        assert _reason(w.cmd([v + 0.05 * k for v in Q0], "stabiliser", t=t)) == "accepted"
        w.p.take_pending(w.now)
    w.owner("release", "stabiliser")
    rep = w.owner("acquire", "gait")
    # the new writer is told what the servos hold and where they are (the load carried)
    assert rep["goal"] == pytest.approx([v + 0.5 for v in Q0])
    assert rep["position"] == pytest.approx(Q0)
    far = [v + 0.55 for v in Q0]  # 0.05 from the goals written, 0.55 from the present
    assert _reason(w.cmd(far, t=5.0)) == "accepted"
    jump = list(far)
    jump[1] += 0.2  # a femur 0.2 rad in 20 ms
    assert _reason(w.cmd(jump, t=5.02)) == "slew"
    w.p.take_pending(w.now)
    w.p.request_hold("test")
    w.p.tick(w.now)
    w.p.held(True, Q0)  # goals := present (Q0)
    assert _reason(w.cmd([v + 0.6 for v in Q0], t=5.04)) == "slew"
    assert _reason(w.cmd([v + 0.1 for v in Q0], t=5.06)) == "accepted"


def gait_held_at_q0(t: float) -> World:
    """The gait owns the servos, its goal Q0 (stamped ``t``) was written, then a hold."""
    w = World()
    w.alive("gait")
    w.owner("acquire", "gait")
    assert _reason(w.cmd(Q0, t=t)) == "accepted"
    w.p.take_pending(w.now)
    w.p.request_hold("test")
    w.p.tick(w.now)
    w.p.held(True, Q0)
    return w


def test_after_a_hold_the_next_stream_is_measured_from_the_goals_it_wrote() -> None:
    """A leg that sags after the hold (the present position moves) does not move the
    reference: the first goal of the next stream is at most one step from the hold's
    goals, which is where the servo was told to be (and what the bus saw last)."""
    w = gait_held_at_q0(t=1.0)
    sag = list(Q0)
    sag[1] -= 0.1
    w.poll(sag)  # a femur sank 0.1 rad under the load since the hold
    w.owner("acquire", "gait")
    step = envelope.slew_budget(ENV, None)
    # one step beyond the sagged present position is 0.1 more than one step from the
    # hold's goals: refused; one step from the goals is fine though 0.1 more from present
    beyond = list(sag)
    beyond[1] -= step - 0.01
    assert _reason(w.cmd(beyond, t=2.0)) == "slew"
    within = list(Q0)
    within[1] += step - 0.01
    assert _reason(w.cmd(within, t=2.0)) == "accepted"


@given(st.lists(st.sampled_from(["good", "jump", "replay", "other", "coxa"]), max_size=30))
def test_no_accepted_goal_leaves_the_envelope(kinds: list[str]) -> None:
    """Whatever mix arrives, every accepted goal is inside the envelope and within the
    slew budget of the previous accepted one (or of the present position)."""
    w = World()
    w.alive("gait", "other")
    w.owner("acquire", "gait")
    q, t, prev = list(Q0), 0.0, list(Q0)
    prev_t: float | None = None
    for kind in kinds:
        t += 0.02
        w.advance(0.02)
        if kind == "good":
            q = [v + (0.05 if i % 3 == 1 and v < 1.5 else 0.0) for i, v in enumerate(q)]
            d = w.cmd(q, t=t)
        elif kind == "jump":
            d = w.cmd([v + (0.7 if i % 3 == 2 else 0.0) for i, v in enumerate(q)], t=t)
        elif kind == "replay":
            d = w.cmd(q, t=t, seq=1)
        elif kind == "other":
            d = w.cmd([v - 0.7 for v in q], "other", t=t)
        else:
            bad = list(q)
            bad[3] = 2.0
            d = w.cmd(bad, t=t)
        if isinstance(d, Accepted):
            assert envelope.check_pose(ENV, d.goal) is None
            dt = None if prev_t is None else t - prev_t
            assert envelope.check_slew(ENV, d.goal, prev, dt) is None
            prev, prev_t = list(d.goal), t
        else:
            assert d.reason in ENVELOPE_REASONS + REFUSAL_REASONS


# --- liveliness, sensing, watchdog, port, stop -------------------------------------------


def test_losing_a_needed_service_refuses_until_it_is_back() -> None:
    w = World()
    w.alive("gait", "monitor", "telemetry")
    w.owner("acquire", "gait")
    assert w.gone("monitor") is not None
    assert w.p.status()["waiting_for"] == ["monitor"]
    assert _reason(w.cmd(Q0)) == "waiting"
    w.alive("monitor")
    assert _reason(w.cmd(Q0)) == "accepted"
    w.gone("telemetry")  # not needed to walk: a hold, no waiting
    assert w.p.hold_reason is not None and w.p.status()["waiting_for"] == []
    assert w.gone("never-seen") is None


def test_sensing_loss_holds_once_and_refuses_until_it_is_back() -> None:
    w = World()
    w.alive("gait")
    w.owner("acquire", "gait")
    assert w.p.tick(w.now) == (None, None)  # live since the first cycle: nothing new
    assert _reason(w.cmd(Q0)) == "accepted"
    w.p.take_pending(w.now)
    # The IMU falls silent; the servos still answer.
    w.now += 0.05
    w.p.on_poll(Q0, [True] * 18, w.now)
    assert w.p.tick(w.now)[0] is None
    w.now += 0.06
    w.p.on_poll(Q0, [True] * 18, w.now)
    reason, note = w.p.tick(w.now)
    assert reason is not None and "IMU silent" in reason and note.startswith("sensing lost")
    assert w.p.should_hold()
    w.p.held(True)
    assert w.p.tick(w.now) == (None, None)  # one hold, not one per cycle
    d = w.cmd(Q0)
    assert isinstance(d, Refused) and d.reason == "sensing" and "IMU" in d.text
    w.advance(0.01)  # the IMU is back
    assert w.p.tick(w.now) == (None, "sensing is live")
    assert _reason(w.cmd(Q0)) == "accepted"


def test_a_silent_servo_is_a_sensing_loss_and_no_imu_needs_none() -> None:
    w = World(has_imu=False)
    w.alive("gait")
    w.owner("acquire", "gait")
    valid = [True] * 18
    valid[5] = False
    for _ in range(6):
        w.now += 0.02
        w.p.on_poll(Q0, valid, w.now)
    assert w.p.tick(w.now)[0] is not None  # (nothing moved: the shell writes no hold)
    d = w.cmd(Q0)
    assert isinstance(d, Refused) and d.reason == "sensing"
    assert f"[{MODEL.servos.ids[5]}]" in d.text
    w.advance(0.02)
    w.p.tick(w.now)
    assert _reason(w.cmd(Q0)) == "accepted"


def test_one_reply_missed_after_the_driver_was_held_up_is_not_a_silence() -> None:
    """The driver did not poll for 0.3 s (its host held it up), then one poll misses a
    servo's reply: the servo was asked once, it is not silent for 0.3 s. Missing its
    replies over the timeout's span is."""
    w = World(has_imu=False)
    w.alive("gait")
    w.owner("acquire", "gait")
    valid = [True] * 18
    valid[5] = False
    w.now += 0.3
    w.p.on_poll(Q0, valid, w.now)
    assert w.p.tick(w.now) == (None, None)
    assert _reason(w.cmd(Q0)) == "accepted"
    for _ in range(5):
        w.now += 0.02
        w.p.on_poll(Q0, valid, w.now)
    reason, _note = w.p.tick(w.now)
    assert reason is not None and f"[{MODEL.servos.ids[5]}]" in reason


def test_a_driver_held_up_by_its_host_is_not_a_sensing_loss() -> None:
    """No poll for a while (the bus thread starved): no servo is silent as of the newest
    poll, so the next cycle does not hold for it."""
    w = World(has_imu=False)
    w.alive("gait")
    w.owner("acquire", "gait")
    w.now += 0.5
    assert w.p.tick(w.now) == (None, None)
    assert _reason(w.cmd(Q0)) == "accepted"


def test_nothing_is_followed_before_the_first_imu_sample() -> None:
    p = DriverPolicy(ENV, MODEL.servos.ids, _encode, has_imu=True, is_service_name=_is_name)
    p.on_alive("gait", True, 1.0)
    p.owner_request("acquire", "gait", 1.0)
    d = p.on_command({"position": Q0, "t": 1.0, "seq": 1, "source": "gait"}, 1.0)
    assert isinstance(d, Refused) and d.reason == "sensing"  # no bus cycle yet
    p.on_poll(Q0, [True] * 18, 1.0)
    p.tick(1.0)
    d = p.on_command({"position": Q0, "t": 1.0, "seq": 2, "source": "gait"}, 1.0)
    assert isinstance(d, Refused) and d.text == "no IMU sample yet"


def test_watchdog_holds_only_after_motion() -> None:
    w = World()
    w.alive("gait")
    w.owner("acquire", "gait")
    w.advance(1.0)
    assert w.p.tick(w.now)[0] is None  # nothing moved: nothing to hold
    w.cmd(Q0)
    assert w.p.tick(w.now)[0] is None
    assert w.p.take_pending(w.now) is not None
    w.advance(0.4)
    assert w.p.tick(w.now)[0] is None
    w.advance(0.2)
    reason, _ = w.p.tick(w.now)
    assert reason == "no servo command for 0.5 s" and w.p.should_hold()


def test_port_loss_refuses_and_holds_once_it_is_back() -> None:
    w = World()
    w.alive("gait")
    w.owner("acquire", "gait")
    w.cmd(Q0)
    w.p.take_pending(w.now)
    w.p.on_port(True, w.now)
    assert w.p.pending is None and w.p.status()["port_lost"] is True
    assert _reason(w.cmd(Q0)) == "port_lost"
    w.p.on_port(False, w.now)
    w.advance(0.01)
    reason, _ = w.p.tick(w.now)
    assert reason == "servo port lost" and w.p.should_hold()


def test_stop_holds_and_refuses() -> None:
    w = World()
    w.alive("gait", "stabiliser")
    w.owner("acquire", "gait")
    w.p.begin_stop()
    assert w.p.tick(w.now)[0] == "stopping"
    assert _reason(w.cmd(Q0)) == "stopping"
    r = w.owner("acquire", "stabiliser")
    assert not r["granted"] and r["reason"] == "the driver is stopping"


def test_a_goal_beyond_the_servo_is_refused_and_restarts_the_stream() -> None:
    """The encoder's ValueError (a calibration offset beyond the servo's 300°) is a range
    refusal, and the refused goal does not become the slew reference."""
    def beyond(position, speeds) -> dict[int, bytes]:
        raise ValueError("servo angle 151° is outside the AX-18A's range")

    p = DriverPolicy(ENV, MODEL.servos.ids, beyond, has_imu=False, is_service_name=_is_name)
    p.on_alive("gait", True, 1.0)
    p.owner_request("acquire", "gait", 1.0)
    p.on_poll(Q0, [True] * 18, 1.0)
    p.tick(1.0)
    d = p.on_command({"position": Q0, "t": 1.0, "seq": 1, "source": "gait"}, 1.0)
    assert isinstance(d, Refused) and d.reason == "range" and "outside" in d.text
    assert p.stream_start


def test_a_command_stamped_before_its_sources_previous_one_is_refused() -> None:
    """Out of order (delayed past a newer one) is a replay, also across a hold, where the
    slew rule has no previous goal of the new stream to measure the stamp against."""
    w = gait_held_at_q0(t=3.0)
    late = [v + 0.05 for v in Q0]
    assert _reason(w.cmd(late, t=2.9)) == "replay"
    assert _reason(w.cmd(late, t=3.02)) == "accepted"
