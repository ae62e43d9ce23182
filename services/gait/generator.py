"""The gait generator: LegAgents stepping to a schedule (thesis §3.3.4), without I/O.

The GaitEngine (services/gait/engine.py) hands it tasks — walk to a goal along the
BodyTrajectoryPlanner's path, walk at a body velocity, stop, pause, a new nominal
stance, a body pose — and ticks it at a fixed rate; each tick returns the joint
angles of all 18 servos.

Per tick, one :class:`LegAgent` per leg follows the schedule (services/gait/schedule.py):
stance tips move by the inverse of the commanded body motion (exactly, so the feet stay
still in W and odometry is the dead reckoning of that motion); a leg lifting off gets
a swing from the LegTrajectoryPlanner (services/gait/swing.py) to its touchdown point
``p + d/2``, re-aimed while the command changes. A velocity governor keeps every stance
tip inside its stride bounds (the stride rectangle around the nominal tip, inside the
tip box of eq. 6.4 minus the critical band of eq. 6.8) until it lifts off. The body
pose (services/gait/pose.py) is applied to the tips last, then the IK (§4.5.2).

On slopes (terrain-aware footholds, :attr:`GaitParams.terrain`) the gait plans in the
frame U of a body tilted by the least-tilt rule of the robot model (``[terrain]``,
:meth:`common.model.TerrainParams.least_tilt`): level while the observed ground is within
the level slope, tilted up the slope beyond it by the least angle the workspace needs, so
the ground in U never rises more steeply than the tip boxes hold with room to step. The
tilt follows the ground estimate at TILT_RATE (the stance feet turned with the body about
its centre) and is reported (``tilt``): it is the deliberate, relaxed orientation the
monitor then judges the body against.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from common.kinematics import ik_body, tips_in_body
from common.model import LEG_NAMES, N_LEGS, RobotModel
from common.rotations import rpy_to_matrix
from services.gait.params import SAFETY, GaitParams, default_params
from services.gait.pose import BodyPose, pose_check, posed_tips
from services.gait.schedule import gait_schedule
from services.gait.swing import (
    BodyStep,
    SwingTrajectory,
    reach_probes,
    stance_displacement,
    swing_samples,
)
from services.gait.touchdown import FootholdMemory

log = logging.getLogger(__name__)

__all__ = ["BodyPlanner", "GaitGenerator", "GaitOutput", "LegAgent"]

# Terrain-aware footholds (GaitGenerator.observe_ground): slopes below this are taken as
# level (IMU noise, servo sag), above this as too steep to be ground; the estimate is
# smoothed over observations with this weight for the newest.
GROUND_DEADBAND = math.tan(math.radians(1.5))
GROUND_MAX = math.tan(math.radians(35.0))
GROUND_ALPHA = 0.2
# How fast the deliberate tilt follows the ground (rad/s): 2° per swing of the standard
# robot, slow next to the IMU's and the monitor's rates, so the body turns with its feet.
TILT_RATE = math.radians(4.0)
# Attitude feedback (GaitGenerator._level_body): the stance feet turn the body towards the
# commanded attitude at LEVEL_GAIN times its error (1/s), at most LEVEL_RATE, ignoring
# errors within LEVEL_DEADBAND (the IG-500N's noise and the AX's quantisation at the tips:
# a body that dithers by a tick loads the servos for nothing) and attitudes older than
# LEVEL_MAX_AGE of generator time (the monitor's states come at the servo rate, ~100 Hz).
LEVEL_GAIN = 2.0
LEVEL_RATE = math.radians(10.0)
LEVEL_DEADBAND = math.radians(0.5)
LEVEL_MAX_AGE = 0.1
# Touchdown heights tried, as fractions of the way from the nominal plane to the ground.
TOUCHDOWN_FRACTIONS = (1.0, 0.75, 0.5, 0.25, 0.0)
# Touchdown sensing (services/gait/touchdown.py): a swing is watched from this fraction of
# its time on (its descent: the apex is half-way), and aimed PROBE_DEPTH below the ground
# the gait expects, so that it meets the ground while still descending and the servos can
# tell (a foot lowered onto the ground at rest does not show: the AX-18As lift the light
# body rather than stall). The ground it meets ends the swing there.
DESCENT_FROM = 0.5
PROBE_DEPTH = 0.0  # m


class BodyPlanner(Protocol):
    def plan(self, start: Sequence[float], goal: Sequence[float]) -> object: ...


@dataclass
class GaitOutput:
    """What one tick produces."""

    t: float  # generator time, s (advances only while not paused)
    mode: str  # "idle" / "walking" / "paused"
    gait: str
    phase: float
    tips: np.ndarray  # (6, 3) in B, as commanded (with the body pose)
    joints: np.ndarray  # (18,)
    stance: np.ndarray  # (6,) bool: feet on the ground
    ok: bool  # IK succeeded for every leg
    unreachable: list[int]
    odometry: np.ndarray  # (3,) x, y, yaw in W (dead reckoning of the commanded motion)
    velocity: np.ndarray  # (3,) commanded body velocity vx, vy, ω (B)
    goal: tuple[float, float] | None
    remaining: float  # path length left, m
    pose: np.ndarray  # (3,) body height (m), roll, pitch (rad) offsets in force
    tilt: np.ndarray  # (2,) the deliberate roll, pitch (rad) against gravity (least tilt)


@dataclass
class LegAgent:
    """One leg's state (thesis §3.3.4): on the ground or in its swing."""

    stance: bool = True
    swing: SwingTrajectory | None = None
    last_psi: float = 0.0
    skip: bool = False  # on the ground through a swing slot (settling)
    t_local: float = 0.0  # s into the swing
    landed: bool = False  # the swing met the ground before its end (touchdown detected)


@dataclass
class GaitGenerator:
    """The gait of six :class:`LegAgent` s (module docstring).

    Tick it at a fixed rate with :meth:`tick` (dt s). Walking to a goal: the body path
    comes from ``body_planner.plan((x, y, yaw), (gx, gy))`` (a BodyTrajectoryPlanner
    with its OMPL MotionValidator) or is the straight line; the generator tracks it,
    decelerating to stop on the goal, then steps every leg back onto its nominal tip and
    goes idle. Walking at a velocity (:meth:`set_velocity`) goes on until :meth:`stop`.
    """

    model: RobotModel
    params: GaitParams | None = None
    body_planner: BodyPlanner | None = None
    joints: ArrayLike | None = None  # start configuration (default: nominal)
    adjustments: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.params is None:
            self.params = default_params(self.model)
        self._pending_params: GaitParams | None = None
        self.schedule = gait_schedule(self.params.gait)
        o = np.asarray(self.model.nominal_tips, dtype=float)
        band = np.asarray(self.model.constraints.tip_box) - self.model.critical.tip_margin
        self.box_lo = o - band  # tip box minus the critical band (eq. 6.4, 6.8)
        self.box_hi = o + band
        q0 = nominal_q = None
        if self.joints is not None:
            q0 = np.asarray(self.joints, dtype=float).reshape(18)
        else:
            nominal_q, ok = ik_body(self.model, o, safe=True)
            if not np.all(ok):
                raise ValueError("nominal tips unreachable")
            q0 = nominal_q
        self._t = 0.0
        self.phase = 0.0
        self.mode = "idle"
        self._paused_from = "idle"
        self.odometry = np.zeros(3)
        self.velocity = np.zeros(3)
        self._goal: tuple[float, float] | None = None
        self._command: np.ndarray | None = None  # body velocity to walk at (set_velocity)
        self._path = np.zeros((0, 2))
        self._wp = 0
        self._remaining = 0.0
        self._stopping = False
        self.legs = [LegAgent() for _ in range(N_LEGS)]
        self.ground: np.ndarray | None = None  # (a, b): ground z = a·x + b·y + c, level frame
        self.tilt = np.zeros(2)  # deliberate roll, pitch of U (the planning frame) vs level
        self.attitude: tuple[float, float, float] | None = None  # roll, pitch seen, at _t
        self.memory = FootholdMemory()
        self._lift = np.zeros(N_LEGS)  # swing apex above the higher end, per leg
        self.pose = BodyPose()  # in force
        self.pose_target = BodyPose()
        self._pose_lift = math.inf  # swing apex the pose leaves room for (while moving)
        self._pose_lift_final = math.inf  # the same once the target is reached
        self._pose_hold: set[int] = set()  # legs whose swing was planned higher than that
        self._set_stance(q0)

    # -- what it is doing ---------------------------------------------------------------------

    @property
    def stance(self) -> np.ndarray:
        """(6,) bool: the legs on the ground."""
        return np.array([leg.stance for leg in self.legs])

    @property
    def remaining(self) -> float:
        """Path length left to the goal, m (0 without one)."""
        return float(self._remaining)

    @property
    def goal(self) -> tuple[float, float] | None:
        return self._goal

    @property
    def paused_from(self) -> str:
        """The mode a resume returns to (meaningful while paused)."""
        return self._paused_from

    @property
    def velocity_command(self) -> np.ndarray | None:
        """The body velocity it walks at (:meth:`set_velocity`), None when not asked to."""
        return None if self._command is None else self._command.copy()

    @property
    def commanded_joints(self) -> np.ndarray:
        """The joints of the last output (before any tick: the stance it stands in)."""
        return self._q.copy()

    # -- configuration ----------------------------------------------------------------------

    def _set_stance(self, joints: np.ndarray) -> None:
        """Stand in ``joints`` as the nominal stance; a stance with no reachable stride
        (ValueError) leaves the gait as it was."""
        before = (getattr(self, "_q", None), getattr(self, "tips", None),
                  getattr(self, "nominal", None), getattr(self, "_nominal_plane", None))
        self._q = np.asarray(joints, dtype=float).reshape(18).copy()
        self.tips = np.asarray(tips_in_body(self.model, self._q), dtype=float)
        self.nominal = self.tips.copy()
        # The nominal stance's plane: its intercept c0 is the body's height over the
        # ground; terrain-aware footholds keep c0 and take the slope from observation.
        a = np.column_stack([self.nominal[:, 0], self.nominal[:, 1], np.ones(N_LEGS)])
        self._nominal_plane = np.linalg.lstsq(a, self.nominal[:, 2], rcond=None)[0]
        try:
            self._configure()
        except ValueError:
            self._q, self.tips, self.nominal, self._nominal_plane = before
            raise
        for leg in self.legs:
            leg.stance = True
            leg.swing = None
            leg.skip = False
            leg.landed = False
        self._sync_leg_phases()

    def _sync_leg_phases(self) -> None:
        psi = self.schedule.leg_phase(self.phase)
        for i, leg in enumerate(self.legs):
            leg.last_psi = float(psi[i])

    def _configure(self) -> None:
        """Stride bounds around the nominal tips, shrunk until the legs reach them."""
        assert self.params is not None
        p = self.params
        first_bad: list[int] = []
        for _ in range(40):
            half = np.array([p.stride / 2.0, p.lateral_stride / 2.0])
            lo = np.maximum(self.nominal[:, :2] - half, self.box_lo[:, :2] + SAFETY)
            hi = np.minimum(self.nominal[:, :2] + half, self.box_hi[:, :2] - SAFETY)
            lo = np.minimum(lo, self.nominal[:, :2])
            hi = np.maximum(hi, self.nominal[:, :2])
            h = min(p.step_height, float(np.min(self.box_hi[:, 2] - SAFETY - self.nominal[:, 2])))
            h = max(h, 0.0)
            bad = self._unreachable(lo, hi, h)
            if not bad:
                break
            first_bad = first_bad or bad
            p = replace(
                p,
                stride=0.9 * p.stride,
                lateral_stride=0.9 * p.lateral_stride,
                step_height=0.95 * p.step_height,
            )
        else:
            raise ValueError("no reachable stride around the nominal stance")
        if first_bad:
            msg = (
                f"gait targets unreachable for legs {first_bad}: stride reduced to "
                f"{p.stride:.3f} m, lateral {p.lateral_stride:.3f} m, step height "
                f"{p.step_height:.3f} m"
            )
            log.warning(msg)
            self.adjustments.append(msg)
            self.params = p
        self.stride_lo, self.stride_hi, self.step_height = lo, hi, h
        t_st = self.schedule.duty_factor * p.cycle_time
        self.t_stance, self.t_swing = t_st, p.cycle_time - t_st
        accel_time = p.accel_time if p.accel_time is not None else p.cycle_time
        vmax = self.velocity_limit(np.array([1.0, 0.0, 0.0]))
        self.accel = vmax[0] / max(accel_time, 1e-3)
        self.yaw_accel = p.max_yaw_rate / max(accel_time, 1e-3)

    def _unreachable(self, lo: np.ndarray, hi: np.ndarray, h: float) -> list[int]:
        """Legs whose stance rectangle or swings between its edge points the IK rejects."""
        _, ok = ik_body(self.model, reach_probes(self.nominal, lo, hi, h), safe=True)
        return [int(i) for i in np.flatnonzero(~np.all(ok, axis=0))]

    def _velocity_scale(self, d: np.ndarray) -> float:
        """How far ``d = (vx, vy, ω)`` may be scaled with every stance stroke inside its
        stride bounds and ω within the yaw-rate limit (inf: nothing binds)."""
        assert self.params is not None
        disp = np.abs(stance_displacement(self.nominal, d, self.t_stance))  # (6, 2)
        room = self.stride_hi - self.stride_lo
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            k = np.where(disp > 1e-12, room / disp, np.inf)
        scale = float(np.min(k))
        if abs(d[2]) > 1e-12:  # a subnormal ω would overflow: nothing binds then
            scale = min(scale, self.params.max_yaw_rate / abs(d[2]))
        return scale

    def velocity_limit(self, direction: ArrayLike) -> np.ndarray:
        """The largest body velocity along ``direction = (vx, vy, ω)`` whose stance stroke
        fits every leg's stride bounds (and the yaw-rate limit)."""
        d = np.asarray(direction, dtype=float)
        if not np.any(d):
            return np.zeros(3)
        scale = self._velocity_scale(d)
        if not math.isfinite(scale):  # too slow to move a tip measurably: no limit binds
            return d.copy()
        return d * scale

    def clip_velocity(self, v: ArrayLike) -> np.ndarray:
        """``v`` scaled down (direction kept) to what the strides and yaw rate allow."""
        out = np.asarray(v, dtype=float).reshape(3).copy()
        if np.any(out):
            scale = self._velocity_scale(out)
            if scale < 1.0:
                out = out * scale
        return out

    def set_params(self, params: GaitParams) -> None:
        """New gait parameters; applied at once when idle, otherwise when next idle."""
        if self.mode == "idle":
            self.params = params
            self.schedule = gait_schedule(params.gait)
            self._configure()
            self._sync_leg_phases()
        else:
            self._pending_params = params

    def set_nominal(self, joints: ArrayLike, nominal: ArrayLike | None = None,
                    level: bool | None = None, swing_first: Sequence[int] = (),
                    tilt: Sequence[float] | None = None) -> None:
        """The robot now stands at ``joints`` (e.g. after a recovery), all feet on the
        ground: continue the gait from there, with the tips of ``nominal`` (default: of
        ``joints``) as the nominal stance. Feet away from it are stepped onto it by their
        next swing (until then the governor keeps them inside their stride bounds).
        ``level``: footholds on the observed ground in the level frame from now on
        (:attr:`GaitParams.terrain`). ``swing_first``: the gait's phase moves to the
        lift-off of the first of these legs, so that it (and the legs that swing with it)
        steps first when walking resumes; the others are then at the start of their stance
        or in a swing of their own, as the schedule has them. The body pose goes back to
        none: the stance given is the one to walk on. ``tilt``: the (roll, pitch) the
        body stands tilted by in it (a recovery on a steep slope), default level."""
        q = np.asarray(joints, dtype=float).reshape(18)
        if not np.all(np.isfinite(q)):
            raise ValueError("set_nominal: joints must be finite")
        if any(not 0 <= int(i) < N_LEGS for i in swing_first):
            raise ValueError(f"set_nominal: swing_first legs must be 0..5, got {list(swing_first)}")
        if nominal is not None:
            qn = np.asarray(nominal, dtype=float).reshape(18)
            if not np.all(np.isfinite(qn)):
                raise ValueError("set_nominal: nominal must be finite")
            self._set_stance(qn)
            self._q = q.copy()
            self.tips = np.asarray(tips_in_body(self.model, q), dtype=float)
        else:
            self._set_stance(q)
        if level is not None and self.params is not None:
            self.params = replace(self.params, terrain=bool(level))
        if len(swing_first):
            leg = int(swing_first[0])
            # ψ_leg = β: its stance ends now, the next tick lifts it (schedule.leg_phase).
            self.phase = (self.schedule.duty_factor + self.schedule.offsets[leg]) % 1.0
            self._sync_leg_phases()
        self.velocity[:] = 0.0
        self.pose = self.pose_target = BodyPose()
        self._pose_lift = self._pose_lift_final = math.inf
        self._pose_hold = set()
        # the stance handed over stands level, or at the deliberate tilt it was given
        self.tilt = (np.zeros(2) if tilt is None
                     else np.array([float(tilt[0]), float(tilt[1])], dtype=float))
        self.attitude = None

    def set_pose(self, pose: BodyPose) -> str | None:
        """Move the body to ``pose`` smoothly (services/gait/pose.py), or say why not (it
        is then left as it was). New swings are no higher than both the present and the
        new pose allow; the body starts moving once the swings in the air planned higher
        than that have landed."""
        problem, lift = pose_check(self.model, self.nominal, self.stride_lo, self.stride_hi,
                                   self.step_height, pose)
        if problem is not None:
            return problem
        lift_now = self._pose_lift_final
        if self.pose != self.pose_target:  # between two poses: what the present one allows
            _, lift_now = pose_check(self.model, self.nominal, self.stride_lo, self.stride_hi,
                                     self.step_height, self.pose)
        self.pose_target = pose
        self._pose_lift = min(lift, lift_now if lift_now > 0.0 else lift)
        self._pose_lift_final = lift
        self._pose_hold = {i for i, leg in enumerate(self.legs)
                           if not leg.stance and self._lift[i] > self._pose_lift + 1e-12}
        return None

    # -- commands ---------------------------------------------------------------------------

    def set_goal(self, x: float, y: float) -> None:
        """Walk to ``(x, y)`` in W (from the current odometry)."""
        start = (float(self.odometry[0]), float(self.odometry[1]), float(self.odometry[2]))
        if self.body_planner is not None:
            path = self.body_planner.plan(start, (float(x), float(y)))
            pts = np.asarray(path.waypoints, dtype=float)[:, :2]  # type: ignore[attr-defined]
        else:
            pts = np.array([start[:2], (float(x), float(y))])
        self._goal = (float(x), float(y))
        self._command = None
        self._path = pts
        self._wp = 1
        self._stopping = False
        self._remaining = self._path_remaining()
        self._start_walking()

    def set_velocity(self, vx: float, vy: float, wz: float) -> np.ndarray:
        """Walk at the body velocity (vx, vy, ω) in B (m/s, rad/s), clipped to what the
        gait can do (:meth:`clip_velocity`), until :meth:`stop`. Returns it clipped."""
        v = np.array([vx, vy, wz], dtype=float)
        if not np.all(np.isfinite(v)):
            raise ValueError("set_velocity: vx, vy, wz must be finite")
        self._command = self.clip_velocity(v)
        self._goal = None
        self._path = np.zeros((0, 2))
        self._remaining = 0.0
        self._stopping = False
        self._start_walking()
        return self._command.copy()

    def _start_walking(self) -> None:
        if self.mode == "idle":
            self.mode = "walking"
        elif self.mode == "paused":
            self._paused_from = "walking"

    def stop(self) -> None:
        """Give up the goal or velocity: decelerate, put every foot back on its nominal
        tip, go idle."""
        self._goal = None
        self._command = None
        self._stopping = True

    def pause(self) -> None:
        """Freeze: tips held, phase and odometry unchanged, until :meth:`resume`."""
        if self.mode != "paused":
            self._paused_from = self.mode
            self.mode = "paused"

    def resume(self) -> None:
        if self.mode == "paused":
            self.mode = self._paused_from

    def reset_odometry(self, pose: ArrayLike = (0.0, 0.0, 0.0)) -> None:
        self.odometry = np.asarray(pose, dtype=float).reshape(3).copy()
        self.memory.clear()  # its footholds were in the old odometry frame

    # -- the tick ---------------------------------------------------------------------------

    def _path_remaining(self) -> float:
        if self._goal is None or len(self._path) == 0:
            return 0.0
        pos = self.odometry[:2]
        rem = float(np.hypot(*(self._path[self._wp] - pos)))
        seg = np.diff(self._path[self._wp :], axis=0)
        return rem + float(np.sum(np.hypot(seg[:, 0], seg[:, 1]))) if len(seg) else rem

    def _desired_velocity(self) -> np.ndarray:
        """Body velocity (B): the one asked for, or towards the goal along the path,
        decelerating onto it."""
        assert self.params is not None
        if self._command is not None:
            return self._command.copy()
        if self._goal is None:
            return np.zeros(3)
        pos = self.odometry[:2]
        while self._wp < len(self._path) - 1 and np.hypot(*(self._path[self._wp] - pos)) < 0.005:
            self._wp += 1
        self._remaining = rem = self._path_remaining()
        if rem < 5e-4:
            return np.zeros(3)
        to = self._path[self._wp] - pos
        heading = math.atan2(to[1], to[0])
        yaw = float(self.odometry[2])
        c, s = math.cos(yaw), math.sin(yaw)
        dir_b = np.array([c * to[0] + s * to[1], -s * to[0] + c * to[1]])
        dir_b /= max(float(np.hypot(*dir_b)), 1e-12)
        w = 0.0
        if self.params.face_goal and rem > 0.15:
            err = math.remainder(heading - yaw, 2.0 * math.pi)
            w = float(np.clip(2.0 * err, -self.params.max_yaw_rate, self.params.max_yaw_rate))
        # Speed: the stride-limited maximum, the braking curve √(2 a d), and a final
        # exponential approach (time constant 0.3 s) so that the goal is not overshot.
        vmax = self.velocity_limit(np.array([dir_b[0], dir_b[1], 0.0]))
        speed = min(float(np.hypot(vmax[0], vmax[1])), math.sqrt(rem * self.accel), rem / 0.3)
        v = np.array([speed * dir_b[0], speed * dir_b[1], w])
        # the combined translation + rotation must fit the strides too
        return self.clip_velocity(v)

    def _ramp(self, desired: np.ndarray, dt: float) -> np.ndarray:
        v = self.velocity.copy()
        dv = desired[:2] - v[:2]
        n = float(np.hypot(*dv))
        step = self.accel * dt
        v[:2] = desired[:2] if n <= step else v[:2] + dv * (step / n)
        dw = desired[2] - v[2]
        v[2] += float(np.clip(dw, -self.yaw_accel * dt, self.yaw_accel * dt))
        return v

    def _governor(self, v: np.ndarray, remaining: np.ndarray, stance: np.ndarray) -> float:
        """Largest k ≤ 1 with every stance tip inside its stride bounds until lift-off."""
        u = -np.stack(
            [v[0] - v[2] * self.tips[:, 1], v[1] + v[2] * self.tips[:, 0]], axis=-1
        )  # tip velocity in B
        k = 1.0
        for i in np.flatnonzero(stance):
            tau = max(float(remaining[i]), 0.0)
            for ax in range(2):
                travel = u[i, ax] * tau
                if abs(travel) < 1e-12:
                    continue
                p = self.tips[i, ax]
                room = (self.stride_hi[i, ax] - p) if travel > 0 else (p - self.stride_lo[i, ax])
                k = min(k, max(room, 0.0) / abs(travel))
        return k

    def observe_ground(self, tips: ArrayLike, rpy: ArrayLike, support: ArrayLike) -> None:
        """The measured tips (B), the IMU's roll and pitch and the legs on the ground (the
        monitor's state): the ground plane under the support feet, in the level frame —
        so that a body tilted over flat ground (a slipped foot) is not taken for a slope
        and footholds put it level again, while on a slope they follow the ground."""
        sup = np.asarray(support, dtype=bool).reshape(N_LEGS)
        sup = sup & self.stance
        if sup.sum() < 3:
            return
        roll, pitch = (float(v) for v in np.asarray(rpy, dtype=float).reshape(-1)[:2])
        if math.isfinite(roll) and math.isfinite(pitch):
            self.attitude = (roll, pitch, self._t)
        r = rpy_to_matrix((roll, pitch, 0.0))  # B → level frame, yaw-free
        p = np.asarray(tips, dtype=float).reshape(N_LEGS, 3)[sup] @ r.T
        a = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
        coef = np.linalg.lstsq(a, p[:, 2], rcond=None)[0]
        g = np.clip(coef[:2], -GROUND_MAX, GROUND_MAX)
        if not np.all(np.isfinite(g)):
            return
        self.ground = g if self.ground is None else (
            (1.0 - GROUND_ALPHA) * self.ground + GROUND_ALPHA * g)

    def _level_ground(self) -> np.ndarray | None:
        """The observed ground's slope (a, b) in the level frame, None when not used."""
        if self.params is None or not self.params.terrain or self.ground is None:
            return None
        return np.where(np.abs(self.ground) < GROUND_DEADBAND, 0.0, self.ground)

    def _ground_slope(self) -> np.ndarray | None:
        """The ground's slope (a, b) in the planning frame U (the level frame tilted by
        :attr:`tilt`): z = a·x + b·y + c in U."""
        g = self._level_ground()
        if g is None or not np.any(self.tilt):
            return g
        r = rpy_to_matrix((float(self.tilt[0]), float(self.tilt[1]), 0.0))  # U → level
        n = r.T @ np.array([-g[0], -g[1], 1.0])  # the ground's normal in U
        return np.array([-n[0] / n[2], -n[1] / n[2]])

    def _update_tilt(self, dt: float) -> None:
        """Move the deliberate tilt towards the least tilt for the observed ground (none
        without terrain-aware footholds), turning the stance feet with the body about its
        centre (they stand still in W); held where it is when a stance foot would leave
        the legs' reach."""
        g = self._level_ground()
        target = (np.zeros(2) if g is None else np.array(self.model.terrain.least_tilt(
            math.atan(float(g[0])), math.atan(float(g[1])))))
        step = np.clip(target - self.tilt, -TILT_RATE * dt, TILT_RATE * dt)
        if not np.any(step):
            return
        new = self.tilt + step
        r_old = rpy_to_matrix((float(self.tilt[0]), float(self.tilt[1]), 0.0))
        r_new = rpy_to_matrix((float(new[0]), float(new[1]), 0.0))
        turn = r_new.T @ r_old  # U_old coordinates → U_new
        if self._turn_stance(turn.T):
            self.tilt = new

    def _turn_stance(self, turn: np.ndarray) -> bool:
        """Turn the stance tips about the body's centre (row vectors: ``tips @ turn``),
        the feet still in W; not (False) when a stance foot would leave the legs' reach."""
        stance = self.stance
        trial = self.tips.copy()
        trial[stance] = trial[stance] @ turn
        ok = np.asarray(ik_body(self.model, posed_tips(trial, self.pose), safe=True)[1])
        if not np.all(ok[stance]):
            return False
        self.tips = trial
        return True

    def _level_body(self, dt: float) -> None:
        """Attitude feedback (GaitParams.attitude_feedback): turn the stance feet about the
        body's centre so that the body turns towards the commanded attitude — the tilt and
        the pose's roll and pitch — by :func:`levelling_turn` of the IMU's error; not when
        a stance foot would leave the legs' reach or the attitude seen is stale."""
        if (self.params is None or not self.params.attitude_feedback
                or self.attitude is None or self._t - self.attitude[2] > LEVEL_MAX_AGE):
            return
        want = self.tilt + np.array([self.pose.roll, self.pose.pitch])
        turn = levelling_turn(np.array(self.attitude[:2]) - want, dt)
        if turn is not None:
            self._turn_stance(turn)

    def _touchdown(self, i: int, v: np.ndarray) -> np.ndarray:
        d = stance_displacement(self.nominal[i : i + 1], v, self.t_stance)[0]
        xy = np.clip(self.nominal[i, :2] + d / 2.0, self.stride_lo[i], self.stride_hi[i])
        slope = self._ground_slope()
        step_height = min(self.step_height, self._pose_lift)
        self._lift[i] = step_height
        if slope is None:
            return np.array([xy[0], xy[1], self.nominal[i, 2]])
        # On the observed ground plane at the nominal height under the body (c0); where the
        # leg cannot reach that (or its swing there), as far towards it as it can. Every
        # candidate (height fraction k, swing lift h) is checked in one IK call: the
        # touchdown, the swing from where the tip is, sampled along its path, and the
        # corners of the stride rectangle the stance that follows may reach (the foot moves
        # on the ground plane through the touchdown: it sinks in B as the body climbs).
        z_flat = self.nominal[i, 2]
        z_ground = float(self._nominal_plane[2] + slope[0] * xy[0] + slope[1] * xy[1])
        z_ground += self._remembered(i, xy)
        if self._sensing():
            z_ground -= PROBE_DEPTH
        lo, hi = self.stride_lo[i], self.stride_hi[i]
        corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
        cands, rows = [], []
        for k in TOUCHDOWN_FRACTIONS:
            z = z_flat + k * (z_ground - z_flat)
            z = min(max(z, self.box_lo[i, 2] + SAFETY), self.box_hi[i, 2] - SAFETY)
            target = np.array([xy[0], xy[1], z])
            zc = z + k * (corners - xy) @ slope
            for h in (step_height, 0.6 * step_height, 0.3 * step_height):
                cands.append((target, h))
                rows.append(np.vstack([swing_samples(self.tips[i], target, h),
                                       np.column_stack([corners, zc])]))
        probe = np.repeat(self.tips[None, None], len(rows), axis=0).repeat(len(rows[0]), axis=1)
        probe[:, :, i] = np.stack(rows)
        ok = np.asarray(ik_body(self.model, probe.reshape(-1, N_LEGS, 3), safe=True)[1])
        fits = np.all(ok[:, i].reshape(len(rows), -1), axis=1)
        best = int(np.argmax(fits)) if np.any(fits) else len(cands) - 1
        target, h = cands[best]
        self._lift[i] = h if np.any(fits) else step_height
        return target.copy()

    # -- touchdown sensing and the foothold memory ----------------------------------------

    def _sensing(self) -> bool:
        """Touchdowns are sensed (and footholds remembered) with terrain-aware footholds."""
        return bool(self.params is not None and self.params.terrain)

    def watching(self) -> np.ndarray:
        """(6,) bool: the legs whose touchdown the servos should tell now — swings past
        their apex (descending) that have not met the ground
        (:class:`services.gait.touchdown.TouchdownDetector`)."""
        out = np.zeros(N_LEGS, dtype=bool)
        if not self._sensing() or self.mode != "walking":
            return out
        for i, leg in enumerate(self.legs):
            out[i] = (not leg.stance and not leg.landed
                      and leg.t_local >= DESCENT_FROM * self.t_swing)
        return out

    def contact(self, leg: int) -> bool:
        """The servos tell that ``leg``'s foot met the ground: its descending swing ends
        where it is (the foot stays there in W, as in stance, until its stance begins) and
        the foothold is remembered. False when the leg was not watched (nothing done)."""
        if not self.watching()[leg]:
            return False
        self.legs[leg].landed = True
        self._remember(leg)
        return True

    def _ground_plane_z(self, xy: np.ndarray) -> float:
        slope = self._ground_slope()
        if slope is None:
            return float(self._nominal_plane[2])
        return float(self._nominal_plane[2] + slope[0] * xy[0] + slope[1] * xy[1])

    def _to_odometry(self, xy: np.ndarray, ahead: float = 0.0) -> np.ndarray:
        """A point in B now (or, ``ahead`` s from now at the present velocity, in B then)
        in the odometry frame."""
        x, y, yaw = (float(v) for v in self.odometry)
        px = float(xy[0]) + self.velocity[0] * ahead
        py = float(xy[1]) + self.velocity[1] * ahead
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([x + c * px - s * py, y + s * px + c * py])

    def _remember(self, i: int) -> None:
        tip = self.tips[i]
        self.memory.add(self._to_odometry(tip[:2]), float(tip[2]) - self._ground_plane_z(tip[:2]))

    def _remembered(self, i: int, xy: np.ndarray) -> float:
        """How far above the observed ground plane the memory puts leg ``i``'s touchdown at
        ``xy`` (B at touchdown, the swing's remaining time from now)."""
        if not self._sensing():
            return 0.0
        rest = max(self.t_swing - self.legs[i].t_local, 0.0) if not self.legs[i].stance \
            else self.t_swing
        return self.memory.height(self._to_odometry(xy, rest))

    def _at_nominal(self, i: int, tol: float) -> bool:
        """Tip i on its nominal stance (x, y only while footholds follow the terrain)."""
        axes = 2 if self._ground_slope() is not None else 3
        return float(np.max(np.abs(self.tips[i, :axes] - self.nominal[i, :axes]))) < tol

    def _stance_velocity(self, i: int, v: np.ndarray) -> np.ndarray:
        p = self.tips[i]
        return -np.array([v[0] - v[2] * p[1], v[1] + v[2] * p[0]])

    def _swing_end_velocity(self, i: int, v: np.ndarray) -> np.ndarray:
        assert self.params is not None
        return self._stance_velocity(i, v) if self.params.match_stance_velocity else np.zeros(2)

    def _plan_swing(self, i: int, v: np.ndarray, t_local: float) -> None:
        """Lift-off of leg i at local swing time ``t_local`` from its current tip."""
        target = self._touchdown(i, v)
        end = self._swing_end_velocity(i, v)
        self.legs[i].swing = SwingTrajectory.lift_off(
            self.tips[i].copy(), target, t_local, self.t_swing, float(self._lift[i]), end, end)

    def _reaim_swing(self, i: int, v: np.ndarray, t_local: float) -> None:
        """The command changed: re-aim the swing over the remaining swing time."""
        sw = self.legs[i].swing
        assert sw is not None
        target = self._touchdown(i, v)
        sw.reaim(target, t_local, self.t_swing, self._swing_end_velocity(i, v))

    def tick(self, dt: float) -> GaitOutput:
        """Advance the gait by ``dt`` seconds and return the new targets."""
        assert self.params is not None
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be positive, got {dt}")
        if self.mode == "paused":
            return self._output()
        if self.pose != self.pose_target and not self._pose_hold:
            self.pose = self.pose.toward(self.pose_target, dt)
            if self.pose == self.pose_target:
                self._pose_lift = self._pose_lift_final
        if self.mode == "idle":
            return self._output()
        self._t += dt
        sched = self.schedule
        beta = sched.duty_factor
        T = self.params.cycle_time
        new_phase = (self.phase + dt / T) % 1.0
        psi_new = sched.leg_phase(new_phase)

        desired = np.zeros(3) if self._stopping else self._desired_velocity()
        v = self._ramp(desired, dt)
        # remaining stance time per leg (for the governor), at least this tick
        rem_stance = np.maximum((beta - psi_new) * T, 0.0) + dt
        stance_now = self.stance
        skipping = np.array([leg.skip for leg in self.legs])
        stays = stance_now & ((psi_new < beta) | skipping)
        v = v * self._governor(v, rem_stance, stays)
        self.velocity = v
        self._update_tilt(dt)
        self._level_body(dt)

        # body motion this tick, in the old body frame (dead reckoning of the command)
        step = BodyStep(v[0] * dt, v[1] * dt, v[2] * dt)
        yaw = float(self.odometry[2])
        c, s = math.cos(yaw), math.sin(yaw)
        self.odometry[0] += c * step.dx - s * step.dy
        self.odometry[1] += s * step.dx + c * step.dy
        self.odometry[2] = math.remainder(yaw + step.dth, 2.0 * math.pi)
        # On a slope the body climbs with the ground: stance feet sink in B by its rise.
        slope = self._ground_slope()
        dz = 0.0 if slope is None else float(slope[0] * step.dx + slope[1] * step.dy)

        settling = not np.any(desired) and not np.any(np.abs(v) > 1e-9)
        sink = np.zeros(N_LEGS, dtype=bool)
        for i, leg in enumerate(self.legs):
            psi = float(psi_new[i])
            in_stance = psi < beta
            t_local = (psi - beta) * T
            leg.t_local = t_local
            if leg.stance and not in_stance and not leg.skip:
                # lift-off (ψ crossed β). Settling with the foot already on its nominal
                # tip: it stays down for this cycle instead of stepping in place.
                if settling and self._at_nominal(i, 5e-4):
                    leg.skip = True
                else:
                    leg.stance = False
                    leg.landed = False
                    self._plan_swing(i, v, t_local)
            if leg.stance or leg.landed:
                # on the ground (a landed swing too: its foot stays where it met the ground)
                self.tips[i, 0], self.tips[i, 1] = step.stance_tip(self.tips[i])
                if dz:
                    sink[i] = True
                if in_stance:
                    leg.skip = False
            if not leg.stance:
                sw = leg.swing
                assert sw is not None
                if in_stance:  # touchdown (ψ wrapped 1 → 0)
                    leg.stance = True
                    leg.swing = None
                    if not leg.landed:
                        self.tips[i] = sw.target
                    leg.landed = False
                    self._pose_hold.discard(i)
                elif not leg.landed:
                    self._reaim_swing(i, v, t_local)
                    p = sw.position(t_local)
                    xy = np.clip(p[:2], self.box_lo[i, :2] + SAFETY, self.box_hi[i, :2] - SAFETY)
                    self.tips[i] = (xy[0], xy[1], p[2])
            leg.last_psi = psi
        if np.any(sink):
            # Stance feet follow the slope down in B as far as the legs reach (the long legs
            # stand near full extension at the rear of their stride).
            trial = self.tips.copy()
            trial[sink, 2] = np.clip(trial[sink, 2] - dz, self.box_lo[sink, 2],
                                     self.box_hi[sink, 2])
            ok = np.asarray(ik_body(self.model, trial, safe=True)[1])
            self.tips[sink & ok] = trial[sink & ok]
        self.phase = new_phase

        if self._goal is not None:
            self._remaining = self._path_remaining()
        if (self._command is None and (self._goal is None or self._remaining < 5e-4)
                and self._settled(v)):
            self._goal = None
            self._stopping = False
            self.mode = "idle"
            self.velocity[:] = 0.0
            if self._pending_params is not None:
                p, self._pending_params = self._pending_params, None
                self.set_params(p)
        return self._output()

    def _settled(self, v: np.ndarray) -> bool:
        return (
            not np.any(np.abs(v) > 1e-9)
            and all(leg.stance for leg in self.legs)
            and all(self._at_nominal(i, 1e-3) for i in range(N_LEGS))
        )

    def _output(self) -> GaitOutput:
        tips = posed_tips(self.tips, self.pose)
        q, ok = ik_body(self.model, tips, safe=True)
        ok = np.asarray(ok)
        bad = [int(i) for i in np.flatnonzero(~ok)]
        if bad:
            # never send NaN: hold the last reachable joints of those legs, and report
            log.warning("gait targets unreachable for legs %s", [LEG_NAMES[i] for i in bad])
            q = q.reshape(N_LEGS, 3)
            q[~ok] = self._q.reshape(N_LEGS, 3)[~ok]
            q = q.reshape(18)
        self._q = q
        return GaitOutput(
            t=self._t,
            mode=self.mode,
            gait=self.schedule.name,
            phase=self.phase,
            tips=np.array(tips, dtype=float),
            joints=q.copy(),
            stance=self.stance,
            ok=not bad,
            unreachable=bad,
            odometry=self.odometry.copy(),
            velocity=self.velocity.copy(),
            goal=self._goal,
            remaining=self._remaining,
            pose=np.array(self.pose.as_list()),
            tilt=self.tilt.copy(),
        )


def levelling_turn(error: np.ndarray, dt: float, gain: float = LEVEL_GAIN,
                   rate: float = LEVEL_RATE, deadband: float = LEVEL_DEADBAND
                   ) -> np.ndarray | None:
    """The turn of the stance tips (B, row vectors: ``tips @ turn``) that turns a body whose
    roll and pitch are ``error`` (rad) off the commanded ones back by ``gain·error·dt``, at
    most ``rate·dt`` per axis; None within the dead band. The feet stand still in W, so
    tips seen from a body turned by ΔR are ΔRᵀ·p: with ΔR the turn by −gain·error·dt,
    ``p @ ΔR`` in row form."""
    e = np.asarray(error, dtype=float).reshape(2)
    if not np.all(np.isfinite(e)) or float(np.max(np.abs(e))) <= deadband:
        return None
    d = np.clip(-gain * e * dt, -rate * dt, rate * dt)
    return rpy_to_matrix((float(d[0]), float(d[1]), 0.0))
