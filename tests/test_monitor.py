"""The state monitor: conversions and classification on recorded inputs, and as a service."""

from __future__ import annotations

import contextlib
import math
import queue
import time

import numpy as np
import pytest

from common import messages as msg
from common.keys import Keys
from common.kinematics import nominal_joints
from common.model import load_model
from common.rotations import rpy_to_quat
from services.monitor.logic import IMU_STALE_S, SUPPORT_LOAD, StateMonitor
from tests.procs import hexapod

LOADED = [0.0, 0.3, 0.1] * 6  # femur loads well above SUPPORT_LOAD: all legs down


def servo_state(q: np.ndarray, load: list[float] = LOADED, seq: int = 1) -> dict:
    return dict(t=time.monotonic(), seq=seq, position=[float(v) for v in q],
                speed=[0.0] * 18, load=list(load), voltage=[12.0] * 18,
                temperature=[30.0] * 18, error=[0] * 18)


@pytest.fixture(params=["phantomx", "phantomx_long"])
def model(request):
    return load_model(request.param)


def test_nominal_level_is_stable(model) -> None:
    mon = StateMonitor(model)
    mon.on_imu([1.0, 0.0, 0.0, 0.0], now=10.0)
    s = mon.on_servo_state(servo_state(nominal_joints(model)), now=10.01)
    assert s["class"] == "stable", s["violations"]
    assert s["margin"] > 0.05
    assert s["support"] == [True] * 6
    np.testing.assert_allclose(s["tips"], model.nominal_tips, atol=1e-9)
    assert s["com_projection"][2] == pytest.approx(model.nominal_tips[0][2], abs=1e-6)
    msg.STATE.encode(**s)  # the state satisfies its own schema


def test_missing_and_stale_imu_is_unknown(model) -> None:
    mon = StateMonitor(model)
    s = mon.on_servo_state(servo_state(nominal_joints(model)), now=1.0)
    assert s["class"] == "unknown" and s["violations"] == ["imu_missing"]
    mon.on_imu([1.0, 0.0, 0.0, 0.0], now=1.0)
    s = mon.on_servo_state(servo_state(nominal_joints(model)), now=1.0 + 2 * IMU_STALE_S)
    assert s["class"] == "unknown" and s["violations"] == ["imu_stale"]


def test_not_a_rotation_is_ignored(model) -> None:
    mon = StateMonitor(model)
    mon.on_imu([0.2, 0.0, 0.0, 0.0], now=1.0)
    assert mon.inputs.quat is None


@pytest.mark.parametrize(("pitch_deg", "cls"), [(1.0, "stable"), (4.0, "critical"),
                                                 (6.0, "unstable")])
def test_orientation_classes(model, pitch_deg: float, cls: str) -> None:
    mon = StateMonitor(model)
    mon.on_imu(list(rpy_to_quat([0.0, math.radians(pitch_deg), 0.3])), now=1.0)
    s = mon.on_servo_state(servo_state(nominal_joints(model)), now=1.0)
    assert s["class"] == cls
    assert s["rpy"][1] == pytest.approx(math.radians(pitch_deg), abs=1e-9)
    if cls != "stable":
        assert "orientation.pitch" in s["violations"]


def test_support_from_gait_and_loads(model) -> None:
    mon = StateMonitor(model)
    mon.on_imu([1.0, 0.0, 0.0, 0.0], now=1.0)
    tripod = [True, False, False, True, True, False]
    mon.on_gait_status(tripod, now=1.0)
    s = mon.on_servo_state(servo_state(nominal_joints(model)), now=1.0)
    assert s["support"] == tripod
    # A stance leg whose femur carries nothing is not in support (lost its footing) ...
    load = list(LOADED)
    load[3 * 3 + 1] = SUPPORT_LOAD / 4
    s = mon.on_servo_state(servo_state(nominal_joints(model), load), now=1.0)
    assert s["support"] == tripod  # ... but three legs are always kept
    # Without a gait status the loads alone decide.
    mon2 = StateMonitor(model)
    mon2.on_imu([1.0, 0.0, 0.0, 0.0], now=1.0)
    load = list(LOADED)
    load[1] = 0.0
    s = mon2.on_servo_state(servo_state(nominal_joints(model), load), now=1.0)
    assert s["support"] == [False] + [True] * 5


def test_state_carries_the_quaternion_and_runs_fk_once(model, monkeypatch) -> None:
    import common.stability.classification as classification
    import services.monitor.logic as logic

    calls = []
    fk = logic.tips_in_body_list
    monkeypatch.setattr(logic, "tips_in_body_list", lambda *a: calls.append(1) or fk(*a))
    monkeypatch.setattr(classification, "tips_in_body_list",
                        lambda *a: pytest.fail("classify ran the FK again"))
    mon = StateMonitor(model)
    q = rpy_to_quat([0.01, -0.02, 0.5])
    mon.on_imu(list(q), now=1.0)
    s = mon.on_servo_state(servo_state(nominal_joints(model)), now=1.0)
    assert calls == [1]
    np.testing.assert_allclose(s["quat"], q, atol=1e-15)  # body → world, (w, x, y, z)
    np.testing.assert_allclose(s["rpy"], [0.01, -0.02, 0.5], atol=1e-12)


def test_missing_servo_is_unknown(model) -> None:
    mon = StateMonitor(model)
    mon.on_imu([1.0, 0.0, 0.0, 0.0], now=1.0)
    st = servo_state(nominal_joints(model))
    mon.on_servo_state(st, now=1.0)
    st["valid"] = [True] * 17 + [False]
    s = mon.on_servo_state(st, now=1.04)  # one dropped reply: its last position stands in
    assert s["class"] == "stable"
    mon.on_imu([1.0, 0.0, 0.0, 0.0], now=1.2)
    s = mon.on_servo_state(st, now=1.2)  # silent for 0.2 s: not to be trusted
    assert s["class"] == "unknown" and s["violations"] == ["servo_missing.17"]


def test_a_femur_at_its_torque_limit_for_50_ms_is_critical(model) -> None:
    from services.monitor.logic import SATURATED_LOAD, SATURATED_S

    mon = StateMonitor(model)
    q = nominal_joints(model)
    ident = model.servos.ids[1]  # front_left's femur
    load = list(LOADED)
    load[1] = -(SATURATED_LOAD + 0.05)
    load[0] = 0.99  # a coxa at its limit is bracing, not carrying the body: not counted
    classes = []
    for k in range(8):
        t = 10.0 + 0.01 * k
        mon.on_imu([1.0, 0.0, 0.0, 0.0], now=t)
        st = servo_state(q, load, seq=k)
        st["t"] = t
        s = mon.on_servo_state(st, now=t)
        classes.append((s["class"], s["violations"]))
    # 10 ms apart: at its limit from the first state, 50 ms later it is said
    assert [c for c, _ in classes[:5]] == ["stable"] * 5
    assert classes[int(round(SATURATED_S / 0.01))] == ("critical", [f"servo.{ident}.saturated"])
    # a drop below the limit starts the count again
    load[1] = -0.5
    st = servo_state(q, load, seq=9)
    st["t"] = 10.1
    mon.on_imu([1.0, 0.0, 0.0, 0.0], now=10.1)
    assert mon.on_servo_state(st, now=10.1)["class"] == "stable"
    load[1] = -0.95
    st = servo_state(q, load, seq=10)
    st["t"] = 10.11
    assert mon.on_servo_state(st, now=10.11)["class"] == "stable"


@pytest.mark.slow
def test_monitor_service(router: str, zsession) -> None:
    keys = Keys("phantomx")
    model = load_model("phantomx")
    proc = hexapod("monitor", "--robot", "phantomx", "--connect", router)
    try:
        proc.wait_for("monitor ready", timeout=30)
        got: queue.Queue[dict] = queue.Queue()
        sub = zsession.declare_subscriber(
            keys.state, lambda s: got.put(msg.STATE.decode(s.payload.to_bytes())))
        servo_pub = zsession.declare_publisher(keys.servo_state)
        imu_pub = zsession.declare_publisher(keys.imu)
        deadline = time.monotonic() + 10
        while not servo_pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        # Garbage first: it must be rejected without killing the service.
        servo_pub.put(b"\x93garbage")
        imu_pub.put(msg.pack({"t": 1.0, "seq": 1, "quat": [math.nan] * 4}))
        q = nominal_joints(model)
        classes = []
        for k in range(40):
            imu_pub.put(msg.IMU.encode(t=time.monotonic(), seq=k, quat=[1.0, 0.0, 0.0, 0.0]))
            servo_pub.put(msg.SERVO_STATE.encode(**servo_state(q, seq=k)))
            time.sleep(0.01)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(classes) < 20:
            with contextlib.suppress(queue.Empty):
                classes.append(got.get(timeout=1.0)["class"])
        sub.undeclare()
        assert len(classes) >= 20
        assert classes[-1] == "stable" and "unstable" not in classes
        assert proc.alive()
    finally:
        assert proc.stop() == 0, proc.output()
    assert "rejected" in proc.output()


def test_lifted_candidate_is_not_support(model) -> None:
    """A leg the gait has just put down that is still in the air is not in support."""
    from common.kinematics import ik_body

    mon = StateMonitor(model)
    mon.on_imu([1.0, 0.0, 0.0, 0.0], now=1.0)
    mon.on_gait_status([True] * 6, now=1.0)
    tips = np.asarray(model.nominal_tips, dtype=float)
    tips[2, 2] += 0.03  # middle_left still 30 mm up
    q, ok = ik_body(model, tips)
    assert ok.all()
    s = mon.on_servo_state(servo_state(q), now=1.0)
    assert s["support"] == [True, True, False, True, True, True]


def test_a_paused_gaits_stance_does_not_decide_support(model) -> None:
    """While the gait is paused the stabiliser moves the legs: its frozen stance flags
    (here: the tripod it stopped in) say nothing; the loads and the ground plane do."""
    from common.kinematics import ik_body

    mon = StateMonitor(model)
    mon.on_imu([1.0, 0.0, 0.0, 0.0], now=1.0)
    frozen = [True, False, False, True, True, False]
    mon.on_gait_status(frozen, now=1.0, mode="paused")
    tips = np.asarray(model.nominal_tips, dtype=float)
    tips[0, 2] += 0.03  # the stabiliser lifts front_left to re-place it
    q, ok = ik_body(model, tips)
    assert ok.all()
    load = list(LOADED)
    load[1] = 0.0  # its femur carries nothing now
    s = mon.on_servo_state(servo_state(q, load=load), now=1.01)
    assert s["support"] == [False, True, True, True, True, True]
    # walking again: the gait's stance counts as before
    mon.on_gait_status(frozen, now=1.02, mode="walking")
    s = mon.on_servo_state(servo_state(nominal_joints(model)), now=1.03)
    assert s["support"] == frozen
