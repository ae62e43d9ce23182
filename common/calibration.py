"""A robot's servo calibration: per-joint offsets measured on the assembled robot.

Kept apart from the robot model (``common/robots/*.toml`` describes every PhantomX of a
kind; a calibration describes one robot, its horns and brackets as assembled). The file
is ``var/calibration/<robot>.toml`` (under ``$HEXAPOD_HOME/var`` when that is set),
written by ``hexapod servo calibrate`` and read by the driver and the kinematics
service. Its offsets *replace* the model's ``servos.offset_deg`` in::

    joint = direction * servo_angle + offset,   servo_angle = (ticks - 512) * 300° / 1023

so the measurement does not depend on whatever offsets the model file carries.

The reference pose is the zero of the joint angles (DESIGN.md §3, thesis eq. 4.5–4.7):
every leg stretched straight out and horizontal along its coxa direction, body on a
stand, torque off. A servo reading ``s`` there has ``offset = 0 - direction * s``.

:func:`calibration_hash` is what the kinematics description (``calibration_hash``) and
the driver status carry, so a client can tell which calibration each side runs with.

Pure standard library (the board-side driver loads it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common import paths
from common.model import JOINT_NAMES, LEG_NAMES, N_JOINTS, RobotModel
from common.protocol.ax18a import RANGE_DEG, TICKS_CENTRE, TICKS_MAX

HOME_ENV = paths.HOME_ENV
FORMAT_VERSION = 1
POSES = ("zero",)  # the reference poses a calibration may be measured in (module doc)
OFFSET_MAX_DEG = 150.0  # the AX-18A turns ±150° about its centre
DECIMALS = 4  # offsets are stored (and hashed) to 1e-4° (a tick is 0.29°)
# "none" turns calibration off; anything else names a file (see :func:`resolve`).
NONE = "none"

_TOP_KEYS = {"version", "robot", "model", "pose", "created", "port", "servos"}
_SERVO_KEYS = {"ids", "direction", "offset_deg", "present_ticks"}


class CalibrationError(ValueError):
    """A calibration file that is missing, malformed, or made for another robot."""


@dataclass(frozen=True)
class Calibration:
    """Offsets of one robot's 18 servos (index 3*leg + joint), degrees as stored."""

    robot: str  # the robot instance the offsets were measured on
    model: str  # the model file whose ids and directions they go with
    ids: tuple[int, ...]
    direction: tuple[int, ...]
    offset_deg: tuple[float, ...]
    pose: str = "zero"
    created: str = ""
    port: str = ""
    present_ticks: tuple[int, ...] = ()  # what was measured (for the record)
    source: str = ""  # the file it was read from

    @property
    def offsets(self) -> tuple[float, ...]:
        """Offsets in rad."""
        return tuple(math.radians(d) for d in self.offset_deg)

    @property
    def hash(self) -> str:
        return calibration_hash(self)


def calibration_hash(cal: Calibration) -> str:
    """16 hex digits over what changes the joint angles (robot, ids, directions, offsets):
    comments, dates and the port do not change it."""
    payload = {"robot": cal.robot, "ids": list(cal.ids), "direction": list(cal.direction),
               "offset_deg": [round(d, DECIMALS) for d in cal.offset_deg]}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- where it lives -----------------------------------------------------------------------


def var_dir() -> Path:
    """``$HEXAPOD_HOME/var`` if set, else the checkout's ``var/``, else the user's data
    directory (:func:`common.paths.var_dir`)."""
    return paths.var_dir()


def default_path(robot: str) -> Path:
    return var_dir() / "calibration" / f"{robot}.toml"


def resolve(option: str | None, robot: str, model: RobotModel) -> Calibration | None:
    """The calibration a service runs with.

    ``option`` is a service's ``--calibration``: ``None`` (not given) loads
    :func:`default_path` if that file exists and runs uncalibrated otherwise; ``"none"``
    runs uncalibrated whatever exists (the simulator is assembled exactly); anything else
    is a file that must exist.
    """
    if option is not None and option.strip().lower() == NONE:
        return None
    if option is None:
        path = default_path(robot)
        if not path.exists():
            return None
    else:
        path = Path(option)
    return load_calibration(path, model, robot)


# --- reading ------------------------------------------------------------------------------


def load_calibration(path: str | Path, model: RobotModel, robot: str | None = None
                     ) -> Calibration:
    """Read and validate a calibration for ``model`` (and the instance ``robot``)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"calibration file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML: {exc}") from None
    try:
        cal = calibration_from_dict(raw, source=str(path))
        check_against(cal, model, robot)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from None
    return cal


def calibration_from_dict(raw: dict[str, Any], source: str = "") -> Calibration:
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise CalibrationError(f"unknown key(s) {', '.join(unknown)}")
    version = raw.get("version")
    if version != FORMAT_VERSION:
        raise CalibrationError(f"version: expected {FORMAT_VERSION}, got {version!r}")
    robot = _string(raw, "robot")
    model = _string(raw, "model")
    pose = _string(raw, "pose")
    if pose not in POSES:
        raise CalibrationError(f"pose: expected one of {list(POSES)}, got {pose!r}")
    servos = raw.get("servos")
    if not isinstance(servos, dict):
        raise CalibrationError("servos: missing table")
    unknown = sorted(set(servos) - _SERVO_KEYS)
    if unknown:
        raise CalibrationError(f"servos: unknown key(s) {', '.join(unknown)}")
    ids = _ints(servos, "ids", 0, 253)
    if len(set(ids)) != N_JOINTS:
        raise CalibrationError("servos.ids: ids must be unique")
    direction = _ints(servos, "direction", -1, 1)
    if any(d == 0 for d in direction):
        raise CalibrationError("servos.direction: each entry must be +1 or -1")
    offsets = servos.get("offset_deg")
    if not isinstance(offsets, list) or len(offsets) != N_JOINTS:
        raise CalibrationError(f"servos.offset_deg: expected {N_JOINTS} numbers")
    out = []
    for i, v in enumerate(offsets):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise CalibrationError(f"servos.offset_deg[{i}]: expected a finite number, got {v!r}")
        if abs(v) > OFFSET_MAX_DEG:
            raise CalibrationError(f"servos.offset_deg[{i}] ({joint_label(i)}): {v}° is beyond "
                                   f"the servo's ±{OFFSET_MAX_DEG:g}°")
        out.append(round(float(v), DECIMALS))
    ticks: tuple[int, ...] = ()
    if "present_ticks" in servos:
        ticks = _ints(servos, "present_ticks", 0, 1023)
    return Calibration(robot=robot, model=model, ids=ids, direction=direction,
                       offset_deg=tuple(out), pose=pose,
                       created=_string(raw, "created", required=False),
                       port=_string(raw, "port", required=False),
                       present_ticks=ticks, source=source)


def check_against(cal: Calibration, model: RobotModel, robot: str | None = None) -> None:
    """A calibration goes with one robot and the ids and directions of its model."""
    want = robot if robot is not None else model.name
    if cal.robot != want:
        raise CalibrationError(f"robot: measured on {cal.robot!r}, not on {want!r}")
    if cal.ids != tuple(model.servos.ids):
        raise CalibrationError(f"servos.ids: {list(cal.ids)} are not the ids of model "
                               f"{model.name} ({list(model.servos.ids)})")
    if cal.direction != tuple(model.servos.direction):
        raise CalibrationError(f"servos.direction: not the directions of model {model.name}: "
                               "the offsets were measured for another mounting")


def apply(model: RobotModel, cal: Calibration | None) -> RobotModel:
    """The model with the calibration's offsets in place of its own (None: as it is)."""
    if cal is None:
        return model
    check_against(cal, model, cal.robot)
    servos = dataclasses.replace(model.servos, offset=cal.offsets)
    return dataclasses.replace(model, servos=servos)


# --- measuring ----------------------------------------------------------------------------


def from_measurement(model: RobotModel, robot: str, ticks: list[int] | tuple[int, ...],
                     created: str = "", port: str = "") -> Calibration:
    """The offsets that make every joint read 0 where it stands (the reference pose).

    ``ticks[i]`` is joint ``i``'s Present Position in the reference pose:
    ``0 = direction * servo_angle(ticks) + offset``, so ``offset = -direction * servo_angle``.
    """
    if len(ticks) != N_JOINTS:
        raise CalibrationError(f"expected {N_JOINTS} positions, got {len(ticks)}")
    offsets = []
    for i, t in enumerate(ticks):
        if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t <= TICKS_MAX:
            raise CalibrationError(f"{joint_label(i)}: position {t!r} is not a tick 0..1023")
        servo_deg = (t - TICKS_CENTRE) * RANGE_DEG / TICKS_MAX
        offsets.append(round(-model.servos.direction[i] * servo_deg, DECIMALS) + 0.0)
    return Calibration(robot=robot, model=model.name, ids=tuple(model.servos.ids),
                       direction=tuple(model.servos.direction), offset_deg=tuple(offsets),
                       pose="zero", created=created, port=port, present_ticks=tuple(ticks))


def unreachable(model: RobotModel, cal: Calibration) -> list[str]:
    """Joints whose safe range (``[safety]`` of the model) the servo cannot cover with
    these offsets: the envelope allows goals there that no tick can express."""
    out = []
    for i, (lo, hi) in enumerate(model.safety.joint_ranges):
        d, off = model.servos.direction[i], math.radians(cal.offset_deg[i])
        ends = [math.degrees(d * (q - off)) for q in (lo, hi)]
        worst = max(abs(e) for e in ends)
        if worst > OFFSET_MAX_DEG + 1e-6:
            out.append(f"{joint_label(i)} (id {model.servos.ids[i]}): its safe range "
                       f"[{math.degrees(lo):g}°, {math.degrees(hi):g}°] needs servo angles "
                       f"up to {worst:.1f}°, beyond the servo's ±{OFFSET_MAX_DEG:g}°")
    return out


# --- writing ------------------------------------------------------------------------------


def joint_label(i: int) -> str:
    return f"{LEG_NAMES[i // 3]} {JOINT_NAMES[i % 3]}"


def to_toml(cal: Calibration) -> str:
    """The file text: comments say what the numbers are; :func:`load_calibration` reads it."""

    def row(values: tuple[Any, ...], fmt: str) -> str:
        legs = [", ".join(fmt.format(v) for v in values[k:k + 3]) for k in range(0, N_JOINTS, 3)]
        return "[\n" + ",\n".join(f"    {leg}" for leg in legs) + ",\n]"

    lines = [
        f"# Servo calibration of robot {cal.robot!r} (model {cal.model}), written by",
        "# `hexapod servo calibrate`. Reference pose: every joint at 0 (DESIGN.md §3): each",
        "# leg stretched straight out, horizontal, along its coxa direction.",
        "# joint = direction * servo_angle + offset; these offsets replace the model's",
        "# servos.offset_deg. Rows: legs in the order front_left, front_right, middle_left,",
        "# middle_right, rear_left, rear_right; columns coxa, femur, tibia.",
        f"version = {FORMAT_VERSION}",
        f"robot = {json.dumps(cal.robot)}",
        f"model = {json.dumps(cal.model)}",
        f"pose = {json.dumps(cal.pose)}",
        f"created = {json.dumps(cal.created)}",
        f"port = {json.dumps(cal.port)}",
        "",
        "[servos]",
        f"ids = {row(cal.ids, '{:d}')}",
        f"direction = {row(cal.direction, '{:d}')}",
        f"offset_deg = {row(cal.offset_deg, '{:.' + str(DECIMALS) + 'f}')}",
    ]
    if cal.present_ticks:
        lines.append("# Present Position (ticks) of each servo in the reference pose.")
        lines.append(f"present_ticks = {row(cal.present_ticks, '{:d}')}")
    return "\n".join(lines) + "\n"


def save(cal: Calibration, path: str | Path) -> Path:
    """Write atomically (a crash leaves the old file or the new one, never half of one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(to_toml(cal), encoding="utf-8")
    tmp.replace(path)
    return path


# --- field readers ------------------------------------------------------------------------


def _string(raw: dict[str, Any], key: str, required: bool = True) -> str:
    v = raw.get(key)
    if v is None and not required:
        return ""
    if not isinstance(v, str) or (required and not v):
        raise CalibrationError(f"{key}: expected a non-empty string, got {v!r}")
    return v


def _ints(raw: dict[str, Any], key: str, lo: int, hi: int) -> tuple[int, ...]:
    v = raw.get(key)
    if not isinstance(v, list) or len(v) != N_JOINTS:
        raise CalibrationError(f"servos.{key}: expected {N_JOINTS} integers")
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
            raise CalibrationError(f"servos.{key}[{i}]: expected an integer {lo}..{hi}, "
                                   f"got {x!r}")
    return tuple(v)
