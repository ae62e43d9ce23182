"""The keyboard teleop's logic, free of I/O: (state, key) → (new state, messages).

``hexapod teleop`` (tools/teleop.py) reads keys from the terminal, feeds them here with
``time.monotonic()``, calls :func:`tick` at its republish rate and sends what comes
back: velocity goals on ``gait/goal`` (``{vx, vy, wz}``, or ``{stop: true}``) and body
poses as ``gait/control {op: "pose"}``.

Keys (body frame, REP 103: x forward, y left, z up):

=================  =================================================================
``w`` / ↑, ``s`` / ↓   forward / back (vx)
``a`` / ←, ``d`` / →   left / right (vy)
``q``, ``e``           turn left / right (wz, counter-clockwise positive)
``+``, ``-``           speed scale up / down (10 % steps, 10–100 % of the maxima)
space                  stop (every axis to 0, ``{stop: true}`` sent)
``r``, ``f``           body up / down (pose height)
``i``, ``k``           nose up / down (pitch: positive pitch is nose down)
``j``, ``l``           roll left / right (left side down / right side down)
``0``                  pose back to level at the nominal height
``x``                  quit (a stop is sent)
=================  =================================================================

A terminal reports key presses, not releases; a held key repeats. In *hold* mode (the
default) an axis moves while its key keeps coming and falls back to 0 ``hold`` s after
its last repeat (longer than a terminal's auto-repeat delay, typically 0.25–0.66 s);
in *latch* mode an axis keeps its direction until the opposite key (which brings it to
0) or space. Every :func:`tick` while moving repeats the velocity goal, so the gait's
0.5 s deadman (its velocity goals stop by themselves) holds exactly as long as the
teleop runs: quit, kill or lose the teleop and the robot stops.

Pose offsets stay inside the model's stable band — the body-height band and the roll /
pitch limits of the constraints (thesis eq. 6.5, 6.6) less their critical margins
(§6.8) — and inside what the ``gait/control`` schema takes; the gait checks the whole
posed stance and may still refuse, and then the teleop goes back to the last pose it
accepted (:func:`on_pose_reply`). Nothing this module emits is refused by the
``GAIT_GOAL`` / ``GAIT_CONTROL`` schemas (the tests check every key sequence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from common.model import RobotModel

# The schema bounds (common/messages.py GAIT_GOAL, GAIT_CONTROL): never exceeded.
SCHEMA_SPEED = 1.0  # |vx|, |vy| m/s
SCHEMA_TURN = 3.0  # |wz| rad/s
SCHEMA_HEIGHT = 0.2  # |height| m
SCHEMA_ANGLE = 0.5  # |roll|, |pitch| rad

HOLD_S = 0.75  # hold mode: an axis stops this long after its key's last repeat
HEIGHT_STEP = 0.005  # m per r / f
ANGLE_STEP = math.radians(1.0)  # rad per i / k / j / l
SCALE_STEP = 0.1
SCALE_MIN = 0.1
SCALE_MAX = 1.0

# key name → (axis, direction): axis 0 vx, 1 vy, 2 wz
MOTION: dict[str, tuple[int, int]] = {
    "w": (0, 1), "up": (0, 1), "s": (0, -1), "down": (0, -1),
    "a": (1, 1), "left": (1, 1), "d": (1, -1), "right": (1, -1),
    "q": (2, 1), "e": (2, -1),
}
# key name → (pose index, sign): 0 height, 1 roll, 2 pitch
POSE: dict[str, tuple[int, int]] = {
    "r": (0, 1), "f": (0, -1),
    "l": (1, 1), "j": (1, -1),
    "k": (2, 1), "i": (2, -1),
}
SPEED_KEYS = {"+": 1, "=": 1, "-": -1, "_": -1}
STOP_KEY = " "
QUIT_KEY = "x"
LEVEL_KEY = "0"


@dataclass(frozen=True)
class Limits:
    """What the teleop may ask for: speed maxima and the pose band."""

    max_speed: float  # m/s, at scale 1
    max_turn: float  # rad/s, at scale 1
    height: tuple[float, float]  # m, pose height offset (lo, hi)
    roll: float  # rad, |roll| ≤
    pitch: float  # rad, |pitch| ≤

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_speed) and 0.0 < self.max_speed <= SCHEMA_SPEED):
            raise ValueError(f"max speed: expected a number in (0, {SCHEMA_SPEED:g}] m/s, "
                             f"got {self.max_speed}")
        if not (math.isfinite(self.max_turn) and 0.0 < self.max_turn <= SCHEMA_TURN):
            raise ValueError(f"max turn: expected a number in (0, {SCHEMA_TURN:g}] rad/s, "
                             f"got {self.max_turn}")
        lo, hi = self.height
        if not (-SCHEMA_HEIGHT <= lo <= 0.0 <= hi <= SCHEMA_HEIGHT):
            raise ValueError(f"height band {self.height}: must hold 0 within ±{SCHEMA_HEIGHT}")
        for name, v in (("roll", self.roll), ("pitch", self.pitch)):
            if not 0.0 <= v <= SCHEMA_ANGLE:
                raise ValueError(f"{name} limit {v}: expected 0..{SCHEMA_ANGLE} rad")


def limits_of(model: RobotModel, max_speed: float, max_turn: float) -> Limits:
    """The pose band of ``model`` (stable, not critical, on level ground with the feet at
    their nominal height) and the given speed maxima."""
    z0 = sum(p[2] for p in model.nominal_tips) / len(model.nominal_tips)  # tips below B
    d_l, d_h = model.constraints.body_height
    band = model.critical.body_height_margin
    # Raised by h, the ground is at z0 − h in the body frame: d_l + band ≤ z0 − h ≤ d_h − band.
    lo = max(-SCHEMA_HEIGHT, min(0.0, z0 - (d_h - band)))
    hi = min(SCHEMA_HEIGHT, max(0.0, z0 - (d_l + band)))
    o_l, o_h = model.constraints.orientation
    om = model.critical.orientation_margin
    angle = min(SCHEMA_ANGLE, max(0.0, min(-o_l, o_h) - om))
    # to the nanometre / nanoradian, as the steps are (the band's arithmetic leaves 1e-17s)
    return Limits(max_speed, max_turn, (_clean(lo), _clean(hi)), _clean(angle), _clean(angle))


@dataclass(frozen=True)
class Out:
    """A message to send: ``goal`` (a GAIT_GOAL payload) or ``pose`` (a GAIT_CONTROL one)."""

    kind: str
    payload: dict[str, Any]


@dataclass(frozen=True)
class Teleop:
    """The teleop's state. ``direction`` per axis (vx, vy, wz) is −1, 0 or +1."""

    limits: Limits
    latch: bool = False
    hold: float = HOLD_S
    direction: tuple[int, int, int] = (0, 0, 0)
    until: tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)
    scale: float = 0.5
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # asked for: height, roll, pitch
    accepted: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the last the gait accepted
    pose_known: bool = False  # pose taken from the gait's status yet
    moving: bool = False  # a velocity goal was the last thing sent
    quit: bool = False
    note: str = field(default="")

    def velocity(self) -> tuple[float, float, float]:
        """The body velocity asked for now (m/s, m/s, rad/s)."""
        lim = self.limits
        maxima = (lim.max_speed, lim.max_speed, lim.max_turn)
        return tuple(  # type: ignore[return-value]
            _clamp(_clean(d * self.scale * m), -m, m)
            for d, m in zip(self.direction, maxima, strict=True))


def _clean(v: float) -> float:
    """Rounded so repeated steps do not drift (0.1 + 0.2 ≠ 0.3), and never −0."""
    return round(v, 9) + 0.0


def _clamp(v: float, lo: float, hi: float) -> float:
    """Into [lo, hi], after rounding (a rounded value may lie just outside)."""
    return min(hi, max(lo, v))


def _goal(state: Teleop) -> Out:
    vx, vy, wz = state.velocity()
    return Out("goal", {"vx": vx, "vy": vy, "wz": wz})


STOP = Out("goal", {"stop": True})


def press(state: Teleop, key: str, now: float) -> tuple[Teleop, list[Out]]:
    """A key pressed (or repeated) at ``now``: the new state and what to send."""
    if state.quit:
        return state, []
    if key in MOTION:
        axis, sign = MOTION[key]
        d = list(state.direction)
        until = list(state.until)
        if state.latch:
            d[axis] = max(-1, min(1, d[axis] + sign))
        else:
            d[axis] = sign
            until[axis] = now + state.hold
        new = replace(state, direction=tuple(d), until=tuple(until),  # type: ignore[arg-type]
                      note="")
        if new.direction == state.direction and state.moving:
            return new, []  # a repeat: the tick republishes it
        return _motion(new)
    if key in SPEED_KEYS:
        scale = _clean(min(SCALE_MAX, max(SCALE_MIN, state.scale
                                          + SPEED_KEYS[key] * SCALE_STEP)))
        new = replace(state, scale=scale, note=f"speed {scale * 100:.0f} %")
        return new, ([_goal(new)] if new.moving else [])
    if key == STOP_KEY:
        return _stopped(state, "stopped"), [STOP]
    if key == QUIT_KEY:
        return replace(_stopped(state, "quit"), quit=True), [STOP]
    if key in POSE or key == LEVEL_KEY:
        return _pose(state, key)
    return replace(state, note=f"key {key!r}: not a teleop key"), []


def _stopped(state: Teleop, note: str) -> Teleop:
    return replace(state, direction=(0, 0, 0), until=(-math.inf,) * 3, moving=False,
                   note=note)


def _motion(state: Teleop) -> tuple[Teleop, list[Out]]:
    """What a change of direction sends: the velocity, or one stop when it fell to 0."""
    if any(state.direction):
        return replace(state, moving=True), [_goal(state)]
    if state.moving:
        return replace(state, moving=False), [STOP]
    return state, []


def tick(state: Teleop, now: float) -> tuple[Teleop, list[Out]]:
    """The republish tick (≥ 5 Hz): held axes whose key stopped repeating fall to 0; while
    moving the velocity goal is sent again (the gait's deadman), and once when it stops."""
    if state.quit:
        return state, []
    if not state.latch:
        d = tuple(0 if now >= u else v for v, u in zip(state.direction, state.until,
                                                        strict=True))
        if d != state.direction:
            return _motion(replace(state, direction=d))  # type: ignore[arg-type]
    if state.moving:
        return state, [_goal(state)]
    return state, []


def _pose(state: Teleop, key: str) -> tuple[Teleop, list[Out]]:
    lim = state.limits
    if key == LEVEL_KEY:
        pose = (0.0, 0.0, 0.0)
    else:
        index, sign = POSE[key]
        p = list(state.pose)
        step = HEIGHT_STEP if index == 0 else ANGLE_STEP
        lo, hi = (lim.height if index == 0 else
                  ((-lim.roll, lim.roll) if index == 1 else (-lim.pitch, lim.pitch)))
        p[index] = _clamp(_clean(p[index] + sign * step), lo, hi)
        pose = (p[0], p[1], p[2])
        if pose == state.pose:
            what = ("height", "roll", "pitch")[index]
            return replace(state, note=f"{what} at its limit"), []
    new = replace(state, pose=pose, note="")
    height, roll, pitch = pose
    return new, [Out("pose", {"op": "pose", "height": height, "roll": roll, "pitch": pitch})]


def on_pose_reply(state: Teleop, pose: tuple[float, float, float], ok: bool,
                  why: str = "") -> Teleop:
    """The gait's answer to the pose request ``pose``: accepted, or refused (``why``) and
    the teleop goes back to the last pose accepted."""
    if ok:
        return replace(state, accepted=pose)
    return replace(state, pose=state.accepted, note=why or "pose refused")


def on_status(state: Teleop, status: dict[str, Any]) -> Teleop:
    """The first gait/status: start posing from the pose the gait has (clamped into the
    teleop's band; what the gait holds was accepted once)."""
    if state.pose_known or "pose" not in status:
        return state
    lim = state.limits
    h, r, p = (float(v) for v in status["pose"])
    if not all(math.isfinite(v) for v in (h, r, p)):
        return replace(state, pose_known=True)
    pose = (_clamp(_clean(h), *lim.height), _clamp(_clean(r), -lim.roll, lim.roll),
            _clamp(_clean(p), -lim.pitch, lim.pitch))
    return replace(state, pose=pose, accepted=pose, pose_known=True)


# --- the terminal's bytes → key names ------------------------------------------------------

_ESCAPES = {"A": "up", "B": "down", "C": "right", "D": "left"}
_MAX_SEQUENCE = 16  # bytes of an escape sequence kept across reads


class KeyDecoder:
    """Bytes from a terminal in cbreak mode → key names (``"w"``, ``"up"``, ``" "``).

    Arrows arrive as ``ESC [ A`` (or ``ESC O A`` in application mode) and may be split
    across reads: an incomplete sequence is kept for the next :meth:`feed`. Other escape
    sequences (function keys) and control bytes are dropped. Letters are lower-cased
    (caps lock must not change what a key does).
    """

    def __init__(self) -> None:
        self._pending = ""

    def feed(self, data: bytes) -> list[str]:
        text = self._pending + data.decode("utf-8", errors="ignore")
        self._pending = ""
        keys: list[str] = []
        i = 0
        while i < len(text):
            c = text[i]
            if c == "\x1b":
                if i + 1 >= len(text) or (text[i + 1] in "[O" and i + 2 >= len(text)):
                    self._pending = text[i:]  # the rest of the sequence comes next
                    break
                if text[i + 1] not in "[O":
                    i += 1  # a lone ESC
                    continue
                j = i + 2
                while j < len(text) and not ("@" <= text[j] <= "~"):
                    j += 1  # parameters of a CSI sequence
                if j >= len(text):
                    # the rest of the sequence comes next (a runaway one is dropped)
                    self._pending = text[i:] if len(text) - i <= _MAX_SEQUENCE else ""
                    break
                name = _ESCAPES.get(text[j]) if j == i + 2 else None
                if name is not None:
                    keys.append(name)
                i = j + 1
                continue
            if c == " " or c.isprintable():
                keys.append(c.lower())
            i += 1
        return keys

    def flush(self) -> list[str]:
        """No more bytes came: a pending lone ESC is dropped."""
        self._pending = ""
        return []
