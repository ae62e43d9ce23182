"""End to end: the whole one-box system walks the simulated robot 1 m forward.

Router, sim (MuJoCo behind emulated AX-18A bus and IG-500N on ptys), driver,
kinematics, monitor and gait as separate processes over Zenoh on loopback.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter

import numpy as np
import pytest

from common import messages as msg
from common.keys import Keys
from common.rotations import quat_to_rpy
from common.session import close_quietly, open_session
from tests.procs import free_port, hexapod

pytestmark = pytest.mark.slow


class Recorder:
    def __init__(self, session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.classes: Counter[str] = Counter()
        self.violations: Counter[str] = Counter()
        self.truth: list[dict] = []
        self.status: dict = {}
        self.walking = False
        self.subs = [
            session.declare_subscriber(keys.state, self._state),
            session.declare_subscriber(keys.sim_truth, self._truth),
            session.declare_subscriber(keys.gait_status, self._status),
        ]

    def _state(self, sample) -> None:
        m = msg.STATE.decode(sample.payload.to_bytes())
        with self.lock:
            if self.walking:
                self.classes[m["class"]] += 1
                self.violations.update(m["violations"])

    def _truth(self, sample) -> None:
        m = msg.SIM_TRUTH.decode(sample.payload.to_bytes())
        with self.lock:
            self.truth.append(m)

    def _status(self, sample) -> None:
        m = msg.GAIT_STATUS.decode(sample.payload.to_bytes())
        with self.lock:
            self.status = m


@pytest.mark.parametrize("robot", ["phantomx", "phantomx_long"])
def test_walks_one_metre(robot: str, tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = hexapod("up", "--robot", robot, "--listen", endpoint, "--no-telemetry",
                 "--stabiliser", "off", env={"HEXAPOD_RUN_DIR": str(tmp_path)})
    session = None
    try:
        up.wait_for("system up", timeout=120)
        keys = Keys(robot)
        session = open_session(connect=endpoint)
        rec = Recorder(session, keys)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and (not rec.truth or not rec.status):
            time.sleep(0.1)
        assert rec.truth and rec.status, "no ground truth / gait status"
        start = np.array(rec.truth[-1]["position"])
        with rec.lock:
            rec.truth.clear()
            rec.walking = True
        session.declare_publisher(keys.gait_goal).put(msg.GAIT_GOAL.encode(x=1.0, y=0.0))
        t0 = time.monotonic()
        seen_walking = False
        while time.monotonic() - t0 < 60:
            time.sleep(0.2)
            mode = rec.status.get("mode")
            seen_walking |= mode == "walking"
            if seen_walking and mode == "idle":
                break
        assert seen_walking and rec.status["mode"] == "idle", (
            f"mode {rec.status.get('mode')}: {rec.status.get('reason')}\n"
            + "\n".join(up.lines[-40:]))
        time.sleep(0.5)
        with rec.lock:
            rec.walking = False
            truth = list(rec.truth)
        end = np.array(truth[-1]["position"])
        moved = end - start
        err = math.hypot(moved[0] - 1.0, moved[1])
        rpy = np.degrees(np.array([quat_to_rpy(np.array(t["quat"]))[:2] for t in truth]))
        heights = np.array([t["position"][2] for t in truth])
        print(f"{robot}: moved {moved[:2].round(3)}, error {err * 100:.1f} cm; "
              f"max |roll| {np.abs(rpy[:, 0]).max():.2f}°, max |pitch| "
              f"{np.abs(rpy[:, 1]).max():.2f}°; classes {dict(rec.classes)}; "
              f"critical/unstable constraints {dict(rec.violations)}")
        assert err <= 0.05
        assert np.abs(rpy).max() <= 3.0
        assert heights.min() > 0.5 * heights.max(), "the body came down: toppled"
        assert rec.classes["stable"] > 0
        assert set(rec.classes) == {"stable"}, dict(rec.classes)
    finally:
        if session is not None:
            close_quietly(session)
        assert up.stop() == 0, up.output()[-3000:]
