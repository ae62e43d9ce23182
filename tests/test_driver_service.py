"""``hexapod driver`` as a process: emulated AX-18A bus on a pty ↔ driver ↔ zenoh.

The emulated bus (services/sim/emulated_bus.py) runs in the test process with ideal
servos behind it (each joint is where its goal is), so these tests check the driver
alone: state arrives, commands reach the servos, bad commands never reach the bus
(the emulator's write log shows every goal write), holds, torque, a silent servo.
The full chain with physics is tested with the simulator.
"""

from __future__ import annotations

import math
import queue
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common.keys import Keys
from common.messages import SERVO_STATE, pack, unpack
from common.model import load_model
from common.protocol import ax18a
from tests.procs import Proc, hexapod

emulated_bus = pytest.importorskip("services.sim.emulated_bus")

ROBOT = "phantomx"
KEYS = Keys(ROBOT)
MODEL = load_model(ROBOT)
A_GOAL = ax18a.register("Goal Position").address
A_SPEED = ax18a.register("Moving Speed").address
WAIT = 20.0  # s: generous upper bound for events on a shared machine (not a timing check)


class IdealServos:
    """A backend whose joints are always at their goal (no physics needed here)."""

    def __init__(self) -> None:
        self.position = [0.0] * 18
        self.torque = [False] * 18

    def servo_read(self, joint: int) -> tuple[float, float, float]:
        return self.position[joint], 0.0, 0.0

    def servo_set_goal(self, joint: int, angle: float) -> None:
        self.position[joint] = angle

    def servo_set_speed(self, joint: int, speed: float) -> None:
        pass

    def servo_set_torque(self, joint: int, enabled: bool) -> None:
        self.torque[joint] = enabled

    def servo_overloaded(self, joint: int) -> bool:
        return False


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


def _cmd(position: list[float], speed: list[float] | None = None, **extra: Any) -> bytes:
    msg: dict[str, Any] = {"v": 1, "position": position, **extra}
    if speed is not None:
        msg["speed"] = speed
    return pack(msg)


def test_state_commands_rejections_and_watchdog(
    router: str, zsession: zenoh.Session, ax_bus: Any, servos: IdealServos
) -> None:
    states = Inbox(zsession, KEYS.servo_state, SERVO_STATE.decode)
    status = Inbox(zsession, KEYS.driver_status, unpack)
    proc = _start_driver(router, ax_bus.path)
    try:
        s = states.wait(lambda m: all(m["valid"]), "servo state with 18 valid servos")
        assert len(s["position"]) == 18 and max(abs(q) for q in s["position"]) < 0.01
        first = states.wait(lambda m: True, "another state")["seq"]
        assert states.wait(lambda m: m["seq"] > first, "a newer state")["seq"] > first

        pub = zsession.declare_publisher(KEYS.servo_cmd)
        good = [0.2] * 18
        pub.put(_cmd(good, [1.0] * 18, source="test"))
        states.wait(
            lambda m: all(abs(q - 0.2) < 0.01 for q in m["position"]),
            "servos at the commanded 0.2 rad",
        )
        good_ticks = {ax18a.joint_to_ticks(MODEL, i, 0.2) for i in range(18)}

        # Bad commands, each with a distinctive angle that must never reach the bus.
        bad_angle = 0.7
        pub.put(_cmd([bad_angle] * 17 + [math.nan]))  # NaN
        pub.put(_cmd([bad_angle] * 17))  # 17 entries
        pub.put(_cmd([bad_angle] * 17 + [2.9]))  # beyond the ±150° joint limit
        pub.put(_cmd([bad_angle] * 18, [20.0] * 18))  # faster than the servo's 10.2 rad/s
        pub.put(b"\x93not msgpack")
        st = status.wait(lambda m: m["rejected"] >= 5, "driver status counting 5 rejections")
        assert st["accepted"] >= 1 and st["silent_ids"] == []
        bad_ticks = {ax18a.joint_to_ticks(MODEL, i, bad_angle) for i in range(18)}
        written = {value for _ident, value in _goal_writes(ax_bus)}
        assert written & good_ticks and not written & bad_ticks
        assert all(abs(q - 0.2) < 0.01 for q in servos.position)
        speeds = [v for _t, _i, a, v in list(ax_bus.write_log) if a == A_SPEED]
        assert speeds and max(speeds) == ax18a.speed_to_moving_speed(1.0)

        # Commands stopped: after the watchdog period the driver holds, and says so.
        status.wait(lambda m: m["holds"] >= 1, "a watchdog hold")
        proc.wait_for("holding position", timeout=WAIT)
        pub.put(_cmd([-0.1] * 18))  # accepted again after the hold
        states.wait(
            lambda m: all(abs(q + 0.1) < 0.01 for q in m["position"]),
            "servos at -0.1 rad after the hold",
        )
        pub.undeclare()
    finally:
        assert proc.stop() == 0, proc.output()


def _first_command_applied(pub: Any, status: Any) -> None:
    """The driver's subscription may not be matched yet: resend until one is applied."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        pub.put(_cmd([0.1] * 18, source="gait"))
        try:
            status.wait(lambda m: m["applied"] >= 1, "the command applied", timeout=1.5)
            return
        except AssertionError:
            continue
    raise AssertionError(f"no command applied within {WAIT} s: {status.last}")


def test_liveliness_loss_of_the_gait_holds(
    router: str, zsession: zenoh.Session, ax_bus: Any
) -> None:
    status = Inbox(zsession, KEYS.driver_status, unpack)
    token = zsession.liveliness().declare_token(KEYS.alive("gait"))
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    try:
        pub = zsession.declare_publisher(KEYS.servo_cmd)
        _first_command_applied(pub, status)
        assert status.last["holds"] == 0
        before = time.monotonic()
        token.undeclare()
        status.wait(lambda m: m["holds"] >= 1, "a hold after the gait's token went away")
        proc.wait_for("liveliness of 'gait' lost", timeout=WAIT)
        # The hold rewrote every goal to the present position (0.1 rad).
        held = _goal_writes(ax_bus, since=before)
        assert len(held) >= 18
        assert {v for _i, v in held} <= {ax18a.joint_to_ticks(MODEL, i, 0.1) for i in range(18)}

        # A command sent after the loss (a commander that has not learnt of it yet) is
        # refused, not written, until the gait's token is back.
        after_hold = time.monotonic()
        pub.put(_cmd([0.2] * 18, source="gait"))
        status.wait(lambda m: m["refused"] >= 1, "the late command refused")
        assert status.last["waiting_for"] == ["gait"], status.last
        assert not _goal_writes(ax_bus, since=after_hold)
        token = zsession.liveliness().declare_token(KEYS.alive("gait"))
        status.wait(lambda m: m["waiting_for"] == [], "the gait's token seen again")
        applied = status.last["applied"]
        pub.put(_cmd([0.2] * 18, source="gait"))
        status.wait(lambda m: m["applied"] > applied, "a command applied once the gait is back")
        assert status.last["holds"] == 1, status.last
        token.undeclare()
        pub.undeclare()
    finally:
        assert proc.stop() == 0, proc.output()


def test_liveliness_loss_of_telemetry_holds_but_does_not_refuse(
    router: str, zsession: zenoh.Session, ax_bus: Any
) -> None:
    """Telemetry is not needed to walk: its loss holds the servos, and the next command is
    followed (no waiting for it to come back, unlike the gait or the monitor)."""
    status = Inbox(zsession, KEYS.driver_status, unpack)
    token = zsession.liveliness().declare_token(KEYS.alive("telemetry"))
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    try:
        pub = zsession.declare_publisher(KEYS.servo_cmd)
        _first_command_applied(pub, status)
        token.undeclare()
        status.wait(lambda m: m["holds"] >= 1, "a hold after telemetry's token went away")
        applied = status.last["applied"]
        pub.put(_cmd([0.2] * 18, source="gait"))
        status.wait(lambda m: m["applied"] > applied, "the next command applied")
        assert status.last["refused"] == 0 and status.last["waiting_for"] == [], status.last
        pub.undeclare()
    finally:
        assert proc.stop() == 0, proc.output()


def test_torque_queryable(
    router: str, zsession: zenoh.Session, ax_bus: Any, servos: IdealServos
) -> None:
    proc = _start_driver(router, ax_bus.path, "--watchdog", "30")
    try:

        def ask(payload: bytes) -> list[zenoh.Reply]:
            return list(zsession.get(KEYS.servo_torque, payload=payload, timeout=WAIT))

        replies = ask(pack({"enable": True}))
        assert len(replies) == 1 and replies[0].ok is not None
        assert unpack(replies[0].ok.payload.to_bytes())["enabled"] is True
        assert all(servos.torque)
        replies = ask(pack({"enable": False}))
        answer = unpack(replies[0].ok.payload.to_bytes())
        assert answer["enabled"] is False and answer["unconfirmed_ids"] == []
        assert not any(servos.torque)
        replies = ask(pack({"enable": "yes"}))
        assert replies[0].err is not None
        assert "enable" in replies[0].err.payload.to_bytes().decode()
    finally:
        assert proc.stop() == 0, proc.output()


def test_silent_servo_is_reported(
    router: str, zsession: zenoh.Session, tmp_path: Path, servos: IdealServos
) -> None:
    silent_id = MODEL.servos.ids[9]
    bus = _bus(tmp_path, servos, frozenset({silent_id}))
    states = Inbox(zsession, KEYS.servo_state, SERVO_STATE.decode)
    status = Inbox(zsession, KEYS.driver_status, unpack)
    proc = _start_driver(router, bus.path)
    try:
        proc.wait_for(f"servo ids [{silent_id}] do not answer", timeout=WAIT)
        st = status.wait(lambda m: m["polls"] > 0, "driver status")
        assert st["silent_ids"] == [silent_id]
        s = states.wait(lambda m: True, "servo state")
        assert s["valid"][9] is False and sum(s["valid"]) == 17
    finally:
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


def test_imu_is_published(
    router: str, zsession: zenoh.Session, ax_bus: Any, tmp_path: Path
) -> None:
    from common.messages import IMU
    from services.sim.emulated_imu import EmulatedIG500N

    half = math.radians(10) / 2  # 10° roll
    imu = EmulatedIG500N(
        tmp_path / "imu",
        lambda: (math.cos(half), math.sin(half), 0.0, 0.0),
        noise_deg=0.0,
        bias_deg=0.0,
    )
    imu.start()
    samples = Inbox(zsession, KEYS.imu, IMU.decode)
    status = Inbox(zsession, KEYS.driver_status, unpack)
    proc = _start_driver(router, ax_bus.path, "--imu-port", imu.path, "--watchdog", "30")
    try:
        first = samples.wait(lambda m: True, "an IMU sample")
        later = samples.wait(lambda m: m["seq"] > first["seq"], "a newer IMU sample")
        w, x, y, z = later["quat"]
        assert abs(w - math.cos(half)) < 1e-3 and abs(x - math.sin(half)) < 1e-3
        st = status.wait(lambda m: m["imu"].get("published", 0) > 0, "IMU counters in status")
        assert st["imu"]["running"] is True
    finally:
        assert proc.stop() == 0, proc.output()
        imu.stop()
