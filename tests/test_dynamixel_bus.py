"""DynamixelBus and AX18Bank against a scripted fake servo bus on a pty.

The fake below is a test double (the simulator's emulated bus is tested on its own):
it answers Protocol 1.0 from a control table per id and can be told to stay silent,
drop or corrupt replies, or push garbage, so the bus's real serial code path runs.
"""

from __future__ import annotations

import math
import select
import threading
import time
from collections.abc import Iterator

import pytest

from common.model import load_model
from common.protocol import ax18a
from common.protocol import dynamixel as dxl
from common.protocol.dynamixel import BROADCAST_ID, Instruction, Packet, PacketParser
from services.driver.dynamixel_bus import AX18Bank, DynamixelBus, NoReply, StartupError
from services.sim.pty_link import PtyLink

TIMEOUT = 0.05  # s per attempt: generous, the test machine is shared


class FakeServoBus:
    """Servos with a 50-byte control table each, answering on the master side of a pty."""

    def __init__(self, ids: list[int], model_number: int = 18, follow_goals: bool = False) -> None:
        self.link = PtyLink()
        self.tables: dict[int, bytearray] = {}
        for ident in ids:
            t = bytearray(ax18a.TABLE_SIZE)
            for reg in ax18a.CONTROL_TABLE:
                if reg.initial is not None:
                    t[reg.address : reg.address + reg.size] = reg.initial.to_bytes(
                        reg.size, "little"
                    )
            t[0:2] = model_number.to_bytes(2, "little")
            t[3] = ident
            t[34:36] = t[14:16]  # power-on: Torque Limit = Max Torque
            t[36:38] = (512).to_bytes(2, "little")
            t[42], t[43] = 120, 35
            self.tables[ident] = t
        self.follow_goals = follow_goals  # an ideal servo: present position = goal at once
        self.silent: set[int] = set()
        self.drop_next = 0  # replies to swallow
        self.corrupt_next = 0  # replies to send with a wrong checksum
        self.error_bits: dict[int, int] = {}
        self.garbage_before_reply = b""
        self.log: list[Packet] = []  # every instruction packet received
        self._registered: dict[int, tuple[int, bytes]] = {}
        self._parser = PacketParser()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def path(self) -> str:
        return self.link.path

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.link.close()

    def instructions(self, code: int) -> list[Packet]:
        return [p for p in self.log if p.code == code]

    def _run(self) -> None:
        while not self._stop.is_set():
            data = self.link.read(0.05)
            for packet in self._parser.feed(data):
                self.log.append(packet)
                self._handle(packet)

    def _apply(self, ident: int, address: int, data: bytes) -> None:
        if ident in self.tables:
            t = self.tables[ident]
            t[address : address + len(data)] = data
            if self.follow_goals and address <= 30 < address + len(data):
                t[36:38] = t[30:32]

    def _handle(self, p: Packet) -> None:
        if p.code == Instruction.SYNC_WRITE:
            address, _n, per_id = dxl.decode_sync_write_params(p.params)
            for ident, data in per_id.items():
                self._apply(ident, address, data)
            return
        targets = list(self.tables) if p.ident == BROADCAST_ID else [p.ident]
        reply = b""
        for ident in targets:
            if ident not in self.tables or ident in self.silent:
                continue
            if p.code == Instruction.WRITE:
                self._apply(ident, *dxl.decode_write_params(p.params))
            elif p.code == Instruction.REG_WRITE:
                self._registered[ident] = dxl.decode_write_params(p.params)
            elif p.code == Instruction.ACTION and ident in self._registered:
                self._apply(ident, *self._registered.pop(ident))
            params = b""
            if p.code == Instruction.READ:
                address, n = dxl.decode_read_params(p.params)
                params = bytes(self.tables[ident][address : address + n])
            reply = dxl.encode_status(ident, self.error_bits.get(ident, 0), params)
        if p.ident == BROADCAST_ID or not reply:
            return  # nobody answers a broadcast
        if self.drop_next:
            self.drop_next -= 1
            return
        if self.corrupt_next:
            self.corrupt_next -= 1
            reply = reply[:-1] + bytes(((reply[-1] + 1) & 0xFF,))
        self.link.write(self.garbage_before_reply + reply)


@pytest.fixture()
def model():
    return load_model("phantomx")


@pytest.fixture()
def fake(model) -> Iterator[FakeServoBus]:
    f = FakeServoBus(list(model.servos.ids))
    try:
        yield f
    finally:
        f.close()


@pytest.fixture()
def bus(fake: FakeServoBus) -> Iterator[DynamixelBus]:
    b = DynamixelBus(fake.path, 1_000_000, timeout=TIMEOUT, retries=1)
    try:
        yield b
    finally:
        b.close()


# --- DynamixelBus ----------------------------------------------------------------------


def test_ping_read_write(bus: DynamixelBus, fake: FakeServoBus) -> None:
    assert bus.ping(2).ident == 2
    assert bus.read_register(2, "Model Number") == 18
    bus.write_register(2, "LED", 1)
    assert fake.tables[2][25] == 1
    assert bus.read(2, 42, 2).params == bytes((120, 35))
    assert bus.counters.timeouts == 0 and bus.counters.retries == 0


def test_silent_servo_times_out_after_bounded_retries(
    bus: DynamixelBus, fake: FakeServoBus
) -> None:
    fake.silent.add(4)
    with pytest.raises(NoReply) as info:
        bus.ping(4)
    assert info.value.ident == 4 and "id 4" in str(info.value)
    assert bus.counters.timeouts == 2  # first attempt + one retry
    assert bus.counters.retries == 1
    assert bus.counters.failures == 1
    assert len(fake.instructions(Instruction.PING)) == 2
    assert bus.try_ping(2)  # the bus is still usable


def test_a_reply_buffered_past_the_deadline_is_read(
    bus: DynamixelBus, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Descheduled between two reads of one reply, the driver wakes after its deadline
    with the rest of the reply waiting: it is a reply, not a timeout."""
    original = bus._read_available
    rest: list[bytes] = []

    def read_available(wait: float) -> bytes:
        if rest:
            return rest.pop()
        data = original(wait)
        if len(data) > 4:
            rest.append(data[4:])
            time.sleep(3 * TIMEOUT)  # descheduled with the rest in the buffer
            return data[:4]
        return data

    monkeypatch.setattr(bus, "_read_available", read_available)
    assert bus.read_register(2, "Model Number") == 18
    assert bus.counters.timeouts == 0 and bus.counters.retries == 0


def test_dropped_reply_is_retried(bus: DynamixelBus, fake: FakeServoBus) -> None:
    fake.drop_next = 1
    assert bus.read_register(6, "Present Voltage") == 120
    assert (bus.counters.timeouts, bus.counters.retries, bus.counters.failures) == (1, 1, 0)


def test_corrupted_reply_is_counted_and_retried(bus: DynamixelBus, fake: FakeServoBus) -> None:
    fake.corrupt_next = 1
    assert bus.read_register(6, "Present Temperature") == 35
    assert bus.counters.checksum_errors == 1
    assert bus.counters.retries == 1
    assert bus.counters.failures == 0


def test_every_reply_corrupted_fails_naming_the_id(bus: DynamixelBus, fake: FakeServoBus) -> None:
    fake.corrupt_next = 10
    with pytest.raises(NoReply, match="id 6"):
        bus.ping(6)
    assert bus.counters.checksum_errors == 2


def test_garbage_and_stale_bytes(bus: DynamixelBus, fake: FakeServoBus) -> None:
    fake.link.write(b"\x00\x13\xff\x42")  # noise waiting on the line before a request
    # A pty hands bytes over asynchronously: wait until the noise is there.
    assert select.select([bus._fd], [], [], 5.0)[0]
    fake.garbage_before_reply = b"\x55\xff\x00\xff\xff\xff"
    assert bus.read_register(1, "ID") == 1
    assert bus.counters.retries == 0
    assert bus.counters.stale_bytes > 0


def test_late_reply_of_another_id_is_ignored(bus: DynamixelBus, fake: FakeServoBus) -> None:
    fake.garbage_before_reply = dxl.encode_status(9, 0, b"\x01")
    assert bus.read_register(2, "ID") == 2


def test_servo_reporting_a_checksum_error_is_retried(bus: DynamixelBus, fake: FakeServoBus) -> None:
    fake.error_bits[3] = dxl.StatusError.CHECKSUM
    with pytest.raises(NoReply):
        bus.ping(3)
    fake.error_bits[3] = dxl.StatusError.OVERLOAD  # a state, not a failed command
    assert bus.ping(3).error == dxl.StatusError.OVERLOAD
    assert bus.counters.servo_errors == 3


def test_reg_write_action_and_sync_write(bus: DynamixelBus, fake: FakeServoBus) -> None:
    bus.reg_write(5, 30, (600).to_bytes(2, "little"))
    assert fake.tables[5][30:32] != (600).to_bytes(2, "little")
    bus.action()
    assert bus.ping(5)  # ping after a broadcast: the fake has handled the action by then
    assert fake.tables[5][30:32] == (600).to_bytes(2, "little")
    bus.sync_write(30, 2, {1: b"\x10\x02", 2: b"\x20\x02"})
    bus.ping(1)
    assert fake.tables[1][30:32] == b"\x10\x02" and fake.tables[2][30:32] == b"\x20\x02"


def test_unopenable_port_is_a_clear_error() -> None:
    from services.driver.dynamixel_bus import BusError

    with pytest.raises(BusError, match="/nonexistent/tty"):
        DynamixelBus("/nonexistent/tty")


# --- AX18Bank --------------------------------------------------------------------------


def _eeprom_writes(fake: FakeServoBus) -> list[tuple[int, int]]:
    """(id, address) of every WRITE into the EEPROM area (addresses below 24)."""
    out = []
    for p in fake.instructions(Instruction.WRITE):
        address, _data = dxl.decode_write_params(p.params)
        if address < ax18a.register("Torque Enable").address:
            out.append((p.ident, address))
    return out


def test_bank_start_sets_return_delay_and_checks_models(
    model, fake: FakeServoBus, bus: DynamixelBus
) -> None:
    bank = AX18Bank(bus, model)
    report = bank.start()
    assert report.ok and len(report.answering) == 18
    assert all(t[5] == 0 for t in fake.tables.values())  # Return Delay Time
    assert all(t[28] == model.servos.compliance_slope for t in fake.tables.values())
    assert sorted(_eeprom_writes(fake)) == sorted((i, 5) for i in model.servos.ids)
    bank.require_all()


def test_bank_start_writes_eeprom_only_where_it_differs(
    model, fake: FakeServoBus, bus: DynamixelBus
) -> None:
    """A driver in a crash loop must not wear out the EEPROM: the second start (and a
    re-opened port) reads Return Delay Time and leaves it alone when it is already 0."""
    AX18Bank(bus, model).start()
    fake.tables[model.servos.ids[3]][5] = 250  # one servo swapped for a factory-fresh one
    before = len(_eeprom_writes(fake))
    AX18Bank(bus, model).start()
    assert _eeprom_writes(fake)[before:] == [(model.servos.ids[3], 5)]
    AX18Bank(bus, model).start()
    assert len(_eeprom_writes(fake)) == before + 1


def test_bank_reports_silent_and_wrong_model_ids(
    model, fake: FakeServoBus, bus: DynamixelBus
) -> None:
    fake.silent.add(13)
    fake.tables[7][0:2] = (12).to_bytes(2, "little")  # an AX-12A where an AX-18A belongs
    bank = AX18Bank(bus, model)
    report = bank.start()
    assert report.silent == [13]
    assert report.wrong_model == {7: 12}
    with pytest.raises(StartupError) as info:
        bank.require_all()
    text = str(info.value)
    assert "[13]" in text and "id 7 is model 12" in text


def test_poll_returns_si_and_marks_silent_servos(
    model, fake: FakeServoBus, bus: DynamixelBus
) -> None:
    bank = AX18Bank(bus, model)
    bank.start()
    i_femur_fr = 4  # mirrored servo: direction -1
    ident = model.servos.ids[i_femur_fr]
    t = fake.tables[ident]
    t[36:38] = (612).to_bytes(2, "little")
    t[38:40] = (1024 + 100).to_bytes(2, "little")  # CW
    t[40:42] = (512).to_bytes(2, "little")  # CCW
    silent_joint = 9
    fake.silent.add(model.servos.ids[silent_joint])
    fake.error_bits[ident] = dxl.StatusError.OVERLOAD
    r = bank.poll()
    assert r.valid[i_femur_fr] and not r.valid[silent_joint]
    assert sum(r.valid) == 17
    assert math.isclose(r.position[i_femur_fr], -100 * ax18a.RAD_PER_TICK)
    assert math.isclose(r.speed[i_femur_fr], 100 * ax18a.RAD_S_PER_SPEED_UNIT)
    assert math.isclose(r.load[i_femur_fr], -512 / 1023)
    assert r.voltage[0] == pytest.approx(12.0) and r.temperature[0] == 35.0
    assert r.error[i_femur_fr] == dxl.StatusError.OVERLOAD
    assert bank.silent_ids == [model.servos.ids[silent_joint]]
    # Exactly one READ of Torque Limit + the state block (34..43) per servo per poll.
    reads = [p for p in fake.instructions(Instruction.READ) if p.params == bytes((34, 10))]
    assert len(reads) == 17 + 2  # the silent one was tried twice (one retry)


def test_poll_reports_limp_servos(model, fake: FakeServoBus, bus: DynamixelBus) -> None:
    """Torque off, or Torque Limit 0 (the AX after an overload shutdown, with Torque
    Enable still 1), is a limp servo; a goal write turns torque on (as the AX does)."""
    bank = AX18Bank(bus, model)
    bank.start()
    assert bank.poll().limp == [True] * 18  # power-on: torque off
    bank.write_goals([0.0] * 18)
    assert bank.poll().limp == [False] * 18
    ident = model.servos.ids[7]
    fake.tables[ident][34:36] = bytes(2)
    fake.error_bits[ident] = dxl.StatusError.OVERLOAD
    r = bank.poll()
    assert [i for i, x in enumerate(r.limp) if x] == [7]
    assert bank.alarms[7] == dxl.StatusError.OVERLOAD


def test_write_goals_is_one_sync_write(model, fake: FakeServoBus, bus: DynamixelBus) -> None:
    bank = AX18Bank(bus, model)
    bank.start()
    bus.ping(1)  # the start-up SYNC_WRITE (compliance) has been handled
    before = len(fake.instructions(Instruction.SYNC_WRITE))
    goals = [0.1 * (i % 3) - 0.1 for i in range(18)]
    speeds = [2.0] * 18
    bank.write_goals(goals, speeds)
    bus.ping(1)  # the fake has handled everything sent before this answer
    syncs = fake.instructions(Instruction.SYNC_WRITE)[before:]
    assert len(syncs) == 1
    address, n, per_id = dxl.decode_sync_write_params(syncs[0].params)
    assert (address, n, len(per_id)) == (30, 4, 18)
    for i, ident in enumerate(model.servos.ids):
        ticks = int.from_bytes(fake.tables[ident][30:32], "little")
        assert abs(ax18a.ticks_to_joint(model, i, ticks) - goals[i]) <= ax18a.RAD_PER_TICK
        speed = int.from_bytes(fake.tables[ident][32:34], "little")
        assert speed == ax18a.speed_to_moving_speed(2.0)
    bank.write_goals(goals)  # no speeds: the speed limit, never 0 (the AX's full speed)
    bus.ping(1)
    limit = ax18a.speed_to_moving_speed(model.safety.joint_speed_max)
    assert 0 < limit < ax18a.speed_to_moving_speed(model.servos.no_load_speed)
    assert all(int.from_bytes(t[32:34], "little") == limit for t in fake.tables.values())
    with pytest.raises(ValueError):
        bank.goal_data([math.radians(170)] * 18)


def test_hold_and_torque(model, fake: FakeServoBus, bus: DynamixelBus) -> None:
    bank = AX18Bank(bus, model)
    bank.start()
    for ident, t in fake.tables.items():
        t[36:38] = (500 + ident).to_bytes(2, "little")
    bank.poll()
    held = bank.hold()
    bus.ping(1)
    assert len(held) == 18
    assert all(t[30:32] == t[36:38] for t in fake.tables.values())
    limit = ax18a.speed_to_moving_speed(model.safety.joint_speed_max)
    assert all(int.from_bytes(t[32:34], "little") == limit for t in fake.tables.values())
    result = bank.torque(True)  # read back from every servo
    assert result.unconfirmed == [] and result.alarmed == []
    assert all(t[24] == 1 for t in fake.tables.values())
    fake.silent.add(5)
    assert bank.torque(False).unconfirmed == [5]
    assert all(t[24] == 0 for i, t in fake.tables.items() if i != 5)


def test_torque_on_rearms_servos_after_an_alarm(
    model, fake: FakeServoBus, bus: DynamixelBus
) -> None:
    """After an overload shutdown Torque Limit is 0: torque on writes it back to Max
    Torque and says which servos still report an alarm."""
    bank = AX18Bank(bus, model)
    bank.start()
    bank.torque(True)
    a, b = model.servos.ids[2], model.servos.ids[11]
    for ident in (a, b):
        fake.tables[ident][34:36] = bytes(2)
        fake.error_bits[ident] = dxl.StatusError.OVERLOAD
    assert [i for i, x in enumerate(bank.poll().limp) if x] == [2, 11]
    fake.error_bits[a] = 0  # a's cause is gone; b is still overloaded
    result = bank.torque(True)
    assert result.unconfirmed == [] and result.alarmed == [b]
    assert fake.tables[a][34:36] == fake.tables[a][14:16]  # Torque Limit = Max Torque
    assert bank.alarms[2] == 0 and bank.alarms[11] == dxl.StatusError.OVERLOAD
    assert [i for i, x in enumerate(bank.poll().limp) if x] == []


def test_poll_is_stamped_when_its_positions_were_read(
    model, fake: FakeServoBus, bus: DynamixelBus, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A poll's time is the mean arrival of its replies, not when the poll returned: a
    host that deschedules the driver after the last reply must not shift the stamp (leg
    odometry pairs the motion read across two polls with their stamps' difference)."""
    bank = AX18Bank(bus, model)
    bank.start()
    arrivals: list[float] = []
    real = time.monotonic
    original = bus.read_each

    def read_each(*args, **kwargs):
        for status in original(*args, **kwargs):
            arrivals.append(real())
            yield status
        time.sleep(0.05)  # descheduled after the last reply

    monkeypatch.setattr(bus, "read_each", read_each)
    t0 = real()
    r = bank.poll()
    t1 = real()
    assert t1 - t0 >= 0.05
    assert len(arrivals) == 18
    assert arrivals[0] - 0.001 <= r.t <= arrivals[-1] + 0.001
    assert r.t == pytest.approx(sum(arrivals) / 18, abs=0.002)
