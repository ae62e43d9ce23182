"""The safety envelope of a servo command: what the driver lets reach the servos.

A goal (18 joint angles, DESIGN §3 order) is inside the envelope when

1. **range** — every joint lies within its safe range (``RobotModel.safety``: narrower
   than the AX-18A's ±150°, see the derivation in common/robots/*.toml);
2. **collision** — no two neighbouring legs come closer than the clearance. Each leg is
   the polyline coxa joint → femur joint → knee → tip of the DH chain (eq. 4.5–4.7,
   the same FK as common.kinematics, here in scalar Python), and the clearance is
   between the centre lines of the links (twice a link's half-width); neighbours
   are the legs next to each other around the body (FL–FR, FL–ML, ML–RL, RL–RR,
   FR–MR, MR–RR). Seen from above, neighbouring legs must not cross either: a leg
   passing over or under its neighbour hits it as soon as one of them moves down;
3. **slew** — no joint is farther than ``v_max · dt + tolerance`` from the reference:
   the previous goal of the same stream, with ``dt`` from the two commands' own ``t``
   stamps (the sender's clock, so network jitter does not shrink it), capped at
   ``dt_cap`` (a stream that paused gets no larger step than that); at the start of a
   stream (after a hold, a new owner, start-up) the reference is the goal the servos
   hold — the previous stream's last one, or after a hold, a torque change or start-up
   their present position (the driver knows which) — and ``dt`` is ``dt_cap``. Nor
   farther than ``v_max · (t − t_j) + tolerance`` from any earlier goal ``j`` of the
   stream, so that many small steps, each within its own
   tolerance, cannot add up to more (:class:`SlewTracker`). The sender's clock is
   trusted for the rate; the servo's Moving Speed (v_max, see 4.) bounds the motion
   whatever the stamps say;
4. **speed** — no requested joint speed above ``v_max`` (and the driver writes
   ``v_max`` where none is requested: Moving Speed 0 would be the AX's full speed).

Each check returns ``None`` or a :class:`Violation` whose ``reason`` is the short name
the driver counts in ``driver/status`` (``range``, ``collision``, ``slew``, ``speed``)
and whose ``text`` says what was wrong.

The same functions check every goal the emulated bus logged (tests/test_fuzz_services.py).
Pure Python, no numpy: the board-side driver imports this module.

::

    top view, leg frames (DESIGN §3)          one leg, side view
          x                                     coxa joint  femur joint
    FL .--^--. FR     mounts: front ±45°,        A ───────── B
      /   |   \\              middle ±90°,                    \\ femur
    ML|   B---|-> −y          rear ±135°                       C  knee
      \\       /                                                \\ tibia
    RL '-----' RR     neighbours: FL–FR, FL–ML, ML–RL,           D  tip
                      RL–RR, FR–MR, MR–RR
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from common.model import N_JOINTS, N_LEGS, RobotModel

Vec = tuple[float, float, float]

# Legs next to each other around the body (leg indices of DESIGN §3).
NEIGHBOURS: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (2, 4), (4, 5), (1, 3), (3, 5))


@dataclass(frozen=True)
class Violation:
    reason: str  # "range", "collision", "slew", "speed"
    text: str

    def __str__(self) -> str:
        return self.text


@dataclass(frozen=True)
class Envelope:
    """The model's numbers the checks need, in SI units, made once per model."""

    ranges: tuple[tuple[float, float], ...]  # 18 × (lo, hi), rad
    v_max: float  # rad/s
    dt_cap: float  # s
    slew_tolerance: float  # rad
    clearance: float  # m
    coxa: float  # link lengths, m
    femur: float
    tibia: float
    mounts: tuple[tuple[float, float, float, float, float], ...]  # x, y, z, cos yaw, sin yaw


def of_model(model: RobotModel) -> Envelope:
    s = model.safety
    mounts = tuple(
        (x, y, z, math.cos(yaw), math.sin(yaw))
        for (x, y, z), yaw in zip(model.mount_xyz, model.mount_yaw, strict=True)
    )
    return Envelope(
        ranges=s.joint_ranges,
        v_max=s.joint_speed_max,
        dt_cap=s.slew_dt_cap,
        slew_tolerance=s.slew_tolerance,
        clearance=s.leg_clearance,
        coxa=model.links.coxa,
        femur=model.links.femur,
        tibia=model.links.tibia,
        mounts=mounts,
    )


# --- 1. ranges ---------------------------------------------------------------------------


def check_ranges(env: Envelope, goal: Sequence[float]) -> Violation | None:
    for i, (q, (lo, hi)) in enumerate(zip(goal, env.ranges, strict=True)):
        if not lo <= q <= hi:
            return Violation("range", f"position[{i}]: {math.degrees(q):.1f}° outside the "
                             f"safe range [{math.degrees(lo):.0f}°, {math.degrees(hi):.0f}°]")
    return None


# --- 2. neighbouring legs ---------------------------------------------------------------


def leg_points(env: Envelope, leg: int, q: Sequence[float]) -> tuple[Vec, Vec, Vec, Vec]:
    """Coxa joint, femur joint, knee and tip of ``leg`` in B for its joints ``q[3 leg:]``."""
    c, f, t = q[3 * leg], q[3 * leg + 1], q[3 * leg + 2]
    x0, y0, z0, cy, sy = env.mounts[leg]
    cc, sc = math.cos(c), math.sin(c)
    # Horizontal direction of the leg (coxa angle about the mount's yaw) in B.
    ux, uy = cy * cc - sy * sc, sy * cc + cy * sc
    r_knee = env.coxa + env.femur * math.cos(f)
    z_knee = env.femur * math.sin(f)
    r_tip = r_knee + env.tibia * math.cos(f + t)
    z_tip = z_knee + env.tibia * math.sin(f + t)
    return (
        (x0, y0, z0),
        (x0 + env.coxa * ux, y0 + env.coxa * uy, z0),
        (x0 + r_knee * ux, y0 + r_knee * uy, z0 + z_knee),
        (x0 + r_tip * ux, y0 + r_tip * uy, z0 + z_tip),
    )


def segment_distance(p1: Vec, q1: Vec, p2: Vec, q2: Vec) -> float:
    """Shortest distance between the segments p1–q1 and p2–q2 (Ericson, *Real-Time
    Collision Detection*, §5.1.9: closest points of two segments)."""
    d1 = (q1[0] - p1[0], q1[1] - p1[1], q1[2] - p1[2])
    d2 = (q2[0] - p2[0], q2[1] - p2[1], q2[2] - p2[2])
    r = (p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2])
    a = d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2]
    e = d2[0] * d2[0] + d2[1] * d2[1] + d2[2] * d2[2]
    f = d2[0] * r[0] + d2[1] * r[1] + d2[2] * r[2]
    eps = 1e-18
    if a <= eps and e <= eps:
        s = t = 0.0
    elif a <= eps:
        s, t = 0.0, min(1.0, max(0.0, f / e))
    else:
        c = d1[0] * r[0] + d1[1] * r[1] + d1[2] * r[2]
        if e <= eps:
            s, t = min(1.0, max(0.0, -c / a)), 0.0
        else:
            b = d1[0] * d2[0] + d1[1] * d2[1] + d1[2] * d2[2]
            denom = a * e - b * b
            s = min(1.0, max(0.0, (b * f - c * e) / denom)) if denom > eps else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t, s = 0.0, min(1.0, max(0.0, -c / a))
            elif t > 1.0:
                t, s = 1.0, min(1.0, max(0.0, (b - c) / a))
    dx = r[0] + d1[0] * s - d2[0] * t
    dy = r[1] + d1[1] * s - d2[1] * t
    dz = r[2] + d1[2] * s - d2[2] * t
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def _cross2(o: Vec, a: Vec, b: Vec) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def segments_cross_in_plan(p1: Vec, q1: Vec, p2: Vec, q2: Vec) -> bool:
    """Whether the segments, seen from above (x, y only), properly intersect."""
    d1, d2 = _cross2(p2, q2, p1), _cross2(p2, q2, q1)
    d3, d4 = _cross2(p1, q1, p2), _cross2(p1, q1, q2)
    return d1 * d2 < 0 and d3 * d4 < 0


_LINKS = ("coxa", "femur", "tibia")

# One link of a leg, ready for the pair tests: its ends, its midpoint and half-length
# (its bounding sphere) and its bounding box seen from above.
_Link = tuple[Vec, Vec, Vec, float, tuple[float, float, float, float]]


def _links(points: tuple[Vec, Vec, Vec, Vec]) -> list[_Link]:
    out = []
    for i in range(3):
        p, q = points[i], points[i + 1]
        mid = ((p[0] + q[0]) / 2, (p[1] + q[1]) / 2, (p[2] + q[2]) / 2)
        box = (min(p[0], q[0]), max(p[0], q[0]), min(p[1], q[1]), max(p[1], q[1]))
        out.append((p, q, mid, math.dist(p, q) / 2, box))
    return out


def _pair(a: list[_Link], b: list[_Link], limit: float) -> tuple[float, str]:
    """Closest approach of two legs' links (exact up to ``limit``: pairs whose bounding
    spheres are farther apart are skipped) and which links it is between."""
    best, which = math.inf, ""
    for i, (p1, q1, m1, h1, _b1) in enumerate(a):
        for j, (p2, q2, m2, h2, _b2) in enumerate(b):
            if math.dist(m1, m2) - h1 - h2 >= min(best, limit):
                continue  # the two links' bounding spheres are farther apart than that
            d = segment_distance(p1, q1, p2, q2)
            if d < best:
                best, which = d, f"{_LINKS[i]}–{_LINKS[j]}"
    return best, which


def _cross_in_plan(a: _Link, b: _Link) -> bool:
    ba, bb = a[4], b[4]
    if ba[1] < bb[0] or bb[1] < ba[0] or ba[3] < bb[2] or bb[3] < ba[2]:
        return False  # their boxes seen from above do not even touch
    return segments_cross_in_plan(a[0], a[1], b[0], b[1])


def closest_neighbours(env: Envelope, goal: Sequence[float]) -> tuple[float, str]:
    """The smallest distance between neighbouring legs' links for ``goal`` (m), and
    which (``"front_left femur – middle_left tibia"``); exact, not bounded."""
    from common.model import LEG_NAMES

    legs = [_links(leg_points(env, leg, goal)) for leg in range(N_LEGS)]
    best, which = math.inf, ""
    for la, lb in NEIGHBOURS:
        d, links = _pair(legs[la], legs[lb], math.inf)
        if d < best:
            a, b = links.split("–")
            best, which = d, f"{LEG_NAMES[la]} {a} – {LEG_NAMES[lb]} {b}"
    return best, which


def check_collision(env: Envelope, goal: Sequence[float]) -> Violation | None:
    from common.model import LEG_NAMES

    legs = [_links(leg_points(env, leg, goal)) for leg in range(N_LEGS)]
    for la, lb in NEIGHBOURS:
        a, b = legs[la], legs[lb]
        d, links = _pair(a, b, env.clearance)
        if d < env.clearance:
            x, y = links.split("–")
            return Violation("collision", f"legs {LEG_NAMES[la]} ({x}) and {LEG_NAMES[lb]} "
                             f"({y}) {d * 1e3:.0f} mm apart, closer than the clearance "
                             f"{env.clearance * 1e3:.0f} mm")
        # Femur and tibia seen from above (the coxa links never reach each other).
        for i in (1, 2):
            for j in (1, 2):
                if _cross_in_plan(a[i], b[j]):
                    return Violation("collision", f"legs {LEG_NAMES[la]} ({_LINKS[i]}) and "
                                     f"{LEG_NAMES[lb]} ({_LINKS[j]}) cross seen from above")
    return None


# --- 3. slew, 4. speed -----------------------------------------------------------------


def slew_budget(env: Envelope, dt: float | None) -> float:
    """How far (rad) a joint may move in one command: ``dt`` None = start of a stream."""
    span = env.dt_cap if dt is None else min(max(dt, 0.0), env.dt_cap)
    return env.v_max * span + env.slew_tolerance


def check_slew(env: Envelope, goal: Sequence[float], reference: Sequence[float],
               dt: float | None) -> Violation | None:
    budget = slew_budget(env, dt)
    for i, (q, r) in enumerate(zip(goal, reference, strict=True)):
        if abs(q - r) > budget:
            since = "the present position" if dt is None else f"the last goal ({dt:.3f} s before)"
            return Violation("slew", f"position[{i}]: {abs(q - r):.3f} rad from {since}, more "
                             f"than {budget:.3f} rad (v_max {env.v_max:g} rad/s)")
    return None


def check_speed(env: Envelope, speed: Sequence[float] | None) -> Violation | None:
    if speed is None:
        return None
    for i, v in enumerate(speed):
        if v > env.v_max:
            return Violation("speed", f"speed[{i}]: {v:.2f} rad/s above the joint speed limit "
                             f"{env.v_max:g} rad/s")
    return None


def check_pose(env: Envelope, goal: Sequence[float]) -> Violation | None:
    """Range, then collision: the checks that need no history."""
    if len(goal) != N_JOINTS:
        return Violation("range", f"position: expected {N_JOINTS} angles, got {len(goal)}")
    return check_ranges(env, goal) or check_collision(env, goal)


class SlewTracker:
    """The slew rule's memory of one stream of goals (the driver keeps one per owner).

    Each goal is checked against the previous one (``dt`` from their stamps, capped) and,
    so that many small steps cannot add up to more than ``v_max`` allows (each step has
    its own tolerance), against every earlier goal of the stream: for all earlier ``j``,
    ``|q − q_j| ≤ v_max · (t − t_j) + tolerance``. That needs only two numbers per joint,
    ``min_j (q_j − v_max t_j)`` and ``max_j (q_j + v_max t_j)``.

    :meth:`restart` starts a new stream at a known position (the present one): the next
    goal is compared with that position over ``dt_cap``.
    """

    def __init__(self, env: Envelope) -> None:
        self.env = env
        self.reference: list[float] | None = None
        self.t: float | None = None  # the stamp of the goal that set the reference
        self._t0: float | None = None  # the stream's first stamp (anchors are relative)
        self._upper: list[float] = []  # min_j (q_j − v_max (t_j − t0)), per joint
        self._lower: list[float] = []  # max_j (q_j + v_max (t_j − t0))

    def restart(self, present: Sequence[float] | None) -> None:
        self.reference = None if present is None else list(present)
        self.t = self._t0 = None
        self._upper, self._lower = [], []

    def check(self, goal: Sequence[float], t: float) -> Violation | None:
        """Check ``goal`` stamped ``t``; on success it becomes the reference."""
        if self.reference is not None:
            dt = None if self.t is None else t - self.t
            v = check_slew(self.env, goal, self.reference, dt)
            if v is not None:
                return v
        env = self.env
        if self._t0 is not None:
            tau = t - self._t0
            reach = env.v_max * tau + env.slew_tolerance
            for i, q in enumerate(goal):
                if q > self._upper[i] + reach or q < self._lower[i] - reach:
                    return Violation("slew", f"position[{i}]: faster than {env.v_max:g} rad/s "
                                     f"over the last {tau:.3f} s of the stream")
            for i, q in enumerate(goal):
                self._upper[i] = min(self._upper[i], q - env.v_max * tau)
                self._lower[i] = max(self._lower[i], q + env.v_max * tau)
        else:
            self._t0 = t
            self._upper, self._lower = list(goal), list(goal)
        self.reference, self.t = list(goal), t
        return None
