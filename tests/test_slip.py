"""The slip detector (services/monitor/slip.py): synthetic feet, recorded slips, the
monitor's violation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.bench_slip import detect, false_alarms, latency, true_onset
from benchmarks.slip_rig import Recording
from common.model import LEG_NAMES, load_model
from services.monitor.logic import StateMonitor
from services.monitor.slip import SlipDetector, SlipParams

DATA = Path(__file__).parent / "data" / "slips"
RATE = 100.0  # states per second


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _walk(feet_w: np.ndarray, seconds: float, slip_leg: int | None = None,
          slip_from: float = 1.0, slip_speed: float = 0.2, noise: float = 0.0,
          seed: int = 0, skid=None):
    """States (t, tips in B, IMU quaternion) of a body moving (forward, yawing) over feet
    fixed in W; one may slide (or ``skid(t, feet)`` moves some)."""
    rng = np.random.default_rng(seed)
    for k in range(int(seconds * RATE)):
        t = k / RATE
        feet = feet_w.copy()
        if slip_leg is not None and t > slip_from:
            feet[slip_leg, 0] += slip_speed * (t - slip_from)
        if skid is not None:
            feet = skid(t, feet)
        pos = np.array([0.1 * t, 0.02 * t, 0.1])
        yaw = 0.2 * t
        tips = (feet - pos) @ _rot_z(yaw)  # Rᵀ (p − pos), row-wise
        quat = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        yield t, tips + rng.uniform(-noise, noise, tips.shape), quat


FEET = np.array([[0.2, 0.15, 0], [0.2, -0.15, 0], [0.0, 0.25, 0], [0.0, -0.25, 0],
                 [-0.2, 0.15, 0], [-0.2, -0.15, 0]], dtype=float)
TRIPOD = np.array([True, False, False, True, True, False])


@given(st.sampled_from([0, 3, 4]), st.floats(0.15, 0.5))
@settings(max_examples=30, deadline=None)
def test_a_sliding_support_foot_is_found_whoever_moves_the_body(leg: int, speed: float) -> None:
    det = SlipDetector()
    first = None
    for t, tips, q in _walk(FEET, 2.0, slip_leg=leg, slip_speed=speed, noise=0.001):
        slipping, v, d = det.update(t, tips, TRIPOD, q)
        assert not slipping[~TRIPOD].any()
        if t <= 1.0:
            assert not slipping.any(), (t, d)
        elif slipping[leg] and first is None:
            first = t
            others = [i for i in np.flatnonzero(TRIPOD) if i != leg]
            assert not slipping[others].any()
    assert first is not None
    # 10 mm of relative slide within the horizon, or the fast path (6 mm, rising)
    # 10 mm of relative slide (or the fast path's 6 mm, rising), seen through the 50 ms
    # average at the horizon's end (half of it late) and the settle time
    p = SlipParams()
    assert first - 1.0 <= p.displacement / speed + 0.5 * p.smooth_s + p.settle + 0.04


def test_noise_and_body_motion_alone_are_no_slip() -> None:
    det = SlipDetector()
    for t, tips, q in _walk(FEET, 20.0, noise=0.002, seed=3):  # ±2 mm: an AX tick at a long tip
        assert not det.update(t, tips, np.ones(6, dtype=bool), q)[0].any()


def test_a_foot_leaving_support_forgets_its_history() -> None:
    det = SlipDetector()
    walk = list(_walk(FEET, 3.0))
    for t, tips, q in walk[:100]:
        det.update(t, tips, TRIPOD, q)
    # leg 0 lifts, is carried 5 cm forward, lands again: no slip, it was in the air
    for t, tips, q in walk[100:150]:
        det.update(t, tips, TRIPOD & (np.arange(6) != 0), q)
    for t, tips, q in walk[150:]:
        tips = tips.copy()
        tips[0, 0] += 0.05
        assert not det.update(t, tips, TRIPOD, q)[0].any()


def test_two_feet_skidding_about_a_third_do_not_blame_a_standing_foot() -> None:
    """Feet 0 and 3 swing about foot 1 (a yawing skid of three feet: their mutual
    distances stay) while foot 4 stands: the distances to 4 change, and a detector of
    distances alone blamed 4 (the long robot's ripple gait at slope 32 with a payload).
    The feet's vectors say 0 and 3 moved: no standing foot is flagged."""
    four = np.array([True, True, False, True, True, False])

    def skid(t: float, feet: np.ndarray) -> np.ndarray:
        a = 0.4 * max(0.0, t - 1.0)  # rad about foot 1
        r = _rot_z(a)
        out = feet.copy()
        for i in (0, 3):
            out[i] = feet[1] + r @ (feet[i] - feet[1])
        return out

    det = SlipDetector()
    for t, tips, q in _walk(FEET, 1.6, skid=skid, noise=0.001):
        slipping = det.update(t, tips, four, q)[0]
        assert not slipping[[1, 4]].any(), t


def test_fewer_than_three_settled_feet_say_nothing() -> None:
    det = SlipDetector(SlipParams())
    two = np.array([True, True, False, False, False, False])
    for t, tips, q in _walk(FEET, 2.0, slip_leg=0):
        slipping, speed, disp = det.update(t, tips, two, q)
        assert not slipping.any() and not speed.any() and not disp.any()


def _recordings(kind: str) -> list[Path]:
    paths = sorted(DATA.glob(f"*-{kind}-*.npz"))
    assert paths, f"no recordings in {DATA} (hexapod bench slip --record {DATA})"
    return paths


@pytest.mark.parametrize("path", _recordings("plate"), ids=lambda p: p.stem)
def test_recorded_plate_slips_are_detected(path: Path) -> None:
    rec = Recording.read(path)
    slipping = detect(rec)
    assert true_onset(rec, rec.plate_leg, rec.plate_at) is not None
    lat = latency(rec, slipping)
    # the whole replay is in sim time: the bound is the algorithm's, not the machine's
    assert lat is not None and lat <= 0.15, lat
    # Until the plate leg is found, every flag is a foot that really slides (the plate,
    # laid at the next foothold, can reach under a standing neighbour too).
    found = float(rec.t[np.flatnonzero(slipping[:, rec.plate_leg] & (rec.t > rec.plate_at))[0]])
    assert false_alarms(rec, slipping, t_to=found) == []


@pytest.mark.parametrize("path", _recordings("walk"), ids=lambda p: p.stem)
def test_recorded_walking_raises_no_alarm(path: Path) -> None:
    rec = Recording.read(path)
    assert not detect(rec)[rec.t > 1.0].any()


def test_the_monitor_calls_a_slipping_state_critical() -> None:
    rec = Recording.read(DATA / "phantomx_long-plate-0.npz")
    model = load_model(rec.robot)
    mon = StateMonitor(model)
    seen: list[tuple[float, str, list[str]]] = []
    for k in range(len(rec.t)):
        now = float(rec.t[k])
        mon.on_imu(list(rec.quat[k]), now)
        mon.on_gait_status([bool(v) for v in rec.stance[k]], now)
        servo = {"t": now, "seq": k, "position": list(rec.joints[k]),
                 "load": list(np.clip(rec.load[k], -1, 1)), "error": [0] * 18,
                 "goal": list(rec.goal[k])}
        s = mon.on_servo_state(servo, now)
        seen.append((now, s["class"], s["violations"]))
        assert len(s["slip"]) == 6
    name = f"slip.{LEG_NAMES[rec.plate_leg]}"
    hits = [(t, c) for t, c, v in seen if name in v]
    assert hits and all(c in ("critical", "unstable") for _t, c in hits)
    assert not [v for t, _c, v in seen if 1.0 < t < rec.plate_at and any(
        x.startswith("slip.") for x in v)]


def test_servo_alarms_and_limp_servos_are_critical_violations() -> None:
    model = load_model("phantomx")
    mon = StateMonitor(model)
    from common.kinematics import nominal_joints

    joints = [float(v) for v in nominal_joints(model)]
    mon.on_imu([1.0, 0.0, 0.0, 0.0], 0.0)
    error = [0] * 18
    error[4] = 0x20  # overload on joint 4
    limp = [False] * 18
    limp[7] = True
    s = mon.on_servo_state({"t": 0.0, "seq": 1, "position": joints, "load": [0.1] * 18,
                            "error": error, "limp": limp}, 0.0)
    ids = model.servos.ids
    assert f"servo.{ids[4]}.overload" in s["violations"]
    assert f"servo.{ids[7]}.limp" in s["violations"]
    assert s["class"] == "critical"


def test_a_state_read_across_a_host_stall_is_kept_out() -> None:
    """A servo state that comes 60 ms late (the host stalled while the driver read the
    servos one by one) mixes positions from before and after: one leg's tip jumping
    10 mm is not a slip."""
    det = SlipDetector()
    walk = list(_walk(FEET, 2.0))
    for k, (t, tips, q) in enumerate(walk):
        if k == 120:
            t += 0.06
            tips = tips.copy()
            tips[0, 0] += 0.012
        elif k > 120:
            t += 0.06
        assert not det.update(t, tips, TRIPOD, q)[0].any(), t
