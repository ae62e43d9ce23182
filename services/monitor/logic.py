"""StateMonitor logic (thesis §3.3.4), free of I/O so it can be tested on recorded inputs.

Per servo state: joint angles + the newest IMU orientation → task-space state (tips in
B, Tait-Bryan angles), the legs in support, support polygon, CoM projection, margins
and the class stable / critical / unstable (common.stability). A missing or stale
IMU makes the state "unknown": without an orientation nothing can be called stable.

The forward kinematics runs once per servo state (the support test, the slip detector
and the classifier share the tips), and the state carries the quaternion it was
classified with, so consumers that need the orientation as a rotation take it from
there instead of converting ``rpy`` back.

Beyond the task-space constraints of §6.6.1, two violations make a stable state
critical (the stabiliser acts on them; the gait pauses on them without one):

* ``slip.<leg>`` — a support foot moving over the ground (services/monitor/slip.py);
  ``slip[6]`` carries each support foot's speed over ground (m/s);
* ``servo.<id>.overload`` / ``.overheating`` / ``.input_voltage`` — a servo reporting
  an AX alarm, and ``servo.<id>.limp`` — one not holding (torque off, or its Torque
  Limit at 0 after an alarm shutdown): its leg no longer carries the body as planned;
* ``servo.<id>.saturated`` — a femur or tibia servo whose Present Load has stayed at its
  Torque Limit (``SATURATED_LOAD``) for ``SATURATED_S``: the AX latches its overload
  alarm once that lasts the overload time, so the leg must be unloaded before. In
  normal walking no femur or tibia stayed there longer than 10 ms (six minutes, both
  robots, every gait, in process); on a front foot's plate slip it comes 0.24–0.43 s
  after the onset: late as a slip cue, but ahead of the alarm.

A relaxed constraint: on a slope steeper than the robot model's ``[terrain]`` level
slope the gait tilts the body up it on purpose, by the least angle the workspace needs,
and says so in ``gait/status.tilt``. The orientation limits (eq. 6.6 and the band of
§6.8) are then taken about that tilt, not about level, and the state lists
``orientation.pitch`` (``.roll``) in ``relaxed``: within the relaxed bound the tilt is
neither critical nor a violation, beyond it it is, so the stabiliser does not fight the
gait. The bound comes from the gait's status — what it deliberately commands, known
before the body moves, where an estimate of the ground from the support feet lags and is
not one plane at the foot of a ramp — and is capped by the model's largest deliberate
tilt (``TerrainParams.max_tilt``, from the workspace analysis), so no status can relax it
further; a stale status relaxes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common import stability
from common.kinematics import tips_in_body_list
from common.messages import AX_ERROR_BITS
from common.model import LEG_NAMES, N_LEGS, RobotModel
from services.monitor.slip import SlipDetector

# The IMU streams at 100 Hz: ten missed frames in a row is a stale orientation (and
# lost sensing: the driver holds after the same 0.1 s).
IMU_STALE_S = 0.1
# Gait status arrives at the gait's command rate; older than this, the gait's view of
# which legs are in stance is not trusted and the loads decide alone.
GAIT_STALE_S = 0.5
# A femur servo carrying less than this fraction of its stall torque is not holding
# the body up: the leg is in the air (swing) or has lost its footing.
SUPPORT_LOAD = 0.04
# A servo that has not answered for this long (≈ 3 polls at the thesis's 35 Hz) makes
# the state unknown; until then its last position stands in.
SERVO_MISSING_S = 0.1
# A commanded tip this far above the measured one is being lifted (in stance the body's
# weight sags the measured tip above the goal instead).
LIFT_TOL = 0.012  # m (a swing rises 30–45 mm; a stance leg under a shifting load moves a few mm)
# The AX status bits that are alarms (the servo shuts down on them by default), in the
# order their violations are listed.
ALARMS = ("overload", "overheating", "input_voltage")
# Present Load (fraction of full scale) at which a servo counts as at its Torque Limit:
# the AX-18A's power-on Torque Limit is 983 / 1023 = 0.96 of full scale, and its load
# reading is the PWM duty, which sits there while the output is saturated. 0.9 was too
# low at Compliance Slope 32 and with a payload: a middle femur held 0.9–0.95 for 0.2 s
# in normal walking (in process), and in the whole system the stabiliser then kept the
# long robot from walking at all in 10 of the grid's 32 cells.
SATURATED_LOAD = 0.95
SATURATED_S = 0.05  # s in a row (five servo states at the bus's 100 Hz)


@dataclass
class MonitorInputs:
    """The newest inputs besides the servo state, with their arrival times (monotonic)."""

    quat: tuple[float, float, float, float] | None = None
    quat_time: float = -np.inf
    stance: list[bool] | None = None  # from gait/status, when the gait publishes it
    stance_time: float = -np.inf
    tilt: tuple[float, float] = (0.0, 0.0)  # the gait's deliberate (roll, pitch), rad
    last_down: np.ndarray = field(default_factory=lambda: np.full(6, -np.inf))


@dataclass
class StateMonitor:
    model: RobotModel
    inputs: MonitorInputs = field(default_factory=MonitorInputs)
    seq: int = 0
    servo_seen: np.ndarray = field(default_factory=lambda: np.full(18, -np.inf))
    slip: SlipDetector = field(default_factory=SlipDetector)
    # per servo: since when (driver clock) its load has been at the Torque Limit
    saturated_since: list[float | None] = field(default_factory=lambda: [None] * 18)

    def on_imu(self, quat: list[float], now: float) -> None:
        q = np.asarray(quat, dtype=float)
        norm = float(np.linalg.norm(q))
        if not 0.9 < norm < 1.1:  # not a rotation: ignore rather than trust
            return
        self.inputs.quat = tuple(float(v) for v in q / norm)  # type: ignore[assignment]
        self.inputs.quat_time = now

    def on_gait_status(self, stance: list[bool] | None, now: float,
                       tilt: list[float] | None = None, mode: str | None = None) -> None:
        # A paused gait's stance flags are frozen while another commander (the
        # stabiliser) puts legs down and lifts them: they say nothing about the feet then,
        # and the tips on the ground decide alone.
        if mode == "paused":
            stance = None
        self.inputs.stance = stance
        self.inputs.stance_time = now
        self.inputs.tilt = (0.0, 0.0) if tilt is None else (float(tilt[0]), float(tilt[1]))
        if stance is not None:
            self.inputs.last_down[np.asarray(stance, dtype=bool)] = now

    def support(self, load: np.ndarray, now: float, tips: np.ndarray | None = None) -> list[bool]:
        """Legs in support: legs the gait has (recently) had in stance whose tips stand on
        the ground plane.

        "Recently" covers the command-to-measurement delay (a leg the gait just lifted is
        still down in this servo state). Of those candidates, a tip more than
        ``common.stability.GROUND_TOL`` above the plane fitted through the others is in
        the air (a leg just put down by the gait that has not landed yet, or one that
        lost its footing).
        Without a recent gait status the candidates are the legs whose femur carries
        load (standing). At least three legs are always kept so the support polygon
        stays defined.
        """
        femur_load = np.abs(np.asarray(load, dtype=float)[1::3])
        st = self.inputs.stance
        if st is not None and now - self.inputs.stance_time <= GAIT_STALE_S:
            recent = now - self.inputs.last_down <= stability.STANCE_MEMORY_S
            cand = recent | np.asarray(st, dtype=bool)
        else:
            cand = femur_load >= SUPPORT_LOAD
            if cand.sum() < 3:
                cand = np.ones(N_LEGS, dtype=bool)
        if tips is None or cand.sum() <= 3:
            sup = cand
        else:
            sup = stability.tips_on_ground(np.asarray(tips, dtype=float), cand)
        if sup.sum() < 3:
            sup = np.zeros(N_LEGS, dtype=bool)
            sup[np.argsort(-femur_load)[:3]] = True
        return [bool(s) for s in sup]

    def on_servo_state(self, servo: dict, now: float) -> dict:
        """A ``state`` message (fields of messages.STATE) for one servo state."""
        joints = np.asarray(servo["position"], dtype=float)
        tips = np.array(tips_in_body_list(self.model, joints.tolist()))  # floats: one state
        support = self.support(np.asarray(servo["load"]), now, tips)
        self.seq += 1
        fresh = self.inputs.quat is not None and now - self.inputs.quat_time <= IMU_STALE_S
        valid = servo.get("valid")
        ok = np.ones(18, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        self.servo_seen[ok] = now
        # One dropped reply leaves a servo's last position in the state: fine for a
        # poll or two; a servo silent for longer makes the state unknown.
        missing = [int(i) for i in np.flatnonzero(now - self.servo_seen > SERVO_MISSING_S)]
        quat = self.inputs.quat if self.inputs.quat is not None else (1.0, 0.0, 0.0, 0.0)
        tilt = self.relaxed_tilt(now)
        c = stability.classify(self.model, joints, quat, support, tips=tips, tilt=tilt)
        relaxed = [name for name, a in zip(("orientation.roll", "orientation.pitch"), tilt,
                                           strict=True) if a != 0.0]
        cls, violations = c.cls, list(c.violations)
        # The driver stamps the servo state when it was read: the detector measures its
        # horizon in that clock, free of the network's jitter.
        slipping, slip_speed, _ = self.slip.update(
            float(servo["t"]), tips, self.slip_candidates(now, support, tips, servo.get("goal")),
            quat)
        extra = [f"slip.{LEG_NAMES[i]}" for i in np.flatnonzero(slipping)]
        extra += self.servo_violations(servo)
        extra += self.saturation_violations(servo)
        if extra:
            violations += extra
            if cls == "stable":
                cls = "critical"
        if not fresh:
            cls = "unknown"
            violations = ["imu_missing" if self.inputs.quat is None else "imu_stale"]
        elif missing:
            cls = "unknown"
            violations = [f"servo_missing.{i}" for i in missing]
        return {
            "t": now,  # the publisher's monotonic clock (DESIGN §3)
            "seq": self.seq,
            "servo_seq": int(servo["seq"]),  # which servo state this state was made from
            "joints": [float(v) for v in joints],
            "rpy": [float(v) for v in c.rpy],
            "quat": [float(v) for v in quat],  # the IMU orientation used, body → world
            "tips": np.asarray(c.tips, dtype=float).tolist(),
            "support": support,
            "com_projection": [float(v) for v in c.com_projection],
            "margin": float(np.clip(c.margin, -10.0, 10.0)),
            "class": cls,
            "violations": violations,
            "nesm": float(np.clip(c.nesm, -10.0, 10.0)),
            "slip": [float(v) for v in np.clip(slip_speed, 0.0, 100.0)],
            "relaxed": relaxed,
            "tilt": [float(tilt[0]), float(tilt[1])],
        }

    def relaxed_tilt(self, now: float) -> tuple[float, float]:
        """The deliberate (roll, pitch) the orientation limits are taken about: the gait's
        (fresh status only), each capped by the model's largest deliberate tilt."""
        if now - self.inputs.stance_time > GAIT_STALE_S:
            return (0.0, 0.0)
        max_pitch, max_roll = self.model.terrain.max_tilt
        roll, pitch = self.inputs.tilt
        return (float(np.clip(roll, -max_roll, max_roll)),
                float(np.clip(pitch, -max_pitch, max_pitch)))

    def slip_candidates(self, now: float, support: list[bool], tips: np.ndarray,
                        goal: list[float] | None) -> np.ndarray:
        """Support legs the gait has in stance *now* and whose servos are not being told
        to lift them: a leg lifted moments ago still stands in this servo state (the
        support test keeps it for the polygon), but it is about to move, and moving is
        what the slip detector looks for. The goal the driver wrote comes in the same
        servo state, so it says so even when the gait's status is late (a loaded host)."""
        sup = np.asarray(support, dtype=bool)
        st = self.inputs.stance
        if st is not None and now - self.inputs.stance_time <= GAIT_STALE_S:
            sup = sup & np.asarray(st, dtype=bool)
        if goal is not None:
            goal_tips = np.array(tips_in_body_list(self.model, list(goal)))
            sup = sup & (goal_tips[:, 2] - tips[:, 2] <= LIFT_TOL)
        return sup

    def saturation_violations(self, servo: dict) -> list[str]:
        """``servo.<id>.saturated`` for each femur / tibia servo at its Torque Limit for
        SATURATED_S (the driver's clock: the poll times, free of the network's jitter).
        Python floats, as the slip detector: per state this is 2 µs, numpy's was 9."""
        t = float(servo["t"])
        since = self.saturated_since
        ids = self.model.servos.ids
        out = []
        for j, v in enumerate(servo["load"]):
            if j % 3 == 0:  # the coxae carry the legs' sideways bracing, not the body
                continue
            if abs(v) >= SATURATED_LOAD:
                s0 = since[j]
                if s0 is None:
                    since[j] = s0 = t
                if t - s0 >= SATURATED_S - 1e-9:
                    out.append(f"servo.{ids[j]}.saturated")
            elif since[j] is not None:
                since[j] = None
        return out

    def servo_violations(self, servo: dict) -> list[str]:
        """``servo.<id>.<alarm>`` for each AX alarm bit, ``servo.<id>.limp`` for each
        servo not holding (ids as on the bus)."""
        ids = self.model.servos.ids
        out = []
        error = servo.get("error") or ()
        limp = servo.get("limp") or ()
        for j, bits in enumerate(error):
            for name in ALARMS:
                if bits & AX_ERROR_BITS[name]:
                    out.append(f"servo.{ids[j]}.{name}")
        out += [f"servo.{ids[j]}.limp" for j, v in enumerate(limp) if v]
        return out
