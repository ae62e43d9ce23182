"""``hexapod sim``: the simulated robot — MuJoCo physics behind emulated serial devices.

Threads::

    physics    steps SimRobot, paced to real time × --realtime-factor (sleep-based)
    ax-bus     EmulatedServoBus: 18 AX-18A servos on a pty at --servo-port
    ig500n     EmulatedIG500N: the IMU on a pty at --imu-port, 100 Hz
    truth      publishes Keys(robot).sim_truth (SIM_TRUTH, with the feet in W) at 50 Hz
    control    answers Keys(robot).sim_control queries handed over by the zenoh callback

The control queryable (DESIGN §4), every request decoded with SIM_CONTROL and
answered with a SIM_CONTROL_REPLY of its op (common/wire.py ``answer``) or an error reply
naming the problem:

    {op: "reset", joints?[18]}                  stand at the nominal stance (or joints)
    {op: "push", force[3] N, duration s}        force on the body's CoM (world frame)
    {op: "plate", leg, friction?, offset?[2],   the metal plate under that foot: fixed to
         free?, mass?, floor_friction?}         the floor, or free (a loose plate the foot
                                                carries away; μ foot–plate = friction,
                                                μ plate–floor = floor_friction)
    {op: "devices"}                             pty paths of the emulated devices
    {op: "scene", scene, slope_deg?,            rebuild the world, reset the robot (flat,
         slope_length?, terrain_seed?}          plate, slope, rough: a seeded ±3 cm height
                                                field, step: 3 cm up and down again)
    {op: "status"}                              scene, time, height, rpy, pacing, and
                                                ``physics``: every physics parameter in
                                                force (the experiments copy it)
    {op: "writelog", since?, limit?}            the bus's write log: entries [t, id, address,
                                                value] (t: this host's time.monotonic()),
                                                oldest first, newer than since, the newest
                                                limit (default 5000) of them; ``dropped``:
                                                left out by limit; ``lost``: newer than since
                                                but no longer held by the bounded log
    {op: "faults", corrupt_byte_fraction?,      faults from now on (FaultConfig; the IMU
         drop_reply_fraction?, silent_ids?,     sends nothing while imu_silent); absent
         imu_silent?}                           fields = none: {op: "faults"} clears them

Physics flags (they override the robot model file; their values are in ``status``):
``--overload-time``, ``--compliance-slope`` (pins the slope the physics uses: the
driver's start-up write of the model's slope, or any later one, reaches the control
table and reads back, but not the physics — the flag wins), ``--payload-kg`` (a mass at
the body's CoM) and ``--floor-friction``.

After a reset (at start-up too) every emulated servo is made to hold the stance the
way a host would: Torque Limit re-armed, Moving Speed 0, Goal Position = its present
position (which also switches torque on, as the AX does), so the physics and the
servos' control tables agree and the robot stands until the driver takes over.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from common.keys import Keys
from common.messages import SIM_CONTROL, SIM_CONTROL_REPLY, SIM_TRUTH, MessageError
from common.model import MAX_FRICTION, ModelError, RobotModel, load_model
from common.protocol import ax18a
from common.runtime import instance_name, model_arg, service_parser, setup_logging, stop_event
from common.session import close_quietly, open_session, reply_error
from common.wire import Rejections, answer
from services.sim import mjcf
from services.sim.emulated_bus import EmulatedServoBus, FaultConfig
from services.sim.emulated_imu import EmulatedIG500N
from services.sim.mjcf import SCENES
from services.sim.physics import MAX_OVERLOAD_TIME, MAX_PAYLOAD, Overrides, SimRobot

log = logging.getLogger("sim")

TRUTH_HZ = 50.0
IMU_HZ = 100.0
BAUDRATE = 1_000_000
CHUNK_STEPS = 5  # steps per lock hold: device threads wait at most ≈ 5 × 40 µs
MAX_LAG_S = 0.25  # behind real time by more than this: re-anchor instead of racing
CONTROL_QUEUE = 16
WRITELOG_DEFAULT = 5000  # entries per writelog reply unless a limit is given


class Pacer:
    """Keeps sim time at ``rtf`` × wall time since an anchor, sleeping between steps."""

    def __init__(self, sim: SimRobot, rtf: float) -> None:
        self.sim = sim
        self.rtf = rtf
        self.lag_resets = 0
        self._window: list[tuple[float, float]] = []
        self._anchor()

    def _anchor(self) -> None:
        self.epoch = self.sim.epoch
        self.wall0 = time.monotonic()
        self.sim0 = self.sim.time
        self._window = []

    def run(self, stop: threading.Event) -> None:
        sim, dt = self.sim, self.sim.dt
        while not stop.is_set():
            t = sim.time
            if sim.epoch != self.epoch:  # a reset restarted the sim clock
                self._anchor()
                t = self.sim0
            due = self.sim0 + (time.monotonic() - self.wall0) * self.rtf
            behind = due - t
            if behind > MAX_LAG_S * self.rtf:
                self.lag_resets += 1
                log.warning("physics %.2f s behind real time: re-anchoring", behind / self.rtf)
                self._anchor()
                behind = 0.0
            n = int(behind / dt)
            if n <= 0:
                # Sleep until the next step is due (in wall seconds).
                stop.wait(max(1e-4, (dt - behind) / self.rtf))
                continue
            sim.step(min(n, CHUNK_STEPS))
            self._note(sim.time)

    def _note(self, t: float) -> None:
        now = time.monotonic()
        self._window.append((now, t))
        while len(self._window) > 2 and now - self._window[0][0] > 2.0:
            self._window.pop(0)

    def measured_rtf(self) -> float | None:
        w = list(self._window)
        if len(w) < 2 or w[-1][0] - w[0][0] <= 0 or w[-1][1] < w[0][1]:
            return None
        return (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0])


def hold_stance(bus: EmulatedServoBus, sim: SimRobot, model: RobotModel) -> None:
    """Make every emulated servo hold where its joint is, as a host's writes would."""
    r_limit = ax18a.register("Torque Limit")
    r_max = ax18a.register("Max Torque")
    r_speed = ax18a.register("Moving Speed")
    r_goal = ax18a.register("Goal Position")
    # The bus thread handles packets under this lock; take it so no packet interleaves.
    with bus._lock:
        for s in bus.servos:
            angle, _, _ = sim.servo_read(s.joint)
            try:
                ticks = ax18a.joint_to_ticks(model, s.joint, angle)
            except ValueError:
                ticks = ax18a.TICKS_MAX if angle > 0 else 0
            s.write(r_limit.address, ax18a.encode_value(r_limit, max(1, s.get(r_max))), "sim")
            s.write(r_speed.address, ax18a.encode_value(r_speed, 0), "sim")
            s.write(r_goal.address, ax18a.encode_value(r_goal, ticks), "sim")


class SimService:
    """The handlers of the sim's control queryable (decoded request → reply fields)."""

    def __init__(self, sim: SimRobot, bus: EmulatedServoBus, imu: EmulatedIG500N,
                 pacer: Pacer, model: RobotModel, slope_deg: float = 10.0) -> None:
        self.sim, self.bus, self.imu, self.pacer, self.model = sim, bus, imu, pacer, model
        self.slope_deg = slope_deg  # a scene request without slope_deg gets the CLI's

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """Carry out one decoded SIM_CONTROL request → the SIM_CONTROL_REPLY fields.

        Raises MessageError whose text names what was wrong (the physics' ValueErrors
        are requests it cannot carry out, reported the same way).
        """
        op = req["op"]
        try:
            return {"ok": True, "op": op, **self._do(op, req)}
        except MessageError:
            raise
        except ValueError as exc:
            raise MessageError(str(exc)) from None

    def _do(self, op: str, req: dict[str, Any]) -> dict[str, Any]:
        if op == "reset":
            self.sim.reset(req.get("joints"))
            hold_stance(self.bus, self.sim, self.model)
            return {"t": self.sim.time, "height": float(self.sim.body_position()[2])}
        if op == "push":
            for key in ("force", "duration"):
                if key not in req:
                    raise MessageError(f"{key}: missing field (push needs force[3] and duration)")
            self.sim.push(req["force"], req["duration"])
            return {"force": req["force"], "duration": req["duration"]}
        if op == "plate":
            if "leg" not in req:
                raise MessageError("leg: missing field (plate needs leg 0..5)")
            free = bool(req.get("free", False))
            if not free:
                for key in ("mass", "floor_friction"):
                    if key in req:
                        raise MessageError(f"{key}: only for a free plate (free: true)")
            centre = self.sim.place_plate(
                req["leg"], req.get("friction"), req.get("offset", (0.0, 0.0)), free=free,
                mass=req.get("mass"), floor_friction=req.get("floor_friction"))
            plate = self.sim.physics()["plate"]
            out = {"leg": req["leg"], "friction": plate["friction"], "centre": centre,
                   "free": free}
            if free:
                out.update(mass=plate["mass_kg"], floor_friction=plate["floor_friction"])
            return out
        if op == "devices":
            return {"servo": self.bus.path, "imu": self.imu.path, "baudrate": self.bus.baudrate,
                    "imu_rate_hz": self.imu.rate_hz}
        if op == "scene":
            if "scene" not in req:
                raise MessageError(f"scene: missing field (one of {', '.join(SCENES)})")
            self.sim.set_scene(req["scene"], req.get("slope_deg", self.slope_deg),
                               slope_length=req.get("slope_length"),
                               terrain_seed=req.get("terrain_seed"))
            hold_stance(self.bus, self.sim, self.model)
            return {"scene": self.sim.scene, "slope_deg": self.sim.slope_deg,
                    "slope_length": self.sim.slope_length,
                    "terrain_seed": self.sim.terrain_seed}
        if op == "writelog":
            since = req.get("since", 0.0)
            limit = req.get("limit", WRITELOG_DEFAULT)
            with self.bus._lock:
                entries = [list(e) for e in self.bus.write_log if e[0] > since]
                lost = self.bus.lost_since(since)
            return {"entries": entries[-limit:], "dropped": max(0, len(entries) - limit),
                    "lost": lost, "now": time.monotonic()}
        if op == "faults":
            faults = FaultConfig(
                corrupt_byte_fraction=req.get("corrupt_byte_fraction", 0.0),
                drop_reply_fraction=req.get("drop_reply_fraction", 0.0),
                silent_ids=frozenset(req.get("silent_ids", ())),
            )
            self.bus.set_faults(faults)
            imu_silent = bool(req.get("imu_silent", False))
            self.imu.set_silent(imu_silent)
            log.warning("faults now %s, IMU %s", faults, "silent" if imu_silent else "sending")
            return {"corrupt_byte_fraction": faults.corrupt_byte_fraction,
                    "drop_reply_fraction": faults.drop_reply_fraction,
                    "silent_ids": sorted(faults.silent_ids), "imu_silent": imu_silent}
        if op == "status":
            st = self.sim.status()
            rtf = self.pacer.measured_rtf()
            st.update(realtime_factor=rtf, target_realtime_factor=self.pacer.rtf,
                      lag_resets=self.pacer.lag_resets, bus=self.bus.stats.as_dict(),
                      imu_silent=self.imu.silent,
                      write_log={"len": len(self.bus.write_log),
                                 "capacity": self.bus.write_log.maxlen,
                                 "dropped": self.bus.write_log_dropped})
            return st
        raise MessageError(f"op: {op!r} not handled")  # unreachable: the schema checks op


def _control_worker(service: SimService, q: queue.Queue[zenoh.Query | None],
                    rejections: Rejections) -> None:
    """Answers control queries one at a time (resets and scene changes take seconds)."""
    while True:
        query = q.get()
        if query is None:
            return
        try:
            answer(query, SIM_CONTROL, service.handle, SIM_CONTROL_REPLY, rejections,
                   "sim/control")
        finally:
            # The querier gets its final "done" only when the query is dropped; a query
            # kept alive by a variable would leave it waiting until its timeout.
            with contextlib.suppress(Exception):
                query.drop()
            del query


def _truth_loop(sim: SimRobot, pub: zenoh.Publisher, stop: threading.Event) -> None:
    period = 1.0 / TRUTH_HZ
    seq = 0
    next_t = time.monotonic()
    while not stop.is_set():
        try:
            # The foot sites in W and the ground's height under them ride along
            # (optional SIM_TRUTH fields): the experiments score static stability and
            # footholds on them (thesis §9.3, experiments).
            with sim._lock:
                truth = sim.truth()
                feet = sim.feet_in_world()
                ground = sim.ground_under_feet()
            pub.put(SIM_TRUTH.encode(seq=seq, **truth, feet=feet.tolist(), ground=ground))
            seq += 1
        except (MessageError, zenoh.ZError) as exc:
            log.warning("sim/truth not published: %s", exc)
        next_t += period
        delay = next_t - time.monotonic()
        if delay < -period:  # fell behind (e.g. a long reset): restart the schedule
            next_t = time.monotonic()
            delay = 0.0
        stop.wait(max(0.0, delay))


def _positive(text: str) -> float:
    v = float(text)
    if not math.isfinite(v) or not 0.0 < v <= 100.0:
        raise argparse.ArgumentTypeError(f"expected 0 < factor <= 100, got {text}")
    return v


def _bounded(lo: float, hi: float, what: str, open_lo: bool = False
             ) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not math.isfinite(v) or v > hi or (v <= lo if open_lo else v < lo):
            op = "<" if open_lo else "<="
            raise argparse.ArgumentTypeError(f"expected {lo:g} {op} {what} <= {hi:g}, "
                                             f"got {text}")
        return v
    return parse


def _slope_register(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer 1..254, got {text!r}") from None
    if not 1 <= v <= 254:
        raise argparse.ArgumentTypeError(f"expected a Compliance Slope 1..254, got {v}")
    return v


def _slope(text: str) -> float:
    v = float(text)
    if not math.isfinite(v) or abs(v) > 45.0:
        raise argparse.ArgumentTypeError(f"expected an angle within ±45°, got {text}")
    return v


def main(argv: list[str]) -> int:
    p = service_parser("sim", "MuJoCo robot behind an emulated AX-18A bus and IG-500N")
    p.add_argument("--scene", default="flat", choices=SCENES)
    p.add_argument("--slope-deg", type=_slope, default=10.0,
                   help="inclination of the slope scene's incline, degrees (default 10; "
                        "negative: down)")
    p.add_argument("--slope-length", type=_bounded(0.1, 20.0, "M"),
                   default=mjcf.SLOPE_LENGTH, metavar="M",
                   help=f"horizontal run of the incline before flat ground again, m "
                        f"(default {mjcf.SLOPE_LENGTH:g})")
    p.add_argument("--terrain-seed", type=int, default=0, metavar="N",
                   help="seed of the rough scene's height field (default 0)")
    p.add_argument("--servo-port", required=True, metavar="PATH",
                   help="symlink to create for the emulated AX-18A bus's pty")
    p.add_argument("--imu-port", required=True, metavar="PATH",
                   help="symlink to create for the emulated IG-500N's pty")
    p.add_argument("--no-timing", action="store_true",
                   help="answer servo packets at once instead of modelling the bus's wire time")
    p.add_argument("--realtime-factor", type=_positive, default=1.0,
                   help="sim seconds per wall second (default 1.0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overload-time", type=_bounded(0.0, MAX_OVERLOAD_TIME, "S", True),
                   default=None, metavar="S",
                   help="seconds a servo's output may sit at its Torque Limit before the "
                        "overload alarm (default: the model file's [sim] overload_time_s)")
    p.add_argument("--compliance-slope", type=_slope_register, default=None, metavar="N",
                   help="AX Compliance Slope the physics uses, whatever is written to the "
                        "servos (the driver writes the model's at start; this flag wins)")
    p.add_argument("--payload-kg", type=_bounded(0.0, MAX_PAYLOAD, "KG"), default=None,
                   metavar="KG", help="extra mass at the body's CoM (default: the model's)")
    p.add_argument("--floor-friction", type=_bounded(0.0, MAX_FRICTION, "MU"), default=None,
                   metavar="MU", help="μ foot–floor (default: the model's [sim] floor_friction)")
    args = p.parse_args(argv)
    setup_logging(args.log_level, "sim")
    stop = stop_event()

    try:
        model = load_model(model_arg(args))
    except ModelError as exc:
        log.error("%s", exc)
        return 2
    keys = Keys(instance_name(args, model.name))
    slope = args.slope_deg if args.scene == "slope" else 0.0
    overrides = Overrides(overload_time=args.overload_time,
                          compliance_slope=args.compliance_slope,
                          payload_kg=args.payload_kg, floor_friction=args.floor_friction)
    if not 0 <= args.terrain_seed < 2**32:
        p.error("--terrain-seed: expected 0 <= N < 2^32")
    sim = SimRobot(model, scene=args.scene, slope_deg=slope, seed=args.seed,
                   overrides=overrides, slope_length=args.slope_length,
                   terrain_seed=args.terrain_seed)

    bus = EmulatedServoBus(model, backend=sim, link_path=args.servo_port, baudrate=BAUDRATE,
                           timing=not args.no_timing, seed=args.seed)
    imu = EmulatedIG500N(args.imu_port, orientation=sim.imu_quaternion, rate_hz=IMU_HZ,
                         seed=args.seed)
    session: zenoh.Session | None = None
    threads: list[threading.Thread] = []
    control_q: queue.Queue[zenoh.Query | None] = queue.Queue(maxsize=CONTROL_QUEUE)
    rejections = Rejections(log)
    physics_stop = threading.Event()
    try:
        bus.start()
        imu.start()
        hold_stance(bus, sim, model)
        pacer = Pacer(sim, args.realtime_factor)
        service = SimService(sim, bus, imu, pacer, model, args.slope_deg)

        session = open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)
        pub = session.declare_publisher(keys.sim_truth)

        def on_query(query: zenoh.Query) -> None:
            try:
                control_q.put_nowait(query)
            except queue.Full:
                reply_error(query, "sim busy: too many control requests pending")

        queryable = session.declare_queryable(keys.sim_control, on_query)
        token = session.liveliness().declare_token(keys.alive("sim"))

        threads = [
            threading.Thread(target=pacer.run, args=(physics_stop,), name="physics", daemon=True),
            threading.Thread(target=_truth_loop, args=(sim, pub, physics_stop), name="truth",
                             daemon=True),
            threading.Thread(target=_control_worker, args=(service, control_q, rejections),
                             name="control", daemon=True),
        ]
        for t in threads:
            t.start()
        detail = {"slope": f" ({sim.slope_deg:g}° over {sim.slope_length:g} m)",
                  "rough": f" (seed {sim.terrain_seed})"}.get(sim.scene, "")
        log.info("robot %s, scene %s%s; servo bus %s, IMU %s; %.2g× real time", model.name,
                 sim.scene, detail,
                 bus.path, imu.path, args.realtime_factor)
        ph = sim.params
        log.info("physics: overload %.3g s, compliance slope %s, payload %.3g kg, "
                 "floor μ %.3g", ph.overload_time,
                 f"{overrides.compliance_slope} (pinned)" if overrides.compliance_slope
                 else "as written to the servos", ph.payload, ph.floor_friction)
        print("sim ready", flush=True)
        stop.wait()
        log.info("stopping")
        token.undeclare()
        queryable.undeclare()
    finally:
        physics_stop.set()
        with contextlib.suppress(queue.Full):
            control_q.put_nowait(None)
        for t in threads:
            t.join(timeout=3.0)
        imu.stop()
        bus.stop()
        close_quietly(session)
    h = float(np.asarray(sim.body_position())[2])
    log.info("sim stopped at t = %.2f s (body height %.3f m)", sim.time, h)
    return 0
