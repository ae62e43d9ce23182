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


def test_pause_resume_and_bad_requests(router: str, zsession) -> None:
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
        time.sleep(0.2)  # commands already in flight
        t1 = time.monotonic()
        time.sleep(1.0)
        assert count_between(t1, time.monotonic()) == 0, "the paused gait still commands"

        # set_nominal: validated; a bad one is refused with a reason.
        ok, err = control(zsession, op="set_nominal", joints=[0.0] * 18)
        assert not ok and "not below the body" in err
        ok, err = control(zsession, op="set_nominal", joints=[0.0] * 17)
        assert not ok and "joints: expected 18" in err
        ok, err = control(zsession, op="set_nominal", joints=[math.nan] * 18)
        assert not ok and "joints" in err
        q = nominal_joints(load_model("phantomx"))
        ok, err = control(zsession, op="set_nominal", joints=[float(v) for v in q],
                          nominal=[0.0] * 18)
        assert not ok and "not below the body" in err  # the nominal is validated too
        ok, err = control(zsession, op="set_nominal", joints=[float(v) for v in q],
                          level="yes")
        assert not ok and "level" in err
        ok, reply = control(zsession, op="set_nominal", joints=[float(v) for v in q],
                            nominal=[float(v) for v in q], level=True)
        assert ok, reply

        ok, reply = control(zsession, op="resume")
        assert ok and reply["mode"] != "paused"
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
        assert proc.stop() == 0, proc.output()
    assert "rejected goal" in proc.output()
