"""The §9 experiment harness: pure scoring on synthetic data, and one short end-to-end run.

The end-to-end test runs the harness as a user would (``hexapod experiment``) against
the whole system: the sensitivity command on one cell with one slip per arm, one
leg-slip event and one slope, and checks that every event is scored with every measure
and that the report has every table and figure (the statistics themselves are not
asserted: they are the experiment's result).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from experiments import grid, report, scoring
from tests.procs import hexapod

SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def test_hull_drops_interior_and_collinear_points() -> None:
    pts = np.vstack([SQUARE, [[0.5, 0.5], [0.5, 0.0], [0.2, 0.7]]])
    hull = scoring.convex_hull(pts)
    assert len(hull) == 4
    assert {tuple(p) for p in hull} == {tuple(p) for p in SQUARE}
    # counter-clockwise: positive shoelace area
    x, y = hull[:, 0], hull[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(1.0)


def test_com_just_inside_and_just_outside_the_support_polygon() -> None:
    assert scoring.polygon_margin([0.5, 0.5], SQUARE) == pytest.approx(0.5)
    assert scoring.polygon_margin([0.999, 0.5], SQUARE) == pytest.approx(0.001)
    assert scoring.polygon_margin([1.001, 0.5], SQUARE) == pytest.approx(-0.001)
    assert scoring.polygon_margin([2.0, 2.0], SQUARE) == pytest.approx(-math.sqrt(2))


def test_static_margin_uses_only_the_feet_in_contact() -> None:
    feet = np.array([[0.3, 0.3, 0], [0.3, -0.3, 0], [0, 0.4, 0], [0, -0.4, 0],
                     [-0.3, 0.3, 0], [-0.3, -0.3, 0]], dtype=float)
    all_down = [True] * 6
    assert scoring.static_margin([0, 0, 0.3], feet, all_down) == pytest.approx(0.3)
    # A tripod FL, MR, RL: the CoM at the origin is inside; shifted left beyond the
    # FL–RL edge (x = ... y = 0.3) it is outside.
    tripod = [True, False, False, True, True, False]
    assert scoring.static_margin([0, 0, 0.3], feet, tripod) > 0
    assert scoring.static_margin([0, 0.31, 0.3], feet, tripod) == pytest.approx(-0.01)
    # Two feet: a segment, never inside.
    assert scoring.static_margin([0, 0, 0.3], feet, [True, True] + [False] * 4) < 0


def test_loss_needs_a_sustained_negative_margin_or_the_body_down() -> None:
    t = np.arange(0.0, 2.0, 0.02)
    margin = np.full_like(t, 0.1)
    margin[10] = -0.3  # one sample (a tripod hand-over): not a loss
    low = np.full_like(t, 0.3)
    assert scoring.stability_losses(t, margin, low) == []
    margin[50:60] = -0.01  # 0.18 s outside
    eps = scoring.stability_losses(t, margin, low)
    assert [e.kind for e in eps] == ["outside"] and eps[0].duration == pytest.approx(0.18)
    low[80:] = 0.0  # the body on the floor
    assert [e.kind for e in scoring.stability_losses(t, margin, low)] == ["outside",
                                                                          "body_down"]


def test_body_lowest_point() -> None:
    half = (0.12, 0.08, 0.02)
    level = scoring.body_lowest_z(np.array([[0, 0, 0.3]]), np.array([[1, 0, 0, 0]]), half)
    assert level[0] == pytest.approx(0.28)
    # rolled 90° about x: the 0.08 half-width now points down
    q = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0]
    side = scoring.body_lowest_z(np.array([[0, 0, 0.3]]), np.array([q]), half)
    assert side[0] == pytest.approx(0.22)


def test_sigma_is_about_zero_not_about_the_mean() -> None:
    # A constant 3° tilt: the sample standard deviation is 0, σ about zero is 3°.
    assert scoring.sigma_about_zero(np.full(100, 3.0)) == pytest.approx(3.0)
    s = np.sin(np.linspace(0, 2 * np.pi, 10_000, endpoint=False)) * 2.0 + 1.0
    assert scoring.sigma_about_zero(s) == pytest.approx(math.sqrt(1.0 + 2.0), rel=1e-6)
    assert math.isnan(scoring.sigma_about_zero([]))
    g = [np.full(10, 1.0), np.full(30, 3.0)]
    pooled = math.sqrt((10 * 1 + 30 * 9) / 40)
    assert scoring.pooled_sigma(g) == pytest.approx(pooled)
    assert scoring.pool_sigmas([1.0, 3.0], [10, 30]) == pytest.approx(pooled)


def test_bootstrap_interval_brackets_the_pooled_sigma() -> None:
    rng = np.random.default_rng(3)
    groups = [rng.normal(0.0, 2.0, 200) for _ in range(20)]
    lo, hi = scoring.bootstrap_sigma_ci(groups, seed=1)
    s = scoring.pooled_sigma(groups)
    assert lo < s < hi
    assert lo > 1.8 and hi < 2.2
    assert all(math.isnan(v) for v in scoring.bootstrap_sigma_ci(groups[:1]))


def test_wilson_interval() -> None:
    # By hand: p = 1/3, n = 18, z = 1.96 → centre (p + z²/2n)/(1 + z²/n) = 0.3626,
    # half-width z·√(p(1−p)/n + z²/4n²)/(1 + z²/n) = 0.1999.
    lo, hi = scoring.wilson_interval(6, 18)
    assert lo == pytest.approx(0.1628, abs=1e-4) and hi == pytest.approx(0.5625, abs=1e-4)
    lo, hi = scoring.wilson_interval(0, 18)
    assert lo == 0.0 and hi == pytest.approx(0.1759, abs=1e-4)
    lo, hi = scoring.wilson_interval(18, 18)
    assert hi == 1.0 and lo == pytest.approx(0.8241, abs=1e-4)
    assert scoring.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        scoring.wilson_interval(3, 2)


def test_slip_and_overloads() -> None:
    t = np.arange(0.0, 1.0001, 0.1)
    v = np.full_like(t, 0.2)
    c = np.ones_like(t, dtype=bool)
    assert scoring.slip_distance(t, v, c) == pytest.approx(0.2)
    c[5:] = False  # in the air from 0.5 s: only 0.4 s of contact pairs count
    assert scoring.slip_distance(t, v, c) == pytest.approx(0.08)
    o = np.zeros((5, 18), dtype=bool)
    o[0, 2] = True  # latched before the event: not new
    o[:, 2] = True
    o[3:, 7] = True
    assert scoring.new_overloads(o) == [7]


# --- topples, CoM outside, external torque, the slip onset and its detection --------------


def _level(n: int) -> np.ndarray:
    return np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))


def test_a_topple_is_a_tilt_beyond_45_degrees_or_the_body_on_the_floor() -> None:
    t = np.arange(0.0, 1.0, 0.02)
    roll = np.zeros_like(t)
    pitch = np.zeros_like(t)
    low = np.full_like(t, 0.2)
    assert scoring.topple_episodes(t, roll, pitch, low) == []
    roll[20:30] = math.radians(44.0)  # steep, but not beyond the limit
    assert scoring.topple_episodes(t, roll, pitch, low) == []
    pitch[25:35] = -math.radians(60.0)
    (tilt,) = scoring.topple_episodes(t, roll, pitch, low)
    assert tilt.kind == "tilt" and tilt.start == pytest.approx(0.5)
    assert tilt.end == pytest.approx(0.68)
    low[40:] = 0.0
    assert [e.kind for e in scoring.topple_episodes(t, roll, pitch, low)] == ["tilt",
                                                                            "body_down"]


def test_every_com_excursion_counts_with_its_seconds() -> None:
    t = np.arange(0.0, 2.0, 0.01)
    m = np.full_like(t, 0.05)
    m[10] = -0.01  # one sample: an episode of one interval (a tripod hand-over)
    m[100:130] = -0.02  # 0.3 s outside
    eps = scoring.outside_episodes(t, m)
    assert len(eps) == 2 and eps[1].duration == pytest.approx(0.29)
    assert scoring.outside_seconds(t, m) == pytest.approx(0.31)
    # the sustained rule counts only the second
    assert len(scoring.stability_losses(t, m, np.full_like(t, 0.3))) == 1
    assert scoring.outside_seconds(t[:1], m[:1]) == 0.0


def test_peak_external_torque_and_its_joint() -> None:
    e = np.zeros((50, 18))
    assert scoring.peak_torque(e) == (0.0, 0)
    e[20, 4] = 0.7
    e[30, 13] = 1.9
    assert scoring.peak_torque(e) == (pytest.approx(1.9), 13)
    assert scoring.peak_torque(np.zeros((0, 18))) == (0.0, None)


def _slip_series() -> dict:
    """A foot that lands at 0.2 s, stands, and from 0.5 s slides at 0.3 m/s until it lifts
    at 0.9 s; the gait has it in stance from 0.18 s to 0.9 s; truth at 50 Hz."""
    t = np.round(np.arange(0.0, 1.2, 0.02), 6)
    contact = (t >= 0.2) & (t < 0.9)
    speed = np.where(contact & (t >= 0.5), 0.3, 0.0)
    speed[(t >= 0.2) & (t < 0.24)] = 0.08  # the touchdown's transient: fast, but brief
    st_t = np.arange(0.0, 1.2, 0.02) + 0.005
    st = (st_t >= 0.18) & (st_t < 0.9)
    return {"t": t, "contact": contact, "speed": speed, "stance_t": st_t, "stance": st}


def test_the_true_slip_onset_is_the_first_fast_sample_of_a_real_slide() -> None:
    s = _slip_series()
    stance = scoring.stance_at(s["t"], s["stance_t"], s["stance"])
    assert not stance[s["t"] < 0.185].any() and stance[(s["t"] > 0.2) & (s["t"] < 0.88)].all()
    on = scoring.slip_onset(s["t"], s["contact"], stance, s["speed"])
    assert on is not None
    # The landing transient (0.08 m/s for 40 ms) is in the same contact run, which slides
    # 12 cm: the onset is that first fast sample in stance, at 0.2 s.
    assert on.t == pytest.approx(0.2) and on.slide_m == pytest.approx(0.1194, abs=1e-4)
    # A run without the transient: the onset is the crossing of 0.05 m/s between the
    # samples at 0.48 (0) and 0.50 s (0.3 m/s).
    quiet = s["speed"].copy()
    quiet[quiet == 0.08] = 0.0
    on = scoring.slip_onset(s["t"], s["contact"], stance, quiet)
    assert on is not None and on.t == pytest.approx(0.48 + 0.02 / 6)
    # Out of the gait's stance it is not a support foot slipping.
    assert scoring.slip_onset(s["t"], s["contact"], np.zeros_like(stance), quiet) is None
    # A contact run that slides less than 10 mm is not a slip.
    short = np.where(s["t"] < 0.52, quiet, 0.0)
    assert scoring.slip_onset(s["t"], s["contact"], stance, short) is None


def test_slip_detection_and_first_command_are_timed_from_the_onset() -> None:
    s = _slip_series()
    speed = s["speed"].copy()
    speed[speed == 0.08] = 0.0
    stance = scoring.stance_at(s["t"], s["stance_t"], s["stance"])
    states_t = list(np.arange(0.0, 1.2, 1 / 130))
    viol = [["slip.front_left"] if 0.53 <= x <= 0.7 else
            (["slip.rear_right"] if abs(x - 0.3) < 0.004 else []) for x in states_t]
    sc = scoring.score_slip(t_truth=s["t"], contact=s["contact"], stance=stance, speed=speed,
                            state_t=states_t, violations=viol, leg_name="front_left",
                            since=0.2, until=1.2, command_t=[0.1, 0.56])
    first = min(x for x in states_t if x >= 0.53)
    assert sc.onset == pytest.approx(0.48 + 0.02 / 6)
    assert sc.detected == pytest.approx(first)
    assert sc.detection_latency == pytest.approx(first - sc.onset)
    assert sc.first_command == 0.56  # the command before the touchdown is not this slip's
    assert sc.command_latency == pytest.approx(0.56 - sc.onset)
    assert sc.other_leg_detections == 1
    # A command that answered an earlier critical state (after the touchdown, long before
    # the slide began) is not this slip's reaction.
    early = scoring.score_slip(t_truth=s["t"], contact=s["contact"], stance=stance,
                               speed=speed, state_t=states_t, violations=viol,
                               leg_name="front_left", since=0.2, until=1.2,
                               command_t=[0.25, 0.56])
    assert early.first_command == 0.56 and early.command_latency > 0
    # A monitor without the detector: nothing detected, the onset still measured.
    none = scoring.score_slip(t_truth=s["t"], contact=s["contact"], stance=stance,
                              speed=speed, state_t=states_t, violations=[[]] * len(states_t),
                              leg_name="front_left", since=0.2, until=1.2, command_t=[])
    assert none.onset is not None and none.detected is None and none.detection_latency is None
    assert none.command_latency is None


def _event(topple: bool = False, overloads: tuple = (), outside_s: float = 0.0,
           sigma: tuple = (0.01, 0.02), latency: float | None = 0.03,
           torque: float = 0.0) -> dict:
    return {"on_plate": True, "stabiliser": [{"event": "critical"}, {"event": "recovered"}],
            "score": {"topple": topple, "lost_static_stability": topple or outside_s >= 0.1,
                      "outside_episodes": 1 if outside_s else 0, "negative_margin_s": outside_s,
                      "overloads": list(overloads), "peak_external_torque": torque,
                      "max_abs_roll_truth": 0.1, "max_abs_pitch_truth": 0.2,
                      "sigma_roll_imu": sigma[0], "sigma_pitch_imu": sigma[1], "n_imu": 100},
            "slip": {"onset": 0.1, "detected": None if latency is None else 0.1 + latency,
                     "detection_latency": latency, "command_latency": latency,
                     "other_leg_detections": 0}}


def test_a_cell_summary_and_its_targets() -> None:
    off = scoring.summarise_events([_event(topple=True, overloads=(4, 5), outside_s=1.2,
                                           sigma=(0.2, 0.3), torque=2.5),
                                    _event(outside_s=0.3)])
    assert off["topples"] == 1 and off["alarm_servos"] == 2 and off["alarm_events"] == 1
    assert off["outside_s"] == pytest.approx(1.5) and off["outside_episodes"] == 2
    assert off["peak_external_torque"] == 2.5 and off["losses"] == 2
    assert off["onsets"] == 2 and off["detected"] == 2
    assert off["sigma_roll_deg"] == pytest.approx(math.degrees(math.sqrt((0.04 + 1e-4) / 2)))
    good = scoring.summarise_events([_event(outside_s=0.1), _event()])
    t = scoring.cell_targets(good, off)
    assert t["applies"] and t["all_met"]
    bad = scoring.summarise_events([_event(overloads=(1,), outside_s=0.2),
                                    _event(sigma=(0.01, 0.2))])
    t = scoring.cell_targets(bad, off)
    assert t["met"] == {"topples": True, "alarms": False, "com_outside": False,
                        "sigma_roll": True, "sigma_pitch": False}
    # No topple and no alarm without stabilisation: the targets do not apply there.
    assert not scoring.cell_targets(good, good)["applies"]
    # Events the stabilised arm could not run meet nothing.
    partial = scoring.summarise_events([_event(), {"index": 1, "error": "could not walk"}])
    t = scoring.cell_targets(partial, off)
    assert all(t["met"].values()) and not t["complete"] and not t["all_met"]
    # A monitor without the slip detector: 0 detected, latencies empty.
    undetected = scoring.summarise_events([_event(latency=None)])
    assert undetected["onsets"] == 1 and undetected["detected"] == 0
    assert undetected["detection_latency"]["n"] == 0


def test_an_event_that_began_failed_is_counted_apart() -> None:
    fell, alarmed, fine = _event(topple=True), _event(), _event()
    fell["at_plate"] = {"overloads": [], "tilt_deg": 80.0, "contacts": 2}
    alarmed["at_plate"] = {"overloads": [7], "tilt_deg": 2.0, "contacts": 6}
    fine["at_plate"] = {"overloads": [], "tilt_deg": 2.0, "contacts": 3}
    s = scoring.summarise_events([fell, alarmed, fine])
    assert s["failed_before_plate"] == 2 and s["topples"] == 1


def test_results_from_before_a_measure_existed_say_not_measured() -> None:
    old = _event()
    del old["slip"]
    for k in ("topple", "outside_episodes", "peak_external_torque"):
        del old["score"][k]
    s = scoring.summarise_events([old])
    assert s["topples"] is None and s["outside_episodes"] is None
    assert s["peak_external_torque"] is None and s["onsets"] is None


@pytest.mark.slow
def test_results_of_side_by_side_runs_are_all_kept(tmp_path) -> None:
    """Two platforms' campaigns write into one directory from two processes: each
    read-modify-write is locked, so neither loses the other's results; an unreadable
    file is kept aside, never overwritten."""
    import multiprocessing as mp

    from experiments.results import load_results, store_result

    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_store_many, args=(tmp_path, robot)) for robot in ("a", "b")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
        assert p.exitcode == 0
    res = load_results(tmp_path)
    assert {r: sorted(res["campaign"][r]) for r in ("a", "b")} == {
        "a": [f"arm{i}" for i in range(10)], "b": [f"arm{i}" for i in range(10)]}
    assert not list(tmp_path.glob(".results.json.*"))  # no temporary file left behind
    (tmp_path / "results.json").write_text("{not json")
    store_result(tmp_path, ("leg_slip", "on"), {"robot": "a", "events": []})
    kept = list(tmp_path.glob("results.json.unreadable-*"))
    assert len(kept) == 1 and kept[0].read_text() == "{not json"


def _store_many(out, robot: str) -> None:
    from experiments.results import store_result

    for i in range(10):
        store_result(out, ("campaign", robot, f"arm{i}"), {"robot": robot, "events": []})


@pytest.mark.slow
def test_experiment_end_to_end(tmp_path) -> None:
    env = {"HEXAPOD_RUN_DIR": str(tmp_path / "run")}
    out = tmp_path / "out"
    # The sensitivity command on one cell (the free plate, a short overload time), one slip
    # per arm: every measure of its table scored end to end.
    sens = hexapod("experiment", "sensitivity", "--cells", "free:0.2:16:0", "--legs", "0",
                   "--repeats", "1", "--campaign", "0", "--observe-cycles", "1.5",
                   "--out", str(out), env=env)
    sens.wait_for("experiment sensitivity: report", timeout=150)
    assert sens.popen.wait(timeout=30) == 0, sens.output()[-3000:]
    slip = hexapod("experiment", "leg-slip", "--robot", "phantomx_long", "--stabiliser", "off",
                   "--legs", "0", "--repeats", "1", "--observe-cycles", "1.5", "--out", str(out),
                   "--overload-time", "0.5", env=env)
    slip.wait_for("experiment leg-slip: report", timeout=150)
    assert slip.popen.wait(timeout=30) == 0, slip.output()[-3000:]
    inc = hexapod("experiment", "incline", "--robot", "phantomx", "--stabiliser", "off",
                  "--slope-deg", "10", "--distance", "1.0", "--out", str(out), env=env)
    inc.wait_for("experiment incline: report", timeout=150)
    assert inc.popen.wait(timeout=30) == 0, inc.output()[-3000:]

    cell_dir = out / "sensitivity" / "phantomx_long"
    for arm in ("on", "off"):
        run = json.loads((cell_dir / f"free-0.2s-cs16-0kg-{arm}.json").read_text())
        assert run["complete"] and run["plate"] == "free"
        # the physics in force, from the sim's status: the cell's flags reached it
        ph = run["physics"]
        assert ph["overload_time_s"] == 0.2 and ph["payload_kg"] == 0.0
        assert ph["compliance_slope_pinned"] and set(ph["compliance_slope"]) == {16}
        (ev,) = run["events"]
        assert ev["leg"] == 0 and ev["plate_reply"]["free"] is True
        sc = ev["score"]
        for key in ("topple", "outside_episodes", "negative_margin_s", "overloads",
                    "peak_external_torque", "sigma_roll_imu", "max_abs_pitch_truth"):
            assert sc[key] is not None, key
        assert set(ev["slip"]) >= {"onset", "detected", "detection_latency", "command_latency"}
        assert ev["timing"]["cycle_time"] > 0 and 0 < ev["timing"]["duty_factor"] < 1
    # a second run of the same cell and settings is skipped (resumable)
    again = hexapod("experiment", "sensitivity", "--cells", "free:0.2:16:0", "--legs", "0",
                    "--repeats", "1", "--campaign", "0", "--observe-cycles", "1.5",
                    "--out", str(out), env=env)
    again.wait_for("experiment sensitivity: report", timeout=60)
    assert again.popen.wait(timeout=30) == 0
    assert sum("done before" in line for line in again.lines) == 2

    results = json.loads((out / "results.json").read_text())
    (ev,) = results["leg_slip"]["off"]["events"]
    assert ev["score"] is not None and results["leg_slip"]["off"]["physics"][
        "overload_time_s"] == 0.5
    assert "10" in results["incline"]["off"]
    assert results["incline"]["off"]["10"]["timing"]["stride"] > 0
    text = (out / "report.md").read_text()
    for needle in ("Where the unstabilised robot fails", "The whole grid", "free | 0.2 s",
                   "Table 9.1", "Table 9.2", "Without stabilisation",
                   "Inclination experiment", "fig_incline.png", "swing clearance, level body",
                   "Physics in force", "overload_time_s"):
        assert needle in text, needle
    assert (out / "fig_incline.png").stat().st_size > 10_000
    # Fig. 9.5 needs the slip on the plate in both arms (a recovery can re-place the foot
    # before it lands): drawn exactly when the rule finds such a pair.
    cells = grid.load_grid(out)["phantomx_long"]
    pick = report.pick_fig_9_5([(c.label, arms) for c, arms in cells.items()])
    if pick is not None:
        assert "fig_9_5.png" in text and (out / "fig_9_5.png").stat().st_size > 10_000
    else:
        assert "Fig. 9.5 shows" not in text


def test_the_robot_whose_unstabilised_arm_fails_leads_the_sensitivity_report(tmp_path) -> None:
    """phantomx sorts first by name, but its slips never hurt it: the long robot's grid,
    where the unstabilised arm latches alarms, comes first."""
    import shutil

    src = Path(__file__).resolve().parents[1] / "docs" / "results" / "sensitivity"
    for robot in ("phantomx", "phantomx_long"):
        (tmp_path / "sensitivity" / robot).mkdir(parents=True)
        for arm in ("off", "on"):
            name = f"free-0.1s-cs16-0kg-{arm}.json"
            shutil.copy(src / robot / name, tmp_path / "sensitivity" / robot / name)
    cells = grid.load_grid(tmp_path)
    assert not report._fails_somewhere(cells["phantomx"])
    assert report._fails_somewhere(cells["phantomx_long"])
    text, _ = report.sensitivity_body(tmp_path)
    assert text.index("(phantomx_long)") < text.index("(phantomx)")
