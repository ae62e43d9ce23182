"""Eighteen emulated AX-18A servos on one Dynamixel Protocol 1.0 bus, served on a pty.

The driver (or any client: the ROBOTIS SDK, a pyserial script) opens the pty's
symlink as it would open ``/dev/ttyUSB0`` and cannot tell the difference: every
servo has the full AX-18A control table (``common.protocol.ax18a.CONTROL_TABLE``),
answers PING, READ, WRITE, REG_WRITE/ACTION, RESET and SYNC_WRITE with status packets
framed by ``common.protocol.dynamixel`` (one dialect for both sides), and honours
Status Return Level, Return Delay Time, Lock, the angle limits and the alarm
shutdown of the real servo.

What the physics needs of the control table reaches it: Goal Position, Moving Speed,
Torque Enable and — for a backend that models the AX's servo law
(:class:`ServoLawBackend`, services/sim/physics.py SimRobot) — Torque Limit, the
Compliance Margins and Slopes, Punch and the Shutdown register's overload bit. An
overload the physics reports is latched here as the AX does: with Shutdown's overload bit
set, Torque Limit becomes 0 (the servo goes limp) until a non-zero Torque Limit is
written, which re-arms it.

The physics stays behind :class:`ServoBackend` (joint index ``3*leg + joint``, joint
radians); servo ids and ticks exist only here, mapped through ``model.servos`` and the
model calibration of ``ax18a.joint_to_ticks`` / ``ticks_to_joint``.

Bus timing. A pty delivers bytes at once, so the wire is modelled here: after an
instruction packet has arrived completely the status packet is written only after ::

    instruction bytes × 10 / baud  the instruction on the wire (8N1: 10 bits a byte)
  + ADAPTER_TURNAROUND             the USB-serial adapter: USB transfers both ways and
                                   the half-duplex direction switch, ≈ 0.2 ms
  + 2 µs × Return Delay Time       the servo's own delay before it answers
  + status bytes × 10 / baud       the status packet on the wire

The 0.2 ms is what makes the model meet the reference bus limits of DESIGN.md §5:
the driver's poll, 18 READs of the 8-byte state block at 36..43 (8 + 14 bytes, 220 µs
on the wire at 1 Mbps), is limited to 1 / (18 × 420 µs) ≈ 132 Hz with Return Delay 0
and 1 / (18 × 920 µs) ≈ 60 Hz with the factory Return Delay 250 (reference ≈ 130 and
≈ 58 Hz); the client's own per-packet overhead takes it the rest of the way
(``benchmarks/bench_bus.py`` measures it). The emulator sleeps until the modelled
time, less the pty's own hops (measured at start) and aiming early by the measured
lateness of ``time.sleep``; it never spins. Packets that get no answer still occupy
the bus for their wire time.
"""

from __future__ import annotations

import logging
import math
import os
import random
import statistics
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

from common.model import RobotModel
from common.protocol import ax18a
from common.protocol.dynamixel import (
    BROADCAST_ID,
    HEADER,
    MAX_ID,
    OVERHEAD,
    Instruction,
    Packet,
    PacketParser,
    ProtocolError,
    StatusError,
    decode_sync_write_params,
    encode_status,
)
from services.sim.pty_link import PtyLink

log = logging.getLogger(__name__)

ADAPTER_TURNAROUND_S = 0.2e-3  # USB-serial adapter, per request/answer (see module doc)
# The two pty hops (client write → this thread awake, our write → client awake) cost
# ≈ 50–70 µs each here (the kernel hands pty data over through a worker thread); on
# real hardware that time is part of the adapter's turnaround, so the status is written
# that much before the modelled time. Measured on the pty at start(), within bounds.
PTY_HOPS_DEFAULT_S = 100e-6
PTY_HOPS_MAX_S = 150e-6
BITS_PER_BYTE = 10  # 8N1
READ_TIMEOUT_S = 0.02  # the serving thread wakes at least this often (alarm checks)
QUIET_DISCARD_S = 0.05  # a torn packet is dropped after the line has been quiet this long
THERMAL_UPDATE_S = 0.5
WRITE_LOG_LEN = 20_000
WRITE_LOG_DROP_MARKS = 1_000_000  # distinct times of dropped entries remembered (for `lost`)

# Environment of the emulated servos.
SUPPLY_VOLTS = 12.0
AMBIENT_C = 30.0
# Steady-state winding temperature rise at the full stall load, and the thermal time
# constant: a servo held near stall for minutes reaches the 75 °C limit, as a real AX does.
TEMP_RISE_AT_STALL_C = 50.0
THERMAL_TAU_S = 120.0

TABLE_SIZE = ax18a.TABLE_SIZE
_REG = ax18a.BY_NAME
A_MODEL = _REG["Model Number"].address
A_FIRMWARE = _REG["Firmware Version"].address
A_ID = _REG["ID"].address
A_BAUD = _REG["Baud Rate"].address
A_RETURN_DELAY = _REG["Return Delay Time"].address
A_CW_LIMIT = _REG["CW Angle Limit"].address
A_CCW_LIMIT = _REG["CCW Angle Limit"].address
A_TEMP_LIMIT = _REG["Temperature Limit"].address
A_MIN_VOLT = _REG["Min Voltage Limit"].address
A_MAX_VOLT = _REG["Max Voltage Limit"].address
A_MAX_TORQUE = _REG["Max Torque"].address
A_STATUS_RETURN = _REG["Status Return Level"].address
A_SHUTDOWN = _REG["Shutdown"].address
A_TORQUE_ENABLE = _REG["Torque Enable"].address
A_CW_MARGIN = _REG["CW Compliance Margin"].address
A_CCW_MARGIN = _REG["CCW Compliance Margin"].address
A_CW_SLOPE = _REG["CW Compliance Slope"].address
A_CCW_SLOPE = _REG["CCW Compliance Slope"].address
A_GOAL = _REG["Goal Position"].address
A_SPEED = _REG["Moving Speed"].address
A_TORQUE_LIMIT = _REG["Torque Limit"].address
A_PUNCH = _REG["Punch"].address
A_PRESENT_POS = _REG["Present Position"].address
A_PRESENT_SPEED = _REG["Present Speed"].address
A_PRESENT_LOAD = _REG["Present Load"].address
A_PRESENT_VOLT = _REG["Present Voltage"].address
A_PRESENT_TEMP = _REG["Present Temperature"].address
A_REGISTERED = _REG["Registered"].address
A_MOVING = _REG["Moving"].address
A_LOCK = _REG["Lock"].address

FIRMWARE_VERSION = 0x29  # what AX-18A units of the PhantomX era report
# The writes tests and experiments want to see on the bus.
LOGGED_ADDRESSES = frozenset({A_GOAL, A_SPEED, A_TORQUE_ENABLE, A_TORQUE_LIMIT})
# Registers of the servo law (compliance, punch) a ServoLawBackend is told about.
_LAW_ADDRESSES = frozenset(range(A_CW_MARGIN, A_CCW_SLOPE + 1)) | {A_PUNCH}
# Present values come from the physics; refreshed when a READ touches them.
_PRESENT_SPAN = range(A_PRESENT_POS, A_MOVING + 1)
# With Lock = 1 the AX accepts writes only to addresses 24..35 until power-off.
_UNLOCKED_SPAN = range(A_TORQUE_ENABLE, A_PRESENT_POS)

_REGISTER_AT: dict[int, ax18a.Register] = {}
for _r in ax18a.CONTROL_TABLE:
    for _a in range(_r.address, _r.address + _r.size):
        _REGISTER_AT[_a] = _r


@runtime_checkable
class ServoBackend(Protocol):
    """What the emulated servos need from the physics (services/sim/physics.py SimRobot)."""

    def servo_read(self, joint: int) -> tuple[float, float, float]:
        """(joint angle rad, joint speed rad/s, load −1..1 fraction of stall torque)."""
        ...

    def servo_set_goal(self, joint: int, angle: float) -> None:
        """Joint-space goal in radians."""
        ...

    def servo_set_speed(self, joint: int, speed: float) -> None:
        """Speed limit in rad/s; 0.0 = the motor's maximum (AX semantics)."""
        ...

    def servo_set_torque(self, joint: int, enabled: bool) -> None: ...

    def servo_overloaded(self, joint: int) -> bool:
        """The physics holds this joint at its torque limit."""
        ...


@runtime_checkable
class ServoLawBackend(ServoBackend, Protocol):
    """A backend that models the AX's servo law: the control table's Torque Limit,
    compliance, punch and alarm shutdown reach it (SimRobot does; simple fakes need not)."""

    def servo_set_torque_limit(self, joint: int, fraction: float) -> None:
        """Torque Limit / 1023; non-zero after zero re-arms."""
        ...

    def servo_set_compliance(self, joint: int, cw_margin: int, ccw_margin: int,
                             cw_slope: int, ccw_slope: int, punch: int) -> None: ...

    def servo_set_alarm_shutdown(self, joint: int, overload: bool) -> None: ...


@dataclass(frozen=True)
class FaultConfig:
    """Faults injected on the bus, drawn from the bus's seeded random generator.

    ``corrupt_byte_fraction``: each byte of a status packet is flipped (one random bit)
    with this probability. ``drop_reply_fraction``: a whole status packet is lost with
    this probability (the servo executed the instruction; its answer never arrived).
    ``silent_ids``: servos that are absent from the bus (unplugged): they neither act
    on nor answer anything, as a dead servo on a daisy chain.
    """

    corrupt_byte_fraction: float = 0.0
    drop_reply_fraction: float = 0.0
    silent_ids: frozenset[int] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        for name in ("corrupt_byte_fraction", "drop_reply_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}: expected a fraction 0..1, got {v!r}")
        ids = frozenset(self.silent_ids)
        if any(isinstance(i, bool) or not isinstance(i, int) or not 0 <= i <= MAX_ID for i in ids):
            raise ValueError(f"silent_ids: expected servo ids 0..{MAX_ID}, got {sorted(ids)!r}")
        object.__setattr__(self, "silent_ids", ids)


@dataclass
class BusStats:
    """Counters of the serving thread (plain ints: read them from any thread)."""

    bytes_in: int = 0
    packets: int = 0  # well-formed instruction packets
    checksum_errors: int = 0
    discarded_bytes: int = 0  # garbage and torn packets the parser skipped
    replies: int = 0  # status packets written
    broadcasts: int = 0
    unanswered: int = 0  # packets to ids nobody has (or silent servos)
    instruction_errors: int = 0
    range_errors: int = 0
    angle_limit_errors: int = 0
    collisions: int = 0  # two servos answered the same id
    replies_dropped: int = 0  # fault injection
    bytes_corrupted: int = 0  # fault injection
    silent_ignored: int = 0  # fault injection: packets a silent servo ignored
    overload_shutdowns: int = 0
    overheat_shutdowns: int = 0
    pty_overruns: int = 0  # bytes the pty could not take (client not reading)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


def wire_time(n_bytes: int, baudrate: int) -> float:
    return n_bytes * BITS_PER_BYTE / baudrate


def transaction_time(
    instruction_bytes: int, status_bytes: int, return_delay: int, baudrate: int
) -> float:
    """Modelled time from the host's write of an instruction to its receipt of the status."""
    return (
        ADAPTER_TURNAROUND_S
        + wire_time(instruction_bytes + status_bytes, baudrate)
        + return_delay * ax18a.RETURN_DELAY_US_PER_UNIT * 1e-6
    )


def modelled_poll_rate(
    n_servos: int = 18, return_delay: int = 0, baudrate: int = 1_000_000
) -> float:
    """Upper bound of the driver's poll (one READ of the state block per servo), in Hz."""
    per = transaction_time(OVERHEAD + 2, OVERHEAD + ax18a.STATE_BLOCK_SIZE, return_delay, baudrate)
    return 1.0 / (n_servos * per)


def ax_baud(register_value: int) -> float:
    """Baud Rate register → bits/s (e-manual: 2 000 000 / (value + 1))."""
    return 2_000_000.0 / (register_value + 1)


# --- one servo -------------------------------------------------------------------------


class EmulatedServo:
    """One AX-18A: its control table and the firmware's handling of instructions.

    ``joint`` is the physical joint it drives (fixed: a servo keeps its place on the
    robot when its ID is rewritten). Bus-level matters (timing, faults, broadcast
    replies) belong to :class:`EmulatedServoBus`.
    """

    def __init__(self, bus: EmulatedServoBus, joint: int, ident: int, rng: random.Random) -> None:
        self.bus = bus
        self.joint = joint
        self.table = bytearray(TABLE_SIZE)
        self.registered: tuple[int, bytes] | None = None  # REG_WRITE awaiting ACTION
        self.locked = False
        self.overload_latched = False
        self.overheat_latched = False
        self.overloaded_now = False
        self.temperature = AMBIENT_C + rng.uniform(-1.0, 1.0)
        self._last_load = 0.0
        self._last_thermal = time.monotonic()
        self.factory_reset(ident)

    # -- table access --

    def get(self, reg: ax18a.Register) -> int:
        return int.from_bytes(self.table[reg.address : reg.address + reg.size], "little")

    def _get(self, address: int) -> int:
        return self.get(_REGISTER_AT[address])

    def _put(self, address: int, value: int) -> None:
        reg = _REGISTER_AT[address]
        self.table[reg.address : reg.address + reg.size] = value.to_bytes(reg.size, "little")

    @property
    def ident(self) -> int:
        return self.table[A_ID]

    @property
    def status_return_level(self) -> int:
        return self.table[A_STATUS_RETURN]

    @property
    def return_delay(self) -> int:
        return self.table[A_RETURN_DELAY]

    @property
    def torque_on(self) -> bool:
        """Torque is produced only with Torque Enable set and a non-zero Torque Limit."""
        return bool(self.table[A_TORQUE_ENABLE]) and self._get(A_TORQUE_LIMIT) > 0

    @property
    def wheel_mode(self) -> bool:
        return self._get(A_CW_LIMIT) == 0 and self._get(A_CCW_LIMIT) == 0

    def deaf(self) -> bool:
        """A servo whose Baud Rate differs from the host's (by > 3 %) cannot read the bus."""
        return abs(ax_baud(self.table[A_BAUD]) - self.bus.baudrate) > 0.03 * self.bus.baudrate

    def factory_reset(self, ident: int) -> None:
        """Factory defaults (the RESET instruction; power-on with ``ident``)."""
        self.table[:] = bytes(TABLE_SIZE)
        for reg in ax18a.CONTROL_TABLE:
            if reg.initial is not None:
                self._put(reg.address, reg.initial)
        self._put(A_ID, ident)
        self.table[A_FIRMWARE] = FIRMWARE_VERSION
        self._put(A_TORQUE_LIMIT, self._get(A_MAX_TORQUE))  # power-on: Max Torque
        model = self.bus.model.servos
        slope = max(0, min(254, model.compliance_slope))
        margin = max(0, min(255, model.compliance_margin))
        self.table[A_CW_SLOPE] = self.table[A_CCW_SLOPE] = slope
        self.table[A_CW_MARGIN] = self.table[A_CCW_MARGIN] = margin
        self.registered = None
        self.locked = False
        self.overload_latched = self.overheat_latched = False
        angle, _, _ = self._backend_read()
        # Power-on: no torque, no speed limit, goal = where the horn is.
        self._put(A_GOAL, self._joint_to_ticks(angle))
        self._put(A_SPEED, 0)
        self.refresh_present(angle_speed_load=(angle, 0.0, 0.0))
        self._apply_torque()
        self._apply_law()
        self.bus.backend.servo_set_speed(self.joint, 0.0)

    # -- unit conversions through the model calibration --

    def _joint_to_ticks(self, angle: float) -> int:
        if not math.isfinite(angle):
            return self._get(A_PRESENT_POS)
        try:
            return ax18a.joint_to_ticks(self.bus.model, self.joint, angle)
        except ValueError:
            # Beyond the pot's 300°: the servo reads the end of its range.
            servo_angle = self.bus.model.servos.direction[self.joint] * (
                angle - self.bus.model.servos.offset[self.joint]
            )
            return ax18a.TICKS_MAX if servo_angle > 0 else 0

    def _signed_units(self, joint_value: float, per_unit: float) -> int:
        """Joint-space signed value → AX sign-magnitude (bit 10 set = CW, negative)."""
        if not math.isfinite(joint_value):
            return 0
        servo_value = self.bus.model.servos.direction[self.joint] * joint_value
        magnitude = min(0x3FF, round(abs(servo_value) / per_unit))
        return magnitude | ax18a.DIRECTION_BIT if servo_value < 0 and magnitude else magnitude

    # -- physics --

    def _backend_read(self) -> tuple[float, float, float]:
        angle, speed, load = self.bus.backend.servo_read(self.joint)
        return float(angle), float(speed), float(load)

    def refresh_present(self, angle_speed_load: tuple[float, float, float] | None = None) -> None:
        """Present Position/Speed/Load/Voltage/Temperature and Moving from the physics."""
        angle, speed, load = angle_speed_load or self._backend_read()
        pos = self._joint_to_ticks(angle)
        self._put(A_PRESENT_POS, pos)
        self._put(A_PRESENT_SPEED, self._signed_units(speed, ax18a.RAD_S_PER_SPEED_UNIT))
        self._put(A_PRESENT_LOAD, self._signed_units(load, 1.0 / 1023.0))
        self._last_load = abs(load) if math.isfinite(load) else 0.0
        self.update_thermal(time.monotonic())
        self.table[A_PRESENT_VOLT] = round(SUPPLY_VOLTS / ax18a.VOLT_PER_UNIT)
        self.table[A_PRESENT_TEMP] = max(0, min(255, round(self.temperature)))
        # Moving: the goal is still being approached (within the compliance margin it
        # is reached); without torque, whether the horn is being turned.
        margin = max(self.table[A_CW_MARGIN], self.table[A_CCW_MARGIN])
        if self.torque_on:
            moving = abs(self._get(A_GOAL) - pos) > margin + 1
        else:
            moving = self._get(A_PRESENT_SPEED) & 0x3FF > 1
        self.table[A_MOVING] = int(moving)

    def update_thermal(self, now: float) -> None:
        """First-order winding temperature: rises towards ambient + k·|load| (τ = 120 s)."""
        dt = max(0.0, now - self._last_thermal)
        self._last_thermal = now
        target = AMBIENT_C + TEMP_RISE_AT_STALL_C * min(1.0, self._last_load)
        self.temperature += (target - self.temperature) * (1.0 - math.exp(-dt / THERMAL_TAU_S))

    def _apply_torque(self) -> None:
        """Torque Enable and Torque Limit to the physics (a law backend has both; a plain
        one only on/off: enabled with a non-zero limit)."""
        backend = self.bus.backend
        if self.bus.law:
            backend.servo_set_torque(self.joint, bool(self.table[A_TORQUE_ENABLE]))
            backend.servo_set_torque_limit(  # type: ignore[attr-defined]
                self.joint, self._get(A_TORQUE_LIMIT) / 1023.0)
        else:
            backend.servo_set_torque(self.joint, self.torque_on)

    def _apply_law(self) -> None:
        """Compliance, punch and the Shutdown register's overload bit to the physics."""
        if not self.bus.law:
            return
        t = self.table
        backend = self.bus.backend
        backend.servo_set_compliance(  # type: ignore[attr-defined]
            self.joint, t[A_CW_MARGIN], t[A_CCW_MARGIN], t[A_CW_SLOPE], t[A_CCW_SLOPE],
            self._get(A_PUNCH))
        backend.servo_set_alarm_shutdown(  # type: ignore[attr-defined]
            self.joint, bool(t[A_SHUTDOWN] & StatusError.OVERLOAD))

    def check_alarms(self, now: float) -> None:
        """Overload / overheat from the physics; the Shutdown register turns torque off.

        The AX shuts down by writing 0 to Torque Limit; writing a non-zero Torque Limit
        re-arms it (the usual way to revive an AX after an overload).
        """
        if self.torque_on:
            self.overloaded_now = bool(self.bus.backend.servo_overloaded(self.joint))
        else:
            self.overloaded_now = False
        shutdown = self.table[A_SHUTDOWN]
        if self.overloaded_now and shutdown & StatusError.OVERLOAD and not self.overload_latched:
            self.overload_latched = True
            self.bus.stats.overload_shutdowns += 1
            log.warning("servo %d (joint %d): overload, torque off", self.ident, self.joint)
            self._put(A_TORQUE_LIMIT, 0)
            self._apply_torque()
        hot = self.temperature > self.table[A_TEMP_LIMIT]
        if hot and shutdown & StatusError.OVERHEATING and not self.overheat_latched:
            self.overheat_latched = True
            self.bus.stats.overheat_shutdowns += 1
            log.warning("servo %d (joint %d): overheating, torque off", self.ident, self.joint)
            self._put(A_TORQUE_LIMIT, 0)
            self._apply_torque()

    def alarm_bits(self) -> int:
        bits = 0
        volts = SUPPLY_VOLTS / ax18a.VOLT_PER_UNIT
        if not self.table[A_MIN_VOLT] <= volts <= self.table[A_MAX_VOLT]:
            bits |= StatusError.INPUT_VOLTAGE
        if self.temperature > self.table[A_TEMP_LIMIT] or self.overheat_latched:
            bits |= StatusError.OVERHEATING
        if self.overloaded_now or self.overload_latched:
            bits |= StatusError.OVERLOAD
        return bits

    # -- instructions --

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        if length < 1 or address + length > TABLE_SIZE:
            return StatusError.RANGE, b""
        if any(a in _PRESENT_SPAN for a in range(address, address + length)):
            self.refresh_present()
        return 0, bytes(self.table[address : address + length])

    def check_write(self, address: int, data: bytes) -> int:
        """Error bits a WRITE of ``data`` at ``address`` would raise (0: acceptable)."""
        end = address + len(data)
        if not data or end > TABLE_SIZE:
            return StatusError.RANGE
        staged = bytearray(self.table)
        staged[address:end] = data
        for a in range(address, end):
            reg = _REGISTER_AT.get(a)
            # Reserved bytes and read-only registers cannot be written: range error.
            if reg is None or reg.access != "RW":
                return StatusError.RANGE
            if self.locked and a not in _UNLOCKED_SPAN:
                return StatusError.RANGE
        for reg in _touched(address, end):
            value = int.from_bytes(staged[reg.address : reg.address + reg.size], "little")
            hi = reg.hi
            if reg.address == A_SPEED and self._wheel_mode_of(staged):
                hi = 2047  # wheel mode: bit 10 is the direction
            if not reg.lo <= value <= hi:
                return StatusError.RANGE
        return 0

    @staticmethod
    def _wheel_mode_of(table: bytearray) -> bool:
        return table[A_CW_LIMIT : A_CCW_LIMIT + 2] == bytes(4)

    def write(self, address: int, data: bytes, via: str) -> int:
        """Apply a WRITE (or a registered one at ACTION); returns the status error bits."""
        err = self.check_write(address, data)
        if err:
            return err
        end = address + len(data)
        touched = _touched(address, end)
        old = bytes(self.table)
        self.table[address:end] = data
        bits = 0
        goal_reg = _REG["Goal Position"]
        if goal_reg in touched and not self.wheel_mode:
            goal = self._get(A_GOAL)
            if not self._get(A_CW_LIMIT) <= goal <= self._get(A_CCW_LIMIT):
                # Outside the angle limits: flagged and not followed.
                bits |= StatusError.ANGLE_LIMIT
                self.bus.stats.angle_limit_errors += 1
                self.table[A_GOAL : A_GOAL + 2] = old[A_GOAL : A_GOAL + 2]
                touched = [r for r in touched if r is not goal_reg]
        self._side_effects(touched, old, via)
        return bits

    def _side_effects(self, touched: Iterable[ax18a.Register], old: bytes, via: str) -> None:
        # The write log stamps every write of one packet with the packet's time: a
        # SYNC_WRITE is one bus transaction, however the host schedules this loop.
        now = self.bus.packet_time
        if now is None:
            now = time.monotonic()
        torque_changed = False
        law_changed = False
        for reg in touched:
            a = reg.address
            value = self.get(reg)
            if a in LOGGED_ADDRESSES:
                self.bus.log_write(now, old[A_ID], a, value)
            if a == A_GOAL:
                if not self.table[A_TORQUE_ENABLE]:
                    # The AX turns its torque on when a Goal Position is written.
                    self.table[A_TORQUE_ENABLE] = 1
                    torque_changed = True
                angle = ax18a.ticks_to_joint(self.bus.model, self.joint, value)
                self.bus.backend.servo_set_goal(self.joint, angle)
            elif a == A_SPEED:
                rad_s = ax18a.moving_speed_to_rad_s(value) if not self.wheel_mode else None
                self.bus.backend.servo_set_speed(self.joint, rad_s or 0.0)
            elif a == A_TORQUE_ENABLE:
                torque_changed = True
            elif a == A_TORQUE_LIMIT:
                if value > 0:
                    # Re-armed after an alarm shutdown; a cause still present (a servo
                    # still hot, a joint still overloaded) shuts it down again.
                    self.overload_latched = self.overheat_latched = False
                torque_changed = True
            elif a in _LAW_ADDRESSES or a == A_SHUTDOWN:
                law_changed = True
            elif a == A_LOCK and value:
                self.locked = True
            elif a == A_ID and value != old[A_ID]:
                self.bus.renumber()
        if torque_changed:
            self._apply_torque()
        if law_changed:
            self._apply_law()
        log.debug("servo joint %d: %s %s", self.joint, via, [r.name for r in touched])

    def reg_write(self, address: int, data: bytes) -> int:
        err = self.check_write(address, data)
        if err:
            return err
        self.registered = (address, data)
        self.table[A_REGISTERED] = 1
        return 0

    def action(self) -> int:
        if self.registered is None:
            return StatusError.INSTRUCTION  # ACTION without REG_WRITE
        address, data = self.registered
        self.registered = None
        self.table[A_REGISTERED] = 0
        return self.write(address, data, "ACTION")


def _touched(start: int, end: int) -> list[ax18a.Register]:
    seen: list[ax18a.Register] = []
    for a in range(start, end):
        reg = _REGISTER_AT.get(a)
        if reg is not None and reg not in seen:
            seen.append(reg)
    return seen


# --- the bus ---------------------------------------------------------------------------


class EmulatedServoBus:
    """The 18 AX-18A servos of ``model`` behind a pty symlinked at ``link_path``.

    ``start()`` creates the pty and serves it on a daemon thread; ``stop()`` ends it.
    ``write_log`` holds ``(time.monotonic(), id, address, value)`` of the newest
    :data:`WRITE_LOG_LEN` accepted Goal Position / Moving Speed / Torque Enable / Torque
    Limit writes (WRITE, SYNC_WRITE, ACTION); :meth:`lost_since` says how many newer than
    a time it no longer holds. ``stats`` counts what happened on the bus.
    """

    def __init__(
        self,
        model: RobotModel,
        backend: ServoBackend,
        link_path: str | Path | None,
        baudrate: int = 1_000_000,
        timing: bool = True,
        faults: FaultConfig | None = None,
        seed: int = 0,
    ) -> None:
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"baudrate: expected a positive integer, got {baudrate!r}")
        if len(model.servos.ids) != 18:
            raise ValueError(f"model {model.name}: expected 18 servo ids")
        self.model = model
        self.backend = backend
        self.law = isinstance(backend, ServoLawBackend)
        self.link_path = Path(link_path) if link_path is not None else None
        self.baudrate = baudrate
        self.timing = timing
        self.faults = faults or FaultConfig()
        self.rng = random.Random(seed)
        self.stats = BusStats()
        self.write_log: deque[tuple[float, int, int, int]] = deque(maxlen=WRITE_LOG_LEN)
        # Dropped entries, as (time, entries dropped up to and including that time): the
        # entries of one packet share a time, so one mark per packet keeps `lost` exact.
        self._dropped: deque[tuple[float, int]] = deque(maxlen=WRITE_LOG_DROP_MARKS)
        self.write_log_dropped = 0
        self._forgotten_drops = 0  # drops counted by marks the bounded deque let go
        self.packet_time: float | None = None  # when the packet being carried out arrived
        self._lock = threading.RLock()  # guards servo state against set_faults/renumber
        self.servos = [
            EmulatedServo(self, joint, ident, self.rng)
            for joint, ident in enumerate(model.servos.ids)
        ]
        self._by_id: dict[int, list[EmulatedServo]] = {}
        self.renumber()
        self._link: PtyLink | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._bus_free_at = 0.0
        self._sleep_lateness = 0.0
        self._pty_hops = 0.0
        self._last_tick = 0.0
        self._last_thermal = 0.0

    # -- lifecycle --

    @property
    def path(self) -> str:
        if self._link is None:
            raise RuntimeError("the bus is not started")
        return self._link.path

    def start(self) -> EmulatedServoBus:
        if self._thread is not None:
            raise RuntimeError("the bus is already started")
        self._sleep_lateness = _measure_sleep_lateness() if self.timing else 0.0
        self._link = PtyLink(self.link_path)
        self._pty_hops = _measure_pty_hops(self._link) if self.timing else PTY_HOPS_DEFAULT_S
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="ax-bus", daemon=True)
        self._thread.start()
        log.info("emulated AX-18A bus on %s (%d baud)", self._link.path, self.baudrate)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._link is not None:
            self.stats.pty_overruns = self._link.dropped
            self._link.close()
            self._link = None

    def __enter__(self) -> EmulatedServoBus:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def set_faults(self, faults: FaultConfig) -> None:
        with self._lock:
            self.faults = faults

    # -- bookkeeping --

    def renumber(self) -> None:
        """Rebuild id → servos after an ID write or RESET (ids may collide, as on a real bus)."""
        by_id: dict[int, list[EmulatedServo]] = {}
        for s in self.servos:
            by_id.setdefault(s.ident, []).append(s)
        self._by_id = by_id

    def servo(self, ident: int) -> EmulatedServo:
        """The servo answering ``ident`` (for tests and the sim's own inspection)."""
        found = self._by_id.get(ident)
        if not found:
            raise KeyError(f"no emulated servo has id {ident}")
        return found[0]

    def servos_with_id(self, ident: int) -> list[EmulatedServo]:
        """Every servo that currently has ``ident`` (more than one after a careless RESET)."""
        return list(self._by_id.get(ident, []))

    def log_write(self, t: float, ident: int, address: int, value: int) -> None:
        log_ = self.write_log
        if len(log_) == log_.maxlen:
            t_old = log_[0][0]
            self.write_log_dropped += 1
            marks = self._dropped
            if marks and marks[-1][0] == t_old:
                marks[-1] = (t_old, self.write_log_dropped)
            else:
                if len(marks) == marks.maxlen:
                    self._forgotten_drops = marks[0][1]
                marks.append((t_old, self.write_log_dropped))
        log_.append((t, ident, address, value))

    def lost_since(self, since: float) -> int:
        """Write-log entries newer than ``since`` that the bounded log has dropped.

        Exact unless more than WRITE_LOG_DROP_MARKS packets' entries were dropped after
        ``since`` (then a lower bound). Call with the bus lock held.
        """
        marks = self._dropped
        if not marks or marks[-1][0] <= since:
            return 0
        lo, hi = 0, len(marks)  # first mark newer than `since`
        while lo < hi:
            mid = (lo + hi) // 2
            if marks[mid][0] <= since:
                lo = mid + 1
            else:
                hi = mid
        before = marks[lo - 1][1] if lo > 0 else self._forgotten_drops
        return self.write_log_dropped - before

    # -- serving thread --

    def _serve(self) -> None:
        link = self._link
        assert link is not None
        parser = PacketParser()
        shadow = bytearray()  # recent raw bytes: to find the id of a bad-checksum frame
        floor = 0  # shadow index where the parser's unconsumed bytes begin
        last_rx = time.monotonic()
        while not self._stop.is_set():
            try:
                data = link.read(READ_TIMEOUT_S)
            except OSError as exc:  # the pty went away under us
                log.error("emulated bus: pty read failed: %s", exc)
                return
            now = time.monotonic()
            if not data:
                if parser.pending and now - last_rx > QUIET_DISCARD_S:
                    parser.discard_partial()
                    floor = len(shadow)
                self.stats.discarded_bytes = parser.discarded_bytes
                self._safe_tick(now)
                continue
            last_rx = now
            self.stats.bytes_in += len(data)
            # Byte by byte, so a frame the parser rejects for its checksum can be
            # located (its id and instruction) and answered as the AX does.
            for b in data:
                shadow.append(b)
                errors_before = parser.checksum_errors
                packets = parser.feed(bytes((b,)))
                self.stats.discarded_bytes = parser.discarded_bytes  # before any answer
                if parser.checksum_errors > errors_before:
                    self.stats.checksum_errors = parser.checksum_errors
                    try:
                        floor = self._bad_checksum(shadow, floor, now)
                    except Exception:
                        log.exception("emulated bus: failed answering a bad checksum")
                for pkt in packets:
                    floor = len(shadow)
                    try:
                        with self._lock:
                            self._handle(pkt, now)
                    except Exception:  # never let one packet (or the backend) kill the bus
                        log.exception("emulated bus: failed on packet %r", pkt)
                if len(shadow) > 1024:
                    cut = len(shadow) - 300
                    del shadow[:cut]
                    floor = max(0, floor - cut)
            self.stats.discarded_bytes = parser.discarded_bytes
            self.stats.pty_overruns = link.dropped
            # After the answers, so the periodic checks never delay a status packet.
            self._safe_tick(time.monotonic())

    def _safe_tick(self, now: float) -> None:
        try:
            with self._lock:
                self._tick(now)
        except Exception:  # a backend failure must not kill the bus
            log.exception("emulated bus: alarm check failed")

    def _tick(self, now: float) -> None:
        """Alarm checks (every READ_TIMEOUT_S) and the thermal model (every 0.5 s).

        A real servo shuts down on overload whether or not anyone is polling it.
        """
        if now - self._last_tick < READ_TIMEOUT_S:
            return
        self._last_tick = now
        thermal = now - self._last_thermal >= THERMAL_UPDATE_S
        if thermal:
            self._last_thermal = now
        for s in self.servos:
            if thermal and s.torque_on:
                _, _, load = s._backend_read()
                s._last_load = abs(load) if math.isfinite(load) else 0.0
            if thermal:
                s.update_thermal(now)
            s.check_alarms(now)

    def _bad_checksum(self, shadow: bytearray, floor: int, now: float) -> int:
        """The frame ending at the newest byte failed its checksum: answer as the AX does."""
        end = len(shadow)
        for j in range(max(floor, end - 259), end - 5):
            if (
                shadow[j : j + 2] == HEADER
                and shadow[j + 2] != 0xFF
                and shadow[j + 3] + 4 == end - j
            ):
                ident, code = shadow[j + 2], shadow[j + 4]
                with self._lock:
                    self._answer_checksum_error(ident, code, end - j, now)
                return j + 2
        return floor

    def _answer_checksum_error(self, ident: int, code: int, n_bytes: int, now: float) -> None:
        if ident == BROADCAST_ID:
            self._occupy(n_bytes, now)
            return
        servos = self._present(ident)
        if not servos:
            self._occupy(n_bytes, now)
            return
        replies = []
        for s in servos:
            s.check_alarms(now)
            # Whether the servo answers depends on what the mangled frame claims to be.
            level = s.status_return_level
            if code == Instruction.PING or level == 2 or (level == 1 and code == Instruction.READ):
                replies.append((s, encode_status(s.ident, s.alarm_bits() | StatusError.CHECKSUM)))
        self._reply(replies, n_bytes, now)

    def _present(self, ident: int) -> list[EmulatedServo]:
        """Servos that hear a packet to ``ident`` (not silent, on the host's baud rate)."""
        found = self._by_id.get(ident, [])
        live = [s for s in found if s.ident not in self.faults.silent_ids and not s.deaf()]
        if len(live) < len(found):
            self.stats.silent_ignored += 1
        return live

    def _handle(self, pkt: Packet, now: float) -> None:
        self.packet_time = now
        try:
            self._carry_out(pkt, now)
        finally:
            self.packet_time = None

    def _carry_out(self, pkt: Packet, now: float) -> None:
        self.stats.packets += 1
        n_bytes = len(pkt.params) + OVERHEAD
        if pkt.ident == BROADCAST_ID:
            self.stats.broadcasts += 1
            self._broadcast(pkt, now)
            self._occupy(n_bytes, now)
            return
        servos = self._present(pkt.ident)
        if not servos:
            self.stats.unanswered += 1
            self._occupy(n_bytes, now)
            return
        replies = []
        for s in servos:
            s.check_alarms(now)
            # The answer carries the id the packet was sent to, also after an ID write
            # or a RESET (clients match the status id against their request).
            ident = s.ident
            error, params, answer = self._execute(s, pkt)
            if error & StatusError.INSTRUCTION:
                self.stats.instruction_errors += 1
            if error & StatusError.RANGE:
                self.stats.range_errors += 1
            if answer:
                replies.append((s, encode_status(ident, s.alarm_bits() | error, params)))
        self._reply(replies, n_bytes, now)

    def _execute(self, s: EmulatedServo, pkt: Packet) -> tuple[int, bytes, bool]:
        """Run one unicast instruction on ``s``: (error bits, reply params, answer?)."""
        code, p = pkt.code, pkt.params
        error, params = 0, b""
        if code == Instruction.PING:
            return 0, b"", True  # PING is answered whatever the Status Return Level
        if code == Instruction.READ:
            if len(p) != 2:
                error = StatusError.INSTRUCTION
            else:
                error, params = s.read(p[0], p[1])
            return error, params, s.status_return_level >= 1
        if code in (Instruction.WRITE, Instruction.REG_WRITE):
            if len(p) < 2:
                error = StatusError.INSTRUCTION
            elif code == Instruction.WRITE:
                error = s.write(p[0], bytes(p[1:]), "WRITE")
            else:
                error = s.reg_write(p[0], bytes(p[1:]))
        elif code == Instruction.ACTION:
            error = s.action()
        elif code == Instruction.RESET:
            s.factory_reset(1)
            self.renumber()
        else:
            # Unknown instruction, or SYNC_WRITE not to the broadcast id.
            error = StatusError.INSTRUCTION
        # The level is checked when the answer is due, i.e. after the instruction ran
        # (a WRITE that sets Status Return Level 0 is itself not answered).
        return error, params, s.status_return_level == 2

    def _broadcast(self, pkt: Packet, now: float) -> None:
        """Broadcast instructions act on every listening servo; none answers."""
        listening = [
            s for s in self.servos if s.ident not in self.faults.silent_ids and not s.deaf()
        ]
        if pkt.code == Instruction.SYNC_WRITE:
            try:
                address, n, data = decode_sync_write_params(pkt.params)
            except ProtocolError as exc:
                self.stats.instruction_errors += 1
                log.debug("SYNC_WRITE rejected: %s", exc)
                return
            for s in listening:
                chunk = data.get(s.ident)
                if chunk is not None:
                    err = s.write(address, chunk, "SYNC_WRITE")
                    if err & StatusError.RANGE:
                        self.stats.range_errors += 1
            return
        for s in listening:
            if pkt.code == Instruction.ACTION:
                if s.registered is not None:
                    s.action()
            elif pkt.code == Instruction.WRITE and len(pkt.params) >= 2:
                s.write(pkt.params[0], bytes(pkt.params[1:]), "WRITE")
            elif pkt.code == Instruction.REG_WRITE and len(pkt.params) >= 2:
                s.reg_write(pkt.params[0], bytes(pkt.params[1:]))
            elif pkt.code == Instruction.RESET:
                s.factory_reset(1)
        if pkt.code == Instruction.RESET:
            self.renumber()

    # -- timing and faults --

    def _occupy(self, n_bytes: int, now: float) -> None:
        """A packet nobody answers still takes its time on the bus."""
        if self.timing:
            start = max(now, self._bus_free_at)
            self._bus_free_at = start + wire_time(n_bytes, self.baudrate)

    def _reply(
        self, replies: list[tuple[EmulatedServo, bytes]], instruction_bytes: int, now: float
    ) -> None:
        if not replies:
            self._occupy(instruction_bytes, now)
            return
        servo, out = replies[0]
        if len(replies) > 1:
            # Two servos with one id drive the line at once: the host reads garbage.
            self.stats.collisions += 1
            garbled = bytearray(out)
            for _, other in replies[1:]:
                for i, b in enumerate(other[: len(garbled)]):
                    garbled[i] &= b
            out = bytes(garbled)
        if self.timing:
            start = max(now, self._bus_free_at)
            due = (
                start
                + transaction_time(instruction_bytes, len(out), servo.return_delay, self.baudrate)
                - self._pty_hops
            )
            self._bus_free_at = due
            self._sleep_until(due)
        faults = self.faults
        if faults.drop_reply_fraction and self.rng.random() < faults.drop_reply_fraction:
            self.stats.replies_dropped += 1
            return
        if faults.corrupt_byte_fraction:
            buf = bytearray(out)
            for i in range(len(buf)):
                if self.rng.random() < faults.corrupt_byte_fraction:
                    buf[i] ^= 1 << self.rng.randrange(8)
                    self.stats.bytes_corrupted += 1
            out = bytes(buf)
        link = self._link
        if link is not None:
            link.write(out)
            self.stats.replies += 1

    def _sleep_until(self, due: float) -> None:
        # time.sleep wakes late by about the timer slack: aim that much early.
        remaining = due - time.monotonic() - self._sleep_lateness
        if remaining > 0.05:
            self._stop.wait(remaining)  # long waits (slow baud rates) stay stoppable
        elif remaining > 0:
            time.sleep(remaining)


def _measure_pty_hops(link: PtyLink, samples: int = 31) -> float:
    """Twice the median latency of one pty hop (slave write → master readable).

    Done before any client has the port open and before the serving thread runs, so
    the probe bytes reach nobody else.
    """
    hops = []
    try:
        for _ in range(samples):
            t0 = time.perf_counter()
            os.write(link.slave, b"\x00")
            got = link.read(0.05)
            if not got:
                return PTY_HOPS_DEFAULT_S
            hops.append(time.perf_counter() - t0)
    except OSError:
        return PTY_HOPS_DEFAULT_S
    return min(PTY_HOPS_MAX_S, 2.0 * statistics.median(hops))


def _measure_sleep_lateness(samples: int = 15) -> float:
    """Median lateness of a short time.sleep here (≈ 50–100 µs on Linux), capped at 0.3 ms."""
    late = []
    for _ in range(samples):
        t0 = time.perf_counter()
        time.sleep(1e-4)
        late.append(time.perf_counter() - t0 - 1e-4)
    return min(3e-4, max(0.0, statistics.median(late)))
