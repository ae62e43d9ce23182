"""Message schemas of the public contract (DESIGN.md §4): one encode, one decode each.

Payloads are msgpack maps with a ``"v"`` schema version. Every decode validates
type, length, finiteness and range and raises :class:`MessageError` with a text
that names the field (``joints: expected 18 finite numbers, got 17``). Extra keys
are allowed (forward compatibility) and passed through.

Every payload a service sends — streams, query requests, replies, statuses, and each
kind of stabiliser event — has its schema here, and senders build payloads only with
``SCHEMA.encode(...)`` (never a hand-written ``{"v": 1, ...}``). Each field kind knows
its JSON Schema, so the whole contract is exported for clients in other languages
(:func:`json_schemas`; ``docs/schemas/``, kept current by a test).

Pure Python (no numpy): the board-side driver imports this module.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024  # far above any real message; bounds what a peer can make us parse
N_JOINTS = 18
N_LEGS = 6
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

CLASSES = ("stable", "critical", "unstable", "unknown")
GAIT_MODES = ("idle", "walking", "paused", "stabilising")
STABILISER_EVENTS = ("critical", "planned", "executing", "rearmed", "recovered", "failed",
                     "observed", "ready")
OWNER_OPS = ("acquire", "release", "status", "hold")
GAIT_OPS = ("pause", "resume", "set_nominal", "status", "pose")
SIM_OPS = ("reset", "push", "plate", "devices", "scene", "status", "writelog", "faults")
SCENES = ("flat", "plate", "slope", "rough", "step")
EXECUTIONS = ("body", "restep", "path", "slip", "limp")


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


def _all_finite_floats(v: list[Any] | tuple[Any, ...], lo: float | None,
                       hi: float | None) -> bool:
    """Every entry a float (not a subclass), finite and within [lo, hi] — what senders
    send — checked in C loops (18 entries ≈ 1 µs, against ≈ 10 entry by entry); False
    leaves the verdict and its message to the entry-by-entry checks."""
    if set(map(type, v)) != {float}:
        return False
    try:
        if not math.isfinite(math.fsum(v)):  # an inf or a NaN makes the sum one
            return False
    except (OverflowError, ValueError):  # huge entries, or inf and -inf together
        return False
    return (lo is None or min(v) >= lo) and (hi is None or max(v) <= hi)


def _floats(
    name: str, v: Any, n: int, lo: float | None = None, hi: float | None = None
) -> list[float]:
    if not isinstance(v, (list, tuple)):
        raise MessageError(f"{name}: expected a list of {n} finite numbers, got {type(v).__name__}")
    if len(v) != n:
        raise MessageError(f"{name}: expected {n} finite numbers, got {len(v)}")
    if n and _all_finite_floats(v, lo, hi):
        return list(v)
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
    if n and set(map(type, v)) == {int} and lo <= min(v) and max(v) <= hi:
        return list(v)  # what senders send, checked in C loops
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
            raise MessageError(f"{name}[{i}]: expected an integer in {lo}..{hi}, got {x!r}")
    return list(v)


def _bools(name: str, v: Any, n: int) -> list[bool]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        got = len(v) if isinstance(v, (list, tuple)) else type(v).__name__
        raise MessageError(f"{name}: expected {n} booleans, got {got}")
    if set(map(type, v)) <= {bool}:
        return list(v)  # what senders send, checked in a C loop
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


def _bool(name: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise MessageError(f"{name}: expected a boolean, got {v!r}")
    return v


def _int(name: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise MessageError(f"{name}: expected an integer in {lo}..{hi}, got {v!r}")
    return v


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


@dataclass(frozen=True)
class Field:
    """A field kind: ``field(name, value)`` checks and returns the cleaned value;
    :meth:`json_schema` describes the same rule in JSON Schema."""

    check: Callable[[str, Any], Any]
    schema: Mapping[str, Any] = field(default_factory=dict)

    def __call__(self, name: str, value: Any) -> Any:
        return self.check(name, value)

    def json_schema(self) -> dict[str, Any]:
        return json.loads(json.dumps(self.schema))  # a deep copy the caller may change


def _number_schema(lo: float | None, hi: float | None, kind: str = "number") -> dict[str, Any]:
    return _drop_none({"type": kind, "minimum": lo, "maximum": hi})


def f_num(lo: float | None = None, hi: float | None = None) -> Field:
    return Field(lambda n, v: _num(n, v, lo, hi), _number_schema(lo, hi))


def f_int(lo: int, hi: int) -> Field:
    return Field(lambda n, v: _int(n, v, lo, hi), _number_schema(lo, hi, "integer"))


def f_floats(count: int, lo: float | None = None, hi: float | None = None) -> Field:
    return Field(lambda n, v: _floats(n, v, count, lo, hi),
                 {"type": "array", "minItems": count, "maxItems": count,
                  "items": _number_schema(lo, hi)})


def f_ints(count: int, lo: int = 0, hi: int = 0xFFFF) -> Field:
    return Field(lambda n, v: _ints(n, v, count, lo, hi),
                 {"type": "array", "minItems": count, "maxItems": count,
                  "items": _number_schema(lo, hi, "integer")})


def f_bools(count: int) -> Field:
    return Field(lambda n, v: _bools(n, v, count),
                 {"type": "array", "minItems": count, "maxItems": count,
                  "items": {"type": "boolean"}})


def f_vectors(count: int, dim: int, bound: float = 1e3) -> Field:
    return Field(lambda n, v: _vectors(n, v, count, dim, bound),
                 {"type": "array", "minItems": count, "maxItems": count,
                  "items": {"type": "array", "minItems": dim, "maxItems": dim,
                            "items": _number_schema(-bound, bound)}})


def f_str(choices: tuple[str, ...] | None = None, maxlen: int = 256) -> Field:
    s: dict[str, Any] = {"type": "string", "maxLength": maxlen}
    if choices is not None:
        s["enum"] = list(choices)
    return Field(lambda n, v: _str(n, v, choices, maxlen), s)


def f_list(item: Field, maxn: int = 64) -> Field:
    """A list of at most ``maxn`` items of one kind (any length up to it)."""

    def check(name: str, v: Any) -> list[Any]:
        if not isinstance(v, (list, tuple)) or len(v) > maxn:
            raise MessageError(f"{name}: expected a list of at most {maxn} items")
        return [item(f"{name}[{i}]", x) for i, x in enumerate(v)]

    return Field(check, {"type": "array", "maxItems": maxn, "items": item.json_schema()})


def f_counts(maxn: int = 64) -> Field:
    """A map of short names to counts (e.g. refusals by reason)."""

    def check(name: str, v: Any) -> dict[str, int]:
        if not isinstance(v, dict) or len(v) > maxn:
            raise MessageError(f"{name}: expected a map of at most {maxn} counts")
        out = {}
        for k, x in v.items():
            _str(f"{name} key", k, maxlen=128)
            out[k] = _int(f"{name}[{k!r}]", x, 0, 2**63 - 1)
        return out

    return Field(check, {"type": "object", "maxProperties": maxn,
                         "additionalProperties": {"type": "integer", "minimum": 0}})


def f_map(schema: Schema) -> Field:
    """A nested map checked by its own schema (without a version of its own)."""
    return Field(lambda n, v: schema.check_fields(v, prefix=f"{n}."),
                 schema.json_schema(nested=True))


def f_nullable(inner: Field) -> Field:
    """A field whose value may also be nil (e.g. "no plate": ``plate_leg: null``)."""

    def check(name: str, v: Any) -> Any:
        return None if v is None else inner(name, v)

    return Field(check, {"anyOf": [inner.json_schema(), {"type": "null"}]})


def f_any() -> Field:
    """A value passed on as it came (diagnostic fields whose shape is free)."""
    return Field(lambda _n, v: v, {})


F_STRS = f_list(f_str(), 64)
F_BOOL = Field(_bool, {"type": "boolean"})
F_T = f_num(0.0, 1e12)
F_SEQ = f_int(0, 2**63 - 1)
F_COUNT = f_int(0, 2**63 - 1)
F_SECONDS = f_num(0.0, 1e6)
F_ID = f_int(0, 253)  # a Dynamixel id (254 is broadcast)
F_IDS = f_list(F_ID, N_JOINTS)

ANGLE = math.pi  # no joint angle on the wire may exceed ±π (limits are checked against the model)
REQ, OPT = True, False

Checker = Callable[[str, Any], Any]


@dataclass(frozen=True)
class Schema:
    """A map's fields: name → (field kind, required).

    ``version_required``: a payload without ``"v"`` is refused (commands that reach the
    servos); elsewhere a missing ``"v"`` means the current version, so a person can type
    a query in the zenoh CLI without it.
    """

    name: str
    fields: Mapping[str, tuple[Checker, bool]]
    version_required: bool = False
    doc: str = ""

    def check(self, msg: Any) -> dict[str, Any]:
        if not isinstance(msg, dict):
            raise MessageError(f"{self.name}: expected a map, got {type(msg).__name__}")
        if "v" in msg:
            if msg["v"] != SCHEMA_VERSION:
                raise MessageError(
                    f"v: schema version {msg['v']!r} not supported (expected {SCHEMA_VERSION})"
                )
        elif self.version_required:
            raise MessageError(f"v: missing field (the schema version, {SCHEMA_VERSION})")
        out = self.check_fields(msg)
        out["v"] = SCHEMA_VERSION
        return out

    def check_fields(self, msg: Any, prefix: str = "") -> dict[str, Any]:
        if not isinstance(msg, dict):
            raise MessageError(f"{prefix.rstrip('.') or self.name}: expected a map, "
                               f"got {type(msg).__name__}")
        out: dict[str, Any] = {k: v for k, v in msg.items() if isinstance(k, str)}
        for key, (checker, required) in self.fields.items():
            if key not in msg or msg[key] is None:
                if required:
                    raise MessageError(f"{prefix}{key}: missing field")
                out.pop(key, None)
                continue
            out[key] = checker(prefix + key, msg[key])
        return out

    def encode(self, **fields: Any) -> bytes:
        """Validate and pack (with ``v``). Raises MessageError on a bad field (a bug in
        the sender)."""
        return pack(self.check({"v": SCHEMA_VERSION, **fields}))

    def decode(self, payload: bytes | bytearray | memoryview | None) -> dict[str, Any]:
        return self.check(unpack(payload))

    def json_schema(self, nested: bool = False) -> dict[str, Any]:
        props: dict[str, Any] = {}
        for key, (checker, _req) in self.fields.items():
            props[key] = checker.json_schema() if isinstance(checker, Field) else {}
        required = [k for k, (_c, r) in self.fields.items() if r]
        s: dict[str, Any] = {"type": "object", "properties": props,
                             "additionalProperties": True}
        if not nested:
            props["v"] = {"const": SCHEMA_VERSION}
            if self.version_required:
                required = ["v", *required]
            s = {"$schema": JSON_SCHEMA_DIALECT, "title": self.name, **s}
        if self.doc:
            s["description"] = self.doc
        if required:
            s["required"] = required
        return s

    def extend(self, name: str, doc: str = "", **fields: tuple[Checker, bool]) -> Schema:
        """This schema's fields plus more (the variants of a tagged union share a base)."""
        return Schema(name, {**self.fields, **fields}, self.version_required, doc or self.doc)


@dataclass(frozen=True)
class Tagged:
    """A tagged union: the value of ``tag`` picks the variant's schema (one schema per
    stabiliser event kind, per sim/control reply)."""

    name: str
    tag: str
    variants: Mapping[str, Schema]
    doc: str = ""

    def check(self, msg: Any) -> dict[str, Any]:
        if not isinstance(msg, dict):
            raise MessageError(f"{self.name}: expected a map, got {type(msg).__name__}")
        if msg.get(self.tag) is None:
            raise MessageError(f"{self.tag}: missing field")
        kind = _str(self.tag, msg[self.tag], tuple(self.variants))
        return self.variants[kind].check(msg)

    def encode(self, **fields: Any) -> bytes:
        return pack(self.check({"v": SCHEMA_VERSION, **fields}))

    def decode(self, payload: bytes | bytearray | memoryview | None) -> dict[str, Any]:
        return self.check(unpack(payload))

    def json_schema(self) -> dict[str, Any]:
        variants = []
        for kind, schema in self.variants.items():
            s = schema.json_schema(nested=True)
            s["properties"][self.tag] = {"const": kind}
            s["properties"]["v"] = {"const": SCHEMA_VERSION}
            s["title"] = f"{self.name} ({kind})"
            variants.append(s)
        out: dict[str, Any] = {"$schema": JSON_SCHEMA_DIALECT, "title": self.name,
                               "oneOf": variants}
        if self.doc:
            out["description"] = self.doc
        return out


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


# --- the schemas of DESIGN.md §4 ------------------------------------------------------

# AX-18A status error bits (e-manual, "Status Packet"): the alarms among them.
AX_ERROR_BITS = {"input_voltage": 0x01, "angle_limit": 0x02, "overheating": 0x04,
                 "range": 0x08, "checksum": 0x10, "overload": 0x20, "instruction": 0x40}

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
        "error": (f_ints(N_JOINTS, 0, 0xFF), REQ),  # AX status bits (AX_ERROR_BITS)
        "valid": (f_bools(N_JOINTS), OPT),  # False where the servo did not answer this poll
        # True where the servo is not holding: torque off, or Torque Limit 0 after an alarm.
        "limp": (f_bools(N_JOINTS), OPT),
        # The goal the driver last wrote, rad (commanded vs measured; touchdown / slip).
        "goal": (f_floats(N_JOINTS, -ANGLE, ANGLE), OPT),
    },
    doc="Driver → all, every poll: the 18 servos in DESIGN §3 order, SI units.",
)

SERVO_CMD = Schema(
    "servo/cmd",
    {
        "position": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ),
        "speed": (f_floats(N_JOINTS, 0.0, 100.0), OPT),
        "t": (F_T, REQ),
        "seq": (F_SEQ, REQ),  # rising per source: a seq not above the last one is a replay
        "source": (f_str(maxlen=64), REQ),  # who sends it: only the servos' owner is followed
    },
    version_required=True,
    doc="Commander → driver: goal joint angles (rad) and optional joint speeds (rad/s).",
)

SERVO_OWNER_REQUEST = Schema(
    "servo/owner request",
    {
        "op": (f_str(OWNER_OPS), REQ),
        "owner": (f_str(maxlen=64), OPT),  # required with acquire / release
    },
    version_required=True,
    doc="Who commands the servos: acquire (granted when nobody or the same owner holds "
        "them), release (only by the owner), status, hold (anyone: every servo held at "
        "its present position, nobody owns them).",
)

SERVO_OWNER_REPLY = Schema(
    "servo/owner reply",
    {
        "owner": (f_str(maxlen=64), REQ),  # "" when nobody owns the servos
        "granted": (F_BOOL, REQ),
        "reason": (f_str(maxlen=512), REQ),
        # A granted acquire: the goals the servos hold and their present positions
        # (rad), so the new writer continues from the load they carry.
        "goal": (f_floats(N_JOINTS, -ANGLE, ANGLE), OPT),
        "position": (f_floats(N_JOINTS, -ANGLE, ANGLE), OPT),
    },
)

TORQUE_REQUEST = Schema("servo/torque", {"enable": (F_BOOL, REQ)}, version_required=True,
                        doc="Torque on (re-arms servos in alarm) or off.")

TORQUE_REPLY = Schema(
    "servo/torque reply",
    {
        "enabled": (F_BOOL, REQ),
        "unconfirmed_ids": (F_IDS, REQ),  # servos whose Torque Enable did not read back
        "alarmed_ids": (F_IDS, OPT),  # servos still in alarm after re-arming
    },
)

IMU = Schema(
    "imu",
    {
        "t": (F_T, REQ),
        "seq": (F_SEQ, REQ),
        "quat": (f_floats(4, -1.0001, 1.0001), REQ),
    },
    doc="Driver → all, at the IMU's rate: body→world orientation (w, x, y, z).",
)

DRIVER_STATUS = Schema(
    "driver/status",
    {
        "t": (F_T, REQ),
        "poll_rate": (f_num(0.0, 1e5), REQ),
        "polls": (F_COUNT, REQ),
        "applied": (F_COUNT, REQ),
        "accepted": (F_COUNT, REQ),
        "rejected": (F_COUNT, REQ),  # malformed or outside the safety envelope
        "refused": (F_COUNT, REQ),  # valid, but not followed (not the owner, holding, ...)
        "reasons": (f_counts(), OPT),  # rejections and refusals by reason
        "holds": (F_COUNT, REQ),
        "hold_requests": (F_COUNT, OPT),  # servo/owner {op: hold}
        "waiting_for": (F_STRS, REQ),
        "owner": (f_str(maxlen=64), OPT),
        "timeouts": (F_COUNT, REQ),
        "checksum_errors": (F_COUNT, REQ),
        "retries": (F_COUNT, REQ),
        "bus": (f_counts(), OPT),
        "silent_ids": (F_IDS, REQ),
        "alarms": (f_ints(N_JOINTS, 0, 0xFF), OPT),  # latched AX alarm bits per joint
        "port_lost": (F_BOOL, OPT),
        "sensing": (f_str(maxlen=512), OPT),  # why sensing is not live ("" when it is)
        "imu": (f_any(), OPT),
    },
    doc="Driver → all, once a second: rates, counters, alarms.",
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
        # The orientation the state was classified with, body→world (w, x, y, z): use it
        # rather than converting rpy back.
        "quat": (f_floats(4, -1.0001, 1.0001), OPT),
        "slip": (f_floats(N_LEGS, 0.0, 100.0), OPT),  # support feet's speed over ground, m/s
        "relaxed": (F_STRS, OPT),  # constraints deliberately relaxed (steep slope pitch)
        # The deliberate (roll, pitch) the orientation limits were taken about, rad: the
        # gait's tilt on a steep slope (zero: none). A recovery aims the body at it.
        "tilt": (f_floats(2, -ANGLE, ANGLE), OPT),
        "nesm": (f_num(-10.0, 10.0), OPT),
        "servo_seq": (F_SEQ, OPT),  # the servo state this state was made from
        "latency_s": (F_SECONDS, OPT),  # servo state received → state published
    },
    doc="Monitor → all, one per servo state: task-space state and its class (§6.6–6.8).",
)

FK_REQUEST = Schema("fk request", {"joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ)})
FK_REPLY = Schema("fk reply", {"tips": (f_vectors(N_LEGS, 3, 10.0), REQ)})
IK_REQUEST = Schema("ik request", {"tips": (f_vectors(N_LEGS, 3, 10.0), REQ)})
IK_REPLY = Schema("ik reply", {"joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ)})

_CRITICAL_BAND = Schema("critical band", {  # §6.8, m and rad
    "tip_margin": (f_num(0.0, 10.0), REQ),
    "orientation_margin": (f_num(0.0, ANGLE), REQ),
    "body_height_margin": (f_num(0.0, 10.0), REQ),
    "support_margin": (f_num(0.0, 10.0), REQ),
})

_CONSTRAINTS = Schema("constraints", {
    "tip_box": (f_floats(3, 0.0, 10.0), REQ),
    "body_height": (f_floats(2, -10.0, 10.0), REQ),
    "orientation": (f_floats(2, -ANGLE, ANGLE), REQ),
    "min_support_margin": (f_num(-10.0, 10.0), REQ),
    "critical": (f_map(_CRITICAL_BAND), REQ),
})

DESCRIPTION = Schema(
    "description",
    {
        "robot": (f_str(maxlen=64), REQ),  # the instance's name in the keys
        "model": (f_str(maxlen=64), OPT),  # the robot model it runs
        "description": (f_str(maxlen=4096), OPT),
        "legs": (f_list(f_str(maxlen=32), N_LEGS), REQ),
        "links": (f_map(Schema("links", {"coxa": (f_num(0.0, 10.0), REQ),
                                         "femur": (f_num(0.0, 10.0), REQ),
                                         "tibia": (f_num(0.0, 10.0), REQ)})), REQ),
        "mounts": (f_vectors(N_LEGS, 4, 10.0), REQ),  # x, y, z (m), yaw (rad)
        "joint_limits": (f_vectors(N_JOINTS, 2, ANGLE), REQ),
        "nominal_joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), REQ),
        "nominal_tips": (f_vectors(N_LEGS, 3, 10.0), REQ),
        "constraints": (f_map(_CONSTRAINTS), REQ),
        "servo_ids": (f_ints(N_JOINTS, 0, 253), REQ),
        "geometry_hash": (f_str(maxlen=128), OPT),
        "constraints_hash": (f_str(maxlen=128), OPT),
        "calibration_hash": (f_str(maxlen=128), OPT),
    },
    doc="The robot model in SI units (kinematics service).",
)

GAIT_GOAL = Schema(
    "gait/goal",
    {
        "x": (f_num(-1e4, 1e4), OPT),  # walk to (x, y) in the odometry frame, m
        "y": (f_num(-1e4, 1e4), OPT),
        "vx": (f_num(-1.0, 1.0), OPT),  # walk at this body velocity, m/s, rad/s
        "vy": (f_num(-1.0, 1.0), OPT),
        "wz": (f_num(-3.0, 3.0), OPT),
        "stop": (F_BOOL, OPT),
    },
    doc="{x, y} (walk there), {vx, vy, wz} (walk at that velocity; stops by itself 0.5 s "
        "after the last one) or {stop: true}.",
)

GAIT_STATUS = Schema(
    "gait/status",
    {
        "t": (F_T, REQ),
        "mode": (f_str(GAIT_MODES), REQ),
        "gait": (f_str(), REQ),
        "phase": (f_num(0.0, 1.0), REQ),
        "odometry": (f_floats(3, -1e4, 1e4), REQ),
        # The legs the gait has in stance, so the monitor can tell support legs without
        # knowing the gait's schedule.
        "stance": (f_bools(N_LEGS), OPT),
        "owner": (f_str(maxlen=64), OPT),  # who paused the gait ("" when nobody)
        "reason": (f_str(maxlen=512), OPT),  # why it is paused
        "remaining": (f_num(0.0, 1e5), OPT),  # m to the goal
        "velocity": (f_floats(3, -10.0, 10.0), OPT),  # commanded vx, vy, wz
        "pose": (f_floats(3, -1.0, 1.0), OPT),  # body height (m), roll, pitch (rad) offsets
        # The deliberate body tilt (roll, pitch, rad, relative to gravity) on a slope steeper
        # than the model's level slope: the least the workspace needs (a relaxed constraint).
        "tilt": (f_floats(2, -1.0, 1.0), OPT),
        # The servos as the driver last answered (servo/owner): "owned" by the gait,
        # "not_owned", or "unconfirmed" (a release it did not acknowledge).
        "servos": (f_str(("owned", "not_owned", "unconfirmed")), OPT),
    },
    doc="Gait → all, at the command rate; also the reply of gait/control.",
)

GAIT_CONTROL = Schema(
    "gait/control",
    {
        "op": (f_str(GAIT_OPS), REQ),
        "owner": (f_str(maxlen=64), OPT),
        "joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), OPT),  # with set_nominal
        # With set_nominal: the stance to walk with when it differs from where the robot
        # stands now (`joints`); the gait steps each foot onto it in its next swing.
        "nominal": (f_floats(N_JOINTS, -ANGLE, ANGLE), OPT),
        # With set_nominal: footholds on the observed ground, body level.
        "level": (F_BOOL, OPT),
        # With set_nominal: legs to lift first when walking resumes (a foot that slipped
        # steps off the ground it slipped on instead of bearing load there again).
        "swing_first": (f_list(f_int(0, N_LEGS - 1), N_LEGS), OPT),
        # With set_nominal: the body stands tilted by this (roll, pitch) about level, rad
        # (a recovery on a steep slope aims at the tilt the monitor relaxes about); the
        # gait's own tilt starts there. Default: level.
        "tilt": (f_floats(2, -0.5, 0.5), OPT),
        # With pose: body offsets within the constraints.
        "height": (f_num(-0.2, 0.2), OPT),  # m
        "roll": (f_num(-0.5, 0.5), OPT),  # rad
        "pitch": (f_num(-0.5, 0.5), OPT),  # rad
    },
    doc="The stabiliser's hand-over (pause / resume / set_nominal), status, body pose.",
)

GAIT_CONTROL_REPLY = GAIT_STATUS

# --- stabiliser events: one schema per kind ---------------------------------------------

_EVENT_BASE = Schema("stabiliser/event", {
    "t": (F_T, REQ),
    "event": (f_str(STABILISER_EVENTS), REQ),
    "attempt": (f_int(0, 100), OPT),
})
F_LEGS = f_list(f_int(0, N_LEGS - 1), N_LEGS)
# The legs a critical state names: slipping (slip.<leg>), lost (a servo in alarm or limp).
_LEGS = {"slipping": (F_LEGS, OPT), "lost": (F_LEGS, OPT)}
_TRIGGER = {
    "class": (f_str(CLASSES), REQ),
    "violations": (F_STRS, REQ),
    "state_seq": (F_SEQ, REQ),
    "margin": (f_num(-10.0, 10.0), REQ),
    "slip": (f_floats(N_LEGS, 0.0, 100.0), OPT),
    "servo_seq": (F_SEQ, OPT),  # the servo state the monitor's state was made from
    "state_t": (F_T, OPT),  # the state's t (the monitor's clock)
    **_LEGS,
}
F_DEG2 = f_floats(2, -180.0, 180.0)

STABILISER_EVENT = Tagged("stabiliser/event", "event", {
    "ready": _EVENT_BASE.extend("ready", mode=(f_str(("on", "off")), REQ)),
    "critical": _EVENT_BASE.extend("critical", "A state turned critical (or unstable).",
                                   **_TRIGGER),
    "observed": _EVENT_BASE.extend("observed", "A critical state seen with --off.",
                                   **_TRIGGER),
    "executing": _EVENT_BASE.extend(
        "executing", "The first recovery command went out.",
        latency_s=(F_SECONDS, REQ),  # the triggering state received → first command
        plan_total_s=(F_SECONDS, OPT),  # recovery planning started → first command
        duration_s=(F_SECONDS, OPT),  # of the stream
        fallback=(F_BOOL, OPT),
        execution=(f_str(EXECUTIONS), OPT),
        # The triggering state: its seq, t (the monitor's clock), servo state seq (the
        # driver's), and when it arrived (the stabiliser's clock); paused_s / acquired_s:
        # from its arrival to the gait's pause acknowledged / the servos granted.
        trigger_seq=(F_SEQ, OPT),
        trigger_t=(F_T, OPT),
        trigger_servo_seq=(F_SEQ, OPT),
        trigger_rx_t=(F_T, OPT),
        paused_s=(F_SECONDS, OPT),
        acquired_s=(F_SECONDS, OPT),
        **_LEGS,
    ),
    "rearmed": _EVENT_BASE.extend(
        "rearmed", "servo/torque enable re-armed a lost leg's servos.",
        ids=(F_IDS, REQ),  # the servos the stabiliser re-armed
        alarmed_ids=(F_IDS, REQ),  # still in alarm afterwards (the driver's reply)
        unconfirmed_ids=(F_IDS, OPT),
    ),
    "planned": _EVENT_BASE.extend(
        "planned", "p_s = p_c ∪ p_near,r planned (§8.4.1) and how the recovery runs.",
        nn_s=(F_SECONDS, REQ),
        plan_s=(F_SECONDS, REQ),
        fallback=(F_BOOL, REQ),
        from_unstable=(F_BOOL, OPT),
        nodes=(F_COUNT, OPT),
        path_nodes=(F_COUNT, OPT),
        connect_nodes=(F_COUNT, OPT),
        valid_fraction=(f_num(0.0, 1.0), OPT),
        inclination_deg=(F_DEG2, OPT),
        tree_inclination_deg=(F_DEG2, OPT),
        drag_m=(f_num(0.0, 100.0), OPT),
        execution=(f_str(EXECUTIONS), REQ),
        step_order=(f_list(f_int(0, N_LEGS - 1), N_LEGS), OPT),
        skipped=(f_list(f_int(0, N_LEGS - 1), N_LEGS), OPT),
        duration_s=(F_SECONDS, OPT),
        notes=(F_STRS, OPT),
        body_why=(F_STRS, OPT),
        body_placed=(f_list(f_int(0, N_LEGS - 1), N_LEGS), OPT),
        body_shift_m=(f_floats(3, -10.0, 10.0), OPT),
        body_class=(f_str(CLASSES), OPT),
        body_notes=(F_STRS, OPT),
        tilt_deg=(F_DEG2, OPT),  # the body's tilt at the end (state.tilt; zero: level)
        # p_s for telemetry, thinned to ≤ 256 rows (first and last kept): 18 floats a row
        # stay well inside MAX_PAYLOAD_BYTES.
        path=(f_list(f_floats(N_JOINTS, -ANGLE, ANGLE), 256), OPT),
        **_LEGS,
    ),
    "recovered": _EVENT_BASE.extend(
        "recovered", "A stable state after the recovery.",
        recovery_s=(F_SECONDS, REQ),  # the first trigger's arrival → the stable state's
        fallback=(F_BOOL, OPT),
        margin=(f_num(-10.0, 10.0), OPT),
        execution=(f_str(EXECUTIONS), OPT),
        placed=(F_LEGS, OPT),  # legs put down at c_init on the way
        rearmed=(F_IDS, OPT),  # servos re-armed on the way
        # How many recoveries in a row this cause came back right after the hand-back
        # (the legs it named, within RECUR_S); resumed false: the gait was left paused.
        recurrence=(f_int(0, 1000), OPT),
        resumed=(F_BOOL, OPT),
    ),
    "failed": _EVENT_BASE.extend(
        "failed", "A recovery step failed; the reason says which and why.",
        reason=(f_str(maxlen=512), REQ),
        # The step that failed: pause, acquire, plan, stream, torque, replace, settle,
        # release, set_nominal, resume, driver, monitor; hold: the driver was asked to.
        step=(f_str(maxlen=64), OPT),
        hold=(F_BOOL, OPT),
        execution=(f_str(EXECUTIONS), OPT),
        last_class=(f_str(("", *CLASSES)), OPT),
        violations=(F_STRS, OPT),
    ),
}, doc="Stabiliser → all: each step of a recovery with its timings.")

# --- the simulator ------------------------------------------------------------------------

SIM_TRUTH = Schema(
    "sim/truth",
    {
        "t": (f_num(0.0, 1e12), REQ),  # sim time, s
        "seq": (F_SEQ, OPT),
        "position": (f_floats(3, -1e4, 1e4), REQ),
        "quat": (f_floats(4, -1.0001, 1.0001), REQ),
        "contacts": (f_bools(N_LEGS), REQ),
        "foot_speed": (f_floats(N_LEGS, 0.0, 1e3), REQ),
        "overload": (f_bools(N_JOINTS), REQ),
        # The foot sites (DH tips) in W, m, for scoring static stability (thesis §9.3).
        "feet": (f_vectors(N_LEGS, 3, 1e4), OPT),
        "ground": (f_floats(N_LEGS, -1e4, 1e4), OPT),  # the ground's height under each foot
        # Joint torque imposed from outside beyond what the servo can hold, N·m (|τ| the
        # gear train carries while back-driven past stall).
        "external_torque": (f_floats(N_JOINTS, 0.0, 1e3), OPT),
        "plate": (f_floats(3, -1e4, 1e4), OPT),  # the plate's centre in W
    },
    doc="Sim → experiments: ground truth (W; floor at z = 0).",
)

SIM_CONTROL = Schema(
    "sim/control",
    {
        "op": (f_str(SIM_OPS), REQ),
        "joints": (f_floats(N_JOINTS, -ANGLE, ANGLE), OPT),  # reset: stand here
        "force": (f_floats(3, -1e3, 1e3), OPT),  # push, N (W)
        "duration": (f_num(0.0, 60.0), OPT),  # push, s
        "leg": (f_int(0, N_LEGS - 1), OPT),  # plate: under this leg's foot
        "friction": (f_num(0.0, 5.0), OPT),  # plate: μ foot–plate
        "offset": (f_floats(2, -1.0, 1.0), OPT),  # plate: m in W's x, y
        "free": (F_BOOL, OPT),  # plate: a loose plate the foot carries away
        "mass": (f_num(0.001, 10.0), OPT),  # plate: kg (free plate)
        "floor_friction": (f_num(0.0, 5.0), OPT),  # plate: μ plate–floor (free plate)
        "scene": (f_str(SCENES), OPT),
        "slope_deg": (f_num(-45.0, 45.0), OPT),
        "slope_length": (f_num(0.1, 20.0), OPT),  # scene: the incline's horizontal run, m
        "terrain_seed": (f_int(0, 2**32 - 1), OPT),  # scene: the rough height field's seed
        # writelog: entries newer than `since` (the sim host's monotonic s), at most `limit`
        "since": (f_num(0.0, 1e12), OPT),
        "limit": (f_int(1, 20_000), OPT),
        # faults: what the emulated devices inject from now on (all absent = no faults)
        "corrupt_byte_fraction": (f_num(0.0, 1.0), OPT),
        "drop_reply_fraction": (f_num(0.0, 1.0), OPT),
        "silent_ids": (f_list(F_ID, N_JOINTS), OPT),
        "imu_silent": (F_BOOL, OPT),
    },
    doc="Requests to the simulated robot (experiments, tests, the demo).",
)

_SIM_REPLY_BASE = Schema("sim/control reply", {"ok": (F_BOOL, REQ), "op": (f_str(SIM_OPS), REQ)})
SIM_CONTROL_REPLY = Tagged("sim/control reply", "op", {
    "reset": _SIM_REPLY_BASE.extend("reset", t=(f_num(0.0, 1e12), REQ),
                                    height=(f_num(-10.0, 10.0), REQ)),
    "push": _SIM_REPLY_BASE.extend("push", force=(f_floats(3, -1e3, 1e3), REQ),
                                   duration=(f_num(0.0, 60.0), REQ)),
    "plate": _SIM_REPLY_BASE.extend("plate", leg=(f_int(0, N_LEGS - 1), REQ),
                                    friction=(f_num(0.0, 5.0), REQ),
                                    centre=(f_floats(3, -1e4, 1e4), REQ),
                                    free=(F_BOOL, OPT), mass=(f_num(0.0, 10.0), OPT),
                                    floor_friction=(f_num(0.0, 5.0), OPT)),
    "devices": _SIM_REPLY_BASE.extend("devices", servo=(f_str(maxlen=4096), REQ),
                                      imu=(f_str(maxlen=4096), REQ),
                                      baudrate=(f_int(1, 10**7), REQ),
                                      imu_rate_hz=(f_num(0.0, 1e4), REQ)),
    "scene": _SIM_REPLY_BASE.extend("scene", scene=(f_str(SCENES), REQ),
                                    slope_deg=(f_num(-45.0, 45.0), REQ),
                                    slope_length=(f_num(0.1, 20.0), OPT),
                                    terrain_seed=(f_int(0, 2**32 - 1), OPT)),
    "writelog": _SIM_REPLY_BASE.extend(
        "writelog",
        # [monotonic s, servo id, register address, value]
        entries=(f_list(f_floats(4, -1e12, 1e12), 20_000), REQ),
        dropped=(F_COUNT, REQ),  # entries newer than `since` left out by `limit`
        lost=(F_COUNT, OPT),  # entries the bounded log no longer holds (overflowed)
        now=(F_T, REQ)),
    "faults": _SIM_REPLY_BASE.extend("faults", corrupt_byte_fraction=(f_num(0.0, 1.0), REQ),
                                     drop_reply_fraction=(f_num(0.0, 1.0), REQ),
                                     silent_ids=(F_IDS, REQ),
                                     imu_silent=(F_BOOL, OPT)),
    # status: the scene and every physics parameter in force (published with results)
    "status": _SIM_REPLY_BASE.extend(
        "status",
        robot=(f_str(maxlen=64), REQ), scene=(f_str(SCENES), REQ),
        t=(f_num(0.0, 1e12), REQ), dt=(f_num(0.0, 1.0), REQ),
        physics=(f_any(), OPT)),
})


ALL: dict[str, Schema | Tagged] = {
    s.name: s for s in (
        SERVO_STATE, SERVO_CMD, SERVO_OWNER_REQUEST, SERVO_OWNER_REPLY, TORQUE_REQUEST,
        TORQUE_REPLY, IMU, DRIVER_STATUS, STATE, FK_REQUEST, FK_REPLY, IK_REQUEST, IK_REPLY,
        DESCRIPTION, GAIT_GOAL, GAIT_STATUS, GAIT_CONTROL, STABILISER_EVENT, SIM_TRUTH,
        SIM_CONTROL, SIM_CONTROL_REPLY,
    )
}


def json_schemas() -> dict[str, dict[str, Any]]:
    """The whole contract as JSON Schemas, by file name (``servo_state.json``, ...)."""
    return {name.replace("/", "_").replace(" ", "_") + ".json": s.json_schema()
            for name, s in ALL.items()}


def write_json_schemas(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for fname, schema in json_schemas().items():
        p = directory / fname
        p.write_text(json.dumps(schema, indent=2, ensure_ascii=False) + "\n")
        out.append(p)
    return out


def check_joint_limits(position: list[float], limits: tuple[tuple[float, float], ...]) -> None:
    """Raise MessageError naming the first joint outside its [lo, hi] limit."""
    for i, (q, (lo, hi)) in enumerate(zip(position, limits, strict=True)):
        if not lo <= q <= hi:
            raise MessageError(
                f"position[{i}]: {math.degrees(q):.1f}° outside the joint limit "
                f"[{math.degrees(lo):.0f}°, {math.degrees(hi):.0f}°]"
            )


if __name__ == "__main__":  # python -m common.messages DIR: export the JSON Schemas
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/schemas")
    for p in write_json_schemas(target):
        print(p)
