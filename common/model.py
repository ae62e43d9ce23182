"""The robot model: link lengths, coxa mounts, limits, constraints, servos.

Loaded from a TOML file in ``common/robots/`` (or any path) and validated at load:
a missing or nonsensical field raises :class:`ModelError` naming the field, and so does
a key the loader does not know (a typo would otherwise leave a default in force). Values
are converted to SI (metres, radians, kilograms) here, once; the file keeps the
thesis's mm/deg where the key says so.

Pure Python (no numpy): the board-side driver imports this module.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

LEG_NAMES: tuple[str, ...] = (
    "front_left",
    "front_right",
    "middle_left",
    "middle_right",
    "rear_left",
    "rear_right",
)
JOINT_NAMES: tuple[str, ...] = ("coxa", "femur", "tibia")
N_LEGS = 6
N_JOINTS = 18

ROBOTS_DIR = Path(__file__).with_name("robots")


class ModelError(ValueError):
    """A robot model file is missing a field or has a nonsensical value."""


@dataclass(frozen=True)
class Links:
    coxa: float  # m
    femur: float  # m
    tibia: float  # m


@dataclass(frozen=True)
class Constraints:
    """Task-space constraints of thesis §6.6.1 (SI units)."""

    tip_box: tuple[float, float, float]  # half-widths (x_b, y_b, z_b), m (eq. 6.4)
    body_height: tuple[float, float]  # (d_l, d_h) for d_p^z, m (eq. 6.5)
    orientation: tuple[float, float]  # (sigma_l, sigma_h) for roll and pitch, rad (eq. 6.6)
    min_support_margin: float  # m; CoM projection this far inside the polygon (§5.1)


@dataclass(frozen=True)
class CriticalBand:
    """Margins inside the stable set that make a state critical (thesis §6.8)."""

    tip_margin: float  # m (eq. 6.8)
    orientation_margin: float  # rad
    body_height_margin: float  # m
    support_margin: float  # m


@dataclass(frozen=True)
class Servos:
    ids: tuple[int, ...]  # 18 Dynamixel ids, index 3*leg + joint
    direction: tuple[int, ...]  # +1 / -1
    offset: tuple[float, ...]  # rad
    model_number: int
    stall_torque: float  # N·m
    no_load_speed: float  # rad/s
    compliance_slope: int
    compliance_margin: int


@dataclass(frozen=True)
class Masses:
    body: float  # kg
    coxa: float
    femur: float
    tibia: float
    body_size: tuple[float, float, float]  # m

    @property
    def total(self) -> float:
        return self.body + N_LEGS * (self.coxa + self.femur + self.tibia)


@dataclass(frozen=True)
class Safety:
    """The driver's safety envelope (common/envelope.py), SI units."""

    joint_ranges: tuple[tuple[float, float], ...]  # 18 × (lo, hi), rad: within the servos'
    joint_speed_max: float  # rad/s: v_max of every command (and the stabiliser's, gait's)
    slew_dt_cap: float  # s: the longest dt a command's step may use
    slew_tolerance: float  # rad: quantisation and timing slack on top of v_max · dt
    leg_clearance: float  # m: between the centre lines of neighbouring legs' links


@dataclass(frozen=True)
class SimParams:
    """Physics of the simulated robot (services/sim), SI units; ``[sim]`` of the model file.

    Only the simulator reads these (docs/SIMULATION.md: each value with its source or the
    sweep that stands in for one); a real robot has its own physics.
    """

    overload_time: float  # s the output sits at its Torque Limit before the overload alarm
    gear_ratio: float
    rotor_inertia: float  # kg·m² at the motor shaft
    gear_damping: float  # N·m·s/rad at the joint
    gear_friction: float  # N·m at the joint
    floor_friction: float  # μ foot–floor
    plate_size: tuple[float, float, float]  # m: the metal plate's edges
    plate_friction: float  # μ foot–plate of the fixed plate
    free_plate_friction: float  # μ foot–plate of the free plate
    plate_floor_friction: float  # μ plate–floor of the free plate
    plate_mass: float  # kg, the free plate
    payload: float  # kg at the body's CoM

    @property
    def armature(self) -> float:
        """The rotor's inertia reflected to the joint, kg·m² (J · n²)."""
        return self.rotor_inertia * self.gear_ratio**2


@dataclass(frozen=True)
class TerrainParams:
    """How the gait walks slopes (``[terrain]`` of the model file), SI units.

    The least-tilt rule: the body is kept level while the ground's inclination is within
    ``level_slope`` (along x: up and down a slope; along y: across it) — the steepest
    ground over which a level body keeps ``swing_clearance`` of swing lift with every
    stance tip in its tip box and reachable (experiments/workspace.py ``level_slope``);
    beyond it the body tilts up the slope by the least angle that brings the ground in B
    back to ``level_slope``, up to the slope ``max_slope``. That tilt is a deliberately
    relaxed orientation constraint (eq. 6.6): the monitor's bound moves with it, never by
    more than :attr:`max_tilt`.
    """

    level_slope: tuple[float, float] = (0.0, 0.0)  # rad, along x and along y
    max_slope: float = 0.0  # rad: the steepest slope the body tilts for
    swing_clearance: float = 0.015  # m of swing lift the rule keeps

    @property
    def max_tilt(self) -> tuple[float, float]:
        """The largest deliberate tilt (rad) about y (pitch) and about x (roll)."""
        return (max(0.0, self.max_slope - self.level_slope[0]),
                max(0.0, self.max_slope - self.level_slope[1]))

    def least_tilt(self, slope_x: float, slope_y: float) -> tuple[float, float]:
        """(roll, pitch) of the body (rad, REP 103: pitch < 0 is nose up) for ground rising
        at ``slope_x`` along the body's heading and ``slope_y`` to its left (rad, in the
        level frame): the least tilt the rule allows, zero within the level slope."""
        tx, ty = self.max_tilt
        up_x = math.copysign(min(max(abs(slope_x) - self.level_slope[0], 0.0), tx), slope_x)
        up_y = math.copysign(min(max(abs(slope_y) - self.level_slope[1], 0.0), ty), slope_y)
        return up_y, -up_x


@dataclass(frozen=True)
class RobotModel:
    name: str
    description: str
    legs: tuple[str, ...]
    links: Links
    mount_xyz: tuple[tuple[float, float, float], ...]  # coxa joint in B, m
    mount_yaw: tuple[float, ...]  # leg frame yaw about B's z, rad
    joint_limits: tuple[tuple[float, float], ...]  # 18 × (lo, hi), rad
    nominal_tips: tuple[tuple[float, float, float], ...]  # o_i in B, m (eq. 9.1 / 9.5)
    servos: Servos
    masses: Masses
    constraints: Constraints
    critical: CriticalBand
    safety: Safety
    sim: SimParams
    terrain: TerrainParams = TerrainParams()
    source: str = ""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("source", None)
        return d

    def geometry_hash(self) -> str:
        """Hash of everything the kinematics depends on (links, mounts, limits)."""
        payload = {
            "links": asdict(self.links),
            "mount_xyz": self.mount_xyz,
            "mount_yaw": self.mount_yaw,
            "joint_limits": self.joint_limits,
            "nominal_tips": self.nominal_tips,
        }
        return _hash(payload)

    def constraints_hash(self) -> str:
        """Hash of the task-space constraints and the critical band."""
        return _hash({"constraints": asdict(self.constraints), "critical": asdict(self.critical)})


def _hash(obj: Any) -> str:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- loading ---------------------------------------------------------------------------


def available_robots() -> list[str]:
    return sorted(p.stem for p in ROBOTS_DIR.glob("*.toml"))


def load_model(name_or_path: str | Path) -> RobotModel:
    """Load a robot model by name (``phantomx``) or from a TOML file path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = ROBOTS_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise ModelError(
                f"unknown robot {str(name_or_path)!r}; known: {', '.join(available_robots())}"
            )
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ModelError(f"robot model file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{path}: not valid TOML: {exc}") from None
    try:
        return model_from_dict(raw, source=str(path))
    except ModelError as exc:
        raise ModelError(f"{path}: {exc}") from None


def _known_keys() -> dict[str, frozenset[str]]:
    """Every key a model file may have: section ("" for the top level) → keys."""
    return {
        "": frozenset({"name", "description", "legs", "links", "mounts", "joints", "servos",
                       "mass", "constraints", "critical", "terrain", "sim", "safety"}),
        "links": frozenset({"coxa_mm", "femur_mm", "tibia_mm"}),
        "mounts": frozenset({"xyz_mm", "yaw_deg"}),
        "joints": frozenset({"limit_deg", "nominal_tips_mm"}),
        "servos": frozenset({"ids", "direction", "offset_deg", "model_number",
                             "stall_torque_nm", "no_load_speed_rad_s", "compliance_slope",
                             "compliance_margin"}),
        "mass": frozenset({"body_g", "coxa_g", "femur_g", "tibia_g", "body_size_mm"}),
        "constraints": frozenset({"tip_box_mm", "body_height_mm", "orientation_deg",
                                  "min_support_margin_mm"}),
        "critical": frozenset({"tip_margin_mm", "orientation_margin_deg",
                               "body_height_margin_mm", "support_margin_mm"}),
        "terrain": frozenset({"level_slope_deg", "max_slope_deg", "swing_clearance_mm"}),
        "sim": frozenset(DEFAULT_SIM),
        "safety": frozenset({f"{kind}_range_deg" for kind in JOINT_NAMES}
                            | {"joint_speed_max_rad_s", "slew_dt_cap_s", "slew_tolerance_deg",
                               "leg_clearance_mm"}),
    }


def check_keys(raw: dict[str, Any]) -> None:
    """Reject keys the loader does not read, naming each with its section."""
    known = _known_keys()
    problems = []
    for key in sorted(set(raw) - known[""]):
        problems.append(f"unknown key {key!r} at the top level")
    for section, keys in known.items():
        table = raw.get(section) if section else None
        if section and table is not None and not isinstance(table, dict):
            problems.append(f"[{section}]: expected a table, got {type(table).__name__}")
        elif isinstance(table, dict):
            problems += [f"unknown key {k!r} in [{section}]" for k in sorted(set(table) - keys)]
    if problems:
        raise ModelError("; ".join(problems) + " (a typo? the keys each section may hold "
                         "are those of common/robots/phantomx.toml)")


def model_from_dict(raw: dict[str, Any], source: str = "") -> RobotModel:
    check_keys(raw)
    r = _Reader(raw)
    mm = 1e-3
    deg = math.pi / 180.0

    name = r.string("name")
    legs = tuple(r.list_of("legs", str, N_LEGS))
    if legs != LEG_NAMES:
        raise ModelError(f"legs: expected the leg order {list(LEG_NAMES)}, got {list(legs)}")

    links = Links(
        coxa=r.positive("links.coxa_mm") * mm,
        femur=r.positive("links.femur_mm") * mm,
        tibia=r.positive("links.tibia_mm") * mm,
    )
    mount_xyz = tuple(tuple(v * mm for v in p) for p in r.vectors("mounts.xyz_mm", N_LEGS, 3))
    mount_yaw = tuple(v * deg for v in r.numbers("mounts.yaw_deg", N_LEGS))
    for i, yaw in enumerate(mount_yaw):
        if abs(yaw) > math.pi + 1e-9:
            raise ModelError(f"mounts.yaw_deg[{i}]: must lie within ±180°")

    lo, hi = r.numbers("joints.limit_deg", 2)
    if not (-180.0 <= lo < hi <= 180.0):
        raise ModelError(f"joints.limit_deg: need -180 <= lo < hi <= 180, got [{lo}, {hi}]")
    joint_limits = tuple((lo * deg, hi * deg) for _ in range(N_JOINTS))
    nominal_tips = tuple(
        tuple(v * mm for v in p) for p in r.vectors("joints.nominal_tips_mm", N_LEGS, 3)
    )

    ids = tuple(int(v) for v in r.list_of("servos.ids", int, N_JOINTS))
    if any(not 0 <= i <= 252 for i in ids):
        raise ModelError("servos.ids: Dynamixel ids must be within 0..252")
    if len(set(ids)) != N_JOINTS:
        raise ModelError("servos.ids: ids must be unique")
    direction = tuple(int(v) for v in r.list_of("servos.direction", int, N_JOINTS))
    if any(d not in (-1, 1) for d in direction):
        raise ModelError("servos.direction: each entry must be +1 or -1")
    offsets = tuple(v * deg for v in r.numbers("servos.offset_deg", N_JOINTS))
    if any(abs(o) > math.radians(150) for o in offsets):
        raise ModelError("servos.offset_deg: offsets must lie within ±150°")
    servos = Servos(
        ids=ids,
        direction=direction,
        offset=offsets,
        model_number=int(r.positive("servos.model_number")),
        stall_torque=r.positive("servos.stall_torque_nm"),
        no_load_speed=r.positive("servos.no_load_speed_rad_s"),
        compliance_slope=int(r.positive("servos.compliance_slope")),
        compliance_margin=int(r.non_negative("servos.compliance_margin")),
    )
    masses = Masses(
        body=r.positive("mass.body_g") * 1e-3,
        coxa=r.positive("mass.coxa_g") * 1e-3,
        femur=r.positive("mass.femur_g") * 1e-3,
        tibia=r.positive("mass.tibia_g") * 1e-3,
        body_size=tuple(v * mm for v in r.positive_numbers("mass.body_size_mm", 3)),
    )

    tip_box = tuple(v * mm for v in r.positive_numbers("constraints.tip_box_mm", 3))
    d_l, d_h = r.numbers("constraints.body_height_mm", 2)
    if not d_l < d_h < 0:
        raise ModelError(
            f"constraints.body_height_mm: need d_l < d_h < 0 (the body is above its feet), "
            f"got [{d_l}, {d_h}]"
        )
    o_l, o_h = r.numbers("constraints.orientation_deg", 2)
    if not (-90 < o_l < 0 < o_h < 90):
        raise ModelError(
            f"constraints.orientation_deg: need -90 < lo < 0 < hi < 90, got [{o_l}, {o_h}]"
        )
    constraints = Constraints(
        tip_box=tip_box,
        body_height=(d_l * mm, d_h * mm),
        orientation=(o_l * deg, o_h * deg),
        min_support_margin=r.non_negative("constraints.min_support_margin_mm") * mm,
    )
    critical = CriticalBand(
        tip_margin=r.non_negative("critical.tip_margin_mm") * mm,
        orientation_margin=r.non_negative("critical.orientation_margin_deg") * deg,
        body_height_margin=r.non_negative("critical.body_height_margin_mm") * mm,
        support_margin=r.non_negative("critical.support_margin_mm") * mm,
    )
    # The critical band must lie inside the stable set, or nothing could be critical.
    for half, label in zip(tip_box, "xyz", strict=True):
        if critical.tip_margin >= half:
            raise ModelError(
                f"critical.tip_margin_mm: the band ({critical.tip_margin / mm:g} mm) leaves no "
                f"stable tip box along {label} (half-width {half / mm:g} mm)"
            )
    if 2 * critical.body_height_margin >= (d_h - d_l) * mm:
        raise ModelError("critical.body_height_margin_mm: band wider than the stable height range")
    if critical.orientation_margin >= min(-o_l, o_h) * deg:
        raise ModelError("critical.orientation_margin_deg: band wider than the orientation limit")

    # Every nominal tip must sit where its leg can reach it.
    reach = links.coxa + links.femur + links.tibia
    for i, (tip, mount) in enumerate(zip(nominal_tips, mount_xyz, strict=True)):
        dist = math.dist(tip, mount)
        if dist >= reach:
            raise ModelError(
                f"joints.nominal_tips_mm[{i}]: {dist / mm:.1f} mm from its coxa joint, beyond "
                f"the leg's reach of {reach / mm:.1f} mm"
            )

    return RobotModel(
        name=name,
        description=r.string("description", default=""),
        legs=legs,
        links=links,
        mount_xyz=mount_xyz,
        mount_yaw=mount_yaw,
        joint_limits=joint_limits,
        nominal_tips=nominal_tips,
        servos=servos,
        masses=masses,
        constraints=constraints,
        critical=critical,
        safety=_safety(r, joint_limits),
        sim=_sim(r),
        terrain=_terrain(r),
        source=source,
    )


def _terrain(r: _Reader) -> TerrainParams:
    """``[terrain]``: the least-tilt rule (absent: the body is always kept level)."""
    if r.get("terrain", None) is None:
        return TerrainParams()
    deg = math.pi / 180.0
    lx, ly = r.numbers("terrain.level_slope_deg", 2)
    top = r.non_negative("terrain.max_slope_deg")
    if not (min(lx, ly) >= 0.0 and max(lx, ly) <= top <= 45.0):
        raise ModelError(f"terrain: need 0 <= level_slope_deg <= max_slope_deg <= 45, got "
                         f"level {[lx, ly]}, max {top}")
    clearance = r.positive("terrain.swing_clearance_mm")
    return TerrainParams(level_slope=(lx * deg, ly * deg), max_slope=top * deg,
                         swing_clearance=clearance * 1e-3)


# Defaults where a model file has no [sim] section (the values and their sources are in
# common/robots/*.toml and docs/SIMULATION.md).
DEFAULT_SIM: dict[str, Any] = {
    "overload_time_s": 0.5,
    "gear_ratio": 254.0,
    "rotor_inertia_g_cm2": 0.7,
    "gear_damping_nm_s_rad": 0.02,
    "gear_friction_nm": 0.01,
    "floor_friction": 1.0,
    "plate_size_mm": [160.0, 160.0, 2.0],
    "plate_friction": 0.1,
    "free_plate_friction": 0.61,
    "plate_floor_friction": 0.2,
    "plate_mass_g": 402.0,
    "payload_g": 0.0,
}
MAX_FRICTION = 5.0


def _sim(r: _Reader) -> SimParams:
    """``[sim]``: the simulator's physics parameters (any key absent: its default)."""

    def num(key: str, lo: float, hi: float) -> float:
        dotted = f"sim.{key}"
        v = r.get(dotted, None)
        v = _finite(dotted, DEFAULT_SIM[key] if v is None else v)
        if not lo <= v <= hi:
            raise ModelError(f"{dotted}: expected {lo:g} <= value <= {hi:g}, got {v:g}")
        return v

    size = r.get("sim.plate_size_mm", None)
    size_mm = (DEFAULT_SIM["plate_size_mm"] if size is None
               else r.positive_numbers("sim.plate_size_mm", 3))
    if any(s > 1000.0 for s in size_mm):
        raise ModelError(f"sim.plate_size_mm: each edge must be at most 1000 mm, got {size_mm}")
    return SimParams(
        overload_time=num("overload_time_s", 1e-3, 60.0),
        gear_ratio=num("gear_ratio", 1.0, 1e4),
        rotor_inertia=num("rotor_inertia_g_cm2", 0.0, 1e4) * 1e-7,
        gear_damping=num("gear_damping_nm_s_rad", 0.0, 10.0),
        gear_friction=num("gear_friction_nm", 0.0, 10.0),
        floor_friction=num("floor_friction", 0.0, MAX_FRICTION),
        plate_size=tuple(v * 1e-3 for v in size_mm),  # type: ignore[arg-type]
        plate_friction=num("plate_friction", 0.0, MAX_FRICTION),
        free_plate_friction=num("free_plate_friction", 0.0, MAX_FRICTION),
        plate_floor_friction=num("plate_floor_friction", 0.0, MAX_FRICTION),
        plate_mass=num("plate_mass_g", 1.0, 1e4) * 1e-3,
        payload=num("payload_g", 0.0, 1e4) * 1e-3,
    )


# Defaults where a model file has no [safety] section: the servos' own limits and a
# joint speed well below the AX-18A's no-load 10.2 rad/s.
DEFAULT_JOINT_SPEED_MAX = 3.0  # rad/s
DEFAULT_SLEW_DT_CAP = 0.1  # s
DEFAULT_SLEW_TOLERANCE_DEG = 1.5
DEFAULT_LEG_CLEARANCE_MM = 40.0


def _safety(r: _Reader, joint_limits: tuple[tuple[float, float], ...]) -> Safety:
    """``[safety]``: per joint kind safe ranges (the same on every leg), speed, clearance."""
    deg = math.pi / 180.0
    kinds = []
    for j, kind in enumerate(JOINT_NAMES):
        key = f"safety.{kind}_range_deg"
        if r.get(key, None) is None:
            kinds.append(joint_limits[j])
            continue
        lo, hi = r.numbers(key, 2)
        servo_lo, servo_hi = joint_limits[j]
        if not (servo_lo - 1e-9 <= lo * deg < hi * deg <= servo_hi + 1e-9):
            raise ModelError(f"{key}: need lo < hi within the joint limits "
                             f"[{math.degrees(servo_lo):g}, {math.degrees(servo_hi):g}], "
                             f"got [{lo}, {hi}]")
        kinds.append((lo * deg, hi * deg))
    ranges = tuple(kinds[i % 3] for i in range(N_JOINTS))

    def opt(key: str, default: float) -> float:
        if r.get(key, None) is None:
            return default
        return r.positive(key)

    speed = opt("safety.joint_speed_max_rad_s", DEFAULT_JOINT_SPEED_MAX)
    no_load = r.positive("servos.no_load_speed_rad_s")
    if speed > no_load:
        raise ModelError(f"safety.joint_speed_max_rad_s: {speed} is above the servos' "
                         f"no-load speed {no_load}")
    return Safety(
        joint_ranges=ranges,
        joint_speed_max=speed,
        slew_dt_cap=opt("safety.slew_dt_cap_s", DEFAULT_SLEW_DT_CAP),
        slew_tolerance=opt("safety.slew_tolerance_deg", DEFAULT_SLEW_TOLERANCE_DEG) * deg,
        leg_clearance=opt("safety.leg_clearance_mm", DEFAULT_LEG_CLEARANCE_MM) * 1e-3,
    )


class _Reader:
    """Reads dotted fields from a TOML table with messages that name the field."""

    _MISSING = object()

    def __init__(self, raw: dict[str, Any]) -> None:
        self.raw = raw

    def get(self, dotted: str, default: Any = _MISSING) -> Any:
        node: Any = self.raw
        for part in dotted.split("."):
            if not isinstance(node, dict) or part not in node:
                if default is not self._MISSING:
                    return default
                raise ModelError(f"{dotted}: missing field")
            node = node[part]
        return node

    def string(self, dotted: str, default: Any = _MISSING) -> str:
        v = self.get(dotted, default)
        if not isinstance(v, str) or (default is self._MISSING and not v):
            raise ModelError(f"{dotted}: expected a non-empty string, got {v!r}")
        return v

    def number(self, dotted: str) -> float:
        v = self.get(dotted)
        return _finite(dotted, v)

    def positive(self, dotted: str) -> float:
        v = self.number(dotted)
        if v <= 0:
            raise ModelError(f"{dotted}: must be positive, got {v}")
        return v

    def non_negative(self, dotted: str) -> float:
        v = self.number(dotted)
        if v < 0:
            raise ModelError(f"{dotted}: must not be negative, got {v}")
        return v

    def list_of(self, dotted: str, kind: type, n: int) -> list[Any]:
        v = self.get(dotted)
        if not isinstance(v, list) or len(v) != n:
            got = f"{len(v)} entries" if isinstance(v, list) else type(v).__name__
            raise ModelError(f"{dotted}: expected a list of {n}, got {got}")
        for i, item in enumerate(v):
            if kind is int and (isinstance(item, bool) or not isinstance(item, int)):
                raise ModelError(f"{dotted}[{i}]: expected an integer, got {item!r}")
            if kind is str and not isinstance(item, str):
                raise ModelError(f"{dotted}[{i}]: expected a string, got {item!r}")
        return v

    def numbers(self, dotted: str, n: int) -> list[float]:
        v = self.get(dotted)
        if not isinstance(v, list) or len(v) != n:
            got = f"{len(v)} entries" if isinstance(v, list) else type(v).__name__
            raise ModelError(f"{dotted}: expected {n} numbers, got {got}")
        return [_finite(f"{dotted}[{i}]", x) for i, x in enumerate(v)]

    def positive_numbers(self, dotted: str, n: int) -> list[float]:
        vals = self.numbers(dotted, n)
        for i, x in enumerate(vals):
            if x <= 0:
                raise ModelError(f"{dotted}[{i}]: must be positive, got {x}")
        return vals

    def vectors(self, dotted: str, n: int, dim: int) -> list[list[float]]:
        v = self.get(dotted)
        if not isinstance(v, list) or len(v) != n:
            got = f"{len(v)} entries" if isinstance(v, list) else type(v).__name__
            raise ModelError(f"{dotted}: expected {n} vectors of {dim}, got {got}")
        out = []
        for i, row in enumerate(v):
            if not isinstance(row, list) or len(row) != dim:
                raise ModelError(f"{dotted}[{i}]: expected {dim} numbers, got {row!r}")
            out.append([_finite(f"{dotted}[{i}][{j}]", x) for j, x in enumerate(row)])
        return out


def _finite(field: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ModelError(f"{field}: expected a number, got {v!r}")
    if not math.isfinite(v):
        raise ModelError(f"{field}: must be finite, got {v}")
    return float(v)
