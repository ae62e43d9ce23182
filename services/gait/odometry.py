"""Leg odometry: the body's motion measured from the standing feet (pure numpy).

The gait's dead reckoning integrates the *commanded* body motion; the servos lag their
goals (AX compliance and speed) and the feet creep, so the body travels less far than
commanded and the robot falls short of its goal. Feet that stand still in W appear, in
two servo states' measured tips (FK of the present positions, in B), moved by the
inverse of the body's planar motion: a 2-D rigid fit (Kabsch) of those tips gives
(dx, dy, dyaw) of the body (:func:`planar_body_motion`). Legs whose fit residual is
large (slipping) are dropped from the fit.

Which feet stand still decides the estimate, and the body's speed is not uniform over
a gait cycle (it slows at the tripod switch), so a foot set that leaves out part of the
cycle is biased. :class:`LegOdometry` follows each leg through the servo states, on the
clock of the reads rather than the gait's:

* the servo state's goal (the driver's echo of what it wrote) is matched with the
  commands the gait sent: that gives the stance the servos had been told at the read;
* a leg told to stand counts once its measured tip stopped coming down
  (:func:`landed`); one told to swing counts until its tip starts to rise
  (:func:`unlifted`): the servos lag, so it still carries the body;
* the fit uses the landed legs, or at the switch, while fewer than two have landed,
  the landed and the not yet lifted ones.

The measured travel is summed against the commanded travel over the same pairs of
servo states; the dead reckoning's translation since the start of a walk (a segment,
at most ``SEGMENT_PAIRS`` pairs) is scaled by that ratio, so the estimate is the
measured travel, not a ratio of the moment applied to each tick (the body lags most as
a walk starts). The yaw is kept as commanded: the fit's rotation is noisier than the
servos' lag.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from common import stability
from common.protocol import ax18a

SERVO_STALE_S = 0.2  # without a servo state this recent the dead reckoning stands alone
# Below this commanded speed (start, stop, settling on the goal) the measured motion is
# mostly servo quantisation noise: not sampled (the ratio still scales the travel).
MIN_SPEED = 0.03  # m/s
# Tighter than the monitor's support test (stability.GROUND_TOL, 10 mm: is the foot
# bearing?): odometry needs feet that do not move, and a foot 5 mm up is already moving
# with the swing.
GROUND_TOL = 0.005
MIN_RATIO_SAMPLES = 20  # pairs of servo states before a segment's own ratio is used
# A segment ends after this many pairs (about 12 s at the bus's 85 Hz) and the next one
# starts from its estimate: long walks follow a change of ground, a 1 m walk is one.
SEGMENT_PAIRS = 1000
# A tip that moved this far down (up) between two servo states is still landing
# (already lifting): more than one AX tick of the long robot's 405 mm tibia at the tip
# (2.1 mm), less than a swing's vertical step between two reads.
Z_STILL = 0.0025  # m
# The driver reports the goal it wrote, rounded to AX ticks: a sent command matches it
# within one tick per joint.
GOAL_MATCH = ax18a.RAD_PER_TICK
SENT_MEMORY = 64  # commands (about 1.3 s at 50 Hz: longer than any command → read delay)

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


def landed(was: np.ndarray, told_now: np.ndarray, told_before: np.ndarray,
           dz: np.ndarray) -> np.ndarray:
    """Legs told to stand whose measured tip has stopped coming down; a leg stays
    landed while it is told to stand (``dz``: each tip's height change since the
    previous servo state, m)."""
    still = np.asarray(dz, dtype=float) >= -Z_STILL
    return told_now & (was | (still & told_before))


def unlifted(was: np.ndarray, told_now: np.ndarray, told_before: np.ndarray,
             dz: np.ndarray) -> np.ndarray:
    """Legs told to swing whose measured tip has not risen since: the servos lag, so
    such a foot still stands and carries the body."""
    not_rising = np.asarray(dz, dtype=float) <= Z_STILL
    return ~told_now & not_rising & (told_before | was)


class LegOdometry:
    """The measured travel from the servo states, and the dead reckoning corrected by
    it. Times are monotonic seconds of the caller's clock, except ``t_servo``: the
    driver's stamp of a servo state (differences between two states are then free of
    the network's delays)."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.prev_tips: np.ndarray | None = None
        self.prev_servo_t = -math.inf
        self.servo_time = -math.inf  # when the newest servo state arrived
        self.sent: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=SENT_MEMORY)
        self.told = np.ones(6, dtype=bool)  # the stance told at the previous read
        self.prev_down = np.zeros(6, dtype=bool)
        self.landed = np.zeros(6, dtype=bool)
        self.unlifted = np.zeros(6, dtype=bool)
        # The segment: measured and commanded travel over its pairs (m, along the
        # command), the pose it started from and the dead-reckoned translation since.
        self.measured = 0.0
        self.commanded = 0.0
        self.pairs = 0
        self.ratio = 1.0  # the last segment's, until this one has enough pairs
        self.anchor: np.ndarray | None = None
        self.dead_reckoned = np.zeros(2)
        self.last_out: np.ndarray | None = None

    def on_sent(self, joints: np.ndarray, stance: np.ndarray) -> None:
        """The joints the gait sent the driver, and the stance they were computed for."""
        self.sent.append((np.asarray(joints, dtype=float).copy(),
                          np.asarray(stance, dtype=bool).copy()))

    def stance_told(self, goal: np.ndarray | None) -> np.ndarray | None:
        """The stance of the newest sent command that the driver's ``goal`` echoes;
        None without a goal or when none matches (the driver holds something else: a
        hold, a re-arm, another owner's stream)."""
        if goal is None:
            return None
        g = np.asarray(goal, dtype=float)
        for joints, stance in reversed(self.sent):
            if joints.shape == g.shape and float(np.max(np.abs(joints - g))) <= GOAL_MATCH:
                return stance
        return None

    def on_measured_tips(self, tips: np.ndarray, now: float, t_servo: float,
                         velocity: np.ndarray, walking: bool,
                         goal: np.ndarray | None = None) -> None:
        """One servo state: the body motion the standing feet show since the previous
        one, against the commanded ``velocity`` (vx, vy, ω in B) over the same time
        (sampled only while ``walking``). ``goal``: the goals the driver reports
        holding at this read."""
        tips = np.asarray(tips, dtype=float)
        told = self.stance_told(goal)
        known = told is not None
        told = self.told if told is None else told
        down = stability.tips_on_ground(tips, np.ones(6, dtype=bool), GROUND_TOL)
        if self.prev_tips is not None:
            dz = tips[:, 2] - self.prev_tips[:, 2]
            self.landed = landed(self.landed, told, self.told, dz)
            self.unlifted = unlifted(self.unlifted, told, self.told, dz)
        standing = down & self.prev_down
        speed = float(np.hypot(velocity[0], velocity[1]))
        dt = t_servo - self.prev_servo_t
        if (self.prev_tips is not None and walking and known and speed >= MIN_SPEED
                and 0.0 < dt < SERVO_STALE_S):
            feet = self.landed & standing
            if feet.sum() < 2:  # the tripod switch: the old tripod still carries
                feet = (self.landed | self.unlifted) & standing
            d = planar_body_motion(self.prev_tips, tips, feet)
            if d is not None:
                direction = np.asarray(velocity[:2], dtype=float) / speed
                self.measured += float(np.dot(d[:2], direction))
                self.commanded += speed * dt
                self.pairs += 1
        self.told = told
        self.prev_down = down
        self.prev_tips = tips
        self.prev_servo_t = t_servo
        self.servo_time = now

    def achieved_ratio(self) -> float:
        """Measured / commanded travel over the segment's pairs (the last segment's
        ratio, 1 at first, while it has too few).

        A ratio of sums, not a median of per-pair ratios: one pair's travel is a few
        AX ticks at the tip, and the body's speed is not uniform over the cycle.
        """
        if self.pairs < MIN_RATIO_SAMPLES or self.commanded <= 0.0:
            return self.ratio
        return float(np.clip(self.measured / self.commanded, 0.5, 1.5))

    def _close_segment(self) -> None:
        if self.pairs >= MIN_RATIO_SAMPLES:
            self.ratio = self.achieved_ratio()
        self.measured = self.commanded = 0.0
        self.pairs = 0
        self.anchor = None
        self.dead_reckoned = np.zeros(2)

    def corrected(self, before: np.ndarray, after: np.ndarray, now: float,
                  walking: bool) -> np.ndarray:
        """The odometry after a tick that dead-reckoned ``before`` → ``after``: while
        walking on fresh servo states, the segment's start plus its dead-reckoned
        translation scaled by the ratio; otherwise ``after`` (and the segment ends)."""
        after = np.asarray(after, dtype=float)
        if not (self.enabled and walking and now - self.servo_time <= SERVO_STALE_S):
            if self.anchor is not None:
                self._close_segment()
            return after
        before = np.asarray(before, dtype=float)
        if self.anchor is not None and self.last_out is not None and not np.allclose(
                before[:2], self.last_out, atol=1e-9):
            self._close_segment()  # the pose was set from outside: start from it
        if self.anchor is None:
            self.anchor = before[:2].copy()
        self.dead_reckoned += after[:2] - before[:2]
        xy = self.anchor + self.achieved_ratio() * self.dead_reckoned
        if self.pairs >= SEGMENT_PAIRS:
            self._close_segment()  # keeps its ratio for the next segment's start
            self.anchor = xy.copy()
        self.last_out = xy.copy()
        return np.array([xy[0], xy[1], after[2]])
