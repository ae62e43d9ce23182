"""The Dynamixel serial bus (owns the pyserial port) and the bank of 18 AX-18A servos.

Layers (STYLE.md): ``common.protocol.dynamixel`` frames bytes, ``common.protocol.ax18a``
knows registers and units, and this module owns the port: one transaction at a time
(half duplex: send an instruction, wait for the one status packet it causes), with a
per-transaction timeout and bounded retries. Waiting is a blocking ``select`` on the
port with the time left, never a busy loop (the PandaBoard has two slow cores).

The bus's own time is the budget: at 1 Mbps a READ of the poll block is ≈ 0.44 ms on the
wire and in the adapter, and every µs the host spends between a reply and the next
request comes on top of it. So on a posix port a transaction is four system calls on
the file descriptor pyserial opened (the input queue's size, write, select, read; no
pyserial wrappers, whose write also selects for writability after every write), a
reply that arrives whole is checked in place (the incremental parser takes everything
else), and :meth:`DynamixelBus.read_each` sends the next servo's READ as soon as a reply
is checked, so decoding a reply costs no bus time.

Only the thread that owns the bus may call it; nothing here is locked.
Standard library + pyserial only (runs on the PandaBoard).
"""

from __future__ import annotations

import fcntl
import logging
import math
import os
import select
import struct
import termios
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import serial

from common.model import RobotModel
from common.protocol import ax18a
from common.protocol import dynamixel as dxl
from common.protocol.dynamixel import BROADCAST_ID, PacketParser, StatusError, StatusPacket

log = logging.getLogger(__name__)

DEFAULT_BAUD = 1_000_000
DEFAULT_TIMEOUT = 0.010  # s per attempt; a healthy AX answers in well under 1 ms at 1 Mbps
DEFAULT_RETRIES = 1
READ_CHUNK = 4096  # bytes taken off the port per read (a status packet is at most 259)
# StatusError of every error byte a status packet can carry (bit 7 is never set): an
# IntFlag costs a few µs to make, one per transaction.
_STATUS_ERRORS = tuple(StatusError(code) for code in range(0x80))
_TIOCINQ_BUF = bytes(4)


class BusError(RuntimeError):
    """The bus could not complete a transaction."""


class NoReply(BusError):
    """A servo did not answer (with a valid status packet) within the retries."""

    def __init__(self, ident: int, what: str, attempts: int) -> None:
        super().__init__(f"servo id {ident}: no valid reply to {what} after {attempts} attempts")
        self.ident = ident


@dataclass
class BusCounters:
    transactions: int = 0  # instruction packets that expected a reply
    timeouts: int = 0  # attempts that ended without a valid reply
    checksum_errors: int = 0  # replies that arrived corrupted
    retries: int = 0  # attempts after the first
    failures: int = 0  # transactions that failed after every retry
    stale_bytes: int = 0  # bytes found waiting before a transaction (late replies, noise)
    servo_errors: int = 0  # status packets with any AX error bit set

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class DynamixelBus:
    """Protocol 1.0 transactions over one serial port."""

    def __init__(
        self,
        port: str,
        baudrate: int = DEFAULT_BAUD,
        timeout: float = DEFAULT_TIMEOUT,
        retries: int = DEFAULT_RETRIES,
    ) -> None:
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"bus timeout: expected a positive number of seconds, got {timeout}")
        if retries < 0:
            raise ValueError(f"bus retries: expected >= 0, got {retries}")
        self.timeout = timeout
        self.retries = retries
        self.counters = BusCounters()
        self._parser = PacketParser()
        self._read_packets: dict[tuple[int, int, int], bytes] = {}
        try:
            self._ser = serial.Serial(port, baudrate, timeout=timeout, write_timeout=1.0)
        except (serial.SerialException, ValueError) as exc:
            raise BusError(f"cannot open servo port {port} at {baudrate} baud: {exc}") from None
        self.port = port
        try:
            self._fd: int | None = self._ser.fileno()
        except (AttributeError, serial.SerialException):  # not a posix port: rely on read timeouts
            self._fd = None

    # --- plumbing ----------------------------------------------------------------------

    def close(self) -> None:
        try:
            self._ser.close()
        except (OSError, serial.SerialException) as exc:
            log.debug("closing %s: %s", self.port, exc)

    def __enter__(self) -> DynamixelBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _flush_input(self) -> None:
        """Drop whatever waits on the line: a late reply must not answer the next request."""
        try:
            if self._fd is not None:
                n = struct.unpack("I", fcntl.ioctl(self._fd, termios.TIOCINQ, _TIOCINQ_BUF))[0]
                if n:
                    self.counters.stale_bytes += len(os.read(self._fd, n))
            else:
                n = self._ser.in_waiting
                if n:
                    self.counters.stale_bytes += len(self._ser.read(n))
        except BlockingIOError:
            pass
        except (OSError, serial.SerialException) as exc:
            raise BusError(f"servo port {self.port}: {exc}") from None
        if self._parser.pending:
            self._parser.discard_partial()

    def _send(self, packet: bytes) -> None:
        try:
            if self._fd is not None:
                try:
                    n = os.write(self._fd, packet)
                except BlockingIOError:
                    n = 0
                if n == len(packet):
                    return
                packet = packet[n:]  # the output queue is full: pyserial waits with a timeout
            self._ser.write(packet)
        except (OSError, serial.SerialException) as exc:  # includes write timeouts
            raise BusError(f"servo port {self.port}: write failed: {exc}") from None

    def _read_available(self, wait: float) -> bytes:
        """Block up to ``wait`` s for bytes, then return what has arrived (b"" if none)."""
        try:
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], max(0.0, wait))
                if not ready:
                    return b""
                try:
                    data = os.read(self._fd, READ_CHUNK)
                except BlockingIOError:
                    return b""
                if not data:  # readable, yet nothing to read: the device is gone
                    raise BusError(f"servo port {self.port}: read failed: the device "
                                   "reports data but returns none (disconnected?)")
                return data
            return self._ser.read(self._ser.in_waiting or 1)
        except (OSError, serial.SerialException) as exc:
            raise BusError(f"servo port {self.port}: read failed: {exc}") from None

    def _await_status(self, ident: int, n_params: int | None) -> StatusPacket | None:
        """The status packet of ``ident`` for this attempt, or None (timeout / corrupted)."""
        deadline = time.monotonic() + self.timeout
        parser = self._parser
        checksum_errors = parser.checksum_errors
        while True:
            remaining = deadline - time.monotonic()
            # Past the deadline, what has arrived is still read (without waiting): a
            # driver the host descheduled mid-reply finds the rest of it buffered.
            expired = remaining <= 0
            data = self._read_available(max(remaining, 0.0))
            if expired and not data:
                self.counters.timeouts += 1
                return None
            if data and not parser.pending:
                status = _whole_status(data, ident, n_params)
                if status is not None:
                    parser.packets += 1
                    return status
            for packet in parser.feed(data):
                try:
                    status = dxl.decode_status(packet)
                except dxl.ProtocolError as exc:
                    log.debug("ignoring a packet on the bus: %s", exc)
                    continue
                if status.ident != ident:
                    # A late reply of an earlier request (or our own echo on a
                    # half-duplex adapter that does not suppress it): keep waiting.
                    continue
                if n_params is not None and len(status.params) != n_params:
                    log.debug(
                        "id %d: %d data bytes, expected %d", ident, len(status.params), n_params
                    )
                    continue
                return status
            if parser.checksum_errors != checksum_errors:
                # The reply came, corrupted: retry now rather than wait out the timeout.
                self.counters.checksum_errors += parser.checksum_errors - checksum_errors
                return None

    def _begin(self, packet: bytes) -> None:
        """Start a transaction: clear the line, send the instruction."""
        self.counters.transactions += 1
        self._flush_input()
        self._send(packet)

    def _complete(self, ident: int, packet: bytes, what: str,
                  n_params: int | None) -> StatusPacket | None:
        """The reply to ``packet`` (already sent once), re-sending it a bounded number of
        times; None when every attempt failed.

        A reply whose error byte says the servo saw a corrupted instruction (CHECKSUM) or
        did not understand it (INSTRUCTION) is retried too: the command was not executed.
        """
        for attempt in range(1 + self.retries):
            if attempt:
                self.counters.retries += 1
                self._flush_input()
                self._send(packet)
            status = self._await_status(ident, n_params)
            if status is None:
                continue
            if status.error:
                self.counters.servo_errors += 1
                if status.error & (StatusError.CHECKSUM | StatusError.INSTRUCTION):
                    log.debug("id %d reports %s for %s", ident, status.error_names, what)
                    continue
            return status
        self.counters.failures += 1
        return None

    def transact(
        self, ident: int, packet: bytes, what: str, n_params: int | None = 0
    ) -> StatusPacket:
        """Send ``packet`` and return ``ident``'s status reply, retrying a bounded number of times
        (:meth:`_complete`); NoReply when no attempt got one."""
        self._begin(packet)
        status = self._complete(ident, packet, what, n_params)
        if status is None:
            raise NoReply(ident, what, 1 + self.retries)
        return status

    def read_each(self, idents: Sequence[int], address: int, length: int,
                  after_first_request: Callable[[], None] | None = None,
                  ) -> Iterator[StatusPacket | None]:
        """READ ``length`` bytes at ``address`` from each id in turn: one status (None when
        the servo did not answer, as :meth:`read` would raise NoReply) per id, in order.

        The next READ goes out as soon as a reply has been checked, before it is handed
        over, so whatever the caller does with it overlaps the next transaction's wire
        time. ``after_first_request`` is called once, right after the first READ went
        out: work the host can do while the bus is busy anyway (a reply's timeout counts
        from when it is awaited, so that work never makes a servo look silent).
        """
        packets = [self._read_packet(ident, address, length) for ident in idents]
        what = f"READ {length} bytes at {address}"
        if packets:
            self._begin(packets[0])
        if after_first_request is not None:
            after_first_request()
        for k, ident in enumerate(idents):
            status = self._complete(ident, packets[k], what, length)
            if k + 1 < len(packets):
                self._begin(packets[k + 1])
            yield status

    def _read_packet(self, ident: int, address: int, length: int) -> bytes:
        key = (ident, address, length)
        packet = self._read_packets.get(key)
        if packet is None:
            packet = self._read_packets[key] = dxl.read(ident, address, length)
        return packet

    # --- instructions ------------------------------------------------------------------

    def ping(self, ident: int) -> StatusPacket:
        return self.transact(ident, dxl.ping(ident), "PING")

    def try_ping(self, ident: int) -> bool:
        try:
            self.ping(ident)
        except NoReply:
            return False
        return True

    def read(self, ident: int, address: int, length: int) -> StatusPacket:
        """READ ``length`` bytes from ``address``; the data is the reply's ``params``."""
        return self.transact(
            ident,
            self._read_packet(ident, address, length),
            f"READ {length} bytes at {address}",
            n_params=length,
        )

    def write(self, ident: int, address: int, data: bytes) -> StatusPacket | None:
        """WRITE; to the broadcast id nobody answers, so None is returned at once."""
        packet = dxl.write(ident, address, data)
        if ident == BROADCAST_ID:
            self._flush_input()
            self._send(packet)
            return None
        return self.transact(ident, packet, f"WRITE at {address}")

    def reg_write(self, ident: int, address: int, data: bytes) -> StatusPacket | None:
        packet = dxl.reg_write(ident, address, data)
        if ident == BROADCAST_ID:
            self._flush_input()
            self._send(packet)
            return None
        return self.transact(ident, packet, f"REG_WRITE at {address}")

    def action(self, ident: int = BROADCAST_ID) -> StatusPacket | None:
        packet = dxl.action(ident)
        if ident == BROADCAST_ID:
            self._flush_input()
            self._send(packet)
            return None
        return self.transact(ident, packet, "ACTION")

    def sync_write(self, address: int, data_length: int, data: dict[int, bytes]) -> None:
        """One SYNC_WRITE packet to every servo in ``data`` (no servo answers it)."""
        packet = dxl.sync_write(address, data_length, data)
        self._flush_input()
        self._send(packet)

    def read_register(self, ident: int, name: str) -> int:
        reg = ax18a.register(name)
        return ax18a.decode_value(reg, self.read(ident, reg.address, reg.size).params)

    def write_register(self, ident: int, name: str, value: int) -> StatusPacket | None:
        reg = ax18a.register(name)
        return self.write(ident, reg.address, ax18a.encode_value(reg, value))


def _whole_status(data: bytes, ident: int, n_params: int | None) -> StatusPacket | None:
    """``data`` as exactly one valid status packet of ``ident`` (with ``n_params`` data
    bytes), or None: then the incremental parser looks at it (garbage, a torn or
    corrupted frame, another id's late reply, several packets)."""
    n = len(data)
    if (n < dxl.OVERHEAD or data[0] != 0xFF or data[1] != 0xFF or data[2] != ident
            or data[3] != n - 4 or (n_params is not None and n != n_params + dxl.OVERHEAD)
            or data[4] & 0x80 or data[-1] != ~sum(data[2:-1]) & 0xFF):
        return None
    return StatusPacket(ident, _STATUS_ERRORS[data[4]], data[5:-1])


# --- the bank of 18 AX-18A --------------------------------------------------------------


class StartupError(BusError):
    """The servos on the bus are not the ones the robot model expects."""


@dataclass
class StartupReport:
    answering: list[int] = field(default_factory=list)  # ids
    silent: list[int] = field(default_factory=list)  # ids that did not answer PING
    wrong_model: dict[int, int] = field(default_factory=dict)  # id → model number read

    @property
    def ok(self) -> bool:
        return not self.silent and not self.wrong_model

    def describe(self) -> str:
        parts = []
        if self.silent:
            parts.append(f"servo ids {self.silent} do not answer")
        if self.wrong_model:
            wrong = ", ".join(f"id {i} is model {m}" for i, m in sorted(self.wrong_model.items()))
            parts.append(f"{wrong} (expected AX-18A, model {ax18a.MODEL_NUMBER})")
        return "; ".join(parts) if parts else f"all {len(self.answering)} servos answer"


@dataclass
class JointReadings:
    """One poll of every joint, SI units, index 3*leg + joint; last value where invalid."""

    position: list[float]  # rad, joint frame
    speed: list[float]  # rad/s
    load: list[float]  # −1..1 of max torque, joint frame
    voltage: list[float]  # V
    temperature: list[float]  # °C
    error: list[int]  # AX status error bits
    valid: list[bool]  # False where the servo did not answer this poll
    limp: list[bool]  # not holding: torque off, or Torque Limit 0 after an alarm shutdown
    # When the positions were read (monotonic s): the mean arrival of the replies. A host
    # that descheduled the driver mid-poll stamps the end of the poll late, and leg
    # odometry pairs the motion read across two polls with their stamps' difference.
    t: float = math.nan

    def as_message_fields(self) -> dict[str, Any]:
        return {
            "position": self.position,
            "speed": self.speed,
            "load": self.load,
            "voltage": self.voltage,
            "temperature": self.temperature,
            "error": self.error,
            "valid": self.valid,
            "limp": self.limp,
        }


@dataclass
class TorqueResult:
    unconfirmed: list[int]  # ids whose Torque Enable did not read back as requested
    alarmed: list[int]  # ids still in alarm (an alarm bit, or Torque Limit 0) afterwards


# A servo that keeps failing is asked only this often, so one dead servo does not slow
# the whole poll down by (retries + 1) timeouts every cycle.
# Short: until it answers again the driver counts its sensing as lost (and holds), and a
# loaded host can starve a live servo for a few polls.
SILENT_PROBE_INTERVAL = 0.05  # s
SILENT_AFTER_FAILURES = 3


class AX18Bank:
    """The 18 AX-18A servos of one robot, addressed by joint index through the model.

    Every goal goes out with a Moving Speed: the command's, or ``speed_limit`` (the
    model's joint speed limit) where it has none — never 0, the AX's "full speed".
    """

    def __init__(self, bus: DynamixelBus, model: RobotModel,
                 speed_limit: float | None = None) -> None:
        self.bus = bus
        self.model = model
        self.ids: tuple[int, ...] = model.servos.ids
        self.speed_limit = model.safety.joint_speed_max if speed_limit is None else speed_limit
        self._speed_units = ax18a.speed_to_moving_speed(self.speed_limit)
        n = len(self.ids)
        self._joint_of = {ident: i for i, ident in enumerate(self.ids)}
        self._failures = [0] * n
        self._next_probe = [0.0] * n
        self._ever_read = [False] * n
        self._last = JointReadings(
            position=[0.0] * n,
            speed=[0.0] * n,
            load=[0.0] * n,
            voltage=[0.0] * n,
            temperature=[0.0] * n,
            error=[0] * n,
            valid=[False] * n,
            limp=[True] * n,
        )
        self._torque_enabled = [False] * n  # as last written or read back
        self._torque_limit = [0] * n  # as last read
        self._max_torque = [ax18a.register("Max Torque").initial or 1023] * n
        self.alarms = [0] * n  # alarm bits latched since the last re-arm, per joint
        self.goal_ticks: list[int | None] = [None] * n  # the last goal written
        self.report = StartupReport()

    def rebind(self, bus: DynamixelBus) -> None:
        """Use a re-opened port (after the old one was lost)."""
        self.bus = bus

    # --- start-up ----------------------------------------------------------------------

    def start(self) -> StartupReport:
        """Ping every servo, check it is an AX-18A, set Return Delay Time 0.

        EEPROM is written only where it differs (a crash loop must not wear it out):
        Return Delay Time is read first. Max Torque (for re-arming after an alarm) and
        Torque Enable are read too. The model's compliance is written every time (RAM:
        reset at every power-up) so the servos behave as the model and the simulator
        assume. Returns what was found; the caller decides whether missing servos are
        fatal (:meth:`require_all`).
        """
        report = StartupReport()
        expected_model = self.model.servos.model_number
        for i, ident in enumerate(self.ids):
            try:
                self.bus.ping(ident)
                number = self.bus.read_register(ident, "Model Number")
                if number == expected_model:
                    # Default 250 (500 µs) more than halves the poll rate (DESIGN.md §5).
                    if self.bus.read_register(ident, "Return Delay Time") != 0:
                        self.bus.write_register(ident, "Return Delay Time", 0)
                    self._max_torque[i] = self.bus.read_register(ident, "Max Torque")
                    self._torque_enabled[i] = bool(
                        self.bus.read_register(ident, "Torque Enable"))
            except NoReply:
                report.silent.append(ident)
                self._failures[i] = SILENT_AFTER_FAILURES
                continue
            self._failures[i] = 0
            if number != expected_model:
                report.wrong_model[ident] = number
            else:
                report.answering.append(ident)
        if report.answering:
            s = self.model.servos
            compliance = bytes(
                (s.compliance_margin, s.compliance_margin, s.compliance_slope, s.compliance_slope)
            )
            margin = ax18a.register("CW Compliance Margin")
            self.bus.sync_write(margin.address, 4, {i: compliance for i in report.answering})
        self.report = report
        return report

    def require_all(self) -> None:
        if not self.report.ok:
            raise StartupError(self.report.describe())

    # --- state -------------------------------------------------------------------------

    def poll(self, after_first_request: Callable[[], None] | None = None) -> JointReadings:
        """Read Torque Limit and the state block (34..43) of every servo: 18 READs (AX has
        no SYNC_READ). A lost port raises BusError; a silent servo is marked invalid.

        ``after_first_request``: called once while the first READ is on the wire
        (:meth:`DynamixelBus.read_each`), e.g. to publish the previous poll."""
        now = time.monotonic()
        last = self._last
        valid = [False] * len(self.ids)
        error = list(last.error)
        model = self.model
        asked = [i for i in range(len(self.ids))
                 if self._failures[i] < SILENT_AFTER_FAILURES or now >= self._next_probe[i]]
        replies = self.bus.read_each([self.ids[i] for i in asked], ax18a.POLL_BLOCK_ADDRESS,
                                     ax18a.POLL_BLOCK_SIZE, after_first_request)
        arrivals: list[float] = []
        for i, status in zip(asked, replies, strict=True):
            if status is None:
                self._failures[i] += 1
                if self._failures[i] >= SILENT_AFTER_FAILURES:
                    self._next_probe[i] = now + SILENT_PROBE_INTERVAL
                continue
            arrivals.append(time.monotonic())
            self._failures[i] = 0
            self._ever_read[i] = True
            torque_limit, r = ax18a.decode_poll_block(status.params)
            self._torque_limit[i] = torque_limit
            last.position[i] = ax18a.ticks_to_joint(model, i, r.position)
            last.speed[i] = ax18a.present_speed_to_joint(model, i, r.speed)
            last.load[i] = ax18a.present_load_to_joint(model, i, r.load)
            last.voltage[i] = ax18a.voltage_to_volts(r.voltage)
            last.temperature[i] = ax18a.temperature_to_celsius(r.temperature)
            error[i] = int(status.error)
            self.alarms[i] |= error[i] & ax18a.ALARM_BITS
            valid[i] = True
        last.error = error
        last.valid = valid
        last.limp = self.limp()
        return JointReadings(
            position=list(last.position),
            speed=list(last.speed),
            load=list(last.load),
            voltage=list(last.voltage),
            temperature=list(last.temperature),
            error=list(error),
            valid=valid,
            limp=list(last.limp),
            t=sum(arrivals) / len(arrivals) if arrivals else time.monotonic(),
        )

    def limp(self) -> list[bool]:
        """Per joint: not holding (torque off, or Torque Limit 0 after an alarm shutdown)."""
        return [not on or limit == 0
                for on, limit in zip(self._torque_enabled, self._torque_limit, strict=True)]

    @property
    def silent_ids(self) -> list[int]:
        """Ids that failed their last poll (or never answered)."""
        return [ident for ident, f in zip(self.ids, self._failures, strict=True) if f > 0]

    def goal_positions(self, ticks: Sequence[int | None] | None = None) -> list[float] | None:
        """The goal last written to every servo (rad), or None while one is unknown;
        ``ticks``: a copy of :attr:`goal_ticks` taken earlier, to convert instead."""
        ticks = self.goal_ticks if ticks is None else ticks
        if any(t is None for t in ticks):
            return None
        return [ax18a.ticks_to_joint(self.model, i, t)  # type: ignore[arg-type]
                for i, t in enumerate(ticks)]

    # --- commands ----------------------------------------------------------------------

    def goal_data(
        self, positions: Sequence[float], speeds: Sequence[float] | None = None
    ) -> dict[int, bytes]:
        """Goal Position + Moving Speed bytes per id; ValueError if a goal leaves the servo.

        Without speeds every servo gets the speed limit, so an earlier command's slow
        speed does not linger and no goal is ever followed at the motor's full speed.
        """
        n = len(self.ids)
        if len(positions) != n or (speeds is not None and len(speeds) != n):
            raise ValueError(f"expected {n} positions (and speeds)")
        data: dict[int, bytes] = {}
        for i, ident in enumerate(self.ids):
            ticks = ax18a.joint_to_ticks(self.model, i, positions[i])
            units = (self._speed_units if speeds is None
                     else ax18a.speed_to_moving_speed(speeds[i]))
            data[ident] = ticks.to_bytes(2, "little") + units.to_bytes(2, "little")
        return data

    def write_goals(
        self, positions: Sequence[float], speeds: Sequence[float] | None = None
    ) -> None:
        """ONE SYNC_WRITE of Goal Position and Moving Speed (addresses 30..33) to all 18."""
        self.write_goal_data(self.goal_data(positions, speeds))

    def write_goal_data(self, data: dict[int, bytes]) -> None:
        self.bus.sync_write(ax18a.register("Goal Position").address, 4, data)
        for ident, chunk in data.items():
            i = self._joint_of.get(ident)
            if i is not None:
                self.goal_ticks[i] = int.from_bytes(chunk[0:2], "little")
                self._torque_enabled[i] = True  # the AX turns torque on with a goal

    def hold(self) -> list[int]:
        """Goal = last present position for every servo whose position is known.

        Returns the ids held. Torque stays as it is. A servo that never answered is left
        alone: there is no position to hold it at.
        """
        last = self._last
        data: dict[int, bytes] = {}
        speed = self._speed_units.to_bytes(2, "little")
        for i, ident in enumerate(self.ids):
            if not self._ever_read[i]:
                continue
            try:
                ticks = ax18a.joint_to_ticks(self.model, i, last.position[i])
            except ValueError:
                continue
            data[ident] = ticks.to_bytes(2, "little") + speed
        if data:
            self.write_goal_data(data)
        return sorted(data)

    def torque(self, enable: bool) -> TorqueResult:
        """Torque on (re-arming servos after an alarm) or off, then read back.

        On: goals are set to the present positions first (no servo jumps to a stale
        goal), then Torque Limit back to each servo's Max Torque in one SYNC_WRITE (after
        an overload or overheating shutdown the AX leaves it at 0, and Torque Enable 1
        alone does not revive it), then Torque Enable in one broadcast WRITE. Off: Torque
        Enable 0. Then every servo is read back (Torque Enable .. Torque Limit, one READ):
        ``unconfirmed`` are the ids not in the requested state (no answer, or a different
        value: a broadcast is never acknowledged), ``alarmed`` those still in alarm (an
        alarm bit in their status, or Torque Limit still 0 with torque on).
        """
        if enable:
            self.hold()
            limits = {ident: self._max_torque[i].to_bytes(2, "little")
                      for i, ident in enumerate(self.ids)}
            self.bus.sync_write(ax18a.POLL_BLOCK_ADDRESS, 2, limits)
        want = 1 if enable else 0
        self.bus.write_register(BROADCAST_ID, "Torque Enable", want)
        unconfirmed, alarmed = [], []
        for i, ident in enumerate(self.ids):
            try:
                status = self.bus.read(ident, ax18a.TORQUE_BLOCK_ADDRESS, ax18a.TORQUE_BLOCK_SIZE)
            except NoReply:
                unconfirmed.append(ident)
                if self.alarms[i]:
                    alarmed.append(ident)
                continue
            block = status.params
            enabled = block[0]
            limit = int.from_bytes(block[-2:], "little")
            self._torque_enabled[i] = bool(enabled)
            self._torque_limit[i] = limit
            if enabled != want:
                unconfirmed.append(ident)
            bits = int(status.error) & ax18a.ALARM_BITS
            if bits or (enable and limit == 0):
                self.alarms[i] |= bits
                alarmed.append(ident)
            elif enable:
                self.alarms[i] = 0  # re-armed: nothing latched any more
        self._last.limp = self.limp()
        return TorqueResult(unconfirmed, alarmed)
