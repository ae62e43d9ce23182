"""hexapod teleop: the key logic (tools/teleop_keys.py) alone, and the tool driving a gait."""

from __future__ import annotations

import math
import queue
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import messages as msg
from common.keys import Keys
from common.model import load_model
from tests.procs import Teleop, hexapod
from tools import teleop_keys as tk
from tools.teleop import render

MODEL = load_model("phantomx")
LIMITS = tk.limits_of(MODEL, 0.1, 0.5)


def fresh(**kw) -> tk.Teleop:
    return tk.Teleop(LIMITS, **kw)


def run(state: tk.Teleop, keys: str | list[str], now: float = 0.0
        ) -> tuple[tk.Teleop, list[tk.Out]]:
    out: list[tk.Out] = []
    for k in keys:
        state, o = tk.press(state, k, now)
        out += o
    return state, out


def check_schema(o: tk.Out) -> None:
    """Every message the teleop sends passes the schema the gait decodes it with."""
    if o.kind == "goal":
        msg.GAIT_GOAL.decode(msg.GAIT_GOAL.encode(**o.payload))
    else:
        assert o.kind == "pose"
        msg.GAIT_CONTROL.decode(msg.GAIT_CONTROL.encode(**o.payload))


# --- the pure logic -----------------------------------------------------------------------


def test_pose_band_is_the_models_stable_band() -> None:
    # phantomx: tips at -95 mm, body height band [-110, -50] mm less 10 mm each side, so the
    # ground may be at -100..-60 mm: up 5 mm, down 35 mm; roll / pitch ±(5° − 2°).
    assert LIMITS.height == pytest.approx((-0.035, 0.005))
    assert LIMITS.roll == pytest.approx(math.radians(3.0))
    assert LIMITS.pitch == pytest.approx(math.radians(3.0))
    long = tk.limits_of(load_model("phantomx_long"), 0.1, 0.5)
    assert long.height[0] < 0.0 <= long.height[1] and long.roll > 0.0


def test_limits_refuse_what_the_schema_would() -> None:
    for bad in ((0.0, 0.5), (1.5, 0.5), (math.nan, 0.5), (0.1, 3.5), (0.1, -1.0)):
        with pytest.raises(ValueError):
            tk.limits_of(MODEL, *bad)


def test_hold_mode_moves_while_the_key_repeats_then_stops_once() -> None:
    s, out = run(fresh(), "w", now=0.0)
    assert out == [tk.Out("goal", {"vx": 0.05, "vy": 0.0, "wz": 0.0})]  # 50 % of 0.1 m/s
    # the terminal's repeats: nothing extra sent, the tick republishes
    for t in (0.5, 0.55, 0.6):
        s, out = tk.press(s, "w", t)
        assert out == []
    for t in (0.7, 0.8, 1.2):
        s, out = tk.tick(s, t)
        assert out == [tk.Out("goal", {"vx": 0.05, "vy": 0.0, "wz": 0.0})]
    s, out = tk.tick(s, 0.6 + tk.HOLD_S)  # no repeat for HOLD_S: stop, once
    assert out == [tk.STOP] and s.direction == (0, 0, 0)
    s, out = tk.tick(s, 3.0)
    assert out == []


def test_hold_mode_axes_expire_on_their_own() -> None:
    s, _ = run(fresh(), "w", now=0.0)
    s, out = tk.press(s, "q", 0.5)  # turning joins walking
    assert out == [tk.Out("goal", {"vx": 0.05, "vy": 0.0, "wz": 0.25})]
    s, out = tk.tick(s, tk.HOLD_S + 0.01)  # w expired, q still held
    assert out == [tk.Out("goal", {"vx": 0.0, "vy": 0.0, "wz": 0.25})]
    s, out = tk.tick(s, 0.5 + tk.HOLD_S)
    assert out == [tk.STOP]


def test_latch_mode_holds_until_the_opposite_key() -> None:
    s, out = run(fresh(latch=True), ["w", "left"], now=0.0)
    assert out[-1] == tk.Out("goal", {"vx": 0.05, "vy": 0.05, "wz": 0.0})
    s, out = tk.tick(s, 100.0)  # no expiry: still republished
    assert out == [tk.Out("goal", {"vx": 0.05, "vy": 0.05, "wz": 0.0})]
    s, out = run(s, ["down"])  # the opposite of w: vx back to 0
    assert out == [tk.Out("goal", {"vx": 0.0, "vy": 0.05, "wz": 0.0})]
    s, out = run(s, ["d"])
    assert out == [tk.STOP] and not s.moving
    s, out = run(s, ["s", "s"])  # saturates at -1
    assert s.direction == (-1, 0, 0) and out[-1].payload["vx"] == -0.05


def test_speed_scale_steps_and_saturates() -> None:
    s, out = run(fresh(), "+")
    assert s.scale == 0.6 and out == []  # not moving: nothing to send
    s, out = run(s, "w+++++++")
    assert s.scale == 1.0 and out[-1].payload["vx"] == 0.1
    s, _ = run(s, "-" * 20)
    assert s.scale == 0.1
    s, out = run(s, "=")  # '+' without shift
    assert s.scale == 0.2 and out[-1].payload["vx"] == pytest.approx(0.02)


def test_space_stops_and_x_quits() -> None:
    s, out = run(fresh(latch=True), "wq ")
    assert out[-1] == tk.STOP and s.direction == (0, 0, 0)
    s, out = run(s, " ")  # a stop asked for is always sent
    assert out == [tk.STOP]
    s, out = run(s, "wx")
    assert out[-1] == tk.STOP and s.quit
    assert run(s, "wrq")[1] == [] and tk.tick(s, 9.0)[1] == []  # nothing after quitting


def test_pose_keys_step_within_the_band_and_follow_the_gaits_answer() -> None:
    s, out = run(fresh(), "r")
    assert out == [tk.Out("pose", {"op": "pose", "height": 0.005, "roll": 0.0,
                                   "pitch": 0.0})]
    s = tk.on_pose_reply(s, s.pose, True)
    s, out = run(s, "r")  # already at the top of the band
    assert out == [] and "height at its limit" in s.note
    s, out = run(s, "f" * 100)
    assert s.pose[0] == pytest.approx(LIMITS.height[0]) and len(out) == 8
    s, out = run(s, "l" * 10)
    assert s.pose[1] == pytest.approx(LIMITS.roll) and len(out) == 3  # 1° steps up to 3°
    s, out = run(s, "i")
    assert out[-1].payload["pitch"] == pytest.approx(-math.radians(1.0))  # nose up
    # refused: back to the last accepted pose
    s = tk.on_pose_reply(s, s.pose, False, "pose refused: legs [0] cannot walk")
    assert s.pose == (0.005, 0.0, 0.0) and "legs [0]" in s.note
    s, out = run(s, "0")
    assert out == [tk.Out("pose", {"op": "pose", "height": 0.0, "roll": 0.0, "pitch": 0.0})]


def test_first_status_sets_the_pose_clamped() -> None:
    s = tk.on_status(fresh(), {"pose": [-0.01, 0.2, -0.01]})
    assert s.pose == pytest.approx((-0.01, LIMITS.roll, -0.01)) and s.accepted == s.pose
    assert tk.on_status(s, {"pose": [0.0, 0.0, 0.0]}).pose == s.pose  # only the first


keys_st = st.sampled_from(sorted(tk.MOTION) + sorted(tk.POSE) + sorted(tk.SPEED_KEYS)
                          + [" ", "0", "x", "z", "up"])


@given(steps=st.lists(st.tuples(st.one_of(keys_st, st.none()),
                                st.floats(0.0, 1.0), st.booleans()), max_size=80),
       latch=st.booleans(),
       speed=st.floats(0.01, 1.0), turn=st.floats(0.01, 3.0))
def test_every_message_is_valid_and_the_deadman_holds(steps, latch, speed, turn) -> None:
    """Any keys at any times: every message passes the schemas, speeds and poses stay in
    their limits, a moving teleop republishes on every tick, nothing follows a quit, and in
    hold mode the robot is told to stop within one tick of the hold running out."""
    limits = tk.limits_of(MODEL, speed, turn)
    s = tk.Teleop(limits, latch=latch)
    now = 0.0
    last_motion = -math.inf
    for key, dt, accept in steps:
        now += dt
        quit_before = s.quit
        if key is None:
            s, out = tk.tick(s, now)
            if s.moving and not quit_before:
                assert out and out[-1].kind == "goal" and "vx" in out[-1].payload
            if not latch and now >= last_motion + tk.HOLD_S:
                assert not s.moving
        else:
            s, out = tk.press(s, key, now)
            if key in tk.MOTION:
                last_motion = now
            for o in out:
                if o.kind == "pose":
                    p = o.payload
                    s = tk.on_pose_reply(s, (p["height"], p["roll"], p["pitch"]), accept)
        if quit_before:
            assert out == []
        for o in out:
            check_schema(o)
            if o.kind == "goal" and "vx" in o.payload:
                assert max(abs(o.payload["vx"]), abs(o.payload["vy"])) <= speed
                assert abs(o.payload["wz"]) <= turn
            if o.kind == "pose":
                assert limits.height[0] <= o.payload["height"] <= limits.height[1]
                assert abs(o.payload["roll"]) <= limits.roll
                assert abs(o.payload["pitch"]) <= limits.pitch


def test_key_decoder() -> None:
    d = tk.KeyDecoder()
    assert d.feed(b"wA \x1b[A\x1b[B\x1b[C\x1b[D\x1bOA") == ["w", "a", " ", "up", "down",
                                                          "right", "left", "up"]
    assert d.feed(b"\x1b[") == [] and d.feed(b"A") == ["up"]  # split across reads
    assert d.feed(b"\x1b") == [] and d.feed(b"[Bq") == ["down", "q"]
    assert d.feed(b"\x1b[15~x") == ["x"]  # F5 dropped
    assert d.feed(b"\x1b[1;5Ax") == ["x"]  # Ctrl-up: not an arrow here
    assert d.feed(b"\x03\x7f\tw") == ["w"]  # control bytes dropped
    assert d.feed(b"\x1b") == [] and d.flush() == [] and d.feed(b"w") == ["w"]  # lone ESC
    assert d.feed(b"\x1b[" + b"1" * 40) == [] and d.feed(b"w") == ["w"]  # runaway dropped


def test_render_without_and_with_status() -> None:
    s, _ = run(fresh(), "w")
    lines = render(s, None, None, "alpha")
    assert any("no gait/status" in line for line in lines) and "alpha" in lines[0]
    gait = {"mode": "walking", "velocity": [0.05, 0.0, 0.0], "pose": [0.0, 0.0, 0.0],
            "odometry": [0.1, 0.0, 0.0], "servos": "owned", "reason": ""}
    monitor = {"class": "stable", "margin": 0.04, "violations": []}
    text = "\n".join(render(s, gait, monitor, "alpha"))
    assert "walking" in text and "stable" in text and "+0.050" in text


# --- the tool driving a gait ----------------------------------------------------------------


@pytest.mark.slow
def test_teleop_walks_the_gait_and_it_stops_when_teleop_quits_or_dies(router: str,
                                                                       zsession) -> None:
    from tests.test_gait_service import OwnerStandIn

    keys = Keys("phantomx")
    driver = OwnerStandIn(zsession)
    status: queue.Queue[dict] = queue.Queue()
    sub = zsession.declare_subscriber(
        keys.gait_status, lambda s: status.put(msg.GAIT_STATUS.decode(s.payload.to_bytes())))

    def wait_status(pred, what: str, timeout: float = 15.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                m = status.get(timeout=1.0)
            except queue.Empty:
                continue
            if pred(m):
                return m
        raise AssertionError(f"no gait/status with {what}; gait output:\n{gait.output()}")

    gait = hexapod("gait", "--robot", "phantomx", "--connect", router)
    teleops: list[Teleop] = []
    try:
        gait.wait_for("gait ready", timeout=60)
        wait_status(lambda m: m.get("servos") == "owned", "the servos owned")

        # latched: one key press walks, and keeps walking past the gait's 0.5 s deadman
        # because the teleop republishes it
        t1 = Teleop("--robot", "phantomx", "--connect", router, "--latch")
        teleops.append(t1)
        t1.wait_for("teleop ready", timeout=30)
        t1.type("w")
        m = wait_status(lambda m: m["mode"] == "walking", "walking")
        wait_status(lambda m: m["velocity"][0] == pytest.approx(0.05), "vx 0.05")
        t_walk = time.monotonic()
        while time.monotonic() - t_walk < 1.5:  # three deadman periods
            m = status.get(timeout=5)
            assert m["mode"] == "walking", m
        # a body pose: one key, 5 mm down
        t1.type("f")
        wait_status(lambda m: m["pose"][0] == pytest.approx(-0.005), "the pose height -5 mm")
        # quitting sends a stop
        t1.type("x")
        assert t1.popen.wait(timeout=15) == 0, t1.output()
        wait_status(lambda m: m["mode"] == "idle", "idle after x")
        gait.wait_for("{'stop': True}: stopping", timeout=5)
        stops = gait.output().count("{'stop': True}")

        # killed while walking: the gait's deadman stops the robot by itself
        t2 = Teleop("--robot", "phantomx", "--connect", router, "--latch")
        teleops.append(t2)
        t2.wait_for("teleop ready", timeout=30)
        t2.type("w")
        wait_status(lambda m: m["mode"] == "walking", "walking again")
        t2.kill9()
        wait_status(lambda m: m["mode"] == "idle", "idle after the teleop was killed")
        assert gait.output().count("{'stop': True}") == stops  # no stop sent: the deadman
    finally:
        for t in teleops:
            t.stop()
        sub.undeclare()
        driver.close()
        assert gait.stop() == 0, gait.output()
