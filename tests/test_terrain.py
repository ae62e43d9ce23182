"""The least-tilt rule on slopes: the model's ``[terrain]`` parameters (common/model.py),
how the gait tilts the body by them (services/gait/generator.py) and how the monitor
relaxes its orientation bound by the gait's deliberate tilt (services/monitor/logic.py)."""

from __future__ import annotations

import math
import tomllib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.model import ROBOTS_DIR, ModelError, TerrainParams, load_model, model_from_dict

DEG = math.pi / 180.0


def _raw() -> dict:
    return tomllib.loads((ROBOTS_DIR / "phantomx.toml").read_text())


def test_terrain_section_is_loaded_and_checked() -> None:
    m = load_model("phantomx")
    assert m.terrain.level_slope[0] == pytest.approx(12.8 * DEG)
    assert m.terrain.max_slope == pytest.approx(25.0 * DEG)
    assert m.terrain.swing_clearance == pytest.approx(0.015)
    raw = _raw()
    del raw["terrain"]
    assert model_from_dict(raw).terrain == TerrainParams()  # absent: always level
    for bad in ({"level_slope_deg": [30.0, 4.0]}, {"level_slope_deg": [-1.0, 4.0]},
                {"max_slope_deg": 50.0}, {"swing_clearance_mm": 0.0}):
        raw = _raw()
        raw["terrain"].update(bad)
        with pytest.raises(ModelError, match="terrain"):
            model_from_dict(raw)


def test_least_tilt_examples() -> None:
    t = load_model("phantomx").terrain
    assert t.least_tilt(10 * DEG, 0.0) == (0.0, 0.0)  # level up to 12.8°
    roll, pitch = t.least_tilt(20 * DEG, 0.0)
    assert roll == 0.0 and pitch == pytest.approx(-7.2 * DEG)  # nose up the slope
    assert t.least_tilt(-20 * DEG, 0.0)[1] == pytest.approx(7.2 * DEG)  # down: nose down
    assert t.least_tilt(40 * DEG, 0.0)[1] == pytest.approx(-t.max_tilt[0])  # capped
    roll, _ = t.least_tilt(0.0, 10 * DEG)  # ground rising to the left: left side up
    assert roll == pytest.approx(5.9 * DEG)


@given(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8))
def test_least_tilt_leaves_the_ground_within_the_level_slope(ax: float, ay: float) -> None:
    t = load_model("phantomx").terrain
    roll, pitch = t.least_tilt(ax, ay)
    assert abs(pitch) <= t.max_tilt[0] + 1e-12 and abs(roll) <= t.max_tilt[1] + 1e-12
    # what is left of the slope in B: within the level slope, or the tilt is at its cap
    left_x, left_y = ax + pitch, ay - roll
    assert abs(left_x) <= t.level_slope[0] + 1e-12 or abs(pitch) == pytest.approx(t.max_tilt[0])
    assert abs(left_y) <= t.level_slope[1] + 1e-12 or abs(roll) == pytest.approx(t.max_tilt[1])
    # least: never more tilt than the slope beyond the level slope, never against it
    assert abs(pitch) <= max(0.0, abs(ax) - t.level_slope[0]) + 1e-12
    assert pitch * ax <= 0.0 and roll * ay >= 0.0


# --- the monitor: a relaxed orientation bound about the gait's deliberate tilt --------------


def _monitor_state(pitch_deg: float, tilt: tuple[float, float] | None, status_age: float = 0.0
                   ) -> dict:
    import time

    from common.kinematics import nominal_joints
    from common.rotations import rpy_to_quat
    from services.monitor.logic import StateMonitor

    model = load_model("phantomx")
    mon = StateMonitor(model)
    mon.on_imu(list(rpy_to_quat([0.0, math.radians(pitch_deg), 0.0])), now=10.0)
    mon.on_gait_status([True] * 6, now=10.0 - status_age,
                       tilt=None if tilt is None else [tilt[0] * DEG, tilt[1] * DEG])
    q = nominal_joints(model)
    return mon.on_servo_state(dict(t=time.monotonic(), seq=1, position=[float(v) for v in q],
                                   speed=[0.0] * 18, load=[0.0, 0.3, 0.1] * 6,
                                   voltage=[12.0] * 18, temperature=[30.0] * 18,
                                   error=[0] * 18), now=10.0)


@pytest.mark.parametrize(("pitch", "tilt", "cls", "relaxed"), [
    (-7.0, None, "unstable", []),  # no tilt asked for: 7° nose up is a violation
    (-7.0, (0.0, -7.2), "stable", ["orientation.pitch"]),  # the deliberate tilt: stable
    (-11.0, (0.0, -7.2), "critical", ["orientation.pitch"]),  # 3.8° past it: critical
    (-13.0, (0.0, -7.2), "unstable", ["orientation.pitch"]),  # beyond the relaxed bound
    (-1.0, (0.0, -7.2), "unstable", ["orientation.pitch"]),  # level, while tilted on purpose
    (-18.0, (0.0, -17.0), "unstable", ["orientation.pitch"]),  # capped at 12.2° (+5°)
    (-14.0, (0.0, -17.0), "stable", ["orientation.pitch"]),
])
def test_the_gaits_tilt_relaxes_the_orientation_bound(pitch: float, tilt, cls: str,
                                                      relaxed: list[str]) -> None:
    s = _monitor_state(pitch, tilt)
    assert s["class"] == cls, s["violations"]
    assert s["relaxed"] == relaxed
    # the tilt the bound was taken about, capped, for a recovery to aim at
    want = 0.0 if tilt is None else max(tilt[1], -12.2) * DEG
    assert s["tilt"] == pytest.approx([0.0, want], abs=1e-9)
    assert s["rpy"][1] == pytest.approx(pitch * DEG, abs=1e-9)  # the measured pitch
    if cls == "unstable":
        assert "orientation.pitch" in s["violations"]


def test_a_stale_gait_status_relaxes_nothing() -> None:
    s = _monitor_state(-7.0, (0.0, -7.2), status_age=1.0)
    assert s["class"] == "unstable" and s["relaxed"] == [] and s["tilt"] == [0.0, 0.0]


# --- the gait: the least tilt, touchdowns and the foothold memory --------------------------


def _slope_tips(model, slope_deg: float, tilt_pitch: float = 0.0):
    """Nominal x, y on a ground rising along x by ``slope_deg`` (level frame), in B of a
    body pitched by ``tilt_pitch`` (rad)."""
    import numpy as np

    from common.rotations import rpy_to_matrix

    p = np.asarray(model.nominal_tips, dtype=float).copy()
    p[:, 2] += math.tan(math.radians(slope_deg)) * p[:, 0]
    return p @ np.asarray(rpy_to_matrix((0.0, tilt_pitch, 0.0)))


def _terrain_gait(model):
    from dataclasses import replace

    from services.gait.generator import GaitGenerator
    from services.gait.params import default_params

    return GaitGenerator(model, replace(default_params(model), terrain=True))


def test_the_gait_tilts_by_the_least_tilt_on_a_steep_slope_and_stays_reachable() -> None:
    import numpy as np

    from services.gait.generator import TILT_RATE

    model = load_model("phantomx")
    gen = _terrain_gait(model)
    for _ in range(30):
        gen.observe_ground(_slope_tips(model, 20.0), (0.0, 0.0, 0.0), [True] * 6)
    gen.set_goal(2.0, 0.0)
    dt = 0.02
    want = model.terrain.least_tilt(math.radians(20.0), 0.0)[1]
    outs = []
    for _ in range(int(abs(want) / TILT_RATE / dt) + 60):
        outs.append(gen.tick(dt))
        # the body turns as it tilts: the ground it sees turns with it
        gen.observe_ground(_slope_tips(model, 20.0, float(gen.tilt[1])),
                           (0.0, float(gen.tilt[1]), 0.0), [True] * 6)
    assert all(o.ok for o in outs)
    assert gen.tilt[1] == pytest.approx(want, abs=1e-9)  # nose up by 7.2°
    assert np.all(np.abs(np.diff([o.tilt[1] for o in outs])) <= TILT_RATE * dt + 1e-12)
    # in U the ground rises at the level slope: the footholds follow 12.8°, not 20°
    slope_u = gen._ground_slope()
    assert math.degrees(math.atan(slope_u[0])) == pytest.approx(20.0 - 7.2, abs=0.2)


def test_flat_ground_is_walked_level_and_untilted() -> None:
    model = load_model("phantomx")
    gen = _terrain_gait(model)
    for _ in range(10):
        gen.observe_ground(_slope_tips(model, 0.5), (0.0, 0.0, 0.0), [True] * 6)
    gen.set_goal(0.5, 0.0)
    outs = [gen.tick(0.02) for _ in range(100)]
    assert all(o.tilt[0] == 0.0 and o.tilt[1] == 0.0 for o in outs)


def test_touchdown_detector_fires_on_a_stopped_foot_only_while_watched() -> None:
    import numpy as np

    from services.gait.touchdown import CONFIRM, TOLERANCE, TouchdownDetector

    det = TouchdownDetector()
    goal = np.zeros((6, 3))
    watched = np.array([True, False, False, False, False, False])
    hits = []
    for k in range(6):
        goal[:, 2] = -0.002 * k  # every goal descending 2 mm a state (0.2 m/s)
        measured = goal.copy()
        measured[0, 2] = measured[1, 2] = 0.0 if k >= 2 else goal[0, 2]  # stopped at 0
        hits.append(det.update(0.01 * k, measured, goal, watched))
    first = next(k for k, h in enumerate(hits) if h[0])
    # stopped at k = 2: above by 2 mm a state; past TOLERANCE + the lag allowance
    assert 2 * (first - 2 + 1) * 1e-3 >= TOLERANCE and first >= 2 + CONFIRM - 1
    assert sum(int(h[0]) for h in hits) == 1  # once per descent
    assert not any(h[1] for h in hits)  # leg 1 was not watched


def test_a_sensed_touchdown_ends_the_swing_where_the_foot_is() -> None:
    import numpy as np

    model = load_model("phantomx")
    gen = _terrain_gait(model)
    gen.ground = np.zeros(2)
    gen.set_goal(2.0, 0.0)
    for _ in range(200):  # into a steady walk
        gen.tick(0.02)
    leg = next(i for i in range(6) if not gen.legs[i].stance)
    while not gen.watching()[leg]:
        gen.tick(0.02)
    assert gen.contact(leg) and gen.legs[leg].landed
    assert not gen.contact(leg)  # no longer watched
    before = gen.tips[leg].copy()
    out = gen.tick(0.02)
    # it moves like a stance foot (still in W): back by the body's step, same height
    assert out.tips[leg, 2] == pytest.approx(before[2], abs=1e-9)
    assert out.tips[leg, 0] == pytest.approx(before[0] - gen.velocity[0] * 0.02, abs=1e-6)
    assert len(gen.memory.points) == 1


def test_foothold_memory_is_local_and_bounded() -> None:
    import numpy as np

    from services.gait.touchdown import MEMORY_LIMIT, MEMORY_RADIUS, FootholdMemory

    mem = FootholdMemory()
    assert mem.height(np.zeros(2)) == 0.0
    mem.add(np.array([1.0, 0.2]), 0.03)
    mem.add(np.array([1.0, -0.2]), -0.02)
    mem.add(np.array([2.0, 0.0]), 1.0)  # clipped
    assert mem.height(np.array([1.01, 0.2])) == pytest.approx(0.03)
    assert mem.height(np.array([1.0, 0.0])) == 0.0  # none within the radius
    assert mem.height(np.array([2.0, 0.0])) == pytest.approx(MEMORY_LIMIT)
    assert MEMORY_RADIUS < 0.4
    mem.add(np.array([np.nan, 0.0]), 0.0)  # ignored
    assert len(mem.points) == 3


# --- the terrain experiment's scoring (experiments/terrain.py) ------------------------------


def test_terrain_scenes_parse() -> None:
    from experiments.terrain import parse_scene

    assert parse_scene("slope:20") == ("slope", 20.0)
    assert parse_scene("slope:-15") == ("slope", -15.0)
    assert parse_scene("rough") == ("rough", 0.0) and parse_scene("step") == ("step", 0.0)
    for bad in ("slope", "slope:x", "slope:40", "stairs", "rough:3"):
        with pytest.raises(ValueError, match="scene"):
            parse_scene(bad)


def test_terrain_walk_is_scored_on_the_truth() -> None:
    import numpy as np

    from common.rotations import rpy_to_quat
    from experiments.terrain import score_walk, table

    feet = [[0.2, 0.2, 0.0], [0.2, -0.2, 0.0], [0.0, 0.25, 0.0], [0.0, -0.25, 0.0],
            [-0.2, 0.2, 0.0], [-0.2, -0.2, 0.0]]
    truth = []
    for k in range(200):  # 4 s at 50 Hz, walking 0.5 m/s up to x = 2, pitching 6° half-way
        x = 0.01 * k
        pitch = -6.0 * DEG if k >= 100 else 0.0
        f = [[a + x, b, c] for a, b, c in feet]
        truth.append((0.02 * k, {"position": [x, 0.0, 0.1], "quat": list(rpy_to_quat(
            [0.0, pitch, 0.0])), "feet": f, "ground": [0.0] * 6, "contacts": [True] * 6}))
    states = [(0.02 * k, [0.0, -6.0 * DEG if k >= 100 else 0.0, 0.0], "stable", [])
              for k in range(200)]
    events = [(1.0, {"event": "critical"}), (1.5, {"event": "recovered"})]
    r = score_walk(truth, states, events, (0.12, 0.08, 0.02), 0.5, "slope")
    assert r["reached_x"] == pytest.approx(1.99) and r["losses"] == 0
    assert r["max_abs_pitch_deg"] == pytest.approx(6.0, abs=1e-6)
    assert r["sigma_pitch_deg"] == pytest.approx(6.0 / math.sqrt(2), abs=1e-6)
    assert r["slope_window_reached"] and r["slope_max_abs_pitch_deg"] == pytest.approx(6.0)
    assert r["critical_states"] == 1 and r["recoveries"] == 1
    # the feet lifted off the ground (none supports): the CoM is outside a polygon of none
    lifted = [(t, {**m, "contacts": [False] * 6,
                   "feet": [[a, b, 0.05] for a, b, _ in m["feet"]]}) for t, m in truth]
    assert score_walk(lifted, states, [], (0.12, 0.08, 0.02), 0.5, "rough")["losses"] >= 1
    text = table([{**r, "robot": "phantomx", "scene_spec": "slope:20", "stalled": False,
                   "pitch_target_deg": 9.2}])
    assert "slope:20" in text and "6.0° (≤ 9.2°)" in text
    assert np.isfinite(r["sigma_roll_imu_deg"])


@pytest.mark.parametrize("robot", ["phantomx", "phantomx_long"])
@pytest.mark.parametrize("slope_deg", [-25.0, 20.0, 25.0])
def test_the_gaits_goals_on_a_steep_slope_stay_inside_the_drivers_safe_ranges(
        robot: str, slope_deg: float) -> None:
    # The driver refuses a goal outside its safe ranges and the gait then stops itself:
    # the footholds, the sinking stance and the tilt must be planned inside them, not
    # inside the servos' wider ±150°.
    import numpy as np

    model = load_model(robot)
    lo, hi = np.asarray(model.safety.joint_ranges).T
    gen = _terrain_gait(model)
    for _ in range(30):
        gen.observe_ground(_slope_tips(model, slope_deg), (0.0, 0.0, 0.0), [True] * 6)
    gen.set_goal(3.0, 0.0)
    worst = 0.0
    for _ in range(600):
        out = gen.tick(0.02)
        worst = max(worst, float(np.max(np.maximum(out.joints - hi, lo - out.joints))))
        gen.observe_ground(_slope_tips(model, slope_deg, float(gen.tilt[1])),
                           (0.0, float(gen.tilt[1]), 0.0), out.stance)
    assert worst <= 1e-9, f"{math.degrees(worst):.2f}° outside a safe range"
    assert gen.odometry[0] > 1.0  # and it walks on


def test_levelling_turn_brings_a_tilted_body_back_and_ignores_small_errors() -> None:
    import numpy as np

    from common.rotations import matrix_to_rpy, rpy_to_matrix
    from services.gait.generator import LEVEL_DEADBAND, LEVEL_RATE, levelling_turn

    assert levelling_turn(np.array([0.4 * LEVEL_DEADBAND, -0.9 * LEVEL_DEADBAND]), 0.02) is None
    assert levelling_turn(np.array([math.nan, 0.0]), 0.02) is None
    # a body 4° nose-down and 2° rolled, feet still in W: each turn applied to the tips is
    # the body turning by the turn's transpose-inverse, R ← R·ΔR (the docstring's rule)
    r = rpy_to_matrix((2 * DEG, 4 * DEG, 0.0))
    err = []
    for _ in range(200):
        rpy = np.asarray(matrix_to_rpy(r))[:2]
        err.append(float(np.max(np.abs(rpy))))
        turn = levelling_turn(rpy, 0.02)
        if turn is None:
            break
        step = np.degrees(np.abs(np.asarray(matrix_to_rpy(turn))[:2]))
        assert np.all(step <= math.degrees(LEVEL_RATE) * 0.02 + 1e-9)
        r = r @ turn
    assert err[0] == pytest.approx(4 * DEG, rel=1e-3)
    assert err[-1] <= LEVEL_DEADBAND + 1e-9  # back within the dead band
    assert all(b <= a + 1e-12 for a, b in zip(err, err[1:], strict=False))


def test_attitude_feedback_turns_the_stance_feet_so_the_body_levels() -> None:
    """The gait walking on flat ground sees the body pitched 3° (a foot landed high): with
    attitude feedback its stance tips turn so that, feet still in W, the body comes level;
    without it, or with a stale attitude, they do not turn."""
    from dataclasses import replace

    import numpy as np

    from common.rotations import matrix_to_rpy, rpy_to_matrix
    from services.gait.generator import GaitGenerator
    from services.gait.params import default_params

    model = load_model("phantomx")

    def run(feedback: bool, fresh: bool) -> float:
        gen = GaitGenerator(model, replace(default_params(model), terrain=True,
                                           attitude_feedback=feedback))
        gen.set_goal(1.0, 0.0)
        r = rpy_to_matrix((0.0, 3 * DEG, 0.0))  # the body's attitude (B → level)
        for k in range(60):
            before = gen.tips.copy()
            stance = gen.stance.copy()
            if fresh or k == 0:
                gen.observe_ground(gen.tips, (*matrix_to_rpy(r)[:2], 0.0), [True] * 6)
            gen.tick(0.02)
            stance &= gen.stance  # feet down before and after: a lift-off is no turn
            if stance.sum() < 3:  # the tripods swapped in this tick
                continue
            # the turn of the stance tips this tick (besides the walk's own translation,
            # which keeps the tips' shape), taken as the body's: tips' = ΔRᵀ·tips
            a, b = before[stance], gen.tips[stance]
            a, b = a - a.mean(axis=0), b - b.mean(axis=0)
            u, _, vt = np.linalg.svd(a.T @ b)  # Kabsch: b ≈ a @ dr.T
            dr = (u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt).T
            r = r @ dr.T
        return float(abs(matrix_to_rpy(r)[1]))

    assert run(True, True) < 0.6 * DEG  # levelled from 3° within 1.2 s (gain 2/s)
    assert run(False, True) == pytest.approx(3 * DEG, abs=0.05 * DEG)
    # one attitude seen at the start is acted on for LEVEL_MAX_AGE only, then no more
    assert run(True, False) == pytest.approx(3 * DEG * math.exp(-2.0 * 0.1), abs=0.1 * DEG)
