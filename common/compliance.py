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
