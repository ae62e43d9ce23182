"""``hexapod driver`` as a process: emulated AX-18A bus on a pty ↔ driver ↔ zenoh.

The emulated bus (services/sim/emulated_bus.py) runs in the test process with ideal
servos behind it (each joint is where its goal is, unless told to be overloaded), so
these tests check the driver alone: state arrives, the owner's commands reach the
servos, bad, dangerous and foreign commands never reach the bus (the emulator's write
log shows every goal write), holds, torque and alarms, a silent servo, the IMU.
The full chain with physics is tested with the simulator.
"""

from __future__ import annotations

import math
import queue
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common import envelope
from common.keys import Keys
from common.kinematics import nominal_joints
from common.messages import (
    DRIVER_STATUS,
    SERVO_OWNER_REPLY,
    SERVO_OWNER_REQUEST,
    SERVO_STATE,
    TORQUE_REPLY,
    pack,
)
from common.model import load_model
from common.protocol import ax18a
from tests.procs import Proc, hexapod

emulated_bus = pytest.importorskip("services.sim.emulated_bus")

ROBOT = "phantomx"
KEYS = Keys(ROBOT)
MODEL = load_model(ROBOT)
ENV = envelope.of_model(MODEL)
A_GOAL = ax18a.register("Goal Position").address
A_SPEED = ax18a.register("Moving Speed").address
WAIT = 20.0  # s: generous upper bound for events on a shared machine (not a timing check)
Q0 = [float(v) for v in nominal_joints(MODEL)]


class IdealServos:
    """A backend whose joints are always at their goal (no physics needed here)."""

    def __init__(self) -> None:
        self.position = list(Q0)
        self.torque = [False] * 18
        self.overloaded = [False] * 18

    def servo_read(self, joint: int) -> tuple[float, float, float]:
        return self.position[joint], 0.0, 0.0

    def servo_set_goal(self, joint: int, angle: float) -> None:
        self.position[joint] = angle

    def servo_set_speed(self, joint: int, speed: float) -> None:
        pass

    def servo_set_torque(self, joint: int, enabled: bool) -> None:
        self.torque[joint] = enabled

    def servo_overloaded(self, joint: int) -> bool:
        return self.overloaded[joint]


class Inbox:
    """Decoded messages of one key, waited on with a predicate."""

    def __init__(self, session: zenoh.Session, key: str, decode: Callable[[bytes], Any]) -> None:
        self._q: queue.Queue[Any] = queue.Queue()
        self.last: Any = None
        self._sub = session.declare_subscriber(
            key, lambda s: self._q.put(decode(s.payload.to_bytes()))
        )

    def wait(self, pred: Callable[[Any], bool], what: str, timeout: float = WAIT) -> Any:
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                msg = self._q.get(timeout=remaining)
            except queue.Empty:
                break
            self.last = msg
            if pred(msg):
                return msg
        raise AssertionError(f"no {what} within {timeout}s; last: {self.last!r}")


class Commander:
    """A client that commands the servos as a service does: a liveliness token, the
    servo/owner protocol, and servo/cmd with rising seq and its own t stamps."""

    def __init__(self, session: zenoh.Session, name: str, token: bool = True) -> None:
        self.session = session
        self.name = name
        self.seq = 0
        self.token = session.liveliness().declare_token(KEYS.alive(name)) if token else None
        self.pub = session.declare_publisher(KEYS.servo_cmd)

    def owner(self, op: str, owner: str | None = None) -> dict[str, Any]:
        fields = {"op": op, "owner": self.name if owner is None else owner}
        replies = list(self.session.get(KEYS.servo_owner,
                                        payload=SERVO_OWNER_REQUEST.encode(**fields),
                                        timeout=WAIT))
        assert len(replies) == 1 and replies[0].ok is not None, replies
        return SERVO_OWNER_REPLY.decode(replies[0].ok.payload.to_bytes())

    def acquire(self) -> None:
        """Acquire once the driver has seen this commander's token (it may take a moment)."""
        deadline = time.monotonic() + WAIT
        while True:
            r = self.owner("acquire")
            if r["granted"]:
                return
            assert time.monotonic() < deadline, r
            time.sleep(0.05)

    def send(self, position: list[float], seq: int | None = None, t: float | None = None,
             **extra: Any) -> None:
        if seq is None:  # an explicit seq (a replay) leaves the counter alone
            self.seq += 1
            seq = self.seq
        self.pub.put(pack({"v": 1, "position": position, "t": time.monotonic() if t is None
                           else t, "seq": seq, "source": self.name, **extra}))

    def close(self) -> None:
        self.pub.undeclare()
        if self.token is not None:
            self.token.undeclare()
            self.token = None


def _start_driver(router: str, port: str, *extra: str) -> Proc:
    proc = hexapod(
        "driver",
        "--robot",
        ROBOT,
        "--servo-port",
        port,
        "--connect",
        router,
        "--rate",
        "50",
        "--bus-timeout",
        "0.02",
        *extra,
    )
    try:
        proc.wait_for("driver ready", timeout=WAIT)
    except AssertionError:
        proc.stop()
        raise
    return proc


@pytest.fixture()
def servos() -> IdealServos:
    return IdealServos()


def _bus(tmp_path: Path, servos: IdealServos, silent: frozenset[int] = frozenset()):
    faults = emulated_bus.FaultConfig(silent_ids=silent)
    return emulated_bus.EmulatedServoBus(
        MODEL, servos, tmp_path / "servo", timing=False, faults=faults
    ).start()


@pytest.fixture()
def ax_bus(tmp_path: Path, servos: IdealServos) -> Iterator[Any]:
    bus = _bus(tmp_path, servos)
    try:
        yield bus
    finally:
        bus.stop()


def _goal_writes(bus: Any, since: float = 0.0) -> list[tuple[int, int]]:
    return [
        (ident, value) for t, ident, a, value in list(bus.write_log) if a == A_GOAL and t >= since
    ]


def _ticks(q: list[float]) -> set[int]:
    return {ax18a.joint_to_ticks(MODEL, i, v) for i, v in enumerate(q)}


def _status(zsession: zenoh.Session) -> Inbox:
    return Inbox(zsession, KEYS.driver_status, DRIVER_STATUS.decode)


def _at(servos: IdealServos, q: list[float]) -> bool:
    return all(abs(a - b) < 0.01 for a, b in zip(servos.position, q, strict=True))


def _applied(gait: Commander, status: Inbox, q: list[float]) -> None:
    """The driver's subscription may not be matched yet: resend until one is applied."""
    deadline = time.monotonic() + WAIT
    applied = status.last["applied"] if status.last else 0
    while time.monotonic() < deadline:
        gait.send(q)
        try:
            status.wait(lambda m: m["applied"] > applied, "the command applied", timeout=1.5)
            return
        except AssertionError:
            continue
    raise AssertionError(f"no command applied within {WAIT} s: {status.last}")


def test_state_commands_rejections_and_watchdog(
    router: str, zsession: zenoh.Session, ax_bus: Any, servos: IdealServos
) -> None:
    states = Inbox(zsession, KEYS.servo_state, SERVO_STATE.decode)
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path)
    gait = Commander(zsession, "gait")
    try:
        s = states.wait(lambda m: all(m["valid"]), "servo state with 18 valid servos")
        assert len(s["position"]) == 18 and max(abs(a - b) for a, b in zip(
            s["position"], Q0, strict=True)) < 0.01
        assert s["limp"] == [True] * 18  # power-on: torque off
        first = states.wait(lambda m: True, "another state")["seq"]
        assert states.wait(lambda m: m["seq"] > first, "a newer state")["seq"] > first

        gait.acquire()
        good = [q + 0.2 for q in Q0]
        gait.send(good, speed=[1.0] * 18)
        states.wait(lambda m: all(abs(q - g) < 0.01 for q, g in zip(m["position"], good,
                                                                     strict=True)),
                    "servos at the commanded goal")
        assert states.last["goal"] == pytest.approx(good, abs=0.006)
        assert states.last["limp"] == [False] * 18  # a goal write turns torque on

        # Bad and dangerous commands, each with a distinctive pose that must never reach
        # the bus; the reason each is counted under.
        bad = [q + 0.07 for q in good]
        coxa = list(bad)
        coxa[0] = 2.4  # inside the servo's ±150°, the leg across its neighbour
        crossed = list(bad)
        crossed[0], crossed[6] = math.radians(55), math.radians(-50)
        jump = list(bad)
        jump[2] += 0.7
        gait.send(bad[:17] + [math.nan])  # NaN: schema
        gait.send(bad[:17])  # 17 entries: schema
        gait.pub.put(pack({"position": bad, "t": 1.0, "seq": 10**6, "source": "gait"}))  # no v
        gait.send(coxa)  # range
        gait.send(crossed)  # collision
        gait.send(jump)  # slew
        gait.send(bad, speed=[20.0] * 18)  # speed
        gait.send(bad, seq=1)  # replay
        gait.pub.put(b"\x93not msgpack")  # schema
        st = status.wait(lambda m: m["rejected"] + m["refused"] >= 9, "9 commands refused")
        assert st["reasons"] == {"schema": 4, "range": 1, "collision": 1, "slew": 1, "speed": 1,
                                 "replay": 1}, st["reasons"]
        assert st["accepted"] >= 1 and st["owner"] == "gait"
        # Every servo still answers. (One status may list a servo whose last poll timed
        # out: the emulated bus runs in this busy test process, and a 20 ms stall of it
        # is a poll's timeout and retry. Persistent silence would fail the wait.)
        status.wait(lambda m: m["silent_ids"] == [], "a poll that every servo answered")
        written = {value for _ident, value in _goal_writes(ax_bus)}
        assert written & _ticks(good) and not written & (_ticks(bad) - _ticks(good))
        assert _at(servos, good)
        speeds = [v for _t, _i, a, v in list(ax_bus.write_log) if a == A_SPEED]
        assert speeds and min(speeds) > 0, "Moving Speed 0 (the AX's full speed) written"
        # The command's own speed, and (a hold, once commands stop) the speed limit.
        limit = ax18a.speed_to_moving_speed(ENV.v_max)
        assert ax18a.speed_to_moving_speed(1.0) in speeds
        assert set(speeds) <= {ax18a.speed_to_moving_speed(1.0), limit}

        # Commands stopped: after the watchdog period the driver holds, and says so.
        status.wait(lambda m: m["holds"] >= 1, "a watchdog hold")
        proc.wait_for("holding position", timeout=WAIT)
        after = [q - 0.1 for q in good]
        gait.send(after)  # no speed: written with the model's joint speed limit
        states.wait(lambda m: all(abs(q - g) < 0.01 for q, g in zip(m["position"], after,
                                                                     strict=True)),
                    "servos at the next goal after the hold")
        speeds = [v for _t, _i, a, v in list(ax_bus.write_log) if a == A_SPEED]
        assert speeds[-1] == ax18a.speed_to_moving_speed(ENV.v_max)
    finally:
        gait.close()
        assert proc.stop() == 0, proc.output()


def test_one_writer_owner_protocol(
    router: str, zsession: zenoh.Session, ax_bus: Any, servos: IdealServos
) -> None:
    """servo/owner: acquire / release / status; only the owner's commands reach the bus;
    the owner's loss clears the ownership and holds; a name without a token cannot own."""
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    gait, stab = Commander(zsession, "gait"), Commander(zsession, "stabiliser")
    ghost = Commander(zsession, "ghost", token=False)
    try:
        assert gait.owner("status") == {"v": 1, "owner": "", "granted": False,
                                        "reason": "nobody owns the servos"}
        gait.acquire()
        r = stab.owner("acquire")
        assert not r["granted"] and r["owner"] == "gait" and "owned by 'gait'" in r["reason"]
        r = stab.owner("release")
        assert not r["granted"] and r["owner"] == "gait"
        r = ghost.owner("acquire")
        assert not r["granted"] and "liveliness token" in r["reason"]
        replies = list(zsession.get(KEYS.servo_owner, payload=pack({"v": 1, "op": "acquire"}),
                                    timeout=WAIT))
        assert replies[0].err is not None and "owner" in replies[0].err.payload.to_bytes().decode()

        # Only the owner is followed: the stabiliser's pose never reaches the bus.
        foreign = [q + 0.15 for q in Q0]
        mine = [q + 0.1 for q in Q0]
        for _ in range(5):
            stab.send(foreign)
        _applied(gait, status, mine)
        st = status.wait(lambda m: m["reasons"].get("not_owner", 0) >= 5, "5 not_owner")
        assert st["owner"] == "gait"
        assert not {v for _i, v in _goal_writes(ax_bus)} & (_ticks(foreign) - _ticks(mine))

        # Hand-over: release, then the other acquires; its first goal starts from the
        # present position.
        assert gait.owner("release") == {"v": 1, "owner": "", "granted": True,
                                          "reason": "released by 'gait': nobody owns the servos"}
        stab.acquire()
        assert stab.owner("status")["granted"]
        _applied(stab, status, [q + 0.05 for q in mine])
        assert _at(servos, [q + 0.05 for q in mine])

        # The owner vanishes: ownership cleared, hold, and nothing moves until it is back.
        holds = status.last["holds"]
        stab.token.undeclare()
        stab.token = None
        st = status.wait(lambda m: m["owner"] == "" and m["holds"] > holds,
                         "ownership cleared and a hold")
        assert st["waiting_for"] == ["stabiliser"]
        r = gait.owner("acquire")
        assert not r["granted"] and "'stabiliser'" in r["reason"], r
        stab.token = zsession.liveliness().declare_token(KEYS.alive("stabiliser"))
        status.wait(lambda m: m["waiting_for"] == [], "the stabiliser back")
        gait.acquire()
    finally:
        for c in (gait, stab, ghost):
            c.close()
        assert proc.stop() == 0, proc.output()


def test_liveliness_loss_of_the_gait_holds(
    router: str, zsession: zenoh.Session, ax_bus: Any
) -> None:
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    gait = Commander(zsession, "gait")
    try:
        gait.acquire()
        q1 = [q + 0.1 for q in Q0]
        _applied(gait, status, q1)
        assert status.last["holds"] == 0
        before = time.monotonic()
        gait.token.undeclare()
        gait.token = None
        status.wait(lambda m: m["holds"] >= 1, "a hold after the gait's token went away")
        proc.wait_for("liveliness of 'gait' lost", timeout=WAIT)
        # The hold rewrote every goal to the present position.
        held = _goal_writes(ax_bus, since=before)
        assert len(held) >= 18 and {v for _i, v in held} <= _ticks(q1)

        # A command sent after the loss (a commander that has not learnt of it yet) is
        # refused, not written, until the gait's token is back and it owns the servos.
        after_hold = time.monotonic()
        gait.send([q + 0.2 for q in Q0])
        st = status.wait(lambda m: m["refused"] >= 1, "the late command refused")
        assert st["waiting_for"] == ["gait"] and st["owner"] == "", st
        assert not _goal_writes(ax_bus, since=after_hold)
        gait.token = zsession.liveliness().declare_token(KEYS.alive("gait"))
        status.wait(lambda m: m["waiting_for"] == [], "the gait's token seen again")
        gait.acquire()
        _applied(gait, status, [q + 0.2 for q in Q0])
        assert status.last["holds"] == 1, status.last
    finally:
        gait.close()
        assert proc.stop() == 0, proc.output()


def test_a_restarted_commander_is_not_a_replay(
    router: str, zsession: zenoh.Session, ax_bus: Any
) -> None:
    """seq is remembered per source until its token goes: a restarted service counts
    from 1 again and is followed."""
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    gait = Commander(zsession, "gait")
    try:
        gait.acquire()
        gait.seq = 500
        _applied(gait, status, [q + 0.05 for q in Q0])
        gait.send(Q0, seq=3)
        status.wait(lambda m: m["reasons"].get("replay", 0) >= 1, "a replay refused")
        gait.close()
        status.wait(lambda m: m["waiting_for"] == ["gait"], "the gait lost")
        gait = Commander(zsession, "gait")  # the restarted gait
        status.wait(lambda m: m["waiting_for"] == [], "the gait back")
        gait.acquire()
        _applied(gait, status, Q0)  # seq 1, 2, … accepted again
    finally:
        gait.close()
        assert proc.stop() == 0, proc.output()


def test_liveliness_loss_of_telemetry_holds_but_does_not_refuse(
    router: str, zsession: zenoh.Session, ax_bus: Any
) -> None:
    """Telemetry is not needed to walk: its loss holds the servos, and the next command is
    followed (no waiting for it to come back, unlike the gait or the monitor)."""
    status = _status(zsession)
    token = zsession.liveliness().declare_token(KEYS.alive("telemetry"))
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    gait = Commander(zsession, "gait")
    try:
        gait.acquire()
        _applied(gait, status, [q + 0.1 for q in Q0])
        token.undeclare()
        status.wait(lambda m: m["holds"] >= 1, "a hold after telemetry's token went away")
        _applied(gait, status, [q + 0.2 for q in Q0])
        assert status.last["refused"] == 0 and status.last["waiting_for"] == [], status.last
    finally:
        gait.close()
        assert proc.stop() == 0, proc.output()


def _torque(zsession: zenoh.Session, payload: bytes) -> zenoh.Reply:
    replies = list(zsession.get(KEYS.servo_torque, payload=payload, timeout=WAIT))
    assert len(replies) == 1, replies
    return replies[0]


def test_torque_queryable(
    router: str, zsession: zenoh.Session, ax_bus: Any, servos: IdealServos
) -> None:
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    try:
        r = _torque(zsession, pack({"v": 1, "enable": True}))
        assert r.ok is not None, r.err.payload.to_bytes()
        answer = TORQUE_REPLY.decode(r.ok.payload.to_bytes())
        assert answer["enabled"] is True and answer["alarmed_ids"] == []
        assert all(servos.torque)
        answer = TORQUE_REPLY.decode(_torque(zsession, pack({"v": 1, "enable": False}))
                                     .ok.payload.to_bytes())
        assert answer["enabled"] is False and answer["unconfirmed_ids"] == []
        assert not any(servos.torque)
        r = _torque(zsession, pack({"v": 1, "enable": "yes"}))
        assert r.err is not None and "enable" in r.err.payload.to_bytes().decode()
        r = _torque(zsession, pack({"enable": True}))  # no "v": refused
        assert r.err is not None and "v" in r.err.payload.to_bytes().decode()
    finally:
        assert proc.stop() == 0, proc.output()


def test_overload_alarm_limp_servo_and_rearm(
    router: str, zsession: zenoh.Session, ax_bus: Any, servos: IdealServos
) -> None:
    """The emulated AX shuts an overloaded servo down (Torque Limit 0): the driver
    publishes its alarm bits and that it is limp; torque on re-arms it (Torque Limit back
    to Max Torque) and replies with the servos still in alarm."""
    states = Inbox(zsession, KEYS.servo_state, SERVO_STATE.decode)
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    ident = MODEL.servos.ids[7]
    overload = int(ax18a.ALARM_BITS & 0x20)
    try:
        r = _torque(zsession, pack({"v": 1, "enable": True}))
        assert TORQUE_REPLY.decode(r.ok.payload.to_bytes())["alarmed_ids"] == []
        servos.overloaded[7] = True
        s = states.wait(lambda m: m["limp"][7] and m["error"][7] & overload,
                        "servo 7 limp with its overload bit")
        assert sum(s["limp"]) == 1
        st = status.wait(lambda m: m["alarms"][7] & overload, "the alarm in driver/status")
        assert sum(1 for a in st["alarms"] if a) == 1
        # Torque on while the cause is still there: re-armed, shut down again, reported.
        r = TORQUE_REPLY.decode(_torque(zsession, pack({"v": 1, "enable": True}))
                                .ok.payload.to_bytes())
        assert r["alarmed_ids"] == [ident], r
        # The cause gone: re-armed for good.
        servos.overloaded[7] = False
        r = TORQUE_REPLY.decode(_torque(zsession, pack({"v": 1, "enable": True}))
                                .ok.payload.to_bytes())
        assert r["alarmed_ids"] == [] and r["unconfirmed_ids"] == [], r
        states.wait(lambda m: not any(m["limp"]) and not m["error"][7], "servo 7 holding again")
        status.wait(lambda m: not any(m["alarms"]), "no alarm left")
        assert servos.torque[7]
    finally:
        assert proc.stop() == 0, proc.output()


def test_silent_servo_is_reported_and_nothing_moves(
    router: str, zsession: zenoh.Session, tmp_path: Path, servos: IdealServos
) -> None:
    silent_id = MODEL.servos.ids[9]
    bus = _bus(tmp_path, servos, frozenset({silent_id}))
    states = Inbox(zsession, KEYS.servo_state, SERVO_STATE.decode)
    status = _status(zsession)
    proc = _start_driver(router, bus.path)
    gait = Commander(zsession, "gait")
    try:
        proc.wait_for(f"servo ids [{silent_id}] do not answer", timeout=WAIT)
        st = status.wait(lambda m: m["polls"] > 0, "driver status")
        assert st["silent_ids"] == [silent_id] and str(silent_id) in st["sensing"]
        s = states.wait(lambda m: True, "servo state")
        assert s["valid"][9] is False and sum(s["valid"]) == 17
        gait.acquire()
        t0 = time.monotonic()
        gait.send(Q0)
        st = status.wait(lambda m: m["reasons"].get("sensing", 0) >= 1, "refused: sensing")
        assert not _goal_writes(bus, since=t0)
    finally:
        gait.close()
        assert proc.stop() == 0, proc.output()
        bus.stop()


def test_no_servo_at_all_is_a_clear_error(tmp_path: Path) -> None:
    from services.sim.pty_link import PtyLink

    with PtyLink(tmp_path / "nothing") as link:
        proc = hexapod(
            "driver",
            "--robot",
            ROBOT,
            "--servo-port",
            link.path,
            "--connect",
            "tcp/127.0.0.1:1",
            "--bus-timeout",
            "0.005",
            "--bus-retries",
            "0",
        )
        try:
            proc.wait_for("no AX-18A answers", timeout=WAIT)
            assert proc.popen.wait(timeout=WAIT) == 1
        finally:
            proc.stop()


@pytest.fixture()
def imu(tmp_path: Path) -> Iterator[Any]:
    from services.sim.emulated_imu import EmulatedIG500N

    half = math.radians(10) / 2  # 10° roll
    dev = EmulatedIG500N(tmp_path / "imu", lambda: (math.cos(half), math.sin(half), 0.0, 0.0),
                         noise_deg=0.0, bias_deg=0.0)
    dev.start()
    try:
        yield dev
    finally:
        dev.stop()


def test_imu_is_published(router: str, zsession: zenoh.Session, ax_bus: Any, imu: Any) -> None:
    from common.messages import IMU

    half = math.radians(10) / 2
    samples = Inbox(zsession, KEYS.imu, IMU.decode)
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path, "--imu-port", imu.path, "--watchdog", "30")
    try:
        first = samples.wait(lambda m: True, "an IMU sample")
        later = samples.wait(lambda m: m["seq"] > first["seq"], "a newer IMU sample")
        w, x, y, z = later["quat"]
        assert abs(w - math.cos(half)) < 1e-3 and abs(x - math.sin(half)) < 1e-3
        st = status.wait(lambda m: m["imu"].get("published", 0) > 0, "IMU counters in status")
        assert st["imu"]["running"] is True and st["sensing"] == ""
    finally:
        assert proc.stop() == 0, proc.output()


def test_imu_silence_holds_and_refuses_until_it_is_back(
    router: str, zsession: zenoh.Session, ax_bus: Any, imu: Any, servos: IdealServos
) -> None:
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path, "--imu-port", imu.path, "--watchdog", "30")
    gait = Commander(zsession, "gait")
    try:
        status.wait(lambda m: m["sensing"] == "", "sensing live")
        gait.acquire()
        q1 = [q + 0.1 for q in Q0]
        _applied(gait, status, q1)
        t_silent = time.monotonic()
        imu.set_silent(True)
        proc.wait_for("sensing lost: IMU silent", timeout=WAIT)
        st = status.wait(lambda m: m["holds"] >= 1 and "IMU" in m["sensing"], "a sensing hold")
        held = [t for t, _i, a, _v in list(ax_bus.write_log) if a == A_GOAL and t > t_silent]
        assert held, "no hold written after the IMU fell silent"
        print(f"IMU silent → hold written after {(min(held) - t_silent) * 1e3:.0f} ms")
        t_refused = time.monotonic()
        gait.send([q + 0.15 for q in Q0])
        status.wait(lambda m: m["reasons"].get("sensing", 0) >= 1, "refused: sensing")
        assert not _goal_writes(ax_bus, since=t_refused)
        imu.set_silent(False)
        status.wait(lambda m: m["sensing"] == "", "sensing live again")
        q2 = [q + 0.15 for q in Q0]
        _applied(gait, status, q2)
        assert _at(servos, q2)
        assert status.last["holds"] == st["holds"], "more than one hold for one loss"
    finally:
        gait.close()
        assert proc.stop() == 0, proc.output()


def test_lost_serial_port_is_reopened(
    router: str, zsession: zenoh.Session, ax_bus: Any, servos: IdealServos
) -> None:
    """The emulated device goes away (its pty closed, the symlink removed) and comes back:
    the driver reports port_lost, refuses commands meanwhile, re-opens it with back-off and
    follows the owner again; it never exits."""
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    gait = Commander(zsession, "gait")
    try:
        gait.acquire()
        _applied(gait, status, [q + 0.1 for q in Q0])
        t_lost = time.monotonic()
        ax_bus.stop()
        proc.wait_for("servo port lost", timeout=WAIT)
        status.wait(lambda m: m["port_lost"] is True, "port_lost in driver/status")
        gait.send([q + 0.12 for q in Q0])
        status.wait(lambda m: m["reasons"].get("port_lost", 0) >= 1, "refused: port_lost")
        ax_bus.start()
        t_back = time.monotonic()
        line = proc.wait_for("servo port back", timeout=WAIT)
        status.wait(lambda m: m["port_lost"] is False, "the port back in driver/status")
        print(f"port lost {t_back - t_lost:.2f} s; {line}")
        q2 = [q + 0.15 for q in Q0]
        _applied(gait, status, q2)
        assert _at(servos, q2)
        assert proc.alive()
    finally:
        gait.close()
        assert proc.stop() == 0, proc.output()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_holds_then_exits(
    router: str, zsession: zenoh.Session, ax_bus: Any, sig: signal.Signals
) -> None:
    status = _status(zsession)
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    gait = Commander(zsession, "gait")
    try:
        gait.acquire()
        q1 = [q + 0.1 for q in Q0]
        _applied(gait, status, q1)
        t_sig = time.monotonic()
        proc.popen.send_signal(sig)
        assert proc.popen.wait(timeout=WAIT) == 0, proc.output()
        held = [(t, v) for t, _i, a, v in list(ax_bus.write_log) if a == A_GOAL and t > t_sig]
        assert len(held) >= 18 and {v for _t, v in held} <= _ticks(q1), held
        assert "holding position (stopping)" in proc.output()
    finally:
        gait.close()
        proc.stop()
