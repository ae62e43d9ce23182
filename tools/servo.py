"""``hexapod servo --port DEV``: find, set up and calibrate the AX-18A servos (board side).

Commands::

    scan [--ids 1-18] [--json]       every servo that answers: id, model, firmware, baud,
                                     return delay, voltage, temperature, torque, alarms
    set-id NEW [--id OLD]            renumber the one servo on the bus
    set-baud BPS [--id OLD]          change the one servo's baud rate
    torque on|off [--id N ...]       (default: every servo that answers)
    read --id N NAME [--json]        one control-table register by its e-manual name
    write --id N NAME VALUE          one register, range-checked and read back
    registers                        the AX-18A control table
    calibrate [--robot R] [--yes]    measure the joint offsets in the reference pose and
                                     write var/calibration/R.toml

The bus work is :mod:`tools.servo_ops` (the project's own Protocol 1.0 code:
services/driver/dynamixel_bus.py, which waits in ``select`` rather than spinning like
the ROBOTIS SDK); this module only parses, prompts and prints. Run it with the driver
stopped: one program owns a serial port at a time.

Standard library + pyserial only (runs on the PandaBoard).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from common import calibration
from common.model import ModelError, load_model
from common.paths import robot_help
from common.protocol import ax18a
from common.protocol.dynamixel import MAX_ID
from services.driver.dynamixel_bus import DEFAULT_BAUD, BusError, DynamixelBus
from tools import servo_ops
from tools.servo_ops import ServoToolError

SCAN_TIMEOUT = 0.01  # s per PING: an AX answers within 0.5 ms at 1 Mbps (return delay 0-500 µs)

REFERENCE_POSE = """\
Reference pose: every joint at 0 (the zero of the joint angles, DESIGN.md §3).
  - Lift the robot onto a stand so that no foot touches anything: torque goes off.
  - Put each leg straight out along its coxa direction (front legs at 45° to the body's
    long axis, middle legs square to it, rear legs at 135°), femur and tibia in one
    straight line, the whole leg horizontal.
Why this pose: it is where every joint angle is 0 by definition, so each offset is read
directly (no inverse kinematics, link lengths or body height enter the measurement);
each joint can be checked on its own with a straight edge, a square and a level; and
on a stand with torque off no servo carries load, so the servos' compliance does not
bend the measurement (standing on the floor, every joint sags under the body's weight).
"""


# --- prompts (the guided part's I/O lives here) ----------------------------------------


class Prompter:
    """Questions to the person at the robot; with ``assume_yes`` every answer is yes."""

    def __init__(self, assume_yes: bool, out: TextIO,
                 read: Callable[[str], str] = input) -> None:
        self.assume_yes = assume_yes
        self.out = out
        self._read = read

    def confirm(self, question: str) -> bool:
        if self.assume_yes:
            print(f"{question} [y/N] yes (--yes)", file=self.out, flush=True)
            return True
        try:
            answer = self._read(f"{question} [y/N] ")
        except EOFError:
            print("\nno answer (not a terminal?): use --yes to run unattended", file=self.out)
            return False
        return answer.strip().lower() in ("y", "yes")

    def wait(self, instruction: str) -> bool:
        """Wait for Enter; False if the input ended."""
        if self.assume_yes:
            print(f"{instruction} (--yes: not waiting)", file=self.out, flush=True)
            return True
        try:
            self._read(f"{instruction} Press Enter when done. ")
        except EOFError:
            print("\nno answer (not a terminal?): use --yes to run unattended", file=self.out)
            return False
        return True


# --- commands -------------------------------------------------------------------------


def _ids(text: str) -> list[int]:
    """``1-18``, ``1,3,5`` or a mix → ids."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected ids like 1-18 or 1,3,5, got {text!r}"
                                             ) from None
        if not 0 <= a <= b <= MAX_ID:
            raise argparse.ArgumentTypeError(f"ids must lie within 0..{MAX_ID}: {part!r}")
        out.extend(range(a, b + 1))
    if not out:
        raise argparse.ArgumentTypeError("no ids given")
    return sorted(set(out))


def cmd_scan(args: argparse.Namespace, bus: DynamixelBus, out: TextIO) -> int:
    result = servo_ops.scan(bus, args.ids or servo_ops.ALL_IDS)
    if args.json:
        print(json.dumps([s.as_dict() for s in result.servos]), file=out)
        return 0
    if not result.servos:
        print(f"no servo answers on {args.port} at {args.baud} bps", file=out)
    else:
        print(f"{'id':>3}  {'model':>5}  {'fw':>3}  {'baud':>8}  {'delay':>7}  {'volt':>6}  "
              f"{'temp':>5}  {'torque':>6}  {'pos':>4}  alarms / errors", file=out)
        for s in result.servos:
            print(f"{s.id:>3}  {s.model_number:>5}  {s.firmware:>3}  {s.baud:>8.0f}  "
                  f"{s.return_delay_us:>4.0f} µs  {s.voltage:>4.1f} V  {s.temperature:>3.0f} °C"
                  f"  {'on' if s.torque_enable else 'off':>6}  {s.present_position:>4}  "
                  f"{', '.join(s.errors) or '-'}", file=out)
        print(f"{len(result.servos)} servo(s) on {args.port} at {args.baud} bps", file=out)
    if result.garbled:
        print(f"warning: garbled answers from id(s) {result.garbled} (two servos with one id?)",
              file=out)
    return 0


def cmd_set_id(args: argparse.Namespace, bus: DynamixelBus, out: TextIO) -> int:
    old, new = servo_ops.set_id(bus, args.new_id, args.id)
    print(f"id {old} is now id {new}" if old != new else f"the servo already has id {new}",
          file=out)
    return 0


def cmd_set_baud(args: argparse.Namespace, bus: DynamixelBus, out: TextIO) -> int:
    ident, value = servo_ops.set_baud(bus, args.bps, args.id)
    print(f"id {ident}: Baud Rate {value} ({servo_ops.register_baud(value):.0f} bps); it "
          f"answers at {args.bps} bps from now on (the driver's --baud must match)", file=out)
    # Check it from the new rate: the servo stops answering at the old one.
    bus.close()
    try:
        with DynamixelBus(args.port, args.bps, args.timeout, args.retries) as again:
            ok = again.try_ping(ident)
    except BusError as exc:
        print(f"could not re-open {args.port} at {args.bps} bps to check: {exc}", file=out)
        return 0
    print(f"id {ident} answers at {args.bps} bps" if ok else
          f"warning: id {ident} does not answer at {args.bps} bps (adapter rate?)", file=out)
    return 0


def cmd_torque(args: argparse.Namespace, bus: DynamixelBus, out: TextIO) -> int:
    ids = args.id or servo_ops.scan(bus).ids
    if not ids:
        raise ServoToolError("no servo answers")
    results = servo_ops.torque(bus, ids, args.state == "on")
    failed = [r for r in results if r.error]
    for r in results:
        state = "?" if r.enabled is None else ("on" if r.enabled else "off")
        limit = "" if r.torque_limit is None else f", Torque Limit {r.torque_limit}"
        print(f"id {r.id}: torque {state}{limit}{'  (' + r.error + ')' if r.error else ''}",
              file=out)
    return 1 if failed else 0


def cmd_read(args: argparse.Namespace, bus: DynamixelBus, out: TextIO) -> int:
    reg, value = servo_ops.read_register(bus, args.id, args.name)
    if args.json:
        print(json.dumps({"id": args.id, "name": reg.name, "address": reg.address,
                          "value": value}), file=out)
        return 0
    unit = servo_ops.describe_value(reg, value)
    print(f"id {args.id} {reg.name} (address {reg.address}) = {value}"
          f"{'  (' + unit + ')' if unit else ''}", file=out)
    return 0


def cmd_write(args: argparse.Namespace, bus: DynamixelBus, out: TextIO) -> int:
    model = load_model(args.robot) if args.robot else None
    reg, back = servo_ops.write_register(bus, args.id, args.name, args.value, model)
    unit = servo_ops.describe_value(reg, back)
    print(f"id {args.id} {reg.name} = {back}{'  (' + unit + ')' if unit else ''} (read back)",
          file=out)
    return 0


def cmd_registers(out: TextIO) -> int:
    print(f"{'address':>7}  {'size':>4}  {'access':>6}  {'area':>6}  {'range':>10}  name",
          file=out)
    for r in ax18a.CONTROL_TABLE:
        print(f"{r.address:>7}  {r.size:>4}  {r.access:>6}  {r.area:>6}  "
              f"{f'{r.lo}..{r.hi}':>10}  {r.name}", file=out)
    return 0


def cmd_calibrate(args: argparse.Namespace, bus: DynamixelBus, out: TextIO,
                  ask: Prompter) -> int:
    model = load_model(args.model or args.robot)
    robot = args.robot
    path = Path(args.out) if args.out else calibration.default_path(robot)
    ids = list(model.servos.ids)
    print(REFERENCE_POSE, file=out)
    problems = servo_ops.check_robot_servos(bus, model)
    if problems:
        raise ServoToolError("the servos of " + model.name + " are not all there: "
                             + "; ".join(problems))
    if not ask.confirm("Is the robot on a stand, every foot free? Torque goes off on all "
                       f"{len(ids)} servos"):
        print("calibration abandoned: nothing written", file=out)
        return 1
    off = servo_ops.torque(bus, ids, False)
    still_on = [r.id for r in off if r.enabled is not False]
    if still_on:
        raise ServoToolError(f"torque did not go off on id(s) {still_on}")
    print(f"torque off on all {len(ids)} servos", file=out)
    while True:
        if not ask.wait("Put every leg in the reference pose and let go."):
            print("calibration abandoned: nothing written", file=out)
            return 1
        sample = servo_ops.sample_positions(bus, ids, args.samples)
        if sample.silent:
            raise ServoToolError(f"id(s) {sample.silent} stopped answering")
        moving = sample.unsteady()
        if not moving:
            break
        names = ", ".join(f"{calibration.joint_label(i)} (id {ids[i]}, ±{sample.spread[i]} "
                          "ticks)" for i in moving)
        print(f"still moving: {names}", file=out)
        if ask.assume_yes or not ask.confirm("Measure again?"):
            raise ServoToolError("the legs did not hold still; nothing written")
    created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    cal = calibration.from_measurement(model, robot, sample.ticks, created=created,
                                       port=args.port)
    print(f"{'joint':<20} {'id':>3} {'ticks':>5} {'offset':>9}", file=out)
    for i, ident in enumerate(ids):
        print(f"{calibration.joint_label(i):<20} {ident:>3} {sample.ticks[i]:>5} "
              f"{cal.offset_deg[i]:>+8.2f}°", file=out)
    for warning in calibration.unreachable(model, cal):
        print(f"warning: {warning}", file=out)
    if path.exists():
        try:
            old = calibration.load_calibration(path, model, robot).hash
        except calibration.CalibrationError:
            old = "unreadable"
        print(f"{path} exists (hash {old}): it will be replaced", file=out)
    if not ask.confirm(f"Write {path}?"):
        print("calibration not written", file=out)
        return 1
    calibration.save(cal, path)
    print(f"calibration written: {path} (hash {cal.hash}); restart the driver and the "
          "kinematics service to use it (copy the file to the laptop's var/calibration/ "
          "too)", file=out)
    return 0


# --- the command line -------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hexapod servo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", required=True, metavar="DEV", help="the servo bus (/dev/ttyUSB0)")
    p.add_argument("--baud", type=int, default=DEFAULT_BAUD,
                   help=f"bus baud rate (default {DEFAULT_BAUD}, the AX-18A's factory rate)")
    p.add_argument("--timeout", type=float, default=SCAN_TIMEOUT, metavar="S",
                   help=f"reply timeout per attempt (default {SCAN_TIMEOUT} s)")
    p.add_argument("--retries", type=int, default=1, help="retries per transaction (default 1)")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("scan", help="list every servo that answers")
    s.add_argument("--ids", type=_ids, default=None, help="ids to try (default 0-253)")
    s.add_argument("--json", action="store_true", help="a JSON list of {id, model_number, ...}")

    s = sub.add_parser("set-id", help="renumber the one servo on the bus")
    s.add_argument("new_id", type=int, metavar="NEW")
    s.add_argument("--id", type=int, default=None, help="refuse unless it has this id now")

    s = sub.add_parser("set-baud", help="change the one servo's baud rate")
    s.add_argument("bps", type=int, metavar="BPS",
                   help=f"one of {', '.join(str(b) for b in servo_ops.BAUD_RATES)}")
    s.add_argument("--id", type=int, default=None, help="refuse unless it has this id now")

    s = sub.add_parser("torque", help="torque on or off")
    s.add_argument("state", choices=["on", "off"])
    s.add_argument("--id", type=int, action="append", default=None,
                   help="this servo (repeatable; default: every servo that answers)")

    s = sub.add_parser("read", help="read one register by name")
    s.add_argument("--id", type=int, required=True)
    s.add_argument("name", metavar="NAME", help='e-manual name, e.g. "Return Delay Time"')
    s.add_argument("--json", action="store_true")

    s = sub.add_parser("write", help="write one register by name (checked, read back)")
    s.add_argument("--id", type=int, required=True)
    s.add_argument("name", metavar="NAME")
    s.add_argument("value", type=int, metavar="VALUE")
    s.add_argument("--robot", default=None,
                   help="also keep a Goal Position inside this robot's safe joint range "
                        f"({robot_help()})")

    sub.add_parser("registers", help="the AX-18A control table")

    s = sub.add_parser("calibrate", help="measure joint offsets in the reference pose")
    s.add_argument("--robot", default=os.environ.get("HEXAPOD_ROBOT", "phantomx"),
                   help="the robot (names the calibration file and, by default, the model)")
    s.add_argument("--model", default=None, help=f"{robot_help()} (default: --robot)")
    s.add_argument("--out", default=None, metavar="FILE",
                   help="where to write (default var/calibration/ROBOT.toml: var/ is "
                        "$HEXAPOD_HOME/var when set, else a checkout's, else the user's "
                        "data directory)")
    s.add_argument("--samples", type=int, default=5,
                   help="readings per servo, median taken (default 5)")
    s.add_argument("--yes", action="store_true",
                   help="answer yes to every question and do not wait (unattended)")
    return p


def main(argv: list[str] | None = None, out: TextIO | None = None,
         read: Callable[[str], str] = input) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    out = out if out is not None else sys.stdout
    if args.command == "registers":
        return cmd_registers(out)
    if not (0 < args.timeout <= 1):
        print("hexapod servo: --timeout: expected (0, 1] s", file=sys.stderr)
        return 2
    if not 0 <= args.retries <= 10:
        print("hexapod servo: --retries: expected 0..10", file=sys.stderr)
        return 2
    try:
        bus = DynamixelBus(args.port, args.baud, args.timeout, args.retries)
    except BusError as exc:
        print(f"hexapod servo: {exc}", file=sys.stderr)
        return 1
    commands: dict[str, Callable[..., int]] = {
        "scan": cmd_scan, "set-id": cmd_set_id, "set-baud": cmd_set_baud,
        "torque": cmd_torque, "read": cmd_read, "write": cmd_write,
    }
    try:
        if args.command == "calibrate":
            return cmd_calibrate(args, bus, out, Prompter(args.yes, out, read))
        return commands[args.command](args, bus, out)
    except (ServoToolError, BusError, ModelError, calibration.CalibrationError) as exc:
        print(f"hexapod servo {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\nhexapod servo {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        bus.close()


if __name__ == "__main__":
    sys.exit(main())
