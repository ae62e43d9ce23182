"""``hexapod driver``: the board-side DynamixelDriver and IG500NDriver (thesis §3.3.4).

A thin shell over :mod:`services.driver.policy` (who owns the servos, which commands
are followed, when to hold; the ``servo/owner`` protocol is written down there) and
:mod:`common.envelope` (the safety envelope). One thread owns the servo bus::

    loop:  poll 18 servos (Torque Limit + state) → publish servo/state
           the policy's tick: a hold to carry out (watchdog, liveliness, sensing, stop)
           or the newest accepted servo/cmd (one SYNC_WRITE); torque requests;
           driver/status once a second
           wait (Event.wait) until the next poll if --rate is set

When the next poll is due at once (``--rate 0``, or a paced loop running late), a poll's
servo/state goes out while the next poll's first READ is on the wire: encoding it then
costs the bus nothing (its ``t`` and ``goal`` are still those of the poll it reports).

Zenoh callbacks never touch the bus: a command is decoded (common/wire.py) and decided
by the policy in the callback, under one lock, and only the newest accepted one is
kept for the bus thread; owner queries are answered there too (no I/O); a torque query
is queued and answered from the bus thread. The IMU has a thread of its own. Publishers
drop rather than block, so a slow subscriber cannot stall the bus.

Faults: a lost serial port (unplugged adapter, simulator gone) is re-opened with
back-off (``port_lost`` in driver/status; commands refused meanwhile, a hold once it is
back); SIGTERM / SIGINT hold, then exit; after a router restart the zenoh session
reconnects by itself, and the liveliness losses it brings hold and refuse until the
commanders are back.

Standard library + pyserial + zenoh + msgpack only (runs on the PandaBoard).
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import dataclasses
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from common import calibration, envelope
from common.keys import Keys, service_of_alive_key
from common.messages import (
    DRIVER_STATUS,
    IMU,
    SERVO_CMD,
    SERVO_OWNER_REPLY,
    SERVO_OWNER_REQUEST,
    SERVO_STATE,
    TORQUE_REPLY,
    TORQUE_REQUEST,
    MessageError,
)
from common.model import ModelError, RobotModel, load_model
from common.runtime import (
    RateLimitedLog,
    instance_name,
    model_arg,
    service_parser,
    setup_logging,
    stop_event,
)
from common.session import close_quietly, open_session
from common.wire import Rejections, answer, on_message, on_query
from services.driver.dynamixel_bus import (
    DEFAULT_BAUD,
    DEFAULT_RETRIES,
    DEFAULT_TIMEOUT,
    AX18Bank,
    BusError,
    DynamixelBus,
    JointReadings,
)
from services.driver.policy import WATCHDOG_S, Accepted, DriverPolicy, Refused

log = logging.getLogger("driver")

STATUS_PERIOD_S = 1.0
MIN_CYCLE_S = 0.001  # never spin: even "as fast as the bus allows" yields the CPU
TEMPERATURE_MAX = 150.0  # SERVO_STATE bound; a servo reporting more is broken anyway
REOPEN_FIRST_S = 0.05  # back-off of re-opening a lost port: doubling up to REOPEN_MAX_S
REOPEN_MAX_S = 0.5
IMU_STATS_EVERY = 25  # frames between snapshots of the IMU's counters in driver/status


def name_os_thread(name: str) -> None:
    """Give the calling thread its name in the OS too (``top -H``, /proc/…/task/*/comm):
    on the board, which of the driver's threads uses the CPU. Linux only; else nothing."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME, at most 15 bytes
    except (OSError, AttributeError):
        pass


class _StateOut:
    """One poll's servo/state, published once (now, or during the next poll's first READ)."""

    __slots__ = ("driver", "readings", "seq", "t", "goal_ticks", "done")

    def __init__(self, driver: Driver, readings: JointReadings, seq: int, t: float,
                 goal_ticks: list[int | None]) -> None:
        self.driver, self.readings, self.seq, self.t = driver, readings, seq, t
        self.goal_ticks = goal_ticks
        self.done = False

    def __call__(self) -> None:
        if not self.done:
            self.done = True
            self.driver._publish_state(self.readings, self.seq, self.t, self.goal_ticks)


class Driver:
    """State shared between the zenoh callbacks, the IMU thread and the bus thread."""

    def __init__(self, model: RobotModel, bank: AX18Bank, keys: Keys, session: zenoh.Session,
                 rate: float, reopen: Callable[[], DynamixelBus], *, has_imu: bool,
                 watchdog: float = WATCHDOG_S) -> None:
        self.model = model
        self.bank = bank
        self.keys = keys
        self.session = session
        self.rate = rate
        self.reopen = reopen
        self.wake = threading.Event()  # a command, a query, a hold request or stop
        self.stop_requested = threading.Event()
        self.ready = threading.Event()
        self.lock = threading.Lock()
        self.policy = DriverPolicy(envelope.of_model(model), model.servos.ids, bank.goal_data,
                                   has_imu=has_imu, is_service_name=self._is_service_name,
                                   watchdog=watchdog)
        self.rejections = Rejections(log)
        self.rlog = RateLimitedLog(log)
        self._torque_queries: queue.Queue[zenoh.Query] = queue.Queue(maxsize=16)
        self._unpublished: _StateOut | None = None  # the last poll's state, not yet out
        self.polls = 0
        self.poll_rate = 0.0
        self.imu_status: dict[str, Any] = {"enabled": False}
        self.calibration_hash = ""  # of the calibration in force ("" uncalibrated)
        self._state_pub = session.declare_publisher(
            keys.servo_state, congestion_control=zenoh.CongestionControl.DROP
        )
        self._status_pub = session.declare_publisher(
            keys.driver_status, congestion_control=zenoh.CongestionControl.DROP
        )

    def _is_service_name(self, name: str) -> bool:
        try:
            self.keys.alive(name)
        except ValueError:
            return False
        return True

    # --- zenoh callbacks (never touch the bus, never block) ----------------------------

    def declare(self) -> list[Any]:
        s = self.session
        return [
            s.declare_subscriber(self.keys.servo_cmd,
                                 on_message(SERVO_CMD, self.on_command, self.rejections)),
            s.liveliness().declare_subscriber(self.keys.alive_all, self.on_alive, history=True),
            s.declare_queryable(self.keys.servo_owner,
                                on_query(SERVO_OWNER_REQUEST, self.on_owner, SERVO_OWNER_REPLY,
                                         self.rejections)),
            s.declare_queryable(self.keys.servo_torque, self.on_torque),
        ]

    def on_command(self, m: dict[str, Any]) -> None:
        with self.lock:
            decision = self.policy.on_command(m, time.monotonic())
        if isinstance(decision, Refused):
            what = "rejected" if decision.rejected else "refused"
            self.rlog.warning(decision.reason, "servo command %s (%s): %s", what,
                              decision.reason, decision.text)
            return
        self.wake.set()

    def on_owner(self, req: dict[str, Any]) -> dict[str, Any]:
        with self.lock:
            before = self.policy.owner
            try:
                reply = self.policy.owner_request(req["op"], req.get("owner"), time.monotonic())
            except ValueError as exc:
                raise MessageError(str(exc)) from None
            hold = self.policy.hold_reason is not None
        if hold:
            self.wake.set()  # the bus thread carries the hold out at once
        if req["op"] == "hold":
            self.rlog.warning("hold", "servo owner: hold: %s", reply["reason"])
        elif reply["owner"] != before:
            log.info("servo owner: %r → %r (%s)", before, reply["owner"], reply["reason"])
        elif req["op"] == "acquire" and not reply["granted"]:
            self.rlog.warning("acquire", "servo owner: acquire by %r refused: %s",
                              req.get("owner"), reply["reason"])
        return reply

    def on_alive(self, sample: zenoh.Sample) -> None:
        service = service_of_alive_key(str(sample.key_expr))
        present = sample.kind != zenoh.SampleKind.DELETE
        with self.lock:
            note = self.policy.on_alive(service, present, time.monotonic())
            hold = self.policy.hold_reason is not None
        if note:
            (log.warning if not present else log.info)("%s", note)
        if hold:
            self.wake.set()

    def on_torque(self, query: zenoh.Query) -> None:
        try:
            self._torque_queries.put_nowait(query)
        except queue.Full:
            try:
                query.reply_err(b"driver busy: too many torque requests pending")
            except Exception as exc:  # noqa: BLE001 - the querier may have gone
                log.debug("torque reply failed: %s", exc)
            return
        self.wake.set()

    def on_imu_sample(self) -> None:
        with self.lock:
            self.policy.on_imu(time.monotonic())

    def request_stop(self) -> None:
        """SIGTERM / SIGINT: the bus thread holds, then ends."""
        with self.lock:
            self.policy.begin_stop()
        self.stop_requested.set()
        self.wake.set()

    # --- the bus thread ----------------------------------------------------------------

    def run(self) -> None:
        """The bus loop; returns after the stop hold (or when stopped with the port lost)."""
        try:
            self._loop()
        finally:
            self._flush_state()

    def _flush_state(self) -> None:
        """Publish the poll whose state is still held back (if it is)."""
        out, self._unpublished = self._unpublished, None
        if out is not None:
            out()

    def _loop(self) -> None:
        seq = 0
        next_status = time.monotonic()
        rate_window = (time.monotonic(), 0)
        period = 1.0 / self.rate if self.rate > 0 else 0.0
        next_poll = time.monotonic()
        while True:
            cycle_start = time.monotonic()
            try:
                readings = self.bank.poll(self._unpublished)
            except BusError as exc:
                self._flush_state()
                if not self._port_lost(exc):
                    return
                next_poll = time.monotonic()
                continue
            self._unpublished = None  # it went out during the poll
            self.polls += 1
            now = time.monotonic()
            with self.lock:
                self.policy.on_poll(readings.position, readings.valid, now)
            # stamped when its positions were read, not when the poll ended
            self._unpublished = _StateOut(self, readings, seq, readings.t,
                                          list(self.bank.goal_ticks))
            seq += 1
            try:
                if self._service_requests():
                    return
            except BusError as exc:
                self._flush_state()
                if not self._port_lost(exc):
                    return
                continue
            now = time.monotonic()
            if now >= next_status:
                t0, n0 = rate_window
                self.poll_rate = (self.polls - n0) / (now - t0) if now > t0 else 0.0
                rate_window = (now, self.polls)
                self._publish_status()
                next_status = now + STATUS_PERIOD_S
            next_poll = max(next_poll + period, cycle_start + MIN_CYCLE_S)
            if next_poll > time.monotonic():
                self._flush_state()  # time to spare: publish now
            # else the next poll starts at once and publishes it with its first READ
            self.ready.set()
            # Pace: wait for the next poll time, but serve commands and queries meanwhile.
            while (remaining := next_poll - time.monotonic()) > 0:
                if self.wake.wait(remaining):
                    self.wake.clear()
                    try:
                        if self._service_requests():
                            return
                    except BusError as exc:
                        if not self._port_lost(exc):
                            return
                        break

    def _service_requests(self) -> bool:
        """Torque queries, then a hold or the newest goal; True once the stop hold is done."""
        while True:
            try:
                query = self._torque_queries.get_nowait()
            except queue.Empty:
                break
            answer(query, TORQUE_REQUEST, self._torque, TORQUE_REPLY, self.rejections,
                   "servo/torque")
        now = time.monotonic()
        with self.lock:
            reason, note = self.policy.tick(now)
            stopping = self.policy.stopping
            hold = reason is not None and self.policy.should_hold()
            cmd: Accepted | None = None if reason is not None else self.policy.take_pending(now)
        if note:
            (log.info if note.startswith("sensing is") else log.warning)("%s", note)
        if reason is not None:
            held = self.bank.hold() if hold else []
            goals = self.bank.goal_positions()
            with self.lock:
                self.policy.held(bool(held), goals)
            if hold:
                log.warning("holding position (%s): %d servos set to their present position",
                            reason, len(held))
            return stopping
        if cmd is not None:
            self.bank.write_goal_data(cmd.data)
        return False

    def _torque(self, req: dict[str, Any]) -> dict[str, Any]:
        enable = req["enable"]
        try:
            result = self.bank.torque(enable)
        except BusError as exc:
            raise MessageError(f"servo/torque: {exc}") from None
        goals = self.bank.goal_positions()
        with self.lock:
            self.policy.held(False, goals)  # goals were rewritten: a new stream starts there
        state = "on" if enable else "off"
        if result.unconfirmed or result.alarmed:
            log.warning("torque %s: not confirmed by servo ids %s; still in alarm: %s", state,
                        result.unconfirmed, result.alarmed)
        else:
            log.info("torque %s", state)
        return {"enabled": enable, "unconfirmed_ids": result.unconfirmed,
                "alarmed_ids": result.alarmed}

    def _port_lost(self, exc: BusError) -> bool:
        """Re-open the lost port with back-off; False if a stop came first."""
        t_lost = time.monotonic()
        log.error("servo port lost: %s; re-opening it", exc)
        with self.lock:
            self.policy.on_port(True, t_lost)
        self.bank.bus.close()
        self.poll_rate = 0.0
        delay = REOPEN_FIRST_S
        next_status = t_lost
        while not self.stop_requested.is_set():
            self._refuse_torque_queries("servo/torque: the servo port is lost")
            if time.monotonic() >= next_status:
                self._publish_status()
                next_status = time.monotonic() + STATUS_PERIOD_S
            if self.stop_requested.wait(delay):
                break
            delay = min(2 * delay, REOPEN_MAX_S)
            try:
                bus = self.reopen()
            except BusError as err:
                self.rlog.warning("reopen", "servo port still lost: %s", err)
                continue
            self.bank.rebind(bus)
            try:
                report = self.bank.start()
            except BusError as err:
                bus.close()
                self.rlog.warning("reopen", "servo port re-opened but unusable: %s", err)
                continue
            if not report.answering:
                bus.close()
                self.rlog.warning("reopen", "servo port re-opened, no servo answers yet")
                continue
            with self.lock:
                self.policy.on_port(False, time.monotonic())
            log.warning("servo port back after %.2f s: %s", time.monotonic() - t_lost,
                        report.describe())
            return True
        return False

    def _refuse_torque_queries(self, text: str) -> None:
        while True:
            try:
                query = self._torque_queries.get_nowait()
            except queue.Empty:
                return
            try:
                query.reply_err(text.encode())
            except Exception as err:  # noqa: BLE001 - the querier may have gone
                log.debug("torque reply failed: %s", err)

    def _publish_state(self, r: JointReadings, seq: int, t: float,
                       goal_ticks: list[int | None]) -> None:
        f = r.as_message_fields()
        # A calibration offset can put a servo's joint angle beyond ±π, a broken sensor
        # report silly temperatures: clamp to the schema rather than lose the message.
        f["position"] = [max(-math.pi, min(math.pi, q)) for q in f["position"]]
        f["temperature"] = [min(TEMPERATURE_MAX, c) for c in f["temperature"]]
        goal = self.bank.goal_positions(goal_ticks)
        if goal is not None:
            f["goal"] = [max(-math.pi, min(math.pi, q)) for q in goal]
        try:
            payload = SERVO_STATE.encode(t=t, seq=seq, **f)
        except MessageError as exc:
            self.rlog.warning("state", "servo state not published: %s", exc)
            return
        self._state_pub.put(payload)

    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        with self.lock:
            fields = self.policy.status()
            sensing = self.policy.sensing or ""
        schema = self.rejections.counts.get(SERVO_CMD.name, 0)
        if schema:
            fields["rejected"] += schema
            fields["reasons"]["schema"] = schema
        bus = self.bank.bus.counters.as_dict()
        return {
            "t": now,
            "poll_rate": round(self.poll_rate, 2),
            "polls": self.polls,
            **fields,
            "timeouts": bus["timeouts"],
            "checksum_errors": bus["checksum_errors"],
            "retries": bus["retries"],
            "bus": bus,
            "silent_ids": self.bank.silent_ids,
            "alarms": list(self.bank.alarms),
            "imu": dict(self.imu_status),
            "sensing": sensing,  # why commands are refused for sensing ("" when live)
            "calibration_hash": self.calibration_hash,
        }

    def _publish_status(self) -> None:
        try:
            self._status_pub.put(DRIVER_STATUS.encode(**self.status()))
        except MessageError as exc:  # a bug here: say it, do not end the bus loop
            self.rlog.error("status", "driver status not published: %s", exc)


def run_imu(driver: Driver, port: str, baudrate: int, stop: threading.Event) -> None:
    """Read the IG-500N and publish its orientation at the IMU's rate (its own thread)."""
    from services.driver.ig500n import IG500N, IG500NError

    pub = driver.session.declare_publisher(
        driver.keys.imu, congestion_control=zenoh.CongestionControl.DROP
    )
    name_os_thread("imu")
    imu = IG500N(port, baudrate)
    seq = 0
    stats_due = 0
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
                    stop.wait(0.5)
                    continue
                status.update(running=True, error="")
            try:
                q = imu.read_quaternion(timeout=0.5)
            except (IG500NError, OSError, ValueError) as exc:
                status.update(running=False, error=str(exc))
                driver.rlog.warning("imu-read", "IMU read failed, restarting: %s", exc)
                imu.close()
                continue
            stats_due -= 1
            if stats_due <= 0 or q is None:  # a snapshot costs more than the frame itself
                status["stats"] = dataclasses.asdict(imu.stats)
                stats_due = IMU_STATS_EVERY
            if q is None:
                driver.rlog.warning("imu-timeout", "no IMU frame for 0.5 s on %s", port)
                continue
            try:
                pub.put(IMU.encode(t=time.monotonic(), seq=seq, quat=list(q)))
            except MessageError as exc:
                driver.rlog.warning("imu-msg", "IMU sample not published: %s", exc)
                continue
            driver.on_imu_sample()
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
        "--calibration",
        default=None,
        metavar="FILE|none",
        help="servo offsets (hexapod servo calibrate); default var/calibration/ROBOT.toml "
        "if it exists; 'none' for the model's offsets (the simulator)",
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
        model = load_model(model_arg(args))
    except ModelError as exc:
        log.error("%s", exc)
        return 2
    try:
        cal = calibration.resolve(args.calibration, instance_name(args, model.name), model)
    except calibration.CalibrationError as exc:
        log.error("%s", exc)
        return 2
    # The offsets go where the model's are applied (ax18a.joint_to_ticks / ticks_to_joint).
    model = calibration.apply(model, cal)
    if cal is not None:
        log.info("calibration %s (hash %s)", cal.source, cal.hash)
    keys = Keys(instance_name(args, model.name))

    def open_bus() -> DynamixelBus:
        return DynamixelBus(args.servo_port, args.baud, args.bus_timeout, args.bus_retries)

    try:
        bus = open_bus()
    except BusError as exc:
        log.error("%s", exc)
        return 1
    bank = AX18Bank(bus, model)
    try:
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
        return _serve(args, model, keys, bank, stop, open_bus,
                      cal.hash if cal is not None else "")
    finally:
        bank.bus.close()  # the port in use now (it may have been re-opened)


def _serve(args: argparse.Namespace, model: RobotModel, keys: Keys, bank: AX18Bank,
           stop: threading.Event, open_bus: Callable[[], DynamixelBus],
           calibration_hash: str = "") -> int:
    session = open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)
    driver: Driver | None = None
    threads: list[threading.Thread] = []
    failure: list[BaseException] = []
    imu_stop = threading.Event()
    try:
        driver = Driver(model, bank, keys, session, args.rate, open_bus,
                        has_imu=bool(args.imu_port), watchdog=args.watchdog)
        driver.calibration_hash = calibration_hash
        declared = driver.declare()
        token = session.liveliness().declare_token(keys.alive("driver"))

        def bus_thread() -> None:
            name_os_thread("servo-bus")
            try:
                driver.run()
            except BaseException as exc:  # noqa: BLE001 - reported and ends the service
                failure.append(exc)
                log.exception("servo bus loop failed")
            finally:
                stop.set()

        bus_worker = threading.Thread(target=bus_thread, name="servo-bus", daemon=True)
        threads.append(bus_worker)
        if args.imu_port:
            threads.append(
                threading.Thread(
                    target=run_imu,
                    args=(driver, args.imu_port, args.imu_baud, imu_stop),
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
        # Hold first (the bus thread does it and ends), then stop the rest.
        driver.request_stop()
        bus_worker.join(timeout=5)
        imu_stop.set()
        for t in threads:
            t.join(timeout=5)
        token.undeclare()
        for d in declared:
            d.undeclare()
    finally:
        if driver is not None:
            driver.request_stop()
        imu_stop.set()
        close_quietly(session)
    log.info("driver stopped")
    return 1 if failure else 0
