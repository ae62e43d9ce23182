"""The test rig: the whole system for one arm of an experiment, and a client session to it.

The rig starts the one-box system (tools.launcher: router, sim, driver, kinematics,
monitor, gait, stabiliser on or off, optionally telemetry recording) and talks to it
over Zenoh only, like any client: walking goals on ``gait/goal``, disturbances and the
physics in force through ``sim/control``, and a :class:`Recorder` of ``sim/truth``,
``state``, ``gait/status`` and ``stabiliser/event``. The services are black boxes: the
gait's timing is measured from its status (:mod:`experiments.gaitinfo`), the physics
read from the simulator's ``status`` reply.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import socket
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as msg
from common.keys import Keys
from common.kinematics import tips_in_body
from common.model import N_LEGS, RobotModel, load_model
from common.session import close_quietly, open_session
from experiments import gaitinfo
from experiments.gaitinfo import GaitTiming
from tools.launcher import ServiceSpec, System, system_specs

log = logging.getLogger("experiment")

WALK_AHEAD = 200.0  # m: a straight walk's goal (the floor plane is unbounded)
STATUS_KEEP = 4000  # gait/status samples kept (≈ 80 s at the gait's 50 Hz)
GAIT_SOURCE = "gait"  # the gait's servo/cmd source
STOPPED_S = 3.0  # s the gait may stop walking (a recovery) while its timing is measured


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def now() -> float:
    return time.monotonic()


def wait_for(cond: Callable[[], bool], timeout: float, poll: float = 0.02) -> bool:
    deadline = now() + timeout
    while now() < deadline:
        if cond():
            return True
        time.sleep(poll)
    return bool(cond())


# A walk that makes no STALL_DX of progress (truth x) in STALL_S has stalled (e.g.
# recoveries that keep the gait from advancing).
STALL_S = 20.0
STALL_DX = 0.05  # m


def walk_until_stalled(r: Any, t_start: float, timeout: float) -> tuple[float, bool]:
    """Wait until the gait is idle again (after 2 s), or no progress for STALL_S, or
    ``timeout``; (the end time, whether it stalled). ``r``: a Recorder
    (``latest_truth``, ``mode``)."""
    progress = [(now(), 0.0)]

    def done() -> bool:
        last = r.latest_truth()
        x = last[1]["position"][0] if last is not None else 0.0
        if x > progress[-1][1] + STALL_DX:
            progress.append((now(), x))
        return (r.mode() == "idle" and now() - t_start > 2.0) or \
            now() - progress[-1][0] > STALL_S

    wait_for(done, timeout, poll=0.1)
    t_end = now()
    return t_end, t_end - progress[-1][0] > STALL_S


@dataclass(frozen=True)
class GaitConfig:
    """How the gait service is started: a gait and, optionally, its stride (m) and cycle
    time (s); None leaves the gait's own default."""

    gait: str = "tripod"
    stride: float | None = None
    cycle_time: float | None = None

    def args(self) -> list[str]:
        out = ["--gait", self.gait]
        if self.stride is not None:
            out += ["--stride", f"{self.stride:.4f}"]
        if self.cycle_time is not None:
            out += ["--cycle-time", f"{self.cycle_time:.4f}"]
        return out


@dataclass(frozen=True)
class StatusSample:
    recv: float  # this host's monotonic clock
    t: float  # the gait's stamp
    mode: str
    gait: str
    phase: float
    odometry: tuple[float, float, float]
    stance: tuple[bool, ...] | None


class Recorder:
    """Time-stamps (receive time, this host's monotonic clock) and stores what the system
    publishes. Zenoh callbacks only decode and append under a lock."""

    def __init__(self, session: Any, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.truth: list[tuple[float, dict]] = []
        self.states: list[tuple[float, list[float], str, list[str]]] = []
        self.events: list[tuple[float, dict]] = []
        self.status: dict = {}
        self.status_hist: deque[StatusSample] = deque(maxlen=STATUS_KEEP)
        self.liftoffs: list[tuple[float, int]] = []
        self.commands: deque[tuple[float, list[float]]] = deque(maxlen=STATUS_KEEP)
        self._stance: list[bool] | None = None
        self._subs = [
            session.declare_subscriber(keys.sim_truth, self._on_truth),
            session.declare_subscriber(keys.servo_cmd, self._on_cmd),
            session.declare_subscriber(keys.state, self._on_state),
            session.declare_subscriber(keys.gait_status, self._on_status),
            session.declare_subscriber(keys.stabiliser_event, self._on_event),
        ]

    def _on_truth(self, sample: Any) -> None:
        try:
            m = msg.SIM_TRUTH.decode(sample.payload.to_bytes())
        except msg.MessageError:
            return
        with self.lock:
            self.truth.append((now(), m))

    def _on_state(self, sample: Any) -> None:
        try:
            m = msg.STATE.decode(sample.payload.to_bytes())
        except msg.MessageError:
            return
        with self.lock:
            self.states.append((now(), m["rpy"], m["class"], m["violations"]))

    def _on_status(self, sample: Any) -> None:
        try:
            m = msg.GAIT_STATUS.decode(sample.payload.to_bytes())
        except msg.MessageError:
            return
        t = now()
        stance = m.get("stance")
        with self.lock:
            self.status = m
            self.status_hist.append(StatusSample(
                t, float(m["t"]), m["mode"], m["gait"], float(m["phase"]),
                tuple(float(v) for v in m["odometry"]),
                None if stance is None else tuple(bool(v) for v in stance)))
            if stance is not None and self._stance is not None and m["mode"] == "walking":
                for leg in range(N_LEGS):
                    if self._stance[leg] and not stance[leg]:
                        self.liftoffs.append((t, leg))
            self._stance = stance

    def _on_cmd(self, sample: Any) -> None:
        try:
            m = msg.SERVO_CMD.decode(sample.payload.to_bytes())
        except msg.MessageError:
            return
        if m["source"] == GAIT_SOURCE:
            with self.lock:
                self.commands.append((now(), m["position"]))

    def _on_event(self, sample: Any) -> None:
        try:
            m = msg.STABILISER_EVENT.decode(sample.payload.to_bytes())
        except msg.MessageError:
            return
        with self.lock:
            self.events.append((now(), m))

    # -- queries (main thread) -------------------------------------------------------------

    def mode(self) -> str:
        with self.lock:
            return str(self.status.get("mode", ""))

    def latest_truth(self) -> tuple[float, dict] | None:
        with self.lock:
            return self.truth[-1] if self.truth else None

    def truth_at(self, t: float) -> dict | None:
        with self.lock:
            if not self.truth:
                return None
            recent = self.truth[-500:]
        i = int(np.argmin(np.abs(np.asarray([x[0] for x in recent]) - t)))
        return recent[i][1]

    def liftoff_after(self, leg: int, after: float) -> float | None:
        with self.lock:
            for t, lg in reversed(self.liftoffs):
                if t <= after:
                    break
                if lg == leg:
                    return t
        return None

    def touchdown_after(self, leg: int, after: float) -> tuple[float, dict] | None:
        """The first truth sample after ``after`` with the leg in contact following one
        without (a touchdown)."""
        with self.lock:
            seen_air = False
            for t, m in self.truth:
                if t <= after:
                    continue
                if not m["contacts"][leg]:
                    seen_air = True
                elif seen_air:
                    return t, m
        return None

    def walking_throughout(self, t0: float, t1: float) -> bool:
        """The gait reported "walking" in every status of [t0, t1] (and some exist)."""
        with self.lock:
            modes = [s.mode for s in self.status_hist if t0 <= s.recv <= t1]
        return bool(modes) and all(m == "walking" for m in modes)

    def statuses(self, t0: float, t1: float) -> list[StatusSample]:
        with self.lock:
            return [s for s in self.status_hist if t0 <= s.recv <= t1]

    def odometry_speed(self, window: float) -> float:
        """Speed (m/s) of the gait's odometry over the last ``window`` s."""
        with self.lock:
            hist = list(self.status_hist)
        if len(hist) < 2:
            return 0.0
        last = hist[-1]
        old = [h for h in hist if h.recv <= last.recv - window] or hist[:1]
        first = old[-1]
        if last.t - first.t <= 0:
            return 0.0
        return math.hypot(last.odometry[0] - first.odometry[0],
                          last.odometry[1] - first.odometry[1]) / (last.t - first.t)

    def timing(self, model: RobotModel, t0: float, t1: float) -> GaitTiming | None:
        """The gait's timing (cycle, duty factor, speed, stride) over the walking statuses
        and the gait's commands received in [t0, t1] (experiments.gaitinfo); the stride
        from the commands over the whole cycles in the window."""
        ss = [s for s in self.statuses(t0, t1) if s.mode == "walking" and s.stance is not None]
        if not ss:
            return None
        tm = gaitinfo.estimate(ss[-1].gait, [s.t for s in ss], [s.phase for s in ss],
                               [s.stance for s in ss], [s.odometry for s in ss])
        if tm is None:
            return None
        with self.lock:
            q = [(t, c) for t, c in self.commands if ss[0].recv <= t <= ss[-1].recv]
        if len(q) < 10:
            return tm
        tips = tips_in_body(model, np.asarray([c for _, c in q], dtype=float))
        d = gaitinfo.stroke([t for t, _ in q], tips[:, :, 0], tm.cycle_time)
        return tm if d is None else replace(tm, stride=d, stride_source="commands")

    def window(self, t0: float, t1: float) -> dict[str, Any]:
        """Everything recorded in [t0, t1]."""
        with self.lock:
            truth = [(t, m) for t, m in self.truth if t0 <= t <= t1]
            states = [s for s in self.states if t0 <= s[0] <= t1]
            events = [(t, e) for t, e in self.events if t0 <= t <= t1]
            status = [s for s in self.status_hist if t0 <= s.recv <= t1]
        return {"truth": truth, "states": states, "events": events, "status": status}

    def trim(self, before: float) -> None:
        """Forget what is older than ``before`` (long runs)."""
        with self.lock:
            self.truth = [x for x in self.truth if x[0] >= before]
            self.states = [x for x in self.states if x[0] >= before]
            self.events = [x for x in self.events if x[0] >= before]
            self.liftoffs = [x for x in self.liftoffs if x[0] >= before]

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()


def _stop_one(system: System, name: str) -> ServiceSpec:
    r = next(x for x in system.running if x.spec.name == name)
    if r.popen.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(r.popen.pid, signal.SIGTERM)
        try:
            r.popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(r.popen.pid, signal.SIGKILL)
            r.popen.wait(timeout=5)
    system.running.remove(r)
    return r.spec


class Rig:
    """The whole system for one arm of an experiment, and the client session to it.

    ``sim_args``: extra ``hexapod sim`` flags (the physics: ``--overload-time`` …).
    """

    def __init__(self, robot: str, scene: str, slope_deg: float, stabiliser: str,
                 gait: GaitConfig, record: Path | None, sim_args: list[str] | None = None
                 ) -> None:
        self.robot = robot
        self.model: RobotModel = load_model(robot)
        self.keys = Keys(robot)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        telemetry = ["--record", str(record)] if record is not None else None
        specs = system_specs(robot, scene, self.endpoint, slope_deg, stabiliser, telemetry,
                             sim_args=sim_args or [])
        for s in specs:
            if s.name == "gait":
                s.args = [*s.args, *gait.args()]
        self.gait = gait
        self.system = System(specs, quiet=True)
        self.session: Any = None
        self.rec: Recorder | None = None
        self.walk_started = -math.inf
        self._timing: GaitTiming | None = None

    def __enter__(self) -> Rig:
        try:
            self.system.start()
            self.session = open_session(connect=self.endpoint)
            self.rec = Recorder(self.session, self.keys)
            self.goal_pub = self.session.declare_publisher(self.keys.gait_goal)
            if not wait_for(lambda: self.r.latest_truth() is not None and bool(self.r.status),
                            20.0):
                raise RuntimeError("no sim/truth or gait/status from the system")
        except BaseException:
            self.__exit__()
            raise
        # The gait stands up from the measured joints first: wait until it idles.
        wait_for(lambda: self.r.mode() == "idle", 15.0)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.rec is not None:
            self.rec.close()
            self.rec = None
        if self.session is not None:
            close_quietly(self.session)
            self.session = None
        self.system.stop()

    @property
    def r(self) -> Recorder:
        assert self.rec is not None
        return self.rec

    def control(self, **req: Any) -> dict:
        replies = list(self.session.get(self.keys.sim_control,
                                        payload=msg.SIM_CONTROL.encode(**req), timeout=15.0))
        if not replies:
            raise RuntimeError(f"sim/control {req.get('op')}: no reply")
        rep = replies[0]
        if rep.ok is None:
            raise RuntimeError(f"sim/control {req.get('op')}: "
                               f"{rep.err.payload.to_bytes().decode(errors='replace')}")
        try:
            return msg.SIM_CONTROL_REPLY.decode(rep.ok.payload.to_bytes())
        except msg.MessageError as exc:
            raise RuntimeError(f"sim/control {req.get('op')}: bad reply: {exc}") from None

    def physics(self) -> dict[str, Any]:
        """Every physics parameter in force (the simulator's ``status.physics``)."""
        st = self.control(op="status")
        if "physics" not in st:
            raise RuntimeError("sim/control status: no physics in the reply")
        return dict(st["physics"])

    def walk(self, distance: float = WALK_AHEAD) -> bool:
        """A goal ``distance`` ahead along the odometry heading; True once walking.

        A gait paused by nobody (a safety stop of its own: sensing lost, a servo alarm)
        takes the goal as a resume once the cause is gone; one paused by its owner (the
        stabiliser during a recovery) is waited for."""
        def ready() -> bool:
            with self.r.lock:
                st = dict(self.r.status)
            return st.get("mode") in ("idle", "walking") or (
                st.get("mode") == "paused" and not st.get("owner"))

        if not wait_for(ready, 10.0):
            log.warning("gait is %s (%s); cannot send a goal", self.r.mode(),
                        self.r.status.get("reason", ""))
            return False
        with self.r.lock:
            x, y, yaw = self.r.status["odometry"]
        self.goal_pub.put(msg.GAIT_GOAL.encode(x=x + distance * math.cos(yaw),
                                               y=y + distance * math.sin(yaw)))
        ok = wait_for(lambda: self.r.mode() == "walking", 5.0)
        self.walk_started = now()
        return ok

    def stop_walk(self, timeout: float = 15.0) -> None:
        self.goal_pub.put(msg.GAIT_GOAL.encode(stop=True))
        wait_for(lambda: self.r.mode() == "idle", timeout)

    def timing(self, min_cycles: float = 1.0) -> GaitTiming:
        """The gait's timing, measured once per gait configuration on the walk under way:
        waits (walking) until the statuses since ``walk_started`` span one accelerating
        cycle plus ``min_cycles`` of steady walking."""
        if self._timing is not None and self._timing.gait == self.gait.gait:
            return self._timing
        t0 = self.walk_started
        first: list[GaitTiming | None] = [None]
        stopped: list[float | None] = [None]  # since when the gait has not been walking

        def enough() -> bool:
            if self.r.mode() != "walking":
                stopped[0] = stopped[0] or now()
                return now() - stopped[0] > STOPPED_S  # it stopped: no need to wait on
            stopped[0] = None
            tm = self.r.timing(self.model, t0, now())
            first[0] = tm
            return tm is not None and now() - t0 >= (1.0 + min_cycles) * tm.cycle_time
        if not wait_for(enough, 60.0, poll=0.1) or first[0] is None or stopped[0] is not None:
            raise RuntimeError(f"gait timing: no steady walking seen (gait {self.r.mode()}: "
                               f"{self.r.status.get('reason', '')})")
        rough = first[0]
        steady = self.r.timing(self.model, t0 + rough.cycle_time, now())
        self._timing = steady if steady is not None else rough
        log.info("gait %s measured: cycle %.3f s, duty factor %.3f, speed %.3f m/s, "
                 "stride %.3f m", self._timing.gait, self._timing.cycle_time,
                 self._timing.duty_factor, self._timing.speed, self._timing.stride)
        return self._timing

    def rearm(self) -> dict:
        """``servo/torque {enable: true}``: torque on, servos in alarm re-armed (the
        driver's reply: ids not confirmed, ids still in alarm)."""
        replies = list(self.session.get(self.keys.servo_torque,
                                        payload=msg.TORQUE_REQUEST.encode(enable=True),
                                        timeout=10.0))
        if not replies or replies[0].ok is None:
            why = "no reply" if not replies else \
                replies[0].err.payload.to_bytes().decode(errors="replace")
            raise RuntimeError(f"servo/torque enable: {why}")
        return msg.TORQUE_REPLY.decode(replies[0].ok.payload.to_bytes())

    def reset(self, gait_too: bool = False) -> None:
        """Stop, stand the robot up at the origin (sim reset), re-arm the servos (a
        latched overload alarm: the thesis's experimenters replaced broken servos), and
        let the gait idle.

        ``gait_too``: restart the gait service as well, which drops a nominal stance the
        stabiliser handed it (the system's state as at the start of the experiment).
        """
        self.stop_walk()
        self.control(op="reset")
        rep = self.rearm()
        if rep.get("alarmed_ids") or rep.get("unconfirmed_ids"):
            log.warning("re-arming after the reset: still in alarm %s, unconfirmed %s",
                        rep.get("alarmed_ids"), rep.get("unconfirmed_ids"))
        if gait_too:
            self.restart_gait(self.gait, force=True)
        wait_for(lambda: self.r.mode() in ("idle", "walking"), 10.0)

    def restart_gait(self, gait: GaitConfig, force: bool = False) -> None:
        """Run the gait service with other parameters (a campaign's walking speed)."""
        if gait == self.gait and not force:
            return
        self.stop_walk()
        spec = _stop_one(self.system, "gait")
        base = spec.args[:4]  # --robot R --connect EP
        self.system.start_one(ServiceSpec("gait", [*base, *gait.args()], spec.ready,
                                          spec.module, spec.timeout))
        if gait != self.gait:
            self._timing = None
        self.gait = gait
        wait_for(lambda: self.r.mode() == "idle", 15.0)

    def probe_gait(self, gait: str, tries: int = 3) -> GaitTiming:
        """The gait's own defaults for ``gait``, measured: the gait service restarted with
        only ``--gait`` and walked for its accelerating cycle plus two steady ones, then
        stopped and the robot reset at the origin. A recovery by the stabiliser (its first
        ``executing``) or a stop ends the measured stretch — the gait walks from another
        stance afterwards; without a whole steady cycle of commands before it the walk is
        tried again."""
        self.restart_gait(GaitConfig(gait))
        for _ in range(tries):
            if not self.walk():
                raise RuntimeError(f"probing {gait}: the gait did not start walking "
                                   f"({self.r.mode()})")
            t0 = self.walk_started

            def recovery(t0: float = t0) -> float | None:
                ev = self.r.window(t0, now())["events"]
                return next((t for t, e in ev if e["event"] == "executing"), None)

            def done(t0: float = t0) -> bool:
                if recovery() is not None or (now() - t0 > 1.0 and self.r.mode() != "walking"):
                    return True
                tm = self.r.timing(self.model, t0, now())
                return tm is not None and now() - t0 >= 3.0 * tm.cycle_time

            wait_for(done, 60.0, poll=0.1)
            t1 = recovery() or now()
            rough = self.r.timing(self.model, t0, t1)
            steady = (self.r.timing(self.model, t0 + rough.cycle_time, t1)
                      if rough is not None and t1 - t0 >= 2.0 * rough.cycle_time else None)
            self.reset()
            if steady is not None and steady.stride_source == "commands":
                log.info("gait %s defaults measured: cycle %.3f s, duty factor %.3f, speed "
                         "%.3f m/s, stride %.3f m (%s)", gait, steady.cycle_time,
                         steady.duty_factor, steady.speed, steady.stride, steady.stride_source)
                return steady
            log.warning("probing %s: the walk stopped or was interrupted within its first "
                        "cycles (%s); walking again", gait, self.r.status.get("reason", ""))
        raise RuntimeError(f"probing {gait}: no walk of {tries} had two steady cycles")

    def dead(self) -> list[str]:
        return self.system.check_alive()
