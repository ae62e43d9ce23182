"""The LegTrajectoryPlanner of thesis §3.3.4: tip paths of one leg, in the body frame B.

* **Stance** (support phase): the tip stays still on the ground and "pushes" the body.
  Per tick the body moves by (dx, dy, dθ) in its old frame, so a still foot at p
  appears at R(−dθ)(p − d) in the new one (:meth:`BodyStep.stance_tip`); for a constant
  command that is the thesis's straight stance line from touchdown to lift-off.
* **Swing** (transfer phase): :class:`SwingTrajectory` lifts the tip where it is, carries
  it and places it on the touchdown point: horizontally the cubic of eq. 2.15–2.19, with
  end velocities zero (or the stance velocity, C¹ at contact); vertically a C² spline
  (eq. 2.20–2.22) through an apex ``lift`` above the higher end. While the command
  changes, the horizontal cubic is re-aimed from the tip's present position and
  velocity over the time left (eq. 2.19 with v0 ≠ 0).

The planners are affine-invariant (lines and cubics map to lines and cubics under the
rigid B → leg-frame transform, which keeps z), so the same paths hold in the leg frames
of §4.2; the generator solves the joint angles of all six tips at once (analytic IK of
§4.5.2) for each tick's sample.

Pure numpy, no I/O.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from common.model import N_LEGS
from common.trajectory import Cubic, CubicSpline

__all__ = ["BodyStep", "SwingTrajectory", "reach_probes", "stance_displacement",
           "swing_samples"]

# A re-aim moves the touchdown point only when it changed by more than this (m), and
# only before this fraction of the swing is left (later, the tip lands where planned).
REAIM_MIN_SHIFT = 5e-4
REAIM_LATEST = 0.25
# A swing that starts with less than this fraction of its time left has no apex: the
# tip goes straight (a cubic) to the touchdown point.
APEX_MIN_REST = 0.5


def stance_displacement(nominal: np.ndarray, velocity: ArrayLike, duration: float) -> np.ndarray:
    """Displacement of each tip in B over a stance of ``duration`` for the body velocity
    ``(vx, vy, ω)`` (body frame): the tip moves by −(v + ω × p) (linearised rotation,
    the chord of the arc). Shape ``(n, 2)``; the stance runs from ``p + d/2`` to
    ``p − d/2`` in reverse direction, i.e. this is the vector from the stance's end to
    its start."""
    vx, vy, w = (float(c) for c in np.asarray(velocity, dtype=float))
    p = np.asarray(nominal, dtype=float)
    return duration * np.stack([vx - w * p[:, 1], vy + w * p[:, 0]], axis=-1)


@dataclass(frozen=True)
class BodyStep:
    """The body's motion over one tick, in its frame before the tick (m, m, rad)."""

    dx: float
    dy: float
    dth: float

    def stance_tip(self, p: np.ndarray) -> tuple[float, float]:
        """Where a foot that stays still in W appears in the new body frame:
        p ← R(−dθ)(p − d)."""
        c, s = math.cos(-self.dth), math.sin(-self.dth)
        x, y = p[0] - self.dx, p[1] - self.dy
        return c * x - s * y, s * x + c * y


@dataclass
class SwingTrajectory:
    """One leg's swing, timed in the leg's local swing time τ ∈ [0, T_swing].

    ``horizontal`` starts at local time ``t0`` (a re-aim restarts it), ``vertical`` at
    ``v_t0``; ``target`` is the touchdown point in B.
    """

    horizontal: Cubic
    t0: float
    vertical: CubicSpline | Cubic
    v_t0: float
    target: np.ndarray

    @classmethod
    def lift_off(cls, start: ArrayLike, target: ArrayLike, t_local: float, duration: float,
                 lift: float, v0: ArrayLike = 0.0, v1: ArrayLike = 0.0) -> SwingTrajectory:
        """A swing leaving ``start`` at local time ``t_local`` of a swing lasting
        ``duration``, landing on ``target`` at its end, its apex ``lift`` above the
        higher end; ``v0``/``v1`` the horizontal velocities at lift-off and touchdown."""
        p0 = np.asarray(start, dtype=float)
        p1 = np.asarray(target, dtype=float)
        rest = max(duration - t_local, 1e-3)
        horizontal = Cubic(p0[:2], p1[:2], rest, v0, v1)  # eq. 2.19
        vertical: CubicSpline | Cubic
        if rest > APEX_MIN_REST * duration and lift > 0.0:
            apex = max(p0[2], p1[2]) + lift
            vertical = CubicSpline([0.0, 0.5 * rest, rest], [p0[2], apex, p1[2]])  # eq. 2.20–2.22
        else:
            vertical = Cubic(p0[2], p1[2], rest)
        return cls(horizontal, t_local, vertical, t_local, p1.copy())

    def reaim(self, target: ArrayLike, t_local: float, duration: float,
              v1: ArrayLike = 0.0) -> bool:
        """Aim the rest of the swing at ``target``'s x, y from where the tip is now, with
        its present velocity (the height keeps its plan). False when it is too late or
        the target did not move."""
        p1 = np.asarray(target, dtype=float)
        rest = duration - t_local
        if (rest < REAIM_LATEST * duration
                or np.max(np.abs(p1[:2] - self.target[:2])) < REAIM_MIN_SHIFT):
            return False
        tau = t_local - self.t0
        pos = self.horizontal.position(tau)
        vel = self.horizontal.velocity(tau)
        self.horizontal = Cubic(pos, p1[:2], rest, vel, v1)
        self.t0 = t_local
        self.target = np.array([p1[0], p1[1], self.target[2]])
        return True

    def position(self, t_local: float) -> np.ndarray:
        """The tip (3,) in B at local swing time ``t_local``."""
        xy = self.horizontal.position(t_local - self.t0)
        z = float(self.vertical.position(t_local - self.v_t0))
        return np.array([xy[0], xy[1], z])

    def velocity(self, t_local: float) -> np.ndarray:
        xy = self.horizontal.velocity(t_local - self.t0)
        z = float(self.vertical.velocity(t_local - self.v_t0))
        return np.array([xy[0], xy[1], z])


def swing_samples(start: ArrayLike, target: ArrayLike, lift: float, n: int = 9
                  ) -> np.ndarray:
    """Tips (n, 3) along a swing from ``start`` to ``target`` with its apex ``lift`` above
    the higher end: the horizontal cubic of eq. 2.19 with zero end velocities and the
    vertical spline of eq. 2.20–2.22, sampled evenly in time (what a reach check walks)."""
    p0 = np.asarray(start, dtype=float)
    p1 = np.asarray(target, dtype=float)
    sh, zb = _swing_basis(n)
    apex = max(p0[2], p1[2]) + lift
    out = np.empty((n, 3))
    out[:, :2] = p0[:2] + sh[:, None] * (p1[:2] - p0[:2])
    out[:, 2] = zb @ np.array([p0[2], apex, p1[2]])
    return out


@functools.lru_cache(maxsize=8)
def _swing_basis(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The even samples' weights (n,) of the horizontal cubic and (n, 3) of the vertical
    spline's three knot heights: with its knot times and zero end velocities fixed the
    spline is linear in the heights, so the terrain footholds' candidate swings (fifteen
    per swing leg and tick) cost a product each, not a spline."""
    s = np.linspace(0.0, 1.0, n)
    sh = 3 * s**2 - 2 * s**3
    zb = CubicSpline([0.0, 0.5, 1.0], np.eye(3)).position(s)
    sh.flags.writeable = False
    zb.flags.writeable = False
    return sh, zb


def reach_probes(nominal: np.ndarray, lo: np.ndarray, hi: np.ndarray, height: float
                 ) -> np.ndarray:
    """Tips (N, 6, 3) in B a gait with these stride bounds may command: a 5 × 5 grid over
    every leg's stance rectangle ``lo``…``hi`` (x, y) at its nominal height, and swings
    between the rectangle's corners and edge midpoints with an apex ``height`` up."""
    u = np.linspace(0.0, 1.0, 5)
    gx = lo[:, 0, None] + u * (hi[:, 0] - lo[:, 0])[:, None]  # (6, 5)
    gy = lo[:, 1, None] + u * (hi[:, 1] - lo[:, 1])[:, None]
    z = nominal[:, 2]
    stance = np.empty((25, N_LEGS, 3))
    stance[..., 0] = np.repeat(gx.T, 5, axis=0)
    stance[..., 1] = np.tile(gy.T, (5, 1))
    stance[..., 2] = z
    # swings between the corners and edge midpoints (lift-off → touchdown), every pair
    ex = np.stack([lo[:, 0], nominal[:, 0], hi[:, 0]])
    ey = np.stack([lo[:, 1], nominal[:, 1], hi[:, 1]])
    edge = [(a, b) for a in range(3) for b in range(3) if (a, b) != (1, 1)]
    ends = np.stack([np.stack([ex[a], ey[b]], axis=-1) for a, b in edge])  # (8, 6, 2)
    s = np.linspace(0.0, 1.0, 11)
    sh = 3 * s**2 - 2 * s**3  # eq. 2.19 with zero end velocities, normalised
    zs = CubicSpline([0.0, 0.5, 1.0], [0.0, height, 0.0]).position(s)
    start = ends[:, None, None]  # (8, 1, 1, 6, 2)
    goal = ends[None, :, None]  # (1, 8, 1, 6, 2)
    xy = start + sh[None, None, :, None, None] * (goal - start)  # (8, 8, 11, 6, 2)
    swings = np.empty(xy.shape[:-1] + (3,))
    swings[..., :2] = xy
    swings[..., 2] = z + zs[:, None]
    return np.concatenate([stance, swings.reshape(-1, N_LEGS, 3)], axis=0)
