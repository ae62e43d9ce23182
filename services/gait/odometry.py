"""Leg odometry: the body's motion measured from the stance feet (pure numpy).

The gait's dead reckoning integrates the *commanded* body motion; the servos lag their
goals (AX compliance and speed), so the feet push the body less far than commanded
and the robot falls short of its goal. Feet in stance stand still in W, so between
two servo states their measured tips (FK of the present positions, in B) move by the
inverse of the body's planar motion: a 2-D rigid fit (Kabsch) of those tips gives
(dx, dy, dyaw) of the body (:func:`planar_body_motion`). Legs whose fit residual is
large (slipping, landing) are dropped from the fit.

:class:`LegOdometry` compares that measured motion with the commanded one over each
pair of servo states and scales the dead reckoning's translation by the median ratio
(the yaw is kept as commanded: the fit's rotation is noisier than the servos' lag).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from common import stability

SERVO_STALE_S = 0.2  # without a servo state this recent the dead reckoning stands alone
# Below this commanded speed (start, stop, settling on the goal) the measured motion is
# mostly servo quantisation noise: dead reckoning is used.
MIN_SPEED = 0.03  # m/s
# Tighter than the monitor's support test (stability.GROUND_TOL, 10 mm: is the foot
# bearing?): odometry needs feet that do not move, and a foot 5 mm up is already moving
# with the swing.
GROUND_TOL = 0.005
RATIO_WINDOW = 200  # servo states (about two gait cycles at the bus's rate)
MIN_RATIO_SAMPLES = 20

SLIP_RESIDUAL = 0.004  # m: a stance tip this far off the rigid fit is not trusted


def planar_body_motion(prev_tips: np.ndarray, tips: np.ndarray, stance: np.ndarray
                       ) -> tuple[float, float, float] | None:
    """Body motion (dx, dy, dyaw) in the previous body frame from stance tips in B.

    A stance foot at p (old B) appears at p' = R(−dθ)(p − d) in the new B, so p = R(dθ)p' + d:
    the rigid transform that maps the new tips onto the old ones is the body motion.
    None with fewer than two usable stance legs.
    """
    idx = np.flatnonzero(np.asarray(stance, dtype=bool))
    if len(idx) < 2:
        return None
    a = np.asarray(tips, dtype=float)[idx, :2]  # new
    b = np.asarray(prev_tips, dtype=float)[idx, :2]  # old
    for _ in range(2):  # fit, drop outliers, refit
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        h = (a - ca).T @ (b - cb)
        theta = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
        c, s = math.cos(theta), math.sin(theta)
        r = np.array([[c, -s], [s, c]])
        d = cb - r @ ca
        resid = np.linalg.norm(a @ r.T + d - b, axis=1)
        keep = resid <= SLIP_RESIDUAL
        if keep.all() or keep.sum() < 2:
            break
        a, b = a[keep], b[keep]
    return float(d[0]), float(d[1]), float(theta)


def compose(pose: np.ndarray, delta: tuple[float, float, float]) -> np.ndarray:
    """Apply a body-frame motion (dx, dy, dyaw) to a world pose (x, y, yaw)."""
    x, y, yaw = (float(v) for v in pose)
    dx, dy, dth = delta
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy,
                     math.remainder(yaw + dth, 2.0 * math.pi)])


class LegOdometry:
    """The achieved / commanded body speed from the servo states, applied to each tick's
    dead-reckoned step. Times are monotonic seconds of the caller's clock, except
    ``t_servo``: the driver's stamp of a servo state (differences between two states
    are then free of the network's delays)."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.prev_tips: np.ndarray | None = None
        self.prev_stance = np.zeros(6, dtype=bool)
        self.prev_servo_t = -math.inf
        self.servo_time = -math.inf  # when the newest servo state arrived
        self.ratios: deque[float] = deque(maxlen=RATIO_WINDOW)
        self.stance_history: deque[tuple[float, np.ndarray]] = deque(maxlen=64)

    def recent_stance(self, now: float) -> np.ndarray:
        """Legs the gait had in stance at any time within the last
        ``stability.STANCE_MEMORY_S`` (the command → servo state delay)."""
        mask = np.zeros(6, dtype=bool)
        for t_cmd, stance in reversed(self.stance_history):
            mask |= stance
            if t_cmd < now - stability.STANCE_MEMORY_S:
                break
        return mask if self.stance_history else np.ones(6, dtype=bool)

    def on_commanded(self, stance: np.ndarray, now: float) -> None:
        """The gait commanded a tick with these legs in stance."""
        self.stance_history.append((now, np.asarray(stance, dtype=bool).copy()))

    def on_measured_tips(self, tips: np.ndarray, now: float, t_servo: float,
                         velocity: np.ndarray, walking: bool) -> None:
        """Compare the body motion the stance feet show between two servo states with
        the commanded ``velocity`` (vx, vy, ω in B): each comparison is one sample of the
        achieved/commanded ratio (only while ``walking``)."""
        down = stability.tips_on_ground(tips, self.recent_stance(now), GROUND_TOL)
        stance = down & self.prev_stance  # on the ground in both servo states
        self.prev_stance = down
        speed = float(np.hypot(velocity[0], velocity[1]))
        dt = t_servo - self.prev_servo_t
        if (self.prev_tips is not None and walking and speed >= MIN_SPEED
                and 0.0 < dt < SERVO_STALE_S):
            d = planar_body_motion(self.prev_tips, tips, stance)
            if d is not None:
                direction = np.asarray(velocity[:2], dtype=float) / speed
                self.ratios.append(float(np.dot(d[:2], direction)) / (speed * dt))
        self.prev_tips = tips
        self.prev_servo_t = t_servo
        self.servo_time = now

    def achieved_ratio(self) -> float:
        """Median achieved/commanded body speed over the recent samples (1 without enough).

        Per-sample estimates are noisy (servo quantisation, feet landing late on a
        loaded machine); the median over about two gait cycles is not.
        """
        if len(self.ratios) < MIN_RATIO_SAMPLES:
            return 1.0
        return float(np.clip(np.median(self.ratios), 0.5, 1.5))

    def corrected(self, before: np.ndarray, after: np.ndarray, now: float,
                  walking: bool) -> np.ndarray:
        """The odometry after a tick that dead-reckoned ``before`` → ``after``: its
        translation scaled by the achieved ratio while walking on fresh servo states."""
        if not (self.enabled and walking and now - self.servo_time <= SERVO_STALE_S):
            return after
        k = self.achieved_ratio()
        step = np.asarray(after, dtype=float) - before
        step[2] = math.remainder(step[2], 2.0 * math.pi)
        return before + np.array([k * step[0], k * step[1], step[2]])
