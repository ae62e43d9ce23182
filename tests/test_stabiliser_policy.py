"""The stabiliser's pure policy (services/stabiliser/policy.py) on a fake clock.

Replies are played by the test, which also keeps the driver's view of who owns the
servos: every command the policy emits must come while the stabiliser owns them and the
gait has acknowledged its pause. Every failed step of the hand-over must fail closed
(no command after it, a hold asked for, one ``failed`` with the step, the gait not
resumed); a slip is unloaded and re-placed; a lost leg is never moved before it is
re-armed; every event validates against STABILISER_EVENT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import envelope, stability
from common import messages as msg
from common.kinematics import ik_body, tips_in_body
from common.model import LEG_NAMES, load_model
from common.rotations import rpy_to_matrix
from services.stabiliser import policy as pol
from services.stabiliser import trees as treelib
from services.stabiliser.plans import Recovery, TreeRecoveries
from services.stabiliser.recovery import RecoveryPlanner

MODEL = load_model("phantomx")
ENV = envelope.of_model(MODEL)
Q0 = np.asarray(treelib.c_init(MODEL), dtype=float)
IDS = MODEL.servos.ids
EVERYONE = ("gait", "driver", "monitor", "kinematics", "telemetry")


def state(joints: np.ndarray = Q0, cls: str = "critical", violations: tuple[str, ...] = (),
          support: tuple[bool, ...] = (True,) * 6, rpy: tuple[float, float, float] = (
              0.0, 0.0, 0.0), seq: int = 7, t: float = 0.0) -> dict[str, Any]:
    tips = tips_in_body(MODEL, joints)
    return {"v": 1, "t": t, "seq": seq, "servo_seq": 1000 + seq,
            "joints": [float(v) for v in joints], "rpy": list(rpy), "tips": tips.tolist(),
            "support": list(support), "com_projection": [0.0, 0.0, -0.1], "margin": 0.01,
            "class": cls, "violations": list(violations), "slip": [0.0] * 6}


class FakeRecoveries:
    """A recovery of ``n`` samples moving every joint by ``step`` rad (within v_max)."""

    def __init__(self, n: int = 10, step: float = 0.01, none: bool = False) -> None:
        self.n, self.step, self.none = n, step, none
        self.firsts: list[tuple[list[int], list[int]]] = []

    def _rec(self, m: dict, execution: str) -> Recovery:
        q = np.asarray(m["joints"], dtype=float)
        samples = q + self.step * np.arange(self.n)[:, None] / max(self.n - 1, 1)
        return Recovery(execution, samples, samples[-1].copy(), Q0.copy(), (0.0, 0.0))

    def first(self, m, slipping, lost, why):
        self.firsts.append((slipping, lost))
        if self.none:
            why.append("fake: nothing")
            return None
        return self._rec(m, "limp" if lost else "slip" if slipping else "body")

    def replace(self, m, legs, why):
        return self._rec(m, "limp")

    def with_path(self, rec, plan) -> None:
        raise AssertionError("not in path mode")

    def planned_fields(self, rec, plan, support):
        return {"nn_s": 0.001, "plan_s": 0.002, "fallback": False, "execution": rec.execution}


@dataclass
class World:
    """A policy, a clock, and the driver's and gait's side played by the test."""

    recoveries: Any = field(default_factory=FakeRecoveries)
    alive: tuple[str, ...] = EVERYONE
    off: bool = False
    now: float = 100.0
    actions: list[Any] = field(default_factory=list)
    open: dict[int, pol.Query] = field(default_factory=dict)
    owned: bool = False
    paused: bool = False
    gait_at_start: bool = False
    commands: list[pol.Command] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.p = pol.StabiliserPolicy(MODEL, None if self.off else self.recoveries)
        for s in self.alive:
            self.take(self.p.on_alive(s, True, self.now))

    # -- feeding the policy --------------------------------------------------------------

    def take(self, actions: list[Any]) -> list[Any]:
        for a in actions:
            self.actions.append(a)
            if isinstance(a, pol.Query):
                self.open[a.id] = a
                if a.fields.get("op") in ("release", "hold"):
                    self.owned = False  # whenever the driver gets to it: from now on
            elif isinstance(a, pol.Command):
                assert self.owned, "a command without the servos"
                assert self.paused or not self.gait_at_start, "a command over the gait"
                assert envelope.check_pose(ENV, list(a.position)) is None
                if self.commands:
                    prev = self.commands[-1]
                    dt = a.t - prev.t
                    assert dt > 0 and a.seq > prev.seq
                    speed = max(abs(x - y) for x, y in zip(a.position, prev.position,
                                                           strict=True)) / dt
                    assert speed <= pol.StabiliserPolicy.speed(MODEL) * 1.001 or dt > 0.1
                self.commands.append(a)
            elif isinstance(a, pol.Event):
                self.events.append(msg.STABILISER_EVENT.check({"v": 1, **a.fields}))
                if a.fields["event"] == "critical":  # a new recovery: nothing granted yet
                    self.paused, self.gait_at_start = False, "gait" in self.p.alive
            elif isinstance(a, pol.PlanPath):
                self.open_plan = a
        return actions

    def tick(self) -> list[Any]:
        out: list[Any] = []
        for _ in range(100):
            if self.p.next_deadline() > self.now:
                break
            got = self.take(self.p.tick(self.now))
            out += got
            if not got:
                break
        return out

    def state(self, **kw: Any) -> list[Any]:
        kw.setdefault("t", self.now)
        out = self.take(self.p.on_state(state(**kw), self.now, self.now))
        return out + self.tick()

    def advance(self, dt: float, step: float = 0.005) -> list[Any]:
        out: list[Any] = []
        end = self.now + dt
        while self.now < end - 1e-12:
            self.now = min(end, self.now + step)
            out += self.tick()
        return out

    def stream(self, limit: float = 10.0) -> None:
        """Advance until the stream is over."""
        end = self.now + limit
        while self.p.phase is pol.Phase.STREAMING and self.now < end:
            self.advance(0.02)
        assert self.p.phase is not pol.Phase.STREAMING

    def query(self, what: str) -> pol.Query:
        for q in self.open.values():
            if q.fields.get("op", "torque" if q.key == "torque" else None) == what:
                return q
        raise AssertionError(f"no open {what} query: {list(self.open.values())}")

    def has_query(self, what: str) -> bool:
        return any(q.fields.get("op", "torque" if q.key == "torque" else None) == what
                   for q in self.open.values())

    def answer(self, what: str, reply: dict | None = None, error: str | None = None
               ) -> list[Any]:
        q = self.query(what)
        del self.open[q.id]
        # Only answers the policy still awaits count (a late grant is cleared by the hold
        # that follows every failure).
        if reply is not None and q.id in self.p.pending:
            if what == "pause":
                self.paused = reply.get("mode") == "paused"
            elif what == "acquire":
                self.owned = reply["granted"]
        out = self.take(self.p.on_reply(q.id, reply, error, self.now))
        return out + self.tick()

    # -- the usual replies -------------------------------------------------------------

    def pause_ok(self) -> list[Any]:
        return self.answer("pause", {"mode": "paused", "owner": "stabiliser",
                                     "servos": "not_owned"})

    def acquire_ok(self) -> list[Any]:
        return self.answer("acquire", {"owner": "stabiliser", "granted": True,
                                       "reason": "granted"})

    def release_ok(self) -> list[Any]:
        return self.answer("release", {"owner": "", "granted": True, "reason": "released"})

    def names(self) -> list[str]:
        return [e["event"] for e in self.events]

    def ops(self) -> list[str]:
        return [q.fields.get("op", "torque") for q in self.actions if isinstance(q, pol.Query)]


def hand_over(w: World, **kw: Any) -> None:
    """Trigger, pause and acquire: the recovery is streaming afterwards."""
    w.state(**kw)
    w.pause_ok()
    w.acquire_ok()


# --- the hand-over ------------------------------------------------------------------------


def test_a_recovery_pauses_acquires_streams_and_hands_back_in_order() -> None:
    w = World()
    out = w.state(violations=("roll",))
    assert isinstance(out[0], pol.Query) and out[0].fields == {"op": "pause"}
    assert w.names() == ["critical"] and not w.commands
    assert any(isinstance(a, pol.PlanPath) for a in out)  # p_s is planned meanwhile
    w.pause_ok()
    assert w.ops() == ["pause", "acquire"] and not w.commands
    w.acquire_ok()
    assert len(w.commands) == 1 and w.names()[-1] == "executing"
    np.testing.assert_allclose(w.commands[0].position, Q0)
    w.advance(0.3)
    assert len(w.commands) == 10
    assert [c.t - w.commands[0].t for c in w.commands] == pytest.approx(
        [k / pol.COMMAND_RATE for k in range(10)])
    w.take(w.p.on_path(w.open_plan.id, object(), None, w.now))
    assert "planned" in w.names()
    w.state(cls="stable", seq=8)
    assert w.names()[-1] == "recovered"
    w.release_ok()
    q = w.query("set_nominal")
    assert q.fields["joints"] == pytest.approx(list(Q0 + 0.01))
    assert q.fields["nominal"] == pytest.approx(list(Q0)) and q.fields["level"] is True
    assert "swing_first" not in q.fields  # no foot slipped: the gait goes on as it was
    w.answer("set_nominal", {"mode": "paused"})
    w.answer("resume", {"mode": "idle"})
    assert w.ops() == ["pause", "acquire", "release", "set_nominal", "resume"]
    assert w.p.phase is pol.Phase.IDLE and w.p.counts["recovered"] == 1
    ex = next(e for e in w.events if e["event"] == "executing")
    assert ex["latency_s"] == pytest.approx(0.0) and ex["trigger_seq"] == 7
    assert ex["trigger_servo_seq"] == 1007 and ex["execution"] == "body"
    # Cooling down: the next critical state is not acted on at once.
    w.state(seq=9)
    assert w.ops()[-1] == "resume"


def test_the_stream_keeps_the_load_the_servos_carry_on_the_legs_it_keeps_down() -> None:
    """The acquire reply says the servos hold goals 0.05 rad off where they stand (the
    compliance carrying the body): the stream keeps that offset on the support legs, so
    its first goal is the one already held and the body does not drop; the slipping leg
    (lifted by the recovery) and a leg in the air carry none."""
    w = World()
    load = np.zeros((6, 3))
    load[:, 1], load[:, 2] = 0.05, -0.04  # femurs and tibiae sag under the body
    load[4] = 0.0  # rear_left is in the air: no load
    w.state(violations=("slip.front_right",), support=(True,) * 4 + (False, True))
    w.pause_ok()
    w.answer("acquire", {"owner": "stabiliser", "granted": True, "reason": "granted",
                         "goal": [float(v) for v in Q0 + load.reshape(18)],
                         "position": [float(v) for v in Q0]})
    w.advance(0.3)
    first = np.asarray(w.commands[0].position).reshape(6, 3)
    expect = Q0.reshape(6, 3) + load
    expect[1] = Q0.reshape(6, 3)[1]  # the slipping leg: lifted, no load kept
    np.testing.assert_allclose(first, expect, atol=1e-12)
    last = np.asarray(w.commands[-1].position).reshape(6, 3)
    np.testing.assert_allclose(last[0] - first[0], 0.01, atol=1e-12)  # the plan, plus it


def test_without_a_gait_it_acquires_at_once_and_hands_back_without_resuming() -> None:
    w = World(alive=("driver", "monitor"))
    w.state()
    assert w.ops() == ["acquire"]
    w.acquire_ok()
    assert w.commands
    w.advance(0.3)
    w.state(cls="stable", seq=8)
    w.release_ok()
    assert w.ops() == ["acquire", "release"] and w.p.phase is pol.Phase.IDLE


def test_acquire_is_retried_while_the_gait_releases() -> None:
    w = World()
    w.state()
    w.pause_ok()
    refused = {"owner": "gait", "granted": False, "reason": "owned by 'gait'"}
    for _ in range(3):
        w.answer("acquire", refused)
        assert not w.has_query("acquire") and not w.commands
        w.advance(pol.ACQUIRE_RETRY_S)
    w.acquire_ok()
    assert w.commands and w.ops().count("acquire") == 4


def test_a_gait_not_seen_yet_that_owns_the_servos_is_paused_first() -> None:
    """The first critical state came before the gait's liveliness: the stabiliser asks
    for the servos at once, the driver says the gait owns them, and the gait is paused
    before anything moves."""
    w = World(alive=("driver", "monitor"))
    w.state(violations=("roll",))
    assert w.ops() == ["acquire"]
    w.answer("acquire", REFUSED)
    assert w.ops() == ["acquire", "pause"] and not w.commands
    w.pause_ok()
    w.acquire_ok()
    assert w.commands and w.names()[-1] == "executing"
    w.advance(0.3)
    w.state(cls="stable", seq=8)
    w.release_ok()
    w.answer("set_nominal", {"mode": "paused"})
    w.answer("resume", {"mode": "idle"})  # and handed back to it
    assert w.ops()[-3:] == ["release", "set_nominal", "resume"]


def test_a_stale_critical_state_is_not_acted_on() -> None:
    w = World()
    out = w.take(w.p.on_state(state(), w.now - 0.5, w.now))
    assert out == [] and w.p.phase is pol.Phase.IDLE


# --- failing closed ------------------------------------------------------------------------

REFUSED = {"owner": "gait", "granted": False, "reason": "owned by 'gait'"}


def _to_step(w: World, step: str) -> None:
    """Run a recovery up to where ``step`` is asked."""
    w.state()
    if step == "pause":
        return
    w.pause_ok()
    if step == "acquire":
        return
    w.acquire_ok()
    w.advance(0.3)
    if step == "torque":
        return
    w.state(cls="stable", seq=8)
    if step == "release":
        return
    w.release_ok()
    if step == "set_nominal":
        return
    w.answer("set_nominal", {"mode": "paused"})


FAILURES = {
    "no reply": lambda w, s: w.answer(s, None, "no reply (nothing answers the query)"),
    "error": lambda w, s: w.answer(s, None, "access denied"),
    "timeout": lambda w, s: w.advance(3.0),
    "refused": lambda w, s: (w.answer(s, {"mode": "walking"}) if s in ("pause",) else
                             w.answer(s, REFUSED) if s in ("acquire", "release") else
                             w.advance(0.6) if s == "acquire" else w.answer(s, None, "refused")),
}


@pytest.mark.parametrize("step", ["pause", "acquire", "release", "set_nominal", "resume"])
@pytest.mark.parametrize("how", sorted(FAILURES))
def test_every_failed_step_fails_closed(step: str, how: str) -> None:
    w = World()
    _to_step(w, step)
    if step == "resume":
        assert w.has_query("resume")
    n_cmd = len(w.commands)
    ops_before = len(w.ops())
    if how == "refused" and step == "acquire":
        # Refused until the retries run out (the gait never releases).
        for _ in range(200):
            if not w.has_query("acquire"):
                w.advance(pol.ACQUIRE_RETRY_S)
                if not w.has_query("acquire"):
                    break
            w.answer("acquire", REFUSED)
    else:
        FAILURES[how](w, step)
    w.advance(3.0)
    failed = [e for e in w.events if e["event"] == "failed"]
    assert len(failed) == 1, w.events
    assert failed[0]["step"] == step and failed[0]["hold"] is True
    assert failed[0]["reason"].startswith(f"{step}:")
    assert len(w.commands) == n_cmd  # nothing streamed after the failure
    later = w.ops()[ops_before:]
    assert "hold" in later and "resume" not in later[later.index("hold"):]
    assert w.p.phase is pol.Phase.IDLE and not w.p.owned
    if step in ("pause", "acquire"):
        assert not w.commands  # nothing was ever streamed over the gait


def test_the_re_arm_failing_holds_and_leaves_the_gait_paused() -> None:
    w = World()
    hand_over(w, violations=("servo.2.overload", "servo.2.limp"))
    w.stream()
    assert w.has_query("torque")
    w.answer("torque", {"enabled": True, "unconfirmed_ids": [], "alarmed_ids": [2]})
    failed = [e for e in w.events if e["event"] == "failed"]
    assert len(failed) == 1 and failed[0]["step"] == "torque" and "[2]" in failed[0]["reason"]
    assert w.ops()[-1] == "hold" and "resume" not in w.ops()
    assert [e["event"] for e in w.events][-2:] == ["rearmed", "failed"]


def test_no_recovery_found_fails_closed_before_anything_moves() -> None:
    w = World(recoveries=FakeRecoveries(none=True))
    w.state()
    failed = [e for e in w.events if e["event"] == "failed"]
    assert len(failed) == 1 and failed[0]["step"] == "plan" and "fake: nothing" in failed[0][
        "reason"]
    assert w.ops() == ["pause", "hold"]
    w.pause_ok()  # the late answer changes nothing
    assert w.ops() == ["pause", "hold"] and not w.commands


def test_a_recovery_outside_the_safe_ranges_is_never_streamed() -> None:
    w = World(recoveries=FakeRecoveries(step=2.0))  # the coxas end beyond ±60°
    w.state()
    w.pause_ok()
    failed = [e for e in w.events if e["event"] == "failed"]
    assert len(failed) == 1 and failed[0]["step"] == "plan" and "safe range" in failed[0][
        "reason"]
    assert not w.commands and w.ops()[-1] == "hold"


@pytest.mark.parametrize("who", ["driver", "monitor"])
def test_losing_the_driver_or_the_monitor_mid_stream_stops_it(who: str) -> None:
    w = World()
    hand_over(w)
    w.advance(0.05)
    n = len(w.commands)
    assert 0 < n < 10
    w.take(w.p.on_alive(who, False, w.now))
    w.advance(1.0)
    assert len(w.commands) == n
    failed = [e for e in w.events if e["event"] == "failed"]
    assert len(failed) == 1 and failed[0]["step"] == who
    assert failed[0]["hold"] is (who == "monitor")  # nobody to ask without a driver


def test_a_recovery_that_does_not_settle_is_tried_again_then_handed_back() -> None:
    w = World()
    hand_over(w)
    w.advance(0.2 + pol.BODY_SETTLE_S + 0.05)
    assert sum(e["event"] == "executing" for e in w.events) == 2  # attempt 2
    assert w.events[-1]["attempt"] == 2
    w.advance(0.2 + pol.BODY_SETTLE_S + 0.05)
    failed = [e for e in w.events if e["event"] == "failed"]
    assert len(failed) == 1 and failed[0]["step"] == "settle" and failed[0]["hold"] is False
    w.release_ok()
    assert w.has_query("set_nominal")  # handed back: the hand-over itself did not fail


def test_a_later_attempt_catches_a_changed_offset_up_at_the_stream_speed() -> None:
    """Attempt 1 lifts the slipping leg (no load kept on it); attempt 2 keeps every leg
    down, so that leg's carried load returns: it comes back at the stream's speed, not in
    one step (World checks the speed of every command)."""
    w = World()
    load = np.tile([0.0, 0.15, -0.15], 6)
    w.state(violations=("slip.front_right",))
    w.pause_ok()
    w.answer("acquire", {"owner": "stabiliser", "granted": True, "reason": "granted",
                         "goal": [float(v) for v in Q0 + load],
                         "position": [float(v) for v in Q0]})
    w.advance(0.1)
    w.state(violations=("roll",), seq=8)  # the foot has stopped; the body is still tilted
    w.advance(0.2 + pol.BODY_SETTLE_S + 0.05)
    assert sum(e["event"] == "executing" for e in w.events) == 2
    w.stream()
    q = np.asarray([c.position for c in w.commands])
    step = pol.StabiliserPolicy.speed(MODEL) / pol.COMMAND_RATE
    assert np.max(np.abs(np.diff(q, axis=0))) <= step + 1e-9  # across the attempts too
    last = np.asarray(w.commands[-1].position).reshape(6, 3)
    np.testing.assert_allclose(last[1] - Q0.reshape(6, 3)[1], 0.01 + load.reshape(6, 3)[1],
                               atol=1e-9)  # caught up before the stream ended


def test_off_only_observes() -> None:
    w = World(off=True)
    w.state(violations=("slip.front_left",))
    assert w.names() == ["critical", "observed"] and not w.ops()
    assert w.events[0]["slipping"] == [0]


def test_torque_off_at_power_on_is_not_a_fault() -> None:
    w = World()
    w.state(violations=tuple(f"servo.{i}.limp" for i in IDS))
    assert not w.actions[len(EVERYONE):] and w.p.phase is pol.Phase.IDLE
    # One servo in alarm among them is a fault.
    w.state(violations=(*(f"servo.{i}.limp" for i in IDS), "servo.5.overload"))
    assert w.names() == ["critical"]


def test_triggers_name_the_slipping_and_the_lost_legs() -> None:
    t = pol.analyse(MODEL, ["slip.middle_right", "servo.8.overload", "servo.8.limp",
                            "servo.99.limp", "slip.nowhere", "roll", "servo.x.limp"])
    leg = IDS.index(8) // 3
    assert t.slipping == [3] and t.lost == [leg] and t.lost_ids == [8] and not t.torque_off


# --- slips and lost legs with the real planners ----------------------------------------


@pytest.fixture(scope="module")
def recoveries() -> TreeRecoveries:
    trees = treelib.build_trees(MODEL, treelib.stability_validity(MODEL), [(0.0, 0.0)],
                                treelib.TreeParams(nodes=60, roots=2), seed=1, progress=False)
    return TreeRecoveries(MODEL, RecoveryPlanner(MODEL, trees),
                          pol.StabiliserPolicy.speed(MODEL), pol.COMMAND_RATE)


def tripod_state(slip: tuple[int, float, float] | None = None, rpy=(0.03, -0.04, 0.0)
                 ) -> tuple[np.ndarray, np.ndarray, tuple[bool, ...]]:
    """Joints with the tripod FL, MR, RL on flat ground (z = −h in the level frame), the
    other legs 3 cm up, the body tilted by ``rpy``; ``slip`` = (leg, dx, dy)."""
    tips_l = np.asarray(MODEL.nominal_tips, dtype=float).copy()
    air = (1, 2, 5)
    tips_l[list(air), 2] += 0.03
    if slip is not None:
        tips_l[slip[0], :2] += slip[1:]
    q, ok = ik_body(MODEL, tips_l @ np.asarray(rpy_to_matrix(rpy)))
    assert ok.all()
    support = tuple(i not in air for i in range(6))
    return q, tips_l, support


def test_a_slip_is_unloaded_and_re_placed(recoveries: TreeRecoveries) -> None:
    rpy = (0.03, -0.04, 0.0)
    q, _tips_l, support = tripod_state((0, 0.02, 0.015), rpy)
    w = World(recoveries=recoveries)
    hand_over(w, joints=q, violations=("slip.front_left",), support=support, rpy=rpy)
    w.stream()
    ex = next(e for e in w.events if e["event"] == "executing")
    assert ex["execution"] == "slip" and ex["slipping"] == [0]
    qs = np.array([c.position for c in w.commands])
    tips = tips_in_body(MODEL, qs)
    r = np.asarray(rpy_to_matrix(rpy))
    # The slipping foot's height above the ground in the level frame: it is lifted only
    # after the legs in the air are down, and ends at c_init's x, y on the ground.
    z0 = (tips[:, 0] @ r.T)[:, 2]
    up = int(np.argmax(z0 > z0[0] + 0.01))
    assert up > 0, "the slipping foot was never lifted"
    air_z = (tips[:up + 1, [1, 2, 5]] @ r.T)[..., 2]
    assert np.all(air_z[-1] < air_z[0] - 0.025)  # the air legs were put down first
    nominal = tips_in_body(MODEL, treelib.c_init(MODEL))
    np.testing.assert_allclose(tips[-1, 0, :2], nominal[0, :2], atol=2e-3)
    fin = stability.classify(MODEL, qs[-1], np.zeros(3), np.ones(6, dtype=bool))
    assert fin.cls == "stable"
    w.state(cls="stable", seq=8, joints=qs[-1])
    assert w.names()[-1] == "recovered"
    w.release_ok()
    # Walking resumes with the slipped foot's swing (off the ground it slipped on).
    assert w.query("set_nominal").fields["swing_first"] == [0]


def test_a_lost_leg_is_never_loaded_then_re_armed_and_re_placed(
        recoveries: TreeRecoveries) -> None:
    rpy = (0.02, 0.03, 0.0)
    q, _, support = tripod_state(None, rpy)
    leg = 4  # rear_left, in the tripod: its femur servo shut down
    femur = IDS[3 * leg + 1]
    violations = (f"servo.{femur}.overload", f"servo.{femur}.limp")
    w = World(recoveries=recoveries)
    hand_over(w, joints=q, violations=violations, support=support, rpy=rpy)
    w.stream()
    ex = next(e for e in w.events if e["event"] == "executing")
    assert ex["execution"] == "limp" and ex["lost"] == [leg]
    qs = np.array([c.position for c in w.commands])
    np.testing.assert_array_equal(qs[:, 3 * leg:3 * leg + 3],
                                  np.repeat(q[None, 3 * leg:3 * leg + 3], len(qs), axis=0))
    # The other five stand it: every leg but the lost one down, statically stable.
    five = np.ones(6, dtype=bool)
    five[leg] = False
    assert stability.classify(MODEL, qs[-1], np.zeros(3), five).cls != "unstable"
    assert w.has_query("torque") and w.query("torque").fields == {"enable": True}
    n = len(w.commands)
    w.answer("torque", {"enabled": True, "unconfirmed_ids": [], "alarmed_ids": []})
    assert w.names()[-1] == "rearmed" and len(w.commands) == n
    # A state that still shows it limp (from before the re-arm) does not start the re-place.
    w.state(joints=qs[-1], violations=violations, support=tuple(five), seq=9)
    assert len(w.commands) == n
    w.advance(0.01)
    w.state(joints=qs[-1], violations=(), support=tuple(five), seq=10)
    w.stream()
    moved = np.array([c.position for c in w.commands[n:]])
    assert len(moved) > 1 and np.ptp(moved[:, 3 * leg:3 * leg + 3], axis=0).max() > 0.05
    nominal = tips_in_body(MODEL, treelib.c_init(MODEL))
    np.testing.assert_allclose(tips_in_body(MODEL, moved[-1])[leg, :2], nominal[leg, :2],
                               atol=2e-3)
    w.state(cls="stable", seq=11, joints=moved[-1])
    rec = w.events[-1]
    assert rec["event"] == "recovered" and rec["rearmed"] == [femur] and leg in rec["placed"]


def test_a_re_armed_leg_pushed_past_its_safe_range_starts_from_the_nearest_safe_angle(
        recoveries: TreeRecoveries) -> None:
    q = Q0.copy()
    leg = 4
    q[3 * leg] = ENV.ranges[3 * leg][1] + 0.1  # the limp coxa was pushed past +60°
    m = state(joints=q, cls="critical")
    why: list[str] = []
    rec = recoveries.replace(m, [leg], why)
    assert rec is not None, why
    lo, hi = ENV.ranges[3 * leg]
    assert lo <= rec.samples[0, 3 * leg] <= hi and abs(rec.samples[0, 3 * leg] - q[3 * leg]) < 0.2
    np.testing.assert_allclose(rec.samples[0, :3 * leg], q[:3 * leg])  # the others as measured
    assert leg in rec.placed


def test_a_lost_leg_is_not_rescued_by_motions_that_would_load_it(
        recoveries: TreeRecoveries) -> None:
    """Four legs lost: no recovery keeps them unloaded, and nothing else is tried."""
    q, _, support = tripod_state()
    lost = [IDS[3 * leg + 1] for leg in (0, 2, 3, 4)]
    w = World(recoveries=recoveries)
    w.state(joints=q, support=support, violations=tuple(f"servo.{i}.limp" for i in lost))
    failed = [e for e in w.events if e["event"] == "failed"]
    assert len(failed) == 1 and failed[0]["step"] == "plan" and not w.commands


# --- the inputs fuzzed -------------------------------------------------------------------

VIOLATIONS = st.sampled_from(
    ["roll", "pitch", "support_polygon", *(f"slip.{n}" for n in LEG_NAMES),
     *(f"servo.{i}.{k}" for i in IDS[:6] for k in ("overload", "limp")), "servo.999.limp",
     "slip.", "servo..limp", "x" * 50])
STEPS = st.one_of(
    st.tuples(st.just("state"), st.sampled_from(msg.CLASSES), st.lists(VIOLATIONS, max_size=4),
              st.lists(st.booleans(), min_size=6, max_size=6)),
    st.tuples(st.just("alive"), st.sampled_from([*EVERYONE, "stabiliser", "other"]),
              st.booleans()),
    st.tuples(st.just("reply"), st.integers(0, 5), st.sampled_from(
        ["ok", "refused", "error", "none", "walking", "alarmed"])),
    st.tuples(st.just("time"), st.floats(0.0, 0.7)),
    st.tuples(st.just("path"), st.booleans()),
)


def _reply(q: pol.Query, kind: str) -> tuple[dict | None, str | None]:
    if kind in ("error", "none"):
        return None, "error" if kind == "error" else "no reply"
    if q.key == "torque":
        return {"enabled": True, "unconfirmed_ids": [],
                "alarmed_ids": list(IDS[:2]) if kind == "alarmed" else []}, None
    if q.key == "gait":
        return {"mode": "walking" if kind == "walking" else "paused"}, None
    granted = kind not in ("refused", "walking")
    return {"owner": "stabiliser" if granted else "gait", "granted": granted,
            "reason": "r"}, None


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(steps=st.lists(STEPS, min_size=1, max_size=40))
def test_fuzzed_inputs_never_command_without_the_servos(steps: list[tuple]) -> None:
    """States, liveliness, replies and time in any order: no exception, every command
    inside the envelope while the (test's) driver has the servos granted to the
    stabiliser and the gait is paused (World.take asserts both)."""
    w = World()
    for step in steps:
        kind = step[0]
        if kind == "state":
            w.state(cls=step[1], violations=tuple(step[2]), support=tuple(step[3]),
                    seq=len(w.actions) + 1)
        elif kind == "alive":
            w.take(w.p.on_alive(step[1], step[2], w.now))
            if step[1] == "driver" and not step[2]:
                w.owned = False  # a new driver owes nobody anything
        elif kind == "time":
            w.advance(step[1], step=0.02)
        elif kind == "path" and hasattr(w, "open_plan"):
            w.take(w.p.on_path(w.open_plan.id, object() if step[1] else None, "x", w.now))
        elif kind == "reply" and w.open:
            q = sorted(w.open.values(), key=lambda q: q.id)[step[1] % len(w.open)]
            what = q.fields.get("op", "torque" if q.key == "torque" else "")
            reply, error = _reply(q, step[2])
            w.answer(what, reply, error)
    # Whatever happened, it ends idle or still working on one recovery, never stuck
    # owning the servos without a step in flight or a deadline.
    w.advance(10.0, step=0.05)
    for q in list(w.open.values()):
        what = q.fields.get("op", "torque" if q.key == "torque" else "")
        w.answer(what, None, "no reply")
        w.advance(5.0, step=0.05)
    assert w.p.phase is pol.Phase.IDLE or w.p.next_deadline() < math.inf


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(sigma=st.sampled_from([0.0, 0.02, 0.1, 0.4]), seed=st.integers(0, 2**31),
       support=st.lists(st.booleans(), min_size=6, max_size=6),
       violations=st.lists(VIOLATIONS, max_size=3),
       tilt=st.floats(-0.4, 0.4), cls=st.sampled_from(["critical", "unstable"]))
def test_fuzzed_states_with_the_real_planners(recoveries: TreeRecoveries, sigma: float,
                                              seed: int, support: list[bool],
                                              violations: list[str], tilt: float,
                                              cls: str) -> None:
    """Any state the schema lets through, planned for by the real planners (p_s
    included): no exception, and whatever is streamed stays in the envelope within the
    speed limit (World.take)."""
    rng = np.random.default_rng(seed)
    q = np.clip(Q0 + rng.normal(0.0, sigma, 18), -3.1, 3.1)
    w = World(recoveries=recoveries)
    w.state(joints=q, cls=cls, violations=tuple(violations), support=tuple(support),
            rpy=(tilt, -tilt / 2, 0.0))
    if w.p.ep is None:
        return  # failed closed at once (or nothing to do): World checked the events
    plan = w.open_plan
    w.take(w.p.on_path(plan.id, recoveries.plan_path(plan.joints, plan.inclination,
                                                     plan.support), None, w.now))
    if w.has_query("pause"):
        w.pause_ok()
    if w.has_query("acquire"):
        w.acquire_ok()
    w.advance(6.0, step=0.02)


def test_on_a_steep_slope_the_recovery_keeps_the_gaits_tilt_and_hands_it_back(
        recoveries: TreeRecoveries) -> None:
    # The state says the orientation limits are taken about the gait's tilt (7.2° nose up
    # on 20°): the recovery turns the body to that tilt, not level, and the gait is told
    # it stands at it (set_nominal tilt), with c_init of the slope as the tilted body sees it.
    from tests.slope_states import mid_stride_on_a_slope

    st = mid_stride_on_a_slope(MODEL, 20.0)
    slope, tilt, rpy, q = st.slope, st.tilt, st.rpy, st.joints
    w = World(recoveries=recoveries)
    m = state(joints=q, violations=("orientation.roll",), rpy=rpy)
    m["tilt"] = list(tilt)
    m["relaxed"] = ["orientation.pitch"]
    w.take(w.p.on_state(msg.STATE.check(m), w.now, w.now))
    w.tick()
    w.pause_ok()
    w.acquire_ok()
    w.stream()
    ex = next(e for e in w.events if e["event"] == "executing")
    assert ex["execution"] == "body"
    qs = np.array([c.position for c in w.commands])
    fin = stability.classify(MODEL, qs[-1], (tilt[0], tilt[1], 0.0), np.ones(6, dtype=bool),
                             tilt=tilt)
    assert fin.cls == "stable"
    w.state(cls="stable", seq=8, joints=qs[-1])
    w.release_ok()
    q_nom = w.query("set_nominal").fields
    assert q_nom["tilt"] == pytest.approx(list(tilt))
    incl = recoveries.inclination(m)
    assert incl == pytest.approx((0.0, -slope), abs=math.radians(1.0))
    np.testing.assert_allclose(q_nom["nominal"],
                               treelib.c_init(MODEL, incl[0] - tilt[0], incl[1] - tilt[1]),
                               atol=1e-9)
    msg.GAIT_CONTROL.check(q_nom)


def test_a_slip_during_a_recovery_makes_it_plan_again_at_once_from_that_state() -> None:
    # A feet-fixed recovery keeps every support foot loaded; a foot that starts sliding
    # under it would stay loaded to the end (its femur at the Torque Limit latches the
    # overload): the recovery is planned again from that state, the servos kept, and
    # the next stream goes on from where the servos are.
    rec = FakeRecoveries(n=40, step=0.05)
    w = World(recoveries=rec)
    hand_over(w, violations=("orientation.roll",))
    w.advance(0.205)  # 5 ms after a goal: the next stream's first is a period after it
    sent = len(w.commands)
    assert w.p.phase is pol.Phase.STREAMING and rec.firsts == [([], [])]
    out = w.state(violations=("slip.front_left",), seq=8)
    w.advance(0.03)
    assert w.commands[sent].t - w.commands[sent - 1].t == pytest.approx(1 / pol.COMMAND_RATE)
    said = "front_left slipping or at its Torque Limit during the recovery"
    assert any(isinstance(a, pol.Log) and said in a.text for a in out)
    assert rec.firsts == [([], []), ([0], [])]
    assert w.ops() == ["pause", "acquire"]  # no new hand-over: the servos are kept
    w.stream()
    assert len(w.commands) > sent  # the new stream went out (the World checks the speed)
    ex = [e for e in w.events if e["event"] == "executing"]
    assert [e["execution"] for e in ex] == ["body", "slip"]
    # A foot the recovery is already unloading, or a state without a new slip: nothing.
    before = list(rec.firsts)
    w.state(violations=("slip.front_left",), seq=9)
    w.state(violations=("orientation.roll",), seq=10)
    assert rec.firsts == before


def test_replans_during_one_recovery_are_bounded() -> None:
    rec = FakeRecoveries(n=200, step=0.05)
    w = World(recoveries=rec)
    hand_over(w, violations=("orientation.roll",))
    for seq, leg in enumerate(LEG_NAMES[:4], start=8):
        w.advance(0.05)
        w.state(violations=(f"slip.{leg}",), seq=seq)
    assert len(rec.firsts) == 1 + pol.MAX_REPLANS


def test_a_leg_at_its_torque_limit_is_unloaded_like_a_slipping_one() -> None:
    femur = MODEL.servos.ids[4]  # front_right's femur
    trig = pol.analyse(MODEL, [f"servo.{femur}.saturated", "orientation.pitch"])
    assert trig.saturated == [1] and trig.slipping == [] and trig.lost == []
    assert trig.unload == [1]
    # a lost leg is never unloaded by lifting it: it is left alone
    both = pol.analyse(MODEL, [f"servo.{femur}.saturated", f"servo.{femur}.overload"])
    assert both.lost == [1] and both.unload == []
    rec = FakeRecoveries()
    w = World(recoveries=rec)
    hand_over(w, violations=(f"servo.{femur}.saturated",))
    assert rec.firsts == [([1], [])]
    w.stream()
    w.state(cls="stable", seq=8)
    w.release_ok()
    assert w.query("set_nominal").fields["swing_first"] == [1]
    # during another recovery, a femur reaching its limit makes it plan again
    rec2 = FakeRecoveries(n=40, step=0.05)
    w2 = World(recoveries=rec2)
    hand_over(w2, violations=("orientation.pitch",))
    w2.advance(0.1)
    w2.state(violations=(f"servo.{femur}.saturated",), seq=8)
    assert rec2.firsts == [([], []), ([1], [])]


def _recover(w: World, violations: tuple[str, ...], seq: int) -> dict:
    """One whole recovery from a critical state to the hand-back; its recovered event."""
    hand_over(w, violations=violations, seq=seq)
    w.stream()
    w.state(cls="stable", seq=seq + 1)
    rec = w.events[-1]
    assert rec["event"] == "recovered", w.names()
    w.release_ok()
    w.answer("set_nominal", {"mode": "paused"})
    return rec


def test_a_cause_that_comes_back_after_each_hand_back_leaves_the_gait_paused() -> None:
    """The long robot's middle femur saturating again about a second after each hand-back
    (the stance the recovery left it in): recovered every time, the gait resumed twice,
    then left paused where the recovery made it stable; an unrelated or late trigger
    starts the count again."""
    femur = MODEL.servos.ids[7]  # middle_left's femur
    w = World()
    sat = (f"servo.{femur}.saturated",)
    seq = 10
    for n in range(pol.MAX_RECURRENCES):
        rec = _recover(w, sat, seq)
        assert rec["recurrence"] == n and rec["resumed"] is True
        w.answer("resume", {"mode": "walking"})
        w.advance(1.0)  # back within RECUR_S
        seq += 10
    rec = _recover(w, sat, seq)
    assert rec["recurrence"] == pol.MAX_RECURRENCES and rec["resumed"] is False
    assert not w.has_query("resume") and w.p.phase is pol.Phase.IDLE
    assert any(isinstance(a, pol.Log) and "left paused" in a.text for a in w.actions)
    resumes = w.ops().count("resume")
    assert resumes == pol.MAX_RECURRENCES
    # the operator resumes: the count starts again
    w.advance(1.0)
    assert _recover(w, sat, seq + 10)["recurrence"] == 0
    w.answer("resume", {"mode": "walking"})
    # later than RECUR_S, or another leg: not the same cause
    w.advance(pol.RECUR_S + 0.5)
    assert _recover(w, sat, seq + 20)["recurrence"] == 0
    w.answer("resume", {"mode": "walking"})
    w.advance(1.0)
    other = (f"servo.{MODEL.servos.ids[4]}.saturated",)  # front_right's femur
    assert _recover(w, other, seq + 30)["recurrence"] == 0


def test_commands_yield_at_a_servos_torque_limit_instead_of_pushing_on() -> None:
    """A joint whose servo state shows it at the AX's Torque Limit, pushing the way the
    stream goes on asking, is held back towards where it stands (compliance.LoadGovernor):
    its error shrinks every command instead of holding the overload timer's condition;
    the other joints stream as planned, and the log says which servo yields, once."""
    rec = FakeRecoveries(n=60, step=0.3)  # every joint moving +0.3 rad over 1.2 s
    w = World(recoveries=rec)
    hand_over(w, violations=("orientation.roll",))
    w.advance(0.2)
    femur = 4  # front_right's femur
    held = np.asarray(w.commands[-1].position)
    present = held.copy()
    present[femur] -= 0.12  # 7° below its goal, at its limit
    load = [0.0] * 18
    load[femur] = 0.96
    logs: list[Any] = []
    for k in range(10):
        servo = {"t": w.now, "seq": 100 + k, "position": [float(v) for v in present],
                 "load": list(load), "goal": [float(v) for v in w.commands[-1].position]}
        logs += w.take(w.p.on_servo_state(servo, w.now, w.now))
        before = len(w.commands)
        logs += w.advance(0.02)
        sent = [c for c in w.commands[before:]]
        assert sent
        err = sent[-1].position[femur] - present[femur]
        plan = rec.firsts and w.p.ep.last[femur] - present[femur]
        assert err < 0.12 * 0.8 ** (k + 1) + 1e-9 < plan  # shrinking, below the plan
        others = [j for j in range(18) if j != femur]
        assert np.allclose(np.asarray(sent[-1].position)[others], w.p.ep.last[others])
    said = [a for a in logs if isinstance(a, pol.Log) and "Torque Limit" in a.text]
    assert len(said) == 1 and str(IDS[femur]) in said[0].text
    # a servo state older than SERVO_STALE_S says nothing about now: the plan goes out
    w.advance(pol.SERVO_STALE_S + 0.02)
    before = len(w.commands)
    w.advance(0.04)
    assert np.allclose(w.commands[-1].position, w.p.ep.last) and len(w.commands) > before
    # lifting that leg (a command the other way) is never held back
    g = w.p.governor
    q = present.copy()
    q[femur] -= 0.3
    out = g.apply(q, np.asarray(w.commands[-1].position), present, np.asarray(load))
    assert out[femur] == pytest.approx(q[femur])


def test_a_stream_ends_only_once_the_governor_lets_its_last_sample_out() -> None:
    """A joint the governor holds back at the end of the plan gets the last sample again
    each period (an outside push that ends lets it reach it) — for GOVERN_TAIL_S at most."""
    rec = FakeRecoveries(n=5, step=0.2)
    w = World(recoveries=rec)
    hand_over(w, violations=("orientation.roll",))
    femur = 4
    present = np.asarray(w.commands[-1].position).copy()
    present[femur] -= 0.1
    load = [0.0] * 18
    load[femur] = 0.96

    def servo(ld: list[float]) -> None:
        w.take(w.p.on_servo_state({"t": w.now, "seq": 1, "position": [float(v) for v in
                                   present], "load": ld, "goal": list(w.commands[-1].position)},
                                  w.now, w.now))

    for _ in range(8):  # the plan's five samples are due within 0.1 s: held back throughout
        servo(load)
        w.advance(0.02)
    assert w.p.phase is pol.Phase.STREAMING  # not done: the last sample is not out yet
    for _ in range(40):  # the push is over: the load falls, the ceiling grows back
        servo([0.0] * 18)
        w.advance(0.02)
        if w.p.phase is not pol.Phase.STREAMING:
            break
    assert w.p.phase is not pol.Phase.STREAMING
    assert w.commands[-1].position[femur] == pytest.approx(w.p.ep.last[femur])
    # held for good: the stream still ends, GOVERN_TAIL_S after its last sample was due
    w2 = World(recoveries=FakeRecoveries(n=5, step=0.2))
    hand_over(w2, violations=("orientation.roll",))
    w = w2
    present = np.asarray(w.commands[-1].position).copy()
    present[femur] -= 0.1
    t_end = w.now + 5 / pol.COMMAND_RATE
    while w.p.phase is pol.Phase.STREAMING and w.now < t_end + 2.0:
        servo(load)
        w.advance(0.02)
    assert w.p.phase is not pol.Phase.STREAMING
    assert w.now <= t_end + pol.GOVERN_TAIL_S + 0.1
