"""``hexapod driver``: the board-side DynamixelDriver and IG500NDriver (thesis §3.3.4).

One thread owns the servo bus::

    loop:  poll 18 servos → publish servo/state
           apply the newest accepted servo/cmd (one SYNC_WRITE)
           torque requests, watchdog hold, driver/status once a second
           wait (Event.wait) until the next poll if --rate is set

Zenoh callbacks never touch the bus: a command is validated in the callback
(schema, joint limits, speed limit, servo range) and only the newest good one is
kept for the bus thread; a torque query is queued and answered from the bus thread.
The IMU has a thread of its own. Publishers drop rather than block, so a slow
subscriber cannot stall the bus.

Watchdog: if commands stop for 0.5 s after motion, or the liveliness token of a
commanding service (or of the monitor) disappears, every servo's goal is set to its
present position (torque stays on). After losing a commander or the monitor, commands
are refused until its token is back: a commander that had not yet learnt of the loss
(the gait pauses itself ms later) must not move the legs again, and without the monitor
nobody watches stability. After a watchdog hold, or the loss of kinematics or
telemetry, the next command is accepted.

Standard library + pyserial + zenoh + msgpack only (runs on the PandaBoard).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from common.keys import Keys, service_of_alive_key
from common.messages import (
    IMU,
    SERVO_CMD,
    SERVO_STATE,
    TORQUE_REQUEST,
    MessageError,
    check_joint_limits,
    pack,
)
from common.model import ModelError, RobotModel, load_model
from common.runtime import service_parser, setup_logging, stop_event
from common.session import close_quietly, open_session, query_payload, reply_error
from services.driver.dynamixel_bus import (
    DEFAULT_BAUD,
    DEFAULT_RETRIES,
    DEFAULT_TIMEOUT,
    AX18Bank,
    BusError,
    DynamixelBus,
    JointReadings,
)

log = logging.getLogger("driver")

WATCHDOG_S = 0.5
STATUS_PERIOD_S = 1.0
MIN_CYCLE_S = 0.001  # never spin: even "as fast as the bus allows" yields the CPU
# Services whose disappearance means nobody is steering the legs any more. Any service
# that names itself in a command's "source" is added when its command is accepted.
COMMANDING_SERVICES = frozenset({"gait", "stabiliser"})
# Services whose disappearance also means hold: without the monitor nobody watches
# stability (the gait pauses itself then and stops commanding; the hold must not wait
# for the watchdog).
# Kinematics and telemetry are not needed to walk, but the loss of any laptop service
# means the laptop side is no longer whole (issue 7: hold on the loss of any of them).
SUPERVISING_SERVICES = frozenset({"monitor", "kinematics", "telemetry"})
# After losing one of these, commands are refused until it is back: a commander that had
# not yet learnt of the loss must not move the legs again, and without the monitor (or
# a dead commander) nobody is watching or steering. Kinematics and telemetry are not
# needed to walk: after their loss the driver holds, and the next command is followed.
NEEDED_SERVICES = frozenset(COMMANDING_SERVICES | {"monitor"})
TEMPERATURE_MAX = 150.0  # SERVO_STATE bound; a servo reporting more is broken anyway


class RateLimitedLog:
    """At most one line per key and period; says how many were suppressed meanwhile."""

    def __init__(self, logger: logging.Logger, period: float = 1.0) -> None:
        self._log = logger
        self._period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -math.inf) < self._period:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            n = self._suppressed.pop(key, 0)
        if n:
            msg += f" ({n} similar suppressed)"
        self._log.warning(msg, *args)


@dataclass(frozen=True)
class GoodCommand:
    data: dict[int, bytes]  # SYNC_WRITE payload per servo id, ready for the bus
    received: float  # monotonic s
    source: str


def validate_command(payload: bytes | None, model: RobotModel, bank: AX18Bank) -> GoodCommand:
    """A servo/cmd payload → bus-ready goal data; MessageError says why it is refused."""
    msg = SERVO_CMD.decode(payload)
    position: list[float] = msg["position"]
    speed: list[float] | None = msg.get("speed")
    check_joint_limits(position, model.joint_limits)
    if speed is not None:
        limit = model.servos.no_load_speed
        for i, v in enumerate(speed):
            if v > limit:
                raise MessageError(
                    f"speed[{i}]: {v:.2f} rad/s above the servo's no-load speed {limit:.2f} rad/s"
                )
    try:
        data = bank.goal_data(position, speed)
    except ValueError as exc:  # joint limits inside ±π but beyond the servo's 300°
        raise MessageError(f"position: {exc}") from None
    return GoodCommand(data, time.monotonic(), str(msg.get("source", "")))


class Driver:
    """State shared between the zenoh callbacks and the bus thread."""

    def __init__(
        self,
        model: RobotModel,
        bank: AX18Bank,
        keys: Keys,
        session: zenoh.Session,
        rate: float,
        watchdog: float = WATCHDOG_S,
    ) -> None:
        self.model = model
        self.bank = bank
        self.keys = keys
        self.session = session
        self.rate = rate
        self.watchdog = watchdog
        self.wake = threading.Event()  # a command, a query, a hold request or stop
        self.stopping = threading.Event()
        self.ready = threading.Event()
        self._lock = threading.Lock()
        self._pending: GoodCommand | None = None
        self._hold_reason: str | None = None
        self._torque_queries: queue.Queue[zenoh.Query] = queue.Queue(maxsize=16)
        self._seen_alive: set[str] = set()
        # services whose loss caused a hold and whose token is not back: commands refused
        self._lost: dict[str, float] = {}
        self._commanders: set[str] = set(COMMANDING_SERVICES | SUPERVISING_SERVICES)
        self._needed: set[str] = set(NEEDED_SERVICES)  # commanders named in commands too
        self.rlog = RateLimitedLog(log)
        # counters (written under _lock by callbacks, read by the bus thread)
        self.accepted = 0
        self.rejected = 0
        self.refused = 0  # valid commands not followed because a held-for service is lost
        self.applied = 0
        self.holds = 0
        self.polls = 0
        self.imu_status: dict[str, Any] = {"enabled": False}
        self._state_pub = session.declare_publisher(
            keys.servo_state, congestion_control=zenoh.CongestionControl.DROP
        )
        self._status_pub = session.declare_publisher(
            keys.driver_status, congestion_control=zenoh.CongestionControl.DROP
        )

    # --- zenoh callbacks (never touch the bus, never block) ----------------------------

    def on_command(self, sample: zenoh.Sample) -> None:
        try:
            cmd = validate_command(sample.payload.to_bytes(), self.model, self.bank)
        except MessageError as exc:
            with self._lock:
                self.rejected += 1
            self.rlog.warning("reject", "servo command rejected: %s", exc)
            return
        with self._lock:
            lost = dict(self._lost)
            if lost:
                self.refused += 1
            else:
                self.accepted += 1
                self._pending = cmd  # only the newest matters: an older goal is stale
                if cmd.source and cmd.source != "driver":
                    try:
                        self.keys.alive(cmd.source)
                        self._commanders.add(cmd.source)
                        self._needed.add(cmd.source)
                    except ValueError:
                        pass  # not a service name: nothing to watch
        if lost:
            now = time.monotonic()
            waiting = ", ".join(f"{s!r} (lost {now - t:.1f} s ago)" for s, t in lost.items())
            self.rlog.warning("refuse", "servo command refused: holding until %s is back",
                              waiting)
            return
        self.wake.set()

    def on_alive(self, sample: zenoh.Sample) -> None:
        service = service_of_alive_key(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.DELETE:
            with self._lock:
                was_seen = service in self._seen_alive
                self._seen_alive.discard(service)
                commanding = service in self._commanders
                if was_seen and commanding and service in self._needed:
                    self._lost[service] = time.monotonic()
            if was_seen and commanding:
                self.request_hold(f"liveliness of {service!r} lost")
        else:
            with self._lock:
                self._seen_alive.add(service)
                back = self._lost.pop(service, None) is not None
            if back:
                log.info("%r is back: commands are accepted again", service)

    def on_torque(self, query: zenoh.Query) -> None:
        try:
            self._torque_queries.put_nowait(query)
        except queue.Full:
            reply_error(query, "driver busy: too many torque requests pending")
            return
        self.wake.set()

    def request_hold(self, reason: str) -> None:
        with self._lock:
            self._hold_reason = reason
            self._pending = None  # a goal from before the hold must not follow it
        self.wake.set()

    # --- the bus thread ----------------------------------------------------------------

    def run(self) -> None:
        """The bus loop; returns when ``stopping`` is set. Exceptions end the service."""
        seq = 0
        last_command: float | None = None  # monotonic time of the last goal written
        next_status = time.monotonic()
        rate_window = (time.monotonic(), 0)
        period = 1.0 / self.rate if self.rate > 0 else 0.0
        next_poll = time.monotonic()
        while not self.stopping.is_set():
            cycle_start = time.monotonic()
            readings = self.bank.poll()
            self.polls += 1
            self._publish_state(readings, seq)
            seq += 1
            if not self.ready.is_set():
                self.ready.set()
            last_command = self._service_requests(last_command)
            now = time.monotonic()
            if now >= next_status:
                t0, n0 = rate_window
                rate = (self.polls - n0) / (now - t0) if now > t0 else 0.0
                rate_window = (now, self.polls)
                self._publish_status(rate)
                next_status = now + STATUS_PERIOD_S
            # Pace: wait for the next poll time, but serve commands and queries meanwhile.
            next_poll = max(next_poll + period, cycle_start + MIN_CYCLE_S)
            while not self.stopping.is_set():
                remaining = next_poll - time.monotonic()
                if remaining <= 0:
                    break
                if self.wake.wait(remaining):
                    self.wake.clear()
                    last_command = self._service_requests(last_command)

    def _service_requests(self, last_command: float | None) -> float | None:
        while True:
            try:
                query = self._torque_queries.get_nowait()
            except queue.Empty:
                break
            self._answer_torque(query)
        with self._lock:
            cmd, self._pending = self._pending, None
            hold_reason, self._hold_reason = self._hold_reason, None
        now = time.monotonic()
        if (
            hold_reason is None
            and cmd is None
            and last_command is not None
            and now - last_command > self.watchdog
        ):
            hold_reason = f"no servo command for {self.watchdog:.1f} s"
        if hold_reason is not None:
            if last_command is not None:  # only after motion; nothing to stop otherwise
                held = self.bank.hold()
                with self._lock:
                    self.holds += 1
                log.warning(
                    "holding position (%s): %d servos set to their present position",
                    hold_reason,
                    len(held),
                )
            last_command = None
            # A goal that arrived after the hold was requested but before it was served
            # was most likely sent before the sender learnt of the loss: not followed.
            cmd = None
        if cmd is not None:
            self.bank.write_goal_data(cmd.data)
            self.applied += 1
            last_command = now
        return last_command

    def _answer_torque(self, query: zenoh.Query) -> None:
        try:
            req = TORQUE_REQUEST.decode(query_payload(query))
        except MessageError as exc:
            reply_error(query, f"servo/torque: {exc}")
            return
        try:
            unconfirmed = self.bank.torque(req["enable"])
        except BusError as exc:
            reply_error(query, f"servo/torque: {exc}")
            return
        state = "on" if req["enable"] else "off"
        if unconfirmed:
            log.warning("torque %s: not confirmed by servo ids %s", state, unconfirmed)
        else:
            log.info("torque %s", state)
        reply = {"v": 1, "enabled": req["enable"], "unconfirmed_ids": unconfirmed}
        try:
            query.reply(query.key_expr, pack(reply))
        except Exception as exc:  # noqa: BLE001 - the querier may have gone
            log.debug("torque reply failed: %s", exc)

    def _publish_state(self, r: JointReadings, seq: int) -> None:
        f = r.as_message_fields()
        # A calibration offset can put a servo's joint angle beyond ±π, a broken sensor
        # report silly temperatures: clamp to the schema rather than lose the message.
        f["position"] = [max(-math.pi, min(math.pi, q)) for q in f["position"]]
        f["temperature"] = [min(TEMPERATURE_MAX, c) for c in f["temperature"]]
        try:
            payload = SERVO_STATE.encode(t=time.monotonic(), seq=seq, **f)
        except MessageError as exc:
            self.rlog.warning("state", "servo state not published: %s", exc)
            return
        self._state_pub.put(payload)

    def status(self, poll_rate: float) -> dict[str, Any]:
        with self._lock:
            counts = {"accepted": self.accepted, "rejected": self.rejected,
                      "refused": self.refused, "holds": self.holds,
                      "waiting_for": sorted(self._lost)}
        bus = self.bank.bus.counters.as_dict()
        return {
            "v": 1,
            "t": time.monotonic(),
            "poll_rate": round(poll_rate, 2),
            "polls": self.polls,
            "applied": self.applied,
            **counts,
            "timeouts": bus["timeouts"],
            "checksum_errors": bus["checksum_errors"],
            "retries": bus["retries"],
            "bus": bus,
            "silent_ids": self.bank.silent_ids,
            "imu": dict(self.imu_status),
        }

    def _publish_status(self, poll_rate: float) -> None:
        self._status_pub.put(pack(self.status(poll_rate)))


def run_imu(driver: Driver, port: str, baudrate: int, stop: threading.Event) -> None:
    """Read the IG-500N and publish its orientation at the IMU's rate (its own thread)."""
    from services.driver.ig500n import IG500N, IG500NError

    pub = driver.session.declare_publisher(
        driver.keys.imu, congestion_control=zenoh.CongestionControl.DROP
    )
    imu = IG500N(port, baudrate)
    seq = 0
    status = driver.imu_status
    status.update(enabled=True, port=port, running=False, published=0)
    try:
        while not stop.is_set():
            if not status["running"]:
                try:
                    imu.start()
                except (IG500NError, ValueError) as exc:
                    status["error"] = str(exc)
                    driver.rlog.warning("imu-start", "IMU not started: %s", exc)
                    stop.wait(2.0)
                    continue
                status.update(running=True, error="")
            try:
                q = imu.read_quaternion(timeout=0.5)
            except (IG500NError, OSError, ValueError) as exc:
                status.update(running=False, error=str(exc))
                driver.rlog.warning("imu-read", "IMU read failed, restarting: %s", exc)
                imu.close()
                continue
            status["stats"] = dataclasses.asdict(imu.stats)
            if q is None:
                driver.rlog.warning("imu-timeout", "no IMU frame for 0.5 s on %s", port)
                continue
            try:
                pub.put(IMU.encode(t=time.monotonic(), seq=seq, quat=list(q)))
            except MessageError as exc:
                driver.rlog.warning("imu-msg", "IMU sample not published: %s", exc)
                continue
            seq += 1
            status["published"] = seq
    finally:
        imu.close()
        pub.undeclare()


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = service_parser("driver", "AX-18A servo bus and IG-500N IMU driver (PandaBoard)")
    p.add_argument(
        "--servo-port",
        required=True,
        metavar="DEV",
        help="serial device of the Dynamixel bus (real /dev/tty… or emulated)",
    )
    p.add_argument(
        "--imu-port",
        default=None,
        metavar="DEV",
        help="serial device of the IG-500N (no IMU without it)",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=0.0,
        metavar="HZ",
        help="servo poll rate; 0 (default) = as fast as the bus allows",
    )
    p.add_argument("--baud", type=int, default=DEFAULT_BAUD, help="servo bus baud rate")
    p.add_argument("--imu-baud", type=int, default=115200, help="IMU baud rate")
    p.add_argument(
        "--bus-timeout",
        type=float,
        default=DEFAULT_TIMEOUT,
        metavar="S",
        help=f"per-attempt reply timeout (default {DEFAULT_TIMEOUT} s)",
    )
    p.add_argument(
        "--bus-retries",
        type=int,
        default=DEFAULT_RETRIES,
        help=f"retries per transaction (default {DEFAULT_RETRIES})",
    )
    p.add_argument(
        "--watchdog",
        type=float,
        default=WATCHDOG_S,
        metavar="S",
        help=f"hold position when commands stop this long (default {WATCHDOG_S} s)",
    )
    p.add_argument(
        "--require-all-servos",
        action="store_true",
        help="exit if any servo of the model does not answer at start-up",
    )
    args = p.parse_args(argv)
    if not (math.isfinite(args.rate) and 0 <= args.rate <= 1000):
        p.error(f"--rate: expected 0..1000 Hz, got {args.rate}")
    if args.baud <= 0 or args.imu_baud <= 0:
        p.error("--baud/--imu-baud: expected positive integers")
    if not (math.isfinite(args.bus_timeout) and 0 < args.bus_timeout <= 1):
        p.error(f"--bus-timeout: expected (0, 1] s, got {args.bus_timeout}")
    if not 0 <= args.bus_retries <= 10:
        p.error(f"--bus-retries: expected 0..10, got {args.bus_retries}")
    if not (math.isfinite(args.watchdog) and 0.05 <= args.watchdog <= 60):
        p.error(f"--watchdog: expected 0.05..60 s, got {args.watchdog}")
    return args


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    setup_logging(args.log_level, "driver")
    stop = stop_event()
    try:
        model = load_model(args.robot)
    except ModelError as exc:
        log.error("%s", exc)
        return 2
    keys = Keys(model.name)
    try:
        bus = DynamixelBus(args.servo_port, args.baud, args.bus_timeout, args.bus_retries)
    except BusError as exc:
        log.error("%s", exc)
        return 1
    with bus:
        bank = AX18Bank(bus, model)
        try:
            report = bank.start()
        except BusError as exc:
            log.error("servo start-up failed: %s", exc)
            return 1
        if not report.answering:
            log.error(
                "no AX-18A answers on %s at %d baud (%s)",
                args.servo_port,
                args.baud,
                report.describe(),
            )
            return 1
        if report.wrong_model or (report.silent and args.require_all_servos):
            log.error("servo bus does not match robot %s: %s", model.name, report.describe())
            return 1
        if report.silent:
            log.error("servo ids %s do not answer: they are reported invalid", report.silent)
        else:
            log.info("servo bus %s: %s", args.servo_port, report.describe())
        return _serve(args, model, keys, bank, stop)


def _serve(
    args: argparse.Namespace, model: RobotModel, keys: Keys, bank: AX18Bank, stop: threading.Event
) -> int:
    session = open_session(connect=args.connect, config_file=args.zenoh_config)
    driver: Driver | None = None
    threads: list[threading.Thread] = []
    failure: list[BaseException] = []
    try:
        driver = Driver(model, bank, keys, session, args.rate, args.watchdog)
        declared = [
            session.declare_subscriber(keys.servo_cmd, driver.on_command),
            session.liveliness().declare_subscriber(keys.alive_all, driver.on_alive, history=True),
            session.declare_queryable(keys.servo_torque, driver.on_torque),
        ]
        token = session.liveliness().declare_token(keys.alive("driver"))

        def bus_thread() -> None:
            try:
                driver.run()
            except BusError as exc:  # the port went away (cable, adapter, simulator)
                failure.append(exc)
                log.error("servo bus lost: %s", exc)
                stop.set()
            except BaseException as exc:  # noqa: BLE001 - reported and ends the service
                failure.append(exc)
                log.exception("servo bus loop failed")
                stop.set()

        threads.append(threading.Thread(target=bus_thread, name="servo-bus", daemon=True))
        if args.imu_port:
            threads.append(
                threading.Thread(
                    target=run_imu,
                    args=(driver, args.imu_port, args.imu_baud, stop),
                    name="imu",
                    daemon=True,
                )
            )
        else:
            log.warning("no --imu-port: not publishing %s", keys.imu)
        for t in threads:
            t.start()
        while not stop.is_set() and not driver.ready.is_set():
            driver.ready.wait(0.2)
        if driver.ready.is_set():
            print("driver ready", flush=True)
            log.info(
                "polling %d servos%s",
                len(model.servos.ids),
                f" at {args.rate:g} Hz" if args.rate else " as fast as the bus allows",
            )
        stop.wait()
        driver.stopping.set()
        driver.wake.set()
        for t in threads:
            t.join(timeout=5)
        token.undeclare()
        for d in declared:
            d.undeclare()
    finally:
        if driver is not None:
            driver.stopping.set()
            driver.wake.set()
        close_quietly(session)
    log.info("driver stopped")
    return 1 if failure else 0
