"""``hexapod gait``: the GaitEngine service (thesis §3.3.4).

Takes goals on ``gait/goal`` (``{x, y}``, ``{vx, vy, wz}`` or ``{stop: true}``), ticks
the gait at a steady rate on absolute deadlines and streams the joint angles on
``servo/cmd`` while the driver grants it the servos (``servo/owner``); publishes
``gait/status``. ``gait/control`` (pause / resume / set_nominal / pose / status) is how
the stabiliser takes the servos over and hands them back: a pause is answered once the
driver has acknowledged the release, so exactly one service commands the servos.

What to do is decided in services/gait/engine.py (tested without Zenoh); this shell
decodes (common/wire.py), forwards under one lock and carries the decisions out. Zenoh
callbacks never block; a worker thread answers gait/control and talks to the driver
(it may wait on it); the main thread only ticks.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import zenoh

from common import messages as msg
from common.keys import Keys, service_of_alive_key
from common.model import load_model
from common.runtime import (
    RateLimitedLog,
    instance_name,
    model_arg,
    service_parser,
    setup_logging,
    short_gil_switch,
    stop_event,
)
from common.session import close_quietly, open_session, reply_error
from common.wire import Rejections, answer, on_message
from services.gait.body_planner import BodyTrajectoryPlanner
from services.gait.engine import SELF, GaitEngine
from services.gait.generator import GaitGenerator
from services.gait.odometry import LegOdometry
from services.gait.params import default_params
from services.gait.schedule import GAITS
from services.gait.timing import LoopTiming, Tick

OWNER_TIMEOUT_S = 0.5
TIMING_LOG_TICKS = 200_000  # ≈ 67 min at 50 Hz: the ticks --timing-log keeps (the newest)


def main(argv: list[str]) -> int:
    p = service_parser("gait", __doc__ or "")
    p.add_argument("--gait", default="tripod", choices=sorted(GAITS))
    p.add_argument("--rate", type=float, default=50.0, help="command rate (Hz)")
    p.add_argument("--stride", type=float, default=None, help="m (default: per platform)")
    p.add_argument("--step-height", type=float, default=None, help="m")
    p.add_argument("--cycle-time", type=float, default=None, help="s")
    p.add_argument("--level-footholds", action="store_true",
                   help="footholds on the observed ground, and the body's attitude held "
                   "at the commanded one against the IMU while walking (the stabiliser "
                   "turns the footholds alone on when it first hands the servos back)")
    p.add_argument("--dead-reckoning", action="store_true",
                   help="odometry from the commanded motion only (no leg odometry)")
    p.add_argument("--timing-log", metavar="FILE", default=None,
                   help="write every tick's timing (deadline, woke, sent, done, the newest "
                   "servo and monitor state's t) to FILE as CSV when stopped (benchmarks)")
    args = p.parse_args(argv)
    log = setup_logging(args.log_level, "gait")
    if not (1.0 <= args.rate <= 200.0):
        p.error("--rate must be within 1..200 Hz")
    stop = stop_event()
    short_gil_switch()
    model = load_model(model_arg(args))
    keys = Keys(instance_name(args, model.name))
    overrides = {k: v for k, v in (("stride", args.stride), ("step_height", args.step_height),
                                   ("cycle_time", args.cycle_time)) if v is not None}
    try:
        params = replace(default_params(model, args.gait), terrain=args.level_footholds,
                         attitude_feedback=args.level_footholds,
                         **overrides)
        generator = GaitGenerator(model, params=params, body_planner=BodyTrajectoryPlanner())
        engine = GaitEngine(model, generator, args.rate, LegOdometry(not args.dead_reckoning))
    except ValueError as exc:
        log.error("bad gait parameters: %s", exc)
        return 2
    lock = threading.Lock()
    rejections = Rejections(log)
    controls: queue.Queue[zenoh.Query] = queue.Queue(maxsize=16)
    first_state: queue.Queue[list[float]] = queue.Queue(maxsize=1)
    # The newest servo state's and monitor state's own t (for the timing of each tick).
    newest = [math.nan, math.nan]

    def note(line: str | None) -> None:
        if line:
            log.warning(line)

    def on_goal(m: dict) -> None:
        with lock:
            result = engine.on_goal(m, time.monotonic())
        log.info("goal %s: %s", {k: v for k, v in m.items() if k not in ("v", "_rx")}, result)

    def on_state(m: dict) -> None:
        with lock:
            newest[1] = m["t"]
            line = engine.on_state(m, m["_rx"])
        note(line)

    def on_servo(m: dict) -> None:
        if first_state.empty():
            first_state.put_nowait(m["position"])
        with lock:
            newest[0] = m["t"]
            engine.on_servo_state(m["position"], m.get("valid"), m["t"], m["_rx"], m.get("goal"))

    def on_driver_status(m: dict) -> None:
        with lock:
            line = engine.on_driver_status(m, m["_rx"])
        note(line)

    def on_event(m: dict) -> None:
        if m["event"] == "ready":
            with lock:
                engine.on_stabiliser_ready(m["mode"])

    def on_alive(sample: zenoh.Sample) -> None:
        service = service_of_alive_key(str(sample.key_expr))
        with lock:
            line = engine.on_alive(service, sample.kind != zenoh.SampleKind.DELETE,
                                   time.monotonic())
        note(line)

    def on_control(query: zenoh.Query) -> None:
        try:
            controls.put_nowait(query)
        except queue.Full:
            reply_error(query, "gait busy: too many gait/control requests pending")

    session = open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)
    cmd_pub = session.declare_publisher(keys.servo_cmd, express=True,
                                        congestion_control=zenoh.CongestionControl.DROP)
    status_pub = session.declare_publisher(keys.gait_status,
                                           congestion_control=zenoh.CongestionControl.DROP)
    decls = [
        session.declare_subscriber(keys.gait_goal, on_message(msg.GAIT_GOAL, on_goal,
                                                              rejections, "goal")),
        session.declare_subscriber(keys.state, on_message(msg.STATE, on_state, rejections)),
        session.declare_subscriber(keys.servo_state,
                                   on_message(msg.SERVO_STATE, on_servo, rejections)),
        session.declare_subscriber(keys.stabiliser_event,
                                   on_message(msg.STABILISER_EVENT, on_event, rejections)),
        session.declare_subscriber(keys.driver_status,
                                   on_message(msg.DRIVER_STATUS, on_driver_status, rejections)),
        session.declare_queryable(keys.gait_control, on_control),
        session.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True),
    ]
    token = session.liveliness().declare_token(keys.alive(SELF))

    def servo_owner(op: str) -> tuple[dict | None, str]:
        """A servo/owner request to the driver: (its reply, "") or (None, why not)."""
        req = msg.SERVO_OWNER_REQUEST.encode(op=op, owner=SELF)
        try:
            for r in session.get(keys.servo_owner, payload=req, timeout=OWNER_TIMEOUT_S):
                if r.ok is not None:
                    return msg.SERVO_OWNER_REPLY.decode(r.ok.payload.to_bytes()), ""
                return None, r.err.payload.to_bytes().decode(errors="replace")
        except (msg.MessageError, zenoh.ZError) as exc:
            return None, str(exc)
        return None, "no answer from the driver (servo/owner)"

    def reconcile() -> None:
        """Carry out the servo/owner request the engine wants now, if any."""
        with lock:
            op = engine.owner_request(time.monotonic())
            had = engine.servos
        if op is None:
            return
        reply, why = servo_owner(op)
        with lock:
            line = engine.on_owner_reply(op, reply, why, time.monotonic())
            now_has = engine.servos
        note(line)
        if now_has != had:
            log.info("servo/owner %s: servos %s (%s)", op, now_has,
                     reply["reason"] if reply is not None else why)

    def control(req: dict) -> dict:
        with lock:
            engine.on_control(req, time.monotonic())
        reconcile()  # a pause is answered after the release, a resume after the acquire
        with lock:
            status = engine.status(time.monotonic())
        log.info("control %s -> %s", req["op"], status["mode"])
        return status

    def worker() -> None:
        while not stop.is_set():
            try:
                query = controls.get(timeout=0.02)
            except queue.Empty:
                query = None
            if query is not None:
                answer(query, msg.GAIT_CONTROL, control, msg.GAIT_CONTROL_REPLY, rejections,
                       "gait/control")
                # zenoh sends the reply's end when the Query is dropped: kept until the
                # next get() returns, every reply would wait up to its 20 ms timeout.
                query = None
            reconcile()

    threading.Thread(target=worker, name="gait-control", daemon=True).start()
    try:
        start = first_state.get(timeout=3.0)
    except queue.Empty:
        start = None
        log.warning("no servo state within 3 s: commanding the nominal stance directly")
    with lock:
        engine.plan_stand_up(start)
    period = 1.0 / args.rate
    timing = LoopTiming(period, keep=TIMING_LOG_TICKS if args.timing_log else 0)
    rlog = RateLimitedLog(log, 5.0)
    log.info("%s gait at %.0f Hz for %s", args.gait, args.rate, keys.root)
    print("gait ready", flush=True)
    next_t = time.monotonic()
    seq = 0
    # Each tick sends the goal computed in the tick before, then computes the next one:
    # what goes out on the deadline waits only for the wake-up, not for the generator's
    # work (0.3 ms median, 2–5 ms at worst), at the price of one period between sensing
    # and a goal. A goal computed ahead is dropped if its stream ended meanwhile (a
    # pause, the servos released).
    ahead: tuple[Any, int] | None = None  # (joints, stream)
    while not stop.is_set():
        woke = now = time.monotonic()
        sent = math.nan
        with lock:  # a pause taken after this tick sends nothing more
            if ahead is not None and engine.may_send(ahead[1]):
                seq += 1
                # t: the tick this goal belongs to (the driver's slew limit measures with
                # it), not the moment it goes out.
                cmd_pub.put(msg.SERVO_CMD.encode(position=[float(v) for v in ahead[0]],
                                                 t=next_t, seq=seq, source=SELF))
                sent = time.monotonic()
            # the status of what just went out (its stance is what the monitor takes for
            # the support legs), before the next tick is computed
            status = engine.status(now)
            # for the next deadline: the engine's clock is the time its goal goes out (its
            # leg odometry pairs the stance it commands with the servo states that follow)
            joints = engine.tick(next_t + period)
            ahead = None if joints is None else (joints, engine.stream)
            lines = engine.take_notes()
            measured = (newest[0], newest[1])
        status_pub.put(msg.GAIT_STATUS.encode(**status))
        for line in lines:
            note(line)
        done = time.monotonic()
        overrun = timing.record(Tick(next_t, woke, sent, done, *measured))
        if overrun:
            rlog.warning("overrun", "%s", overrun)
        if (line := timing.summary(done)) is not None:
            log.info("%s", line)
        # Absolute deadlines: the next tick is due one period after this one was due,
        # however late this one woke, so lateness never accumulates into drift.
        next_t += period
        delay = next_t - time.monotonic()
        if delay < -5 * period:  # fell far behind (suspended?): do not burst to catch up
            behind = int(-delay / period)
            rlog.warning("skipped", "%s", timing.skip(behind))
            next_t += behind * period
        elif delay > 0:
            stop.wait(delay)
    if args.timing_log:
        timing.write(Path(args.timing_log))
    for d in decls:
        d.undeclare()
    token.undeclare()
    close_quietly(session)
    log.info("gait stopped; rejected %s", rejections.counts)
    return 0
