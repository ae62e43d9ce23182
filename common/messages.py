"""Message schemas of the public contract (DESIGN.md §4): one encode, one decode each.

Payloads are msgpack maps with a ``"v"`` schema version. Every decode validates
type, length, finiteness and range and raises :class:`MessageError` with a text
that names the field (``joints: expected 18 finite numbers, got 17``). Extra keys
are allowed (forward compatibility) and passed through.

Pure Python (no numpy): the board-side driver imports this module.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024  # far above any real message; bounds what a peer can make us parse
N_JOINTS = 18
N_LEGS = 6

CLASSES = ("stable", "critical", "unstable", "unknown")
GAIT_MODES = ("idle", "walking", "paused", "stabilising")
STABILISER_EVENTS = ("critical", "planned", "executing", "recovered", "failed", "observed", "ready")


class MessageError(ValueError):
    """A payload that does not satisfy its schema; the text says what was wrong."""


# --- field kinds -----------------------------------------------------------------------


def _num(name: str, v: Any, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MessageError(f"{name}: expected a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise MessageError(f"{name}: expected a finite number, got {f}")
    if lo is not None and f < lo:
        raise MessageError(f"{name}: {f:g} is below the minimum {lo:g}")
    if hi is not None and f > hi:
        raise MessageError(f"{name}: {f:g} is above the maximum {hi:g}")
    return f


def _floats(
    name: str, v: Any, n: int, lo: float | None = None, hi: float | None = None
) -> list[float]:
    if not isinstance(v, (list, tuple)):
        raise MessageError(f"{name}: expected a list of {n} finite numbers, got {type(v).__name__}")
    if len(v) != n:
        raise MessageError(f"{name}: expected {n} finite numbers, got {len(v)}")
    out = []
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise MessageError(f"{name}: expected {n} finite numbers, entry {i} is {x!r}")
        fx = float(x)
        if lo is not None and fx < lo:
            raise MessageError(f"{name}[{i}]: {fx:g} is below the minimum {lo:g}")
        if hi is not None and fx > hi:
            raise MessageError(f"{name}[{i}]: {fx:g} is above the maximum {hi:g}")
        out.append(fx)
    return out


def _ints(name: str, v: Any, n: int, lo: int = 0, hi: int = 0xFFFF) -> list[int]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        got = len(v) if isinstance(v, (list, tuple)) else type(v).__name__
        raise MessageError(f"{name}: expected {n} integers, got {got}")
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
            raise MessageError(f"{name}[{i}]: expected an integer in {lo}..{hi}, got {x!r}")
    return list(v)


def _bools(name: str, v: Any, n: int) -> list[bool]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        got = len(v) if isinstance(v, (list, tuple)) else type(v).__name__
        raise MessageError(f"{name}: expected {n} booleans, got {got}")
    for i, x in enumerate(v):
        if not isinstance(x, bool):
            raise MessageError(f"{name}[{i}]: expected a boolean, got {x!r}")
    return list(v)


def _vectors(name: str, v: Any, n: int, dim: int, bound: float = 1e3) -> list[list[float]]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        got = len(v) if isinstance(v, (list, tuple)) else type(v).__name__
        raise MessageError(f"{name}: expected {n} vectors of {dim} numbers, got {got}")
    return [_floats(f"{name}[{i}]", row, dim, -bound, bound) for i, row in enumerate(v)]


def _str(name: str, v: Any, choices: tuple[str, ...] | None = None, maxlen: int = 256) -> str:
    if not isinstance(v, str):
        raise MessageError(f"{name}: expected a string, got {type(v).__name__}")
    if len(v) > maxlen:
        raise MessageError(f"{name}: longer than {maxlen} characters")
    if choices is not None and v not in choices:
        raise MessageError(f"{name}: {v!r} is not one of {', '.join(choices)}")
    return v


def _strs(name: str, v: Any, maxn: int = 64) -> list[str]:
    if not isinstance(v, (list, tuple)) or len(v) > maxn:
        raise MessageError(f"{name}: expected a list of at most {maxn} strings")
    return [_str(f"{name}[{i}]", x) for i, x in enumerate(v)]


def _bool(name: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise MessageError(f"{name}: expected a boolean, got {v!r}")
    return v


def _int(name: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise MessageError(f"{name}: expected an integer in {lo}..{hi}, got {v!r}")
    return v


# A field: (checker(name, value) -> cleaned value, required)
Checker = Callable[[str, Any], Any]


@dataclass(frozen=True)
class Schema:
    name: str
    fields: Mapping[str, tuple[Checker, bool]]

    def check(self, msg: Any) -> dict[str, Any]:
        if not isinstance(msg, dict):
            raise MessageError(f"{self.name}: expected a map, got {type(msg).__name__}")
        if "v" in msg and msg["v"] != SCHEMA_VERSION:
            raise MessageError(
                f"v: schema version {msg['v']!r} not supported (expected {SCHEMA_VERSION})"
            )
        out: dict[str, Any] = {k: v for k, v in msg.items() if isinstance(k, str)}
        for key, (checker, required) in self.fields.items():
            if key not in msg or msg[key] is None:
                if required:
                    raise MessageError(f"{key}: missing field")
                out.pop(key, None)
                continue
            out[key] = checker(key, msg[key])
        out["v"] = SCHEMA_VERSION
        return out

    def encode(self, **fields: Any) -> bytes:
        """Validate and pack. Raises MessageError on a bad field (a bug in the sender)."""
        return pack(self.check(dict(fields)))

    def decode(self, payload: bytes | bytearray | memoryview | None) -> dict[str, Any]:
        return self.check(unpack(payload))


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack(payload: bytes | bytearray | memoryview | None) -> Any:
    if payload is None:
        raise MessageError("empty payload: expected a msgpack map")
    data = bytes(payload)
    if not data:
        raise MessageError("empty payload: expected a msgpack map")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {len(data)} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
        raise MessageError(f"not a msgpack message: {str(exc) or type(exc).__name__}") from None
    except Exception as exc:  # noqa: BLE001 - msgpack raises a few odd types on garbage
        raise MessageError(f"not a msgpack message: {type(exc).__name__}: {exc}") from None


# --- field factories -------------------------------------------------------------------
def f_num(lo: float | None = None, hi: float | None = None) -> Checker:
    return lambda n, v: _num(n, v, lo, hi)


def f_floats(count: int, lo: float | None = None, hi: float | None = None) -> Checker:
    return lambda n, v: _floats(n, v, count, lo, hi)


def f_ints(count: int, lo: int = 0, hi: int = 0xFFFF) -> Checker:
    return lambda n, v: _ints(n, v, count, lo, hi)


def f_bools(count: int) -> Checker:
    return lambda n, v: _bools(n, v, count)


def f_vectors(count: int, dim: int, bound: float = 1e3) -> Checker:
    return lambda n, v: _vectors(n, v, count, dim, bound)


def f_str(choices: tuple[str, ...] | None = None) -> Checker:
    return lambda n, v: _str(n, v, choices)


F_STRS: Checker = _strs
F_BOOL: Checker = _bool
F_T: Checker = f_num(0.0, 1e12)
F_SEQ: Checker = lambda n, v: _int(n, v, 0, 2**63 - 1)  # noqa: E731

ANGLE = math.pi  # no joint angle on the wire may exceed ±π (limits are checked against the model)
REQ, OPT = True, False

# --- the schemas of DESIGN.md §4 ------------------------------------------------------

SERVO_STATE = Schema(
    "servo/state",
    {
        "t": (F_T, REQ),
        "seq": (F_SEQ, REQ),
        "position": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ),
        "speed": (f_floats(N_JOINTS, -100.0, 100.0), REQ),
        "load": (f_floats(N_JOINTS, -1.0, 1.0), REQ),
        "voltage": (f_floats(N_JOINTS, 0.0, 30.0), REQ),
        "temperature": (f_floats(N_JOINTS, -40.0, 150.0), REQ),
        "error": (f_ints(N_JOINTS, 0, 0xFF), REQ),
        "valid": (f_bools(N_JOINTS), OPT),  # False where the servo did not answer this poll
    },
)

SERVO_CMD = Schema(
    "servo/cmd",
    {
        "position": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ),
        "speed": (f_floats(N_JOINTS, 0.0, 100.0), OPT),
        "t": (F_T, OPT),
        "seq": (F_SEQ, OPT),
        "source": (f_str(), OPT),
    },
)

IMU = Schema(
    "imu",
    {
        "t": (F_T, REQ),
        "seq": (F_SEQ, REQ),
        "quat": (f_floats(4, -1.0001, 1.0001), REQ),
    },
)

STATE = Schema(
    "state",
    {
        "t": (F_T, REQ),
        "seq": (F_SEQ, REQ),
        "joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ),
        "rpy": (f_floats(3, -ANGLE, ANGLE), REQ),
        "tips": (f_vectors(N_LEGS, 3, 10.0), REQ),
        "support": (f_bools(N_LEGS), REQ),
        "com_projection": (f_floats(3, -10.0, 10.0), REQ),
        "margin": (f_num(-10.0, 10.0), REQ),
        "class": (f_str(CLASSES), REQ),
        "violations": (F_STRS, REQ),
    },
)

FK_REQUEST = Schema("fk request", {"joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ)})
FK_REPLY = Schema("fk reply", {"tips": (f_vectors(N_LEGS, 3, 10.0), REQ)})
IK_REQUEST = Schema("ik request", {"tips": (f_vectors(N_LEGS, 3, 10.0), REQ)})
IK_REPLY = Schema("ik reply", {"joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ)})

GAIT_GOAL = Schema(
    "gait/goal",
    {
        "x": (f_num(-1e4, 1e4), OPT),
        "y": (f_num(-1e4, 1e4), OPT),
        "stop": (F_BOOL, OPT),
    },
)

GAIT_STATUS = Schema(
    "gait/status",
    {
        "t": (F_T, REQ),
        "mode": (f_str(GAIT_MODES), REQ),
        "gait": (f_str(), REQ),
        "phase": (f_num(0.0, 1.0), REQ),
        "odometry": (f_floats(3, -1e4, 1e4), REQ),
        # Extension of DESIGN.md §4: the legs the gait has in stance, so the monitor can
        # tell support legs without knowing the gait's schedule.
        "stance": (f_bools(N_LEGS), OPT),
    },
)

STABILISER_EVENT = Schema(
    "stabiliser/event",
    {
        "t": (F_T, REQ),
        "event": (f_str(STABILISER_EVENTS), REQ),
        "fallback": (F_BOOL, OPT),
        "nn_s": (f_num(0.0, 1e3), OPT),
        "plan_s": (f_num(0.0, 1e3), OPT),
        "latency_s": (f_num(0.0, 1e3), OPT),
    },
)

SIM_TRUTH = Schema(
    "sim/truth",
    {
        "t": (f_num(0.0, 1e12), REQ),
        "position": (f_floats(3, -1e4, 1e4), REQ),
        "quat": (f_floats(4, -1.0001, 1.0001), REQ),
        "contacts": (f_bools(N_LEGS), REQ),
        "foot_speed": (f_floats(N_LEGS, 0.0, 1e3), REQ),
        "overload": (f_bools(N_JOINTS), REQ),
        # Extension of DESIGN.md §4: the foot sites (DH tips) in W, m, for scoring static
        # stability in the experiments (thesis §9.3).
        "feet": (f_vectors(N_LEGS, 3, 1e4), OPT),
    },
)

def _id_list(name: str, v: Any) -> list[int]:
    """At most 18 distinct Dynamixel ids (0..253), e.g. the servos made silent."""
    if not isinstance(v, (list, tuple)) or len(v) > N_JOINTS:
        raise MessageError(f"{name}: expected a list of at most {N_JOINTS} servo ids")
    ids = [_int(f"{name}[{i}]", x, 0, 253) for i, x in enumerate(v)]
    return sorted(set(ids))


SIM_CONTROL = Schema(
    "sim/control",
    {
        "op": (f_str(("reset", "push", "plate", "devices", "scene", "status", "writelog",
                      "faults")), REQ),
        "force": (f_floats(3, -1e3, 1e3), OPT),
        "duration": (f_num(0.0, 60.0), OPT),
        "leg": (lambda n, v: _int(n, v, 0, N_LEGS - 1), OPT),
        "friction": (f_num(0.0, 5.0), OPT),
        "offset": (f_floats(2, -1.0, 1.0), OPT),
        "scene": (f_str(("flat", "plate", "slope")), OPT),
        "slope_deg": (f_num(-45.0, 45.0), OPT),
        # writelog: entries newer than `since` (the sim host's monotonic s), at most `limit`
        "since": (f_num(0.0, 1e12), OPT),
        "limit": (lambda n, v: _int(n, v, 1, 20_000), OPT),
        # faults: what the emulated bus injects from now on (all absent = no faults)
        "corrupt_byte_fraction": (f_num(0.0, 1.0), OPT),
        "drop_reply_fraction": (f_num(0.0, 1.0), OPT),
        "silent_ids": (_id_list, OPT),
    },
)

TORQUE_REQUEST = Schema("servo/torque", {"enable": (F_BOOL, REQ)})

GAIT_CONTROL = Schema(
    "gait/control",
    {
        "op": (f_str(("pause", "resume", "set_nominal", "status")), REQ),
        "joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), OPT),  # with set_nominal
        # With set_nominal: the stance to walk with when it differs from where the robot
        # stands now (`joints`); the gait steps each foot onto it in its next swing.
        "nominal": (f_floats(N_JOINTS, -ANGLE, ANGLE), OPT),
        # With set_nominal: footholds on the observed ground, body level (GaitParams.terrain).
        "level": (F_BOOL, OPT),
        "owner": (f_str(), OPT),
    },
)


def check_joint_limits(position: list[float], limits: tuple[tuple[float, float], ...]) -> None:
    """Raise MessageError naming the first joint outside its [lo, hi] limit."""
    for i, (q, (lo, hi)) in enumerate(zip(position, limits, strict=True)):
        if not lo <= q <= hi:
            raise MessageError(
                f"position[{i}]: {math.degrees(q):.1f}° outside the joint limit "
                f"[{math.degrees(lo):.0f}°, {math.degrees(hi):.0f}°]"
            )
