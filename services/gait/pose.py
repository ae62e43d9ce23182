"""Body pose: the body's height, roll and pitch over its feet (``gait/control`` "pose").

The feet stay where they stand; the body is raised by ``height`` (m) and turned by
``roll`` and ``pitch`` (rad, R = Ry(pitch) Rx(roll), common.rotations) about its centre.
A tip at p in the unposed body frame (level over the feet) appears in the posed body
frame B at

    p_B = Rᵀ (p − height · e_z)

so the gait plans its steps unposed and applies the pose to every tick's tips before
the IK. A pose is accepted only if the stance it makes stays inside the constraints
with all six feet down — ``stable`` by common.stability on level ground (tip boxes,
body height, roll and pitch, support margin; a critical pose would only call the
stabiliser) — and if every tip the gait may command with it (the stride rectangles and
swings of :func:`services.gait.swing.reach_probes`) is reachable and within the safe
joint ranges of the driver's envelope; where the full step height does not fit (a
lowered body leaves a folded leg less room), the swings are made lower, down to 30 %
of it. The pose is approached smoothly (:meth:`BodyPose.toward`).

Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common import envelope
from common.kinematics import ik_body
from common.model import RobotModel
from common.rotations import rpy_to_matrix
from common.stability import classify_configurations
from services.gait.swing import reach_probes

__all__ = ["LIFT_FRACTIONS", "POSE_RATE", "BodyPose", "pose_check", "posed_tips"]

# How fast a new pose is approached: m/s for the height, rad/s for roll and pitch (joint
# speeds well below the gait's own).
POSE_RATE = (0.02, 0.1, 0.1)
# The swing apex a pose may lower the gait's step height to (fractions of it, tried in
# order); lower than the last, the pose is refused for walking.
LIFT_FRACTIONS = (1.0, 0.8, 0.6, 0.4, 0.3)


@dataclass(frozen=True)
class BodyPose:
    height: float = 0.0  # m, up
    roll: float = 0.0  # rad
    pitch: float = 0.0  # rad

    def as_list(self) -> list[float]:
        return [float(self.height), float(self.roll), float(self.pitch)]

    @property
    def is_zero(self) -> bool:
        return self.height == 0.0 and self.roll == 0.0 and self.pitch == 0.0

    def toward(self, target: BodyPose, dt: float) -> BodyPose:
        """One step of ``dt`` s towards ``target`` at :data:`POSE_RATE`."""
        now, goal = self.as_list(), target.as_list()
        out = []
        for a, b, rate in zip(now, goal, POSE_RATE, strict=True):
            step = rate * dt
            out.append(b if abs(b - a) <= step else a + math.copysign(step, b - a))
        return BodyPose(*out)


def posed_tips(tips: np.ndarray, pose: BodyPose) -> np.ndarray:
    """Tips (..., 6, 3) of the unposed body frame in the posed one (module docstring)."""
    if pose.is_zero:
        return tips
    r = np.asarray(rpy_to_matrix((pose.roll, pose.pitch, 0.0)), dtype=float)
    shifted = np.asarray(tips, dtype=float) - np.array([0.0, 0.0, pose.height])
    return shifted @ r  # row-wise Rᵀ p


def pose_check(model: RobotModel, nominal: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               step_height: float, pose: BodyPose) -> tuple[str | None, float]:
    """Whether the gait can walk with ``pose`` on the stance ``nominal`` (6, 3) with the
    stride bounds ``lo``, ``hi`` (6, 2) and swings ``step_height`` high, all unposed:
    ``(None, lift)`` with the highest swing apex that fits the pose (a fraction of
    ``step_height``: a lower body leaves the folded leg less room to lift its foot), or
    ``(why not, 0)``."""
    values = pose.as_list()
    if not all(math.isfinite(v) for v in values):
        return "height, roll and pitch must be finite", 0.0
    q, ok = ik_body(model, posed_tips(np.asarray(nominal, dtype=float), pose))
    ok = np.asarray(ok)
    if not np.all(ok):
        return f"legs {np.flatnonzero(~ok).tolist()} cannot reach the posed stance", 0.0
    c = classify_configurations(model, np.asarray(q, dtype=float).reshape(1, 18))
    if int(c.codes[0]) != 0:
        cls = ("stable", "critical", "unstable")[int(c.codes[0])]
        return f"the posed stance would be {cls} ({', '.join(c.names(0))})", 0.0
    env = envelope.of_model(model)
    v = envelope.check_pose(env, [float(x) for x in np.asarray(q).reshape(18)])
    if v is not None:
        return f"the posed stance is outside the safety envelope: {v.text}", 0.0
    safe_lo, safe_hi = np.asarray(env.ranges, dtype=float).T
    nom = np.asarray(nominal, dtype=float)
    probes = [reach_probes(nom, lo, hi, f * step_height) for f in LIFT_FRACTIONS]
    qp, okp = ik_body(model, posed_tips(np.stack(probes), pose))  # every lift in one call
    with np.errstate(invalid="ignore"):  # NaN joints of unreachable legs
        inside = np.all((qp >= safe_lo) & (qp <= safe_hi), axis=1)  # (lifts, 18)
    fits = np.all(np.asarray(okp), axis=1) & np.all(inside.reshape(-1, 6, 3), axis=2)
    for k, fraction in enumerate(LIFT_FRACTIONS):
        if np.all(fits[k]):
            return None, fraction * step_height
    bad = np.flatnonzero(~fits[-1]).tolist()
    return (f"legs {bad} cannot walk in this pose (strides, or a swing "
            f"{LIFT_FRACTIONS[-1] * step_height * 1e3:.0f} mm high, out of reach or "
            "beyond the safe joint ranges)"), 0.0
