"""The gait service over Zenoh: commands at a steady rate, pause / resume / set_nominal."""

from __future__ import annotations

import math
import queue
import threading
import time

import pytest

from common import messages as msg
from common.keys import Keys
from common.kinematics import nominal_joints
from common.model import load_model
from tests.procs import hexapod

pytestmark = pytest.mark.slow
KEYS = Keys("phantomx")


def control(zsession, **req) -> tuple[bool, object]:
    for r in zsession.get(KEYS.gait_control, payload=msg.pack(req), timeout=5.0):
        if r.ok is not None:
            return True, msg.unpack(r.ok.payload.to_bytes())
        return False, r.err.payload.to_bytes().decode()
    raise AssertionError("gait/control did not answer")


class OwnerStandIn:
    """The driver's servo/owner queryable, as services/driver/policy.py answers it (the
    gait commands only servos it owns); records the requests."""

    def __init__(self, zsession) -> None:
        self.owner = ""
        self.ops: list[str] = []
        self.q = zsession.declare_queryable(KEYS.servo_owner, self._answer)

    def _answer(self, query) -> None:
        req = msg.SERVO_OWNER_REQUEST.decode(query.payload.to_bytes())
        self.ops.append(req["op"])
        who = req.get("owner", "")
        if req["op"] == "acquire" and self.owner in ("", who):
            self.owner, granted = who, True
        elif req["op"] == "release" and self.owner == who:
            self.owner, granted = "", True
        else:
            granted = False
        query.reply(query.key_expr, msg.SERVO_OWNER_REPLY.encode(
            owner=self.owner, granted=granted, reason="stand-in"))

    def close(self) -> None:
        self.q.undeclare()


def test_pause_resume_and_bad_requests(router: str, zsession) -> None:
    driver = OwnerStandIn(zsession)
    proc = hexapod("gait", "--robot", "phantomx", "--connect", router)
    lock = threading.Lock()
    stamps: list[float] = []
    status: queue.Queue[dict] = queue.Queue()

    def on_cmd(sample) -> None:
        m = msg.SERVO_CMD.decode(sample.payload.to_bytes())
        assert m["source"] == "gait"
        with lock:
            stamps.append(time.monotonic())

    subs = [zsession.declare_subscriber(KEYS.servo_cmd, on_cmd),
            zsession.declare_subscriber(
                KEYS.gait_status,
                lambda s: status.put(msg.GAIT_STATUS.decode(s.payload.to_bytes())))]
    try:
        proc.wait_for("gait ready", timeout=30)

        def count_between(a: float, b: float) -> int:
            with lock:
                return sum(1 for t in stamps if a <= t <= b)

        t0 = time.monotonic()
        time.sleep(1.0)
        assert count_between(t0, time.monotonic()) > 20  # commands at (about) 50 Hz

        ok, reply = control(zsession, op="pause", owner="test")
        assert ok and reply["mode"] == "paused" and reply["owner"] == "test"
        # answered after the driver acknowledged the release
        assert reply["servos"] == "not_owned" and driver.owner == "", reply
        assert "servos released" in reply["reason"]
        time.sleep(0.2)  # commands already in flight
        t1 = time.monotonic()
        time.sleep(1.0)
        assert count_between(t1, time.monotonic()) == 0, "the paused gait still commands"

        # set_nominal: validated; a bad one is refused with a reason.
        ok, err = control(zsession, op="set_nominal", owner="test", joints=[0.0] * 18)
        assert not ok and "not below the body" in err
        ok, err = control(zsession, op="set_nominal", owner="test", joints=[0.0] * 17)
        assert not ok and "joints: expected 18" in err
        ok, err = control(zsession, op="set_nominal", owner="test", joints=[math.nan] * 18)
        assert not ok and "joints" in err
        q = nominal_joints(load_model("phantomx"))
        ok, err = control(zsession, op="set_nominal", owner="test", joints=[float(v) for v in q],
                          nominal=[0.0] * 18)
        assert not ok and "not below the body" in err  # the nominal is validated too
        ok, err = control(zsession, op="set_nominal", owner="test", joints=[float(v) for v in q],
                          level="yes")
        assert not ok and "level" in err
        ok, err = control(zsession, op="set_nominal", owner="other",
                          joints=[float(v) for v in q])
        assert not ok and "paused by test, not by other" in err  # only the one who paused
        ok, reply = control(zsession, op="set_nominal", owner="test", joints=[float(v) for v in q],
                            nominal=[float(v) for v in q], level=True)
        assert ok, reply

        ok, reply = control(zsession, op="resume")
        assert ok and reply["mode"] != "paused"
        assert reply["servos"] == "owned" and driver.owner == "gait"  # acquired again
        t2 = time.monotonic()
        time.sleep(1.0)
        assert count_between(t2, time.monotonic()) > 20, "no commands after resume"

        # A goal while paused by someone else is refused (logged), then a goal walks.
        control(zsession, op="pause", owner="test")
        zsession.put(KEYS.gait_goal, msg.GAIT_GOAL.encode(x=0.2, y=0.0))
        time.sleep(0.3)
        control(zsession, op="resume")
        zsession.put(KEYS.gait_goal, msg.GAIT_GOAL.encode(x=0.2, y=0.0))
        deadline = time.monotonic() + 10
        modes = set()
        while time.monotonic() < deadline and "walking" not in modes:
            modes.add(status.get(timeout=5)["mode"])
        assert "walking" in modes
        ok, err = control(zsession, op="dance")
        assert not ok and "op" in err
        zsession.put(KEYS.gait_goal, b"\x00garbage")
        assert proc.alive()
    finally:
        for s in subs:
            s.undeclare()
        driver.close()
        assert proc.stop() == 0, proc.output()
    assert "rejected goal" in proc.output()


def test_velocity_goal_and_body_pose(router: str, zsession) -> None:
    driver = OwnerStandIn(zsession)
    proc = hexapod("gait", "--robot", "phantomx", "--connect", router)
    status: queue.Queue[dict] = queue.Queue()
    sub = zsession.declare_subscriber(
        KEYS.gait_status, lambda s: status.put(msg.GAIT_STATUS.decode(s.payload.to_bytes())))

    def wait_status(pred, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = status.get(timeout=timeout)
            if pred(m):
                return m
        raise AssertionError("no such gait/status")

    try:
        proc.wait_for("gait ready", timeout=30)
        wait_status(lambda m: m.get("servos") == "owned")
        goal = zsession.declare_publisher(KEYS.gait_goal)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:  # a teleop at 10 Hz
            goal.put(msg.GAIT_GOAL.encode(vx=0.05, wz=0.1))
            time.sleep(0.1)
        m = status.get(timeout=5)
        while not status.empty():  # the newest
            m = status.get_nowait()
        assert m["mode"] == "walking" and m["velocity"] == pytest.approx([0.05, 0.0, 0.1])
        t_last = time.monotonic()
        wait_status(lambda m: m["mode"] == "idle")  # stops by itself, then settles
        assert time.monotonic() - t_last > 0.5
        ok, err = control(zsession, op="pose", roll=0.3)
        assert not ok and "orientation.roll" in err
        ok, reply = control(zsession, op="pose", height=-0.01, pitch=0.02)
        assert ok, reply
        wait_status(lambda m: m["pose"] == pytest.approx([-0.01, 0.0, 0.02]))
    finally:
        sub.undeclare()
        driver.close()
        assert proc.stop() == 0, proc.output()


def test_servo_alarm_and_sensing_loss_pause_it(router: str, zsession) -> None:
    """A stand-in monitor: a servo alarm with no stabiliser running pauses the gait (and a
    goal is refused until it is gone); unknown states (sensing lost) pause it too."""
    from common.kinematics import nominal_joints

    driver = OwnerStandIn(zsession)
    model = load_model("phantomx")
    state = {"t": 1.0, "seq": 1, "joints": [float(v) for v in nominal_joints(model)],
             "rpy": [0.0] * 3, "tips": [list(map(float, p)) for p in model.nominal_tips],
             "support": [True] * 6, "com_projection": [0.0, 0.0, -0.09], "margin": 0.05,
             "class": "stable", "violations": []}
    current = [dict(state)]
    stop = threading.Event()
    status: queue.Queue[dict] = queue.Queue()

    def monitor() -> None:
        pub = zsession.declare_publisher(KEYS.state)
        while not stop.wait(0.02):
            pub.put(msg.STATE.encode(**current[0]))

    def wait_mode(mode: str, servos: str | None = None, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = status.get(timeout=timeout)
            if m["mode"] == mode and servos in (None, m.get("servos")):
                return m
        raise AssertionError(f"the gait did not become {mode}")

    proc = hexapod("gait", "--robot", "phantomx", "--connect", router)
    sub = zsession.declare_subscriber(
        KEYS.gait_status, lambda s: status.put(msg.GAIT_STATUS.decode(s.payload.to_bytes())))
    threading.Thread(target=monitor, daemon=True).start()
    goal = zsession.declare_publisher(KEYS.gait_goal)
    try:
        proc.wait_for("gait ready", timeout=30)
        goal.put(msg.GAIT_GOAL.encode(x=2.0, y=0.0))
        wait_mode("walking")
        current[0] = {**state, "class": "critical", "violations": ["servo.13.overload"]}
        m = wait_mode("paused")
        assert "servo alarm: servo.13.overload" in m["reason"], m
        goal.put(msg.GAIT_GOAL.encode(x=2.0, y=0.0))  # refused while the alarm lasts
        proc.wait_for("re-arm the servos", timeout=10)
        current[0] = dict(state)
        time.sleep(0.1)
        goal.put(msg.GAIT_GOAL.encode(x=2.0, y=0.0))
        wait_mode("walking")
        current[0] = {**state, "class": "unknown", "violations": ["imu_stale"]}
        m = wait_mode("paused", servos="not_owned")  # released
        assert "sensing lost: imu_stale" in m["reason"], m
        assert driver.owner == ""
    finally:
        stop.set()
        sub.undeclare()
        driver.close()
        assert proc.stop() == 0, proc.output()
