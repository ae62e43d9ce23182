"""The README's scenario, run by ``hexapod up --demo`` against the running system.

A client like any other: it talks to the services only over Zenoh. Each step runs if
the services it needs are alive (liveliness tokens) and reports what it saw. Every wait
also watches the launcher's stop event, so Ctrl-C ends the demo at any step.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time

import zenoh

from common import messages as msg
from common.keys import Keys, service_of_alive_key
from common.session import SessionAborted, close_quietly, open_session
from tools.launcher import Interrupted


def _get(session: zenoh.Session, key: str, payload: bytes | None, timeout: float = 5.0):
    replies = list(session.get(key, payload=payload, timeout=timeout))
    if not replies:
        raise RuntimeError(f"{key}: no queryable answered")
    r = replies[0]
    if r.ok is not None:
        return True, r.ok.payload.to_bytes()
    return False, r.err.payload.to_bytes().decode(errors="replace")


def alive_services(session: zenoh.Session, keys: Keys) -> set[str]:
    names = set()
    for r in session.liveliness().get(keys.alive_all, timeout=2.0):
        if r.ok is not None:
            names.add(service_of_alive_key(str(r.ok.key_expr)))
    return names


def step_kinematics(session: zenoh.Session, keys: Keys) -> None:
    ok, desc = _get(session, keys.description, None)
    d = msg.unpack(desc) if ok else {}
    print(f"[demo] description: robot {d.get('robot')}, links {d.get('links')}")
    nominal = d["nominal_joints"]
    ok, fk = _get(session, keys.fk, msg.FK_REQUEST.encode(joints=nominal))
    tips = msg.FK_REPLY.decode(fk)["tips"] if ok else fk
    print("[demo] fk(nominal joints) -> tips (mm):",
          [[round(1000 * c, 1) for c in tip] for tip in tips])
    ok, ik = _get(session, keys.ik, msg.IK_REQUEST.encode(tips=tips))
    joints = msg.IK_REPLY.decode(ik)["joints"] if ok else ik
    print("[demo] ik(tips) -> joints (deg):", [round(math.degrees(q), 1) for q in joints])
    far = [list(t) for t in tips]
    far[2] = [2.0, 2.0, -0.1]
    ok, err = _get(session, keys.ik, msg.IK_REQUEST.encode(tips=far))
    print(f"[demo] ik(a tip 2.8 m away) -> error reply: {err!r}")
    ok, err = _get(session, keys.fk, msg.pack({"joints": [0.0] * 17}))
    print(f"[demo] fk(17 joints) -> error reply: {err!r}")


class Watch:
    """Collects the system's messages the demo reports on."""

    def __init__(self, session: zenoh.Session, keys: Keys,
                 stop: threading.Event | None = None) -> None:
        self.stop = stop or threading.Event()
        self.status: dict = {}
        self.truth: dict = {}
        self.state: dict = {}
        self.events: list[dict] = []
        self.classes: list[tuple[float, str]] = []
        self._subs = [
            session.declare_subscriber(keys.gait_status, lambda s: self._put("status", s)),
            session.declare_subscriber(keys.sim_truth, lambda s: self._put("truth", s)),
            session.declare_subscriber(keys.state, lambda s: self._put("state", s)),
            session.declare_subscriber(keys.stabiliser_event, self._event),
        ]

    def _put(self, name: str, sample) -> None:
        try:
            m = msg.unpack(sample.payload.to_bytes())
        except msg.MessageError:
            return
        getattr(self, name).update(m)
        if name == "state":
            self.classes.append((time.monotonic(), m.get("class", "?")))

    def _event(self, sample) -> None:
        with contextlib.suppress(msg.MessageError):
            self.events.append(msg.STABILISER_EVENT.decode(sample.payload.to_bytes()))

    def wait(self, cond, timeout: float) -> bool:
        """Until ``cond()`` or ``timeout``; :class:`Interrupted` on a stop."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return True
            if self.stop.wait(0.05):
                raise Interrupted("demo stopped")
        return False

    def pause(self, seconds: float) -> None:
        if self.stop.wait(seconds):
            raise Interrupted("demo stopped")


def step_walk(session: zenoh.Session, keys: Keys, w: Watch, distance: float) -> bool:
    if not w.wait(lambda: w.status and w.truth, 10.0):
        print("[demo] walk: no gait status / ground truth")
        return False
    start = list(w.truth["position"])
    ox, oy, _ = w.status["odometry"]
    session.declare_publisher(keys.gait_goal).put(msg.GAIT_GOAL.encode(x=ox + distance, y=oy))
    print(f"[demo] walk: goal {distance:.1f} m ahead sent")
    w.wait(lambda: w.status.get("mode") == "walking", 5.0)
    t0 = time.monotonic()
    ok = w.wait(lambda: w.status.get("mode") == "idle", 90.0)
    end = w.truth["position"]
    dx, dy = end[0] - start[0], end[1] - start[1]
    print(f"[demo] walk: {'reached' if ok else 'NOT reached'} in {time.monotonic() - t0:.1f} s; "
          f"ground truth moved ({dx:.3f}, {dy:.3f}) m, error "
          f"{100 * math.hypot(dx - distance, dy):.1f} cm")
    return ok


def sim_control(session: zenoh.Session, keys: Keys, **req):
    ok, reply = _get(session, keys.sim_control, msg.pack(req))
    return msg.unpack(reply) if ok else reply


def step_slip(session: zenoh.Session, keys: Keys, w: Watch, leg: int, force: list[float],
              duration: float) -> bool:
    """A foot on the low-friction plate and a shove: the slip the stabiliser recovers."""
    print(f"[demo] slip: metal plate under leg {leg}, push {force} N for {duration} s")
    sim_control(session, keys, op="plate", leg=leg, friction=0.05)
    w.pause(1.0)
    n0 = len(w.events)
    t0 = time.monotonic()
    sim_control(session, keys, op="push", force=force, duration=duration)
    w.wait(lambda: any(e["event"] in ("recovered", "failed", "observed")
                       for e in w.events[n0:]), 8.0)
    w.pause(1.0)
    for e in w.events[n0:]:
        extras = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in e.items()
                  if k in ("class", "violations", "nn_s", "plan_s", "latency_s", "fallback",
                           "recovery_s", "path_nodes", "drag_m", "reason")}
        print(f"[demo] slip: +{e['t'] - t0:5.2f} s {e['event']:<10} {extras}")
    changes, last = [], None
    for t, c in w.classes:
        if t >= t0 and c != last:
            changes.append(f"+{t - t0:.2f}s {c}")
            last = c
    print(f"[demo] slip: monitor classes {' → '.join(changes[:12]) or 'none'}; now "
          f"{w.state.get('class')}")
    sim_control(session, keys, op="plate", leg=leg, friction=1.0)
    return w.state.get("class") == "stable"


def run(robot: str, endpoint: str, stop: threading.Event | None = None,
        model: str | None = None) -> int:
    """The scenario on the robot named ``robot`` (of ``model``, default: ``robot``);
    :class:`~tools.launcher.Interrupted` when ``stop`` is set."""
    keys = Keys(robot)
    try:
        session = open_session(connect=endpoint, stop=stop)
    except SessionAborted as exc:
        raise Interrupted(str(exc)) from None
    try:
        services = alive_services(session, keys)
        print(f"[demo] services alive: {', '.join(sorted(services))}")
        if "kinematics" in services:
            step_kinematics(session, keys)
        w = Watch(session, keys, stop)
        if {"gait", "sim", "driver", "monitor"} <= services:
            step_walk(session, keys, w, 1.0)
        if {"stabiliser", "sim"} <= services:
            # A sideways shove with the middle-left foot on the plate: enough to slide the
            # foot (and make the state critical) on either platform, not to topple it.
            shove = 15.0 if (model or robot) == "phantomx_long" else 25.0
            step_slip(session, keys, w, leg=2, force=[0.0, -shove, 0.0], duration=0.4)
        print("[demo] done", flush=True)
        time.sleep(0.1)
        return 0
    finally:
        close_quietly(session)
