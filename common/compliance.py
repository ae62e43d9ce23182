"""Carrying the load through the AX compliance: the offset a commander adds to the joints
it wants on the legs that bear the body.

An AX servo is a proportional controller with a dead band (Compliance Margin) and a
ramp (Compliance Slope): to give torque it must be off its goal. A leg that bears the
body therefore stands below the joints commanded — with the 405 mm tibiae and the AX
default slope 32 the body sags 40–50 mm, out of the height band of eq. 9.7 while merely
standing (common/robots/phantomx_long.toml). The thesis does not model it; a commander
that sends the joints it wants gets the sag, and one that takes over by sending the
joints it measures (the stabiliser planning from the measured state) lets the servos
relax and the body drop once more.

A commander therefore never starts a stream from the measured joints alone. At a
hand-over the offset the servos carry is ``goal − present position`` (the goals the
driver holds, the positions it measures; the driver's acquire reply gives both): the new
writer adds it to the femur and tibia joints it wants on the legs that stay in support,
so its first command holds the body as the goals already held do and it does not drop
(:func:`carried`; not the coxa's: see there). The
gait keeps it on each leg until that leg lifts off (ramped out over RAMP_S, so no
command jumps); its own commands then load the leg as before
(:class:`CarriedLoad`).

Integral action on the error (driving every loaded joint onto its goal) was tried and
measured worse: with several feet fixed on the ground the joint errors cannot all be
zeroed (the feet stand where they landed, not where planned), the integrators brace the
legs against each other up to the Torque Limit, and at the AX default slope the
overload alarms latched within a few steps (the long robot walking, no plate: body down
to 0.276 m against 0.349 m without it).
"""

from __future__ import annotations

import numpy as np

from common.protocol.ax18a import RAD_PER_TICK

# The AX default Compliance Slope (e-manual): full torque at (margin + slope) ticks off
# the goal. The widest slope the project's robots run (a model may pin a stiffer one; a
# physics run may pin this default behind the model's back: the bound must hold for it).
AX_DEFAULT_SLOPE = 32
RAMP_S = 0.1  # s: a carried offset ramps out after lift-off


def full_error(compliance_margin: int, slope: int = AX_DEFAULT_SLOPE) -> float:
    """rad: the position error at which the AX compliance law gives its full torque."""
    return (compliance_margin + max(slope, AX_DEFAULT_SLOPE)) * RAD_PER_TICK


def carried(goal: np.ndarray, position: np.ndarray, loaded: np.ndarray, bound: float
            ) -> np.ndarray:
    """(6, 3): the offset the femur and tibia servos carry now on the ``loaded`` legs
    (goal − position, clipped), zero on the others and on every coxa.

    The coxa turns about the body's vertical axis: it carries only horizontal foot forces,
    which on legs standing still are the legs bracing against each other on the ground,
    not the body's weight. Kept across a recovery that shifts the body they add to it:
    with them carried, the stabilised long robot latched coxa overloads on legs that did
    not slip (front_right, middle_right) where neither it nor the unstabilised robot had
    before (the grid's 0.5 s and 1 s cells)."""
    off = np.clip((np.asarray(goal, float) - np.asarray(position, float)).reshape(6, 3),
                  -bound, bound)
    off[~np.asarray(loaded, dtype=bool)] = 0.0
    off[:, 0] = 0.0
    return off


def apply(desired: np.ndarray, offset: np.ndarray, lo: np.ndarray | None = None,
          hi: np.ndarray | None = None) -> np.ndarray:
    """(18,): ``desired + offset``, kept inside the joints' safe ranges ``[lo, hi]`` where
    the desired joint is inside them (an offset never makes a command the envelope
    refuses; a desired joint already outside is left for the envelope to refuse)."""
    q = np.asarray(desired, dtype=float).reshape(18)
    out = q + np.asarray(offset, dtype=float).reshape(18)
    if lo is None or hi is None:
        return out
    inside = (q >= lo) & (q <= hi)
    return np.where(inside, np.clip(out, lo, hi), out)


class CarriedLoad:
    """The offset a stream carries on from the hand-over (module docstring)."""

    def __init__(self, bound: float, ramp_s: float = RAMP_S,
                 ranges: np.ndarray | None = None) -> None:
        if not (bound > 0.0 and ramp_s > 0.0):
            raise ValueError(f"bad settings: bound {bound}, ramp {ramp_s}")
        self.bound = bound
        self.ramp_s = ramp_s
        # (18, 2) safe ranges (rad) the commands stay inside (common.envelope)
        self.lo, self.hi = (None, None) if ranges is None else (
            np.asarray(ranges, float)[:, 0], np.asarray(ranges, float)[:, 1])
        self.offset = np.zeros((6, 3))
        self.weight = np.zeros(6)

    def start_from(self, goal: np.ndarray | None, position: np.ndarray | None,
                   loaded: np.ndarray) -> None:
        """A new stream: carry ``goal − position`` (the goals the servos hold against the
        joints the new stream starts from: where they stand, or the stance it was handed;
        unknown: nothing)."""
        loaded = np.asarray(loaded, dtype=bool)
        if goal is None or position is None or not (np.all(np.isfinite(goal))
                                                     and np.all(np.isfinite(position))):
            self.offset[:] = 0.0
        else:
            self.offset = carried(goal, position, loaded, self.bound)
        self.weight = loaded.astype(float)

    def command(self, desired: np.ndarray, loaded: np.ndarray, dt: float) -> np.ndarray:
        """The 18 joints to send for ``desired`` with ``loaded`` legs (6,) in support."""
        q = np.asarray(desired, dtype=float).reshape(6, 3)
        lifted = ~np.asarray(loaded, dtype=bool)
        self.weight[lifted] = np.maximum(0.0, self.weight[lifted] - dt / self.ramp_s)
        self.offset[self.weight <= 0.0] = 0.0  # gone with the lift-off
        return apply(q, self.weight[:, None] * self.offset, self.lo, self.hi)

    def applied(self) -> np.ndarray:
        """(6, 3): the offset in the last command."""
        return self.weight[:, None] * self.offset


# The load governor (LoadGovernor): a joint whose Present Load is at this fraction of full
# scale, pushed further the way it pushes, is given no more error than it has, shrunk by
# GOVERN_SHRINK per command until its load falls below; the ceiling then grows back by
# GOVERN_GROW per command. 0.85 is below the AX-18A's power-on Torque Limit (983 / 1023 =
# 0.96 of full scale), at which the overload alarm's timer runs (services/sim/physics.py),
# and above what the femurs read standing and walking at the defaults (the monitor's
# SATURATED_LOAD note: 0.9–0.95 at worst, with slope 32 and a payload).
GOVERN_LOAD = 0.85
GOVERN_SHRINK = 0.8
GOVERN_GROW = 1.25
GOVERN_OPEN = 1.0  # rad: a ceiling grown past this is no ceiling


class LoadGovernor:
    """Commands that yield where a servo is at its Torque Limit instead of latching its
    overload alarm.

    An AX at its Torque Limit for the overload time shuts its output down (Alarm Shutdown),
    and the leg goes limp: the load it carried falls on the others at once, and the servo
    stays off until re-armed. A commander that keeps asking such a joint for more than it
    gives gets exactly that. This one, per command, caps the error (command − present) of
    each joint pushing at GOVERN_LOAD or more, in the direction it pushes, at the error it
    holds now shrunk by GOVERN_SHRINK: the joint yields a little each period (the body
    sags over that leg, a slipping foot is pushed less) until its load is below the cap,
    and the load goes to the other legs gradually rather than all at once after an alarm.
    Commands the other way (lifting a loaded leg) are never held back. The sign of the AX's
    Present Load is the sign of goal − present position (measured on the rig's recordings:
    every state with |load| > 0.3)."""

    def __init__(self, n: int = 18) -> None:
        self.ceiling = np.full(n, np.inf)

    def reset(self) -> None:
        self.ceiling[:] = np.inf

    def apply(self, command: np.ndarray, held: np.ndarray, present: np.ndarray,
              load: np.ndarray) -> np.ndarray:
        """The joints to send for ``command``: ``held`` the goals the servos hold now (the
        last command), ``present`` and ``load`` the newest measured positions (rad) and
        Present Loads (−1..1)."""
        q = np.asarray(command, dtype=float)
        pres = np.asarray(present, dtype=float)
        lo = np.asarray(load, dtype=float)
        holding = np.asarray(held, dtype=float) - pres
        s = np.sign(lo)
        at_cap = (np.abs(lo) >= GOVERN_LOAD) & (s * holding > 0.0)
        grown = self.ceiling * GOVERN_GROW
        self.ceiling = np.where(at_cap, np.abs(holding) * GOVERN_SHRINK,
                                np.where(grown > GOVERN_OPEN, np.inf, grown))
        e = q - pres
        over = (s != 0.0) & (s * e > self.ceiling)
        return np.where(over, pres + s * np.where(over, self.ceiling, 0.0), q)
