"""The emulated AX-18A bus against independent clients.

The ROBOTIS dynamixel_sdk (Protocol 1.0) is the independent client that proves the
dialect is the real one; a small pyserial client using common/protocol checks the
byte-level behaviour (error bits, silence, resync). "No answer" is checked by order,
not by time: the bus serves packets one after the other, so if a PING sent after the
packet in question is answered first, that packet got no answer.

The SDK busy-waits and waits ≈34 ms for every absent answer: those cases stay few.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from common.model import load_model
from common.protocol import ax18a
from common.protocol import dynamixel as dxl
from common.protocol.dynamixel import BROADCAST_ID, Instruction, StatusError
from services.sim.emulated_bus import (
    EmulatedServoBus,
    FaultConfig,
    ServoBackend,
    modelled_poll_rate,
)

sdk = pytest.importorskip("dynamixel_sdk")

MODEL = load_model("phantomx")
IDS = MODEL.servos.ids
A = ax18a.BY_NAME


class FakeBackend:
    """18 first-order joints: each angle relaxes to its goal (τ = 20 ms), speed-capped."""

    TAU = 0.02

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.angle = [0.1 * (i % 3) - 0.1 for i in range(18)]
        self.goal = list(self.angle)
        self.speed_limit = [0.0] * 18
        self.torque = [True] * 18
        self.overloaded = [False] * 18
        self.load = [0.0] * 18
        self._velocity = [0.0] * 18
        self._t = time.monotonic()
        self.calls: list[tuple[str, int, object]] = []

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        for i in range(18):
            if not self.torque[i]:
                self._velocity[i] = 0.0
                continue
            v = (self.goal[i] - self.angle[i]) / self.TAU
            cap = self.speed_limit[i] or MODEL.servos.no_load_speed
            v = max(-cap, min(cap, v))
            step = v * dt
            if abs(step) > abs(self.goal[i] - self.angle[i]):
                step = self.goal[i] - self.angle[i]
            self.angle[i] += step
            self._velocity[i] = v

    def servo_read(self, joint: int) -> tuple[float, float, float]:
        with self._lock:
            self._advance()
            return self.angle[joint], self._velocity[joint], self.load[joint]

    def servo_set_goal(self, joint: int, angle: float) -> None:
        with self._lock:
            self._advance()
            self.goal[joint] = angle
            self.calls.append(("goal", joint, angle))

    def servo_set_speed(self, joint: int, speed: float) -> None:
        with self._lock:
            self.speed_limit[joint] = speed
            self.calls.append(("speed", joint, speed))

    def servo_set_torque(self, joint: int, enabled: bool) -> None:
        with self._lock:
            self._advance()
            self.torque[joint] = enabled
            self.calls.append(("torque", joint, enabled))

    def servo_overloaded(self, joint: int) -> bool:
        with self._lock:
            return self.overloaded[joint] and self.torque[joint]


class Client:
    """A minimal pyserial Protocol 1.0 client built on common/protocol."""

    def __init__(self, path: str) -> None:
        self.port = serial.Serial(path, 1_000_000, timeout=1.0)
        self.parser = dxl.PacketParser()
        self._queue: list[dxl.Packet] = []

    def close(self) -> None:
        self.port.close()

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def receive(self) -> dxl.StatusPacket:
        deadline = time.monotonic() + 2.0
        while not self._queue:
            if time.monotonic() > deadline:
                raise TimeoutError("no status packet")
            chunk = self.port.read(max(1, self.port.in_waiting))
            self._queue.extend(self.parser.feed(chunk))
        return dxl.decode_status(self._queue.pop(0))

    def txn(self, data: bytes) -> dxl.StatusPacket:
        self.send(data)
        return self.receive()

    def assert_no_answer(self, data: bytes, probe_id: int = IDS[0]) -> None:
        """``data`` gets no status packet: the next one is the answer to a later PING."""
        self.send(data)
        reply = self.txn(dxl.ping(probe_id))
        assert reply.ident == probe_id and reply.params == b"", reply
        self.send(dxl.ping(probe_id))  # and nothing else came before it
        assert self.receive().ident == probe_id


@pytest.fixture()
def backend() -> FakeBackend:
    return FakeBackend()


def _bus(backend: FakeBackend, tmp_path: Path, **kw: object) -> EmulatedServoBus:
    return EmulatedServoBus(MODEL, backend, tmp_path / "ttyAX", **kw).start()


@pytest.fixture()
def bus(backend: FakeBackend, tmp_path: Path) -> Iterator[EmulatedServoBus]:
    b = _bus(backend, tmp_path, timing=False)
    try:
        yield b
    finally:
        b.stop()


@pytest.fixture()
def client(bus: EmulatedServoBus) -> Iterator[Client]:
    c = Client(bus.path)
    try:
        yield c
    finally:
        c.close()


@pytest.fixture()
def sdk_port(bus: EmulatedServoBus) -> Iterator[tuple[object, object]]:
    port = sdk.PortHandler(bus.path)
    assert port.openPort()
    try:
        yield port, sdk.PacketHandler(1.0)
    finally:
        port.closePort()


def test_backend_fake_satisfies_the_protocol(backend: FakeBackend) -> None:
    assert isinstance(backend, ServoBackend)


# --- the ROBOTIS SDK as client ------------------------------------------------------------


def test_sdk_pings_all_18_servos_with_timing(backend: FakeBackend, tmp_path: Path) -> None:
    bus = _bus(backend, tmp_path)  # with the bus timing model
    port = sdk.PortHandler(bus.path)
    try:
        assert port.openPort()
        ph = sdk.PacketHandler(1.0)
        for ident in IDS:
            model_number, result, error = ph.ping(port, ident)
            assert result == sdk.COMM_SUCCESS, ph.getTxRxResult(result)
            assert error == 0
            assert model_number == ax18a.MODEL_NUMBER
        firmware, result, _ = ph.read1ByteTxRx(port, IDS[0], A["Firmware Version"].address)
        assert result == sdk.COMM_SUCCESS and firmware > 0
    finally:
        port.closePort()
        bus.stop()


def test_sdk_reads_factory_defaults_and_present_position(
    bus: EmulatedServoBus, backend: FakeBackend, sdk_port: tuple
) -> None:
    port, ph = sdk_port
    ident = IDS[4]  # front_right femur: direction -1
    expect = {
        "Return Delay Time": 250,
        "Status Return Level": 2,
        "ID": ident,
        "Baud Rate": 1,
        "CCW Angle Limit": 1023,
        "Max Torque": 983,
        "Torque Limit": 983,
        "Torque Enable": 0,
        "Shutdown": 36,
        "Punch": 32,
        "CW Compliance Slope": 32,
        "Present Voltage": 120,
    }
    for name, value in expect.items():
        reg = A[name]
        read = ph.read1ByteTxRx if reg.size == 1 else ph.read2ByteTxRx
        got, result, error = read(port, ident, reg.address)
        assert result == sdk.COMM_SUCCESS and error == 0
        assert got == value, name
    ticks, result, _ = ph.read2ByteTxRx(port, ident, A["Present Position"].address)
    assert result == sdk.COMM_SUCCESS
    angle = ax18a.ticks_to_joint(MODEL, 4, ticks)
    assert abs(angle - backend.angle[4]) <= ax18a.RAD_PER_TICK
    assert 20 <= bus.servo(ident).table[A["Present Temperature"].address] <= 40


def test_sdk_write_goal_position_moves_the_joint(
    bus: EmulatedServoBus, backend: FakeBackend, sdk_port: tuple
) -> None:
    port, ph = sdk_port
    joint = 7
    ident = IDS[joint]
    goal = ax18a.joint_to_ticks(MODEL, joint, 0.5)
    result, error = ph.write1ByteTxRx(port, ident, A["Torque Enable"].address, 1)
    assert result == sdk.COMM_SUCCESS and error == 0
    result, error = ph.write2ByteTxRx(port, ident, A["Goal Position"].address, goal)
    assert result == sdk.COMM_SUCCESS and error == 0
    assert math.isclose(backend.goal[joint], ax18a.ticks_to_joint(MODEL, joint, goal))
    deadline = time.monotonic() + 5.0
    ticks = -1
    while time.monotonic() < deadline:
        ticks, result, _ = ph.read2ByteTxRx(port, ident, A["Present Position"].address)
        if result == sdk.COMM_SUCCESS and abs(ticks - goal) <= 1:
            break
        time.sleep(0.005)
    assert abs(ticks - goal) <= 1, (ticks, goal)
    moving, _, _ = ph.read1ByteTxRx(port, ident, A["Moving"].address)
    assert moving == 0
    assert (ident, A["Goal Position"].address, goal) in [e[1:] for e in bus.write_log]


def test_sdk_group_sync_write_reaches_all_servos(
    bus: EmulatedServoBus, backend: FakeBackend, sdk_port: tuple
) -> None:
    port, ph = sdk_port
    addr = A["Goal Position"].address
    group = sdk.GroupSyncWrite(port, ph, addr, 4)  # Goal Position + Moving Speed
    wanted = {}
    for joint, ident in enumerate(IDS):
        goal = ax18a.joint_to_ticks(MODEL, joint, 0.01 * joint - 0.05)
        speed = ax18a.speed_to_moving_speed(2.0)
        wanted[ident] = (goal, speed)
        data = list(goal.to_bytes(2, "little") + speed.to_bytes(2, "little"))
        assert group.addParam(ident, data)
    assert group.txPacket() == sdk.COMM_SUCCESS
    # SYNC_WRITE gets no answer; a READ afterwards sees every value in place.
    for joint, ident in enumerate(IDS):
        data, result, _ = ph.readTxRx(port, ident, addr, 4)
        assert result == sdk.COMM_SUCCESS
        assert (data[0] | data[1] << 8, data[2] | data[3] << 8) == wanted[ident]
        assert math.isclose(
            backend.goal[joint], ax18a.ticks_to_joint(MODEL, joint, wanted[ident][0])
        )
        assert math.isclose(
            backend.speed_limit[joint], ax18a.moving_speed_to_rad_s(wanted[ident][1])
        )
    logged = {(e[1], e[2]): e[3] for e in bus.write_log}
    for ident, (goal, speed) in wanted.items():
        assert logged[(ident, addr)] == goal
        assert logged[(ident, A["Moving Speed"].address)] == speed
    assert bus.stats.broadcasts == 1


def test_sdk_reg_write_then_broadcast_action(
    bus: EmulatedServoBus, backend: FakeBackend, sdk_port: tuple
) -> None:
    port, ph = sdk_port
    addr = A["Goal Position"].address
    joints = [0, 1, 2]
    goals = {j: ax18a.joint_to_ticks(MODEL, j, 0.3) for j in joints}
    before = list(backend.goal)
    for j in joints:
        result, error = ph.regWriteTxRx(port, IDS[j], addr, 2, list(goals[j].to_bytes(2, "little")))
        assert result == sdk.COMM_SUCCESS and error == 0
        registered, _, _ = ph.read1ByteTxRx(port, IDS[j], A["Registered"].address)
        assert registered == 1
    assert backend.goal == before  # nothing moves before ACTION
    assert ph.action(port, BROADCAST_ID) == sdk.COMM_SUCCESS
    for j in joints:
        got, result, _ = ph.read2ByteTxRx(port, IDS[j], addr)
        assert result == sdk.COMM_SUCCESS and got == goals[j]
        assert math.isclose(backend.goal[j], ax18a.ticks_to_joint(MODEL, j, goals[j]))
        registered, _, _ = ph.read1ByteTxRx(port, IDS[j], A["Registered"].address)
        assert registered == 0
    # A second ACTION has nothing registered: the servo says so.
    result = ph.txRxPacket(port, [0, 0, IDS[0], 2, Instruction.ACTION, 0])
    assert result[1] == sdk.COMM_SUCCESS and result[2] & StatusError.INSTRUCTION


def test_sdk_sees_a_silent_servo_as_absent(backend: FakeBackend, tmp_path: Path) -> None:
    silent = IDS[5]
    bus = _bus(backend, tmp_path, timing=False, faults=FaultConfig(silent_ids={silent}))
    port = sdk.PortHandler(bus.path)
    try:
        assert port.openPort()
        ph = sdk.PacketHandler(1.0)
        _, result, _ = ph.ping(port, silent)
        assert result == sdk.COMM_RX_TIMEOUT
        model_number, result, _ = ph.ping(port, IDS[6])
        assert result == sdk.COMM_SUCCESS and model_number == 18
        assert bus.stats.silent_ignored >= 1
    finally:
        port.closePort()
        bus.stop()


# --- byte level ---------------------------------------------------------------------------


def test_bad_checksum_is_answered_with_the_checksum_bit(
    bus: EmulatedServoBus, client: Client
) -> None:
    good = dxl.read(IDS[2], A["Present Position"].address, 2)
    bad = good[:-1] + bytes(((good[-1] + 1) & 0xFF,))
    reply = client.txn(bad)
    assert reply.ident == IDS[2]
    assert reply.error & StatusError.CHECKSUM and reply.params == b""
    assert bus.stats.checksum_errors == 1
    # The bus resynchronises: the next good packet is answered normally.
    reply = client.txn(good)
    assert reply.error == 0 and len(reply.params) == 2


def test_garbage_and_torn_packets_are_skipped(bus: EmulatedServoBus, client: Client) -> None:
    reply = client.txn(b"\x00\x13\xff\x42" + dxl.ping(IDS[3]))
    assert reply.ident == IDS[3] and reply.error == 0
    # A torn READ swallows the start of the next PING: that frame fails its checksum
    # (answered as such by the servo it names), then the parser finds the PING again.
    torn = dxl.read(IDS[3], 36, 8)[:5]
    reply = client.txn(torn + dxl.ping(IDS[1]))
    assert reply.ident == IDS[3] and reply.error & StatusError.CHECKSUM
    reply = client.receive()
    assert reply.ident == IDS[1] and reply.error == 0
    assert bus.stats.discarded_bytes > 0 and bus.stats.checksum_errors == 1


def test_broadcast_and_unknown_ids_never_answer(bus: EmulatedServoBus, client: Client) -> None:
    client.assert_no_answer(dxl.ping(BROADCAST_ID))
    client.assert_no_answer(dxl.write(BROADCAST_ID, A["LED"].address, b"\x01"))
    client.assert_no_answer(dxl.ping(200))
    assert all(bus.servo(i).table[A["LED"].address] == 1 for i in IDS)


def test_error_bits_for_bad_instructions(bus: EmulatedServoBus, client: Client) -> None:
    ident = IDS[0]
    r = client.txn(dxl.write(ident, A["Present Position"].address, b"\x00\x02"))
    assert r.error & StatusError.RANGE  # read-only
    r = client.txn(dxl.write(ident, A["Goal Position"].address, (2000).to_bytes(2, "little")))
    assert r.error & StatusError.RANGE  # value out of range
    r = client.txn(dxl.write(ident, A["ID"].address, b"\xfe"))
    assert r.error & StatusError.RANGE and bus.servo(ident).ident == ident
    r = client.txn(dxl.read(ident, 45, 10))
    assert r.error & StatusError.RANGE and r.params == b""  # beyond the table
    r = client.txn(dxl.encode_instruction(ident, 0x42))
    assert r.error & StatusError.INSTRUCTION
    r = client.txn(dxl.encode_instruction(ident, Instruction.READ, b"\x24"))
    assert r.error & StatusError.INSTRUCTION  # READ needs two parameters
    r = client.txn(dxl.action(ident))
    assert r.error & StatusError.INSTRUCTION  # ACTION without REG_WRITE
    assert bus.stats.range_errors >= 4 and bus.stats.instruction_errors >= 3
    # None of the rejected writes landed.
    assert bus.servo(ident).get(A["Goal Position"]) <= 1023


def test_write_spanning_registers_and_angle_limits(
    bus: EmulatedServoBus, backend: FakeBackend, client: Client
) -> None:
    joint, ident = 9, IDS[9]
    goal = ax18a.joint_to_ticks(MODEL, joint, -0.2)
    speed = 300
    limit = 800
    data = goal.to_bytes(2, "little") + speed.to_bytes(2, "little") + limit.to_bytes(2, "little")
    r = client.txn(dxl.write(ident, A["Goal Position"].address, data))
    assert r.error == 0
    s = bus.servo(ident)
    assert (s.get(A["Goal Position"]), s.get(A["Moving Speed"]), s.get(A["Torque Limit"])) == (
        goal,
        speed,
        limit,
    )
    assert s.get(A["Torque Enable"]) == 1  # a Goal Position write turns torque on
    assert math.isclose(backend.speed_limit[joint], speed * ax18a.RAD_S_PER_SPEED_UNIT)
    logged = [e[2] for e in bus.write_log if e[1] == ident]
    assert A["Goal Position"].address in logged and A["Moving Speed"].address in logged
    # Narrow the angle limits: a goal outside them is flagged and not followed.
    r = client.txn(dxl.write(ident, A["CW Angle Limit"].address, bytes((0, 1, 0xFF, 2))))
    assert r.error == 0
    r = client.txn(dxl.write(ident, A["Goal Position"].address, (100).to_bytes(2, "little")))
    assert r.error & StatusError.ANGLE_LIMIT
    assert s.get(A["Goal Position"]) == goal


def test_status_return_levels(bus: EmulatedServoBus, client: Client) -> None:
    ident = IDS[8]
    srl = A["Status Return Level"].address
    # Level 1: only READ (and PING) are answered; the WRITE that set it is not.
    client.assert_no_answer(dxl.write(ident, srl, b"\x01"), probe_id=ident)
    client.assert_no_answer(dxl.write(ident, A["LED"].address, b"\x01"), probe_id=ident)
    r = client.txn(dxl.read(ident, A["LED"].address, 1))
    assert r.params == b"\x01"
    # Level 0: only PING.
    client.assert_no_answer(dxl.write(ident, srl, b"\x00"), probe_id=ident)
    client.assert_no_answer(dxl.read(ident, A["LED"].address, 1), probe_id=ident)
    assert client.txn(dxl.ping(ident)).ident == ident
    assert bus.servo(ident).status_return_level == 0


def test_sdk_status_return_level_zero(bus: EmulatedServoBus, sdk_port: tuple) -> None:
    port, ph = sdk_port
    ident = IDS[11]
    ph.write1ByteTxOnly(port, ident, A["Status Return Level"].address, 0)
    _, result, _ = ph.read1ByteTxRx(port, ident, A["LED"].address)
    assert result == sdk.COMM_RX_TIMEOUT
    model_number, result, _ = ph.ping(port, ident)  # the PING answers, its READ does not
    assert result == sdk.COMM_RX_TIMEOUT and model_number == 0


def test_lock_keeps_eeprom_and_reset_restores_defaults(
    bus: EmulatedServoBus, client: Client
) -> None:
    ident = IDS[12]
    assert client.txn(dxl.write(ident, A["Lock"].address, b"\x01")).error == 0
    r = client.txn(dxl.write(ident, A["Return Delay Time"].address, b"\x00"))
    assert r.error & StatusError.RANGE
    assert client.txn(dxl.write(ident, A["LED"].address, b"\x01")).error == 0
    r = client.txn(dxl.write(ident, A["Lock"].address, b"\x00"))
    assert r.error & StatusError.RANGE  # only a power cycle unlocks
    # RESET: factory defaults, ID 1 (which collides with the servo that has id 1).
    other = IDS[13]
    assert client.txn(dxl.write(other, A["Return Delay Time"].address, b"\x00")).error == 0
    r = client.txn(dxl.reset(other))
    assert r.ident == other and r.error == 0
    assert len(bus.servos_with_id(1)) == 2
    assert other not in [sv.ident for sv in bus.servos]
    assert any(sv.joint == 13 and sv.get(A["Return Delay Time"]) == 250 for sv in bus.servos)


def test_id_write_renumbers(bus: EmulatedServoBus, client: Client) -> None:
    ident = IDS[17]
    r = client.txn(dxl.write(ident, A["ID"].address, b"\x28"))
    assert r.ident == ident and r.error == 0
    assert client.txn(dxl.ping(40)).ident == 40
    assert bus.servo(40).joint == 17
    client.assert_no_answer(dxl.ping(ident))


def test_overload_raises_the_alarm_and_shuts_down(
    bus: EmulatedServoBus, backend: FakeBackend, client: Client
) -> None:
    joint, ident = 4, IDS[4]
    tl = A["Torque Limit"].address
    assert client.txn(dxl.write(ident, A["Torque Enable"].address, b"\x01")).error == 0
    assert backend.torque[joint]
    backend.overloaded[joint] = True
    r = client.txn(dxl.ping(ident))
    assert r.error & StatusError.OVERLOAD
    # Shutdown (default 36) has the overload bit: the servo drops its torque.
    assert not backend.torque[joint]
    r = client.txn(dxl.read(ident, tl, 2))
    assert r.params == b"\x00\x00" and r.error & StatusError.OVERLOAD
    assert bus.stats.overload_shutdowns == 1
    # Writing a Torque Limit re-arms it.
    backend.overloaded[joint] = False
    assert client.txn(dxl.write(ident, tl, (1023).to_bytes(2, "little"))).error == 0
    assert backend.torque[joint]
    assert client.txn(dxl.ping(ident)).error == 0


def test_overload_without_shutdown_only_reports(
    bus: EmulatedServoBus, backend: FakeBackend, client: Client
) -> None:
    joint, ident = 2, IDS[2]
    assert client.txn(dxl.write(ident, A["Shutdown"].address, b"\x04")).error == 0
    assert client.txn(dxl.write(ident, A["Torque Enable"].address, b"\x01")).error == 0
    backend.overloaded[joint] = True
    assert client.txn(dxl.ping(ident)).error & StatusError.OVERLOAD
    assert backend.torque[joint]
    backend.overloaded[joint] = False
    assert client.txn(dxl.ping(ident)).error == 0


def test_load_and_speed_signs_follow_the_calibration(
    bus: EmulatedServoBus, backend: FakeBackend, client: Client
) -> None:
    joint = 4  # direction -1
    backend.load[joint] = 0.5
    r = client.txn(dxl.read(IDS[joint], A["Present Load"].address, 2))
    raw = int.from_bytes(r.params, "little")
    assert math.isclose(ax18a.present_load_to_joint(MODEL, joint, raw), 0.5, abs_tol=1e-3)
    assert raw & ax18a.DIRECTION_BIT  # servo frame: clockwise


# --- faults -------------------------------------------------------------------------------


def test_fault_corruption_and_drops(backend: FakeBackend, tmp_path: Path) -> None:
    faults = FaultConfig(corrupt_byte_fraction=1.0)
    bus = _bus(backend, tmp_path, timing=False, faults=faults)
    c = Client(bus.path)
    try:
        c.send(dxl.ping(IDS[0]))
        data = c.port.read(6)
        assert len(data) == 6 and data != dxl.encode_status(IDS[0])
        assert bus.stats.bytes_corrupted == 6
        bus.set_faults(FaultConfig(drop_reply_fraction=1.0))
        c.send(dxl.ping(IDS[0]))
        deadline = time.monotonic() + 5.0
        while bus.stats.replies_dropped < 1 and time.monotonic() < deadline:
            time.sleep(0.001)  # until the bus has served (and lost) that answer
        bus.set_faults(FaultConfig())
        r = c.txn(dxl.ping(IDS[1]))
        assert r.ident == IDS[1]
        assert bus.stats.replies_dropped == 1
    finally:
        c.close()
        bus.stop()


def test_fault_fractions_are_roughly_honoured(backend: FakeBackend, tmp_path: Path) -> None:
    bus = _bus(backend, tmp_path, timing=False, faults=FaultConfig(drop_reply_fraction=0.3), seed=7)
    c = Client(bus.path)
    try:
        for _ in range(100):
            c.send(dxl.ping(IDS[0]))
        deadline = time.monotonic() + 10.0
        while bus.stats.packets < 100 and time.monotonic() < deadline:
            time.sleep(0.001)  # until the bus has taken all 100
        # Then a PING that is never dropped: once it is answered, all 100 are done.
        bus.set_faults(FaultConfig())
        c.send(dxl.ping(IDS[1]))
        while c.receive().ident != IDS[1]:
            pass
        assert 15 <= bus.stats.replies_dropped <= 45
        print(f"\ndropped {bus.stats.replies_dropped} of 100 answers at drop fraction 0.3")
    finally:
        c.close()
        bus.stop()


def test_fault_config_validates() -> None:
    with pytest.raises(ValueError):
        FaultConfig(drop_reply_fraction=1.5)
    with pytest.raises(ValueError):
        FaultConfig(silent_ids={300})


# --- timing -------------------------------------------------------------------------------


def _poll_rate(client: Client, polls: int) -> float:
    t0 = time.perf_counter()
    for _ in range(polls):
        for ident in IDS:
            client.send(dxl.read(ident, ax18a.STATE_BLOCK_ADDRESS, ax18a.STATE_BLOCK_SIZE))
            client.receive()
    return polls / (time.perf_counter() - t0)


def test_timing_model_slows_the_poll(backend: FakeBackend, tmp_path: Path) -> None:
    bus = _bus(backend, tmp_path)
    c = Client(bus.path)
    try:
        for ident in IDS[:1]:
            c.txn(dxl.read(ident, 0, 2))
        slow = _poll_rate(c, 5)  # factory Return Delay 250
        c.send(dxl.write(BROADCAST_ID, A["Return Delay Time"].address, b"\x00"))
        fast = _poll_rate(c, 5)
        print(
            f"\n18-servo poll: {slow:.0f} Hz at return delay 250 (model "
            f"{modelled_poll_rate(18, 250):.0f}), {fast:.0f} Hz at 0 (model "
            f"{modelled_poll_rate(18, 0):.0f})"
        )
        assert all(s.return_delay == 0 for s in bus.servos)
    finally:
        c.close()
        bus.stop()


def test_overheating_shuts_down_and_a_baud_change_deafens(
    bus: EmulatedServoBus, backend: FakeBackend, client: Client
) -> None:
    joint, ident = 10, IDS[10]
    assert client.txn(dxl.write(ident, A["Torque Enable"].address, b"\x01")).error == 0
    bus.servo(ident).temperature = 80.0  # above the 75 °C Temperature Limit
    r = client.txn(dxl.read(ident, A["Present Temperature"].address, 1))
    assert r.error & StatusError.OVERHEATING and r.params == bytes((80,))
    assert not backend.torque[joint] and bus.stats.overheat_shutdowns == 1
    # Baud Rate 3 = 500 kbps: the answer still goes out, then the servo no longer
    # understands the 1 Mbps host.
    other = IDS[11]
    assert client.txn(dxl.write(other, A["Baud Rate"].address, b"\x03")).error == 0
    client.assert_no_answer(dxl.ping(other))


# --- the servo law reaches a law backend -----------------------------------------------------


class LawBackend(FakeBackend):
    """The fake plus the AX servo-law setters (services/sim/physics.py has the real ones)."""

    def __init__(self) -> None:
        super().__init__()
        self.limit = [1.0] * 18
        self.compliance: list[tuple[int, ...] | None] = [None] * 18
        self.shutdown = [True] * 18

    def servo_set_torque_limit(self, joint: int, fraction: float) -> None:
        with self._lock:
            self.limit[joint] = fraction
            self.calls.append(("limit", joint, fraction))

    def servo_set_compliance(self, joint: int, cw_margin: int, ccw_margin: int,
                             cw_slope: int, ccw_slope: int, punch: int) -> None:
        with self._lock:
            self.compliance[joint] = (cw_margin, ccw_margin, cw_slope, ccw_slope, punch)

    def servo_set_alarm_shutdown(self, joint: int, overload: bool) -> None:
        with self._lock:
            self.shutdown[joint] = overload


@pytest.fixture()
def law_client(tmp_path: Path) -> Iterator[tuple[EmulatedServoBus, LawBackend, Client]]:
    backend = LawBackend()
    b = _bus(backend, tmp_path, timing=False)
    c = Client(b.path)
    try:
        yield b, backend, c
    finally:
        c.close()
        b.stop()


def test_law_backend_gets_the_power_on_table(
    law_client: tuple[EmulatedServoBus, LawBackend, Client],
) -> None:
    bus, backend, _ = law_client
    assert bus.law and not EmulatedServoBus(MODEL, FakeBackend(), None).law
    s = MODEL.servos
    margin, slope = s.compliance_margin, s.compliance_slope
    assert backend.compliance == [(margin, margin, slope, slope, 32)] * 18  # Punch 32
    assert backend.shutdown == [True] * 18  # Shutdown 36 has the overload bit
    assert backend.limit == [pytest.approx(983 / 1023)] * 18  # Torque Limit = Max Torque
    assert backend.torque == [False] * 18  # Torque Enable 0 at power-on


def test_compliance_punch_torque_limit_and_shutdown_writes_reach_the_physics(
    law_client: tuple[EmulatedServoBus, LawBackend, Client],
) -> None:
    _bus_, backend, client = law_client
    joint, ident = 7, IDS[7]
    # The driver's start-up write: margins and slopes in one 4-byte write at 26.
    assert client.txn(dxl.write(ident, A["CW Compliance Margin"].address,
                                bytes((2, 3, 16, 64)))).error == 0
    assert backend.compliance[joint] == (2, 3, 16, 64, 32)
    assert client.txn(dxl.write(ident, A["Punch"].address, (100).to_bytes(2, "little"))
                      ).error == 0
    assert backend.compliance[joint] == (2, 3, 16, 64, 100)
    assert client.txn(dxl.write(ident, A["Torque Limit"].address,
                                (512).to_bytes(2, "little"))).error == 0
    assert backend.limit[joint] == pytest.approx(512 / 1023)
    assert client.txn(dxl.write(ident, A["Shutdown"].address, b"\x04")).error == 0
    assert backend.shutdown[joint] is False
    # SYNC_WRITE of the compliance block to two servos at once.
    client.send(dxl.sync_write(A["CW Compliance Margin"].address, 4,
                               {IDS[0]: bytes((1, 1, 32, 32)), IDS[1]: bytes((0, 0, 8, 8))}))
    client.txn(dxl.ping(IDS[0]))  # served in order: the sync write came first
    assert backend.compliance[0] == (1, 1, 32, 32, 32)
    assert backend.compliance[1] == (0, 0, 8, 8, 32)
    s = MODEL.servos
    untouched = (s.compliance_margin, s.compliance_margin, s.compliance_slope,
                 s.compliance_slope, 32)
    assert backend.compliance[2] == untouched


def test_overload_shutdown_sets_the_law_backends_torque_limit_to_zero(
    law_client: tuple[EmulatedServoBus, LawBackend, Client],
) -> None:
    bus, backend, client = law_client
    joint, ident = 4, IDS[4]
    tl = A["Torque Limit"].address
    assert client.txn(dxl.write(ident, A["Torque Enable"].address, b"\x01")).error == 0
    backend.overloaded[joint] = True
    assert client.txn(dxl.ping(ident)).error & StatusError.OVERLOAD
    assert backend.limit[joint] == 0.0 and backend.torque[joint]  # limp, enable untouched
    assert client.txn(dxl.read(ident, tl, 2)).params == b"\x00\x00"
    backend.overloaded[joint] = False
    assert client.txn(dxl.write(ident, tl, (983).to_bytes(2, "little"))).error == 0
    assert backend.limit[joint] == pytest.approx(983 / 1023)
    assert client.txn(dxl.ping(ident)).error == 0
    assert bus.stats.overload_shutdowns == 1


def test_write_log_counts_what_it_lost(backend: FakeBackend, tmp_path: Path) -> None:
    bus = EmulatedServoBus(MODEL, backend, None)
    bus.write_log = type(bus.write_log)(maxlen=10)
    goal = A["Goal Position"].address
    # 8 packets of 3 entries (one SYNC_WRITE each: the entries share a time).
    times = []
    for k in range(8):
        t = 100.0 + k
        times.append(t)
        for ident in IDS[:3]:
            bus.log_write(t, ident, goal, 500 + k)
    assert len(bus.write_log) == 10 and bus.write_log_dropped == 14
    assert bus.lost_since(0.0) == 14  # everything before the log's oldest entry
    assert bus.lost_since(times[1]) == 14 - 6  # the first two packets are not newer
    assert bus.lost_since(times[3]) == 14 - 12
    assert bus.lost_since(times[4]) == 0  # packet 4 is partly held: its lost part is older
    assert bus.lost_since(times[4] - 0.5) == 2
    assert bus.lost_since(times[7]) == 0
    held = [e[0] for e in bus.write_log]
    assert held[0] == times[4] and held[-1] == times[7]


def test_one_sync_write_is_logged_at_one_time_however_slow_the_host(
    backend: FakeBackend,
) -> None:
    """A SYNC_WRITE is one bus transaction: its 18 goal writes share the packet's time in
    the write log even when the emulator is descheduled between servos (a busy 2-core
    machine), so a reader can tell one command or hold from the next."""

    class SlowBackend(FakeBackend):
        def servo_set_goal(self, joint: int, angle: float) -> None:
            time.sleep(0.002)
            super().servo_set_goal(joint, angle)

    bus = EmulatedServoBus(MODEL, SlowBackend(), None)
    goal = A["Goal Position"].address
    data = {ident: (512 + j).to_bytes(2, "little") + (100).to_bytes(2, "little")
            for j, ident in enumerate(IDS)}
    packets = dxl.PacketParser().feed(dxl.sync_write(goal, 4, data))
    assert len(packets) == 1
    t0 = time.monotonic()
    bus._handle(packets[0], t0)
    assert time.monotonic() - t0 >= 18 * 0.002  # it did take that long
    stamps = {e[0] for e in bus.write_log if e[2] == goal}
    assert stamps == {t0}, sorted(stamps)
    assert len([e for e in bus.write_log if e[2] == goal]) == 18
    assert bus.packet_time is None  # nothing outside a packet borrows its time
