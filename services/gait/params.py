"""Gait parameters and their per-platform defaults (SI units).

* stride: the tip's travel relative to the body during one stance, along x of B (the
  *stroke*); the body advances ``stride`` per stance and ``stride / β`` per cycle.
  ``lateral_stride`` is the same along y.

Defaults per platform (:func:`default_params`), inside the tip boxes of eq. 9.2 / 9.6
minus the 20 mm critical band of eq. 6.8 and limited by what the legs reach (checked
with ``ik_body`` inside the driver's safe ranges; the tibia's −150° bounds the step
height on the short leg):

=============== ====== ======= ====== ===== ======= ======= ===========================
platform        stride lateral height swing tripod  ripple  wave (cycle = swing/(1−β))
=============== ====== ======= ====== ===== ======= ======= ===========================
phantomx        0.10 m 0.02 m  0.03 m 0.5 s 1.0 s   1.5 s   3.0 s; tripod 0.20 m/s
phantomx_long   0.10 m 0.05 m  0.045 m 0.8 s 1.6 s  2.4 s   4.8 s; tripod 0.125 m/s
=============== ====== ======= ====== ===== ======= ======= ===========================

With these the tips stay within 83 % (phantomx) and 34 % (phantomx_long) of the
band-reduced boxes in x, and joint speeds stay below 4 rad/s (AX-18A: 10.2 rad/s).
The long platform's box (±170 mm in x) is far larger than its legs reach from the
nominal stance of eq. 9.5 while lifting. Its stride is not set by reach (0.14 m is
reachable) but by what its AX-18As carry: at the rear of a 0.14 m stroke the stretched
legs saturate femur and tibia servos and the front feet slide after landing, 9–16
critical states a minute walking on flat ground (``servo.<id>.saturated``,
``slip.<leg>``; the slides are in sim/truth too), against 0–2 at 0.10 m (three 60 s
walks each, stabiliser off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.model import RobotModel
from services.gait.schedule import gait_schedule

__all__ = ["SAFETY", "GaitParams", "default_params"]

SAFETY = 0.005  # m kept inside the critical band's edge


@dataclass(frozen=True)
class GaitParams:
    """Gait parameters (SI). See the module docstring for the per-platform defaults."""

    gait: str = "tripod"
    stride: float = 0.08  # tip stroke along x of B per stance, m
    lateral_stride: float = 0.02  # tip stroke along y of B per stance, m
    step_height: float = 0.03  # swing apex above the ground, m
    cycle_time: float = 1.0  # s
    max_yaw_rate: float = 0.5  # rad/s (further limited by the strides)
    accel_time: float | None = None  # s to reach full speed (default: one cycle)
    face_goal: bool = True  # turn towards the goal while walking
    match_stance_velocity: bool = False  # swing ends move with the ground (C¹ at contact)
    # Footholds on the ground plane the support feet show, in the level frame, so that the
    # body stays level over slopes (GaitGenerator.observe_ground) — the task constraint
    # "keep the body level" of §9.2; the stabiliser turns it on when it hands the servos
    # back (set_nominal level=True). Off, or before any observation: on the nominal plane.
    terrain: bool = False
    # The body's attitude held at the commanded one (the deliberate tilt plus the pose) by
    # turning the stance feet against the IMU's error (GaitGenerator._level_body): a foot
    # that met the ground early or sank tilts the body, and nothing else brings it back
    # while walking. Needs ``terrain`` (the attitude comes with the ground observations).
    attitude_feedback: bool = False

    def __post_init__(self) -> None:
        gait_schedule(self.gait)
        for name in ("stride", "lateral_stride", "step_height", "cycle_time", "max_yaw_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be finite and non-negative, got {v}")
        if self.cycle_time <= 0.0:
            raise ValueError("cycle_time: must be positive")


# Per platform: stride, lateral stride, step height (m) and swing time (s); the cycle
# time follows from the duty factor, cycle = swing / (1 − β), so every gait lifts a leg
# for the same time (joint speeds stay well below the AX-18A's no-load speed).
_DEFAULTS: dict[str, tuple[float, float, float, float]] = {
    "phantomx": (0.10, 0.02, 0.03, 0.5),
    "phantomx_long": (0.10, 0.05, 0.045, 0.8),
}


def default_params(model: RobotModel, gait: str = "tripod") -> GaitParams:
    """Defaults for ``model`` (table in the module docstring). An unknown platform gets
    strides from its tip box minus the critical band; the generator then shrinks them
    until every target is reachable."""
    beta = gait_schedule(gait).duty_factor
    base = _DEFAULTS.get(model.name)
    if base is None:
        xb, yb, zb = model.constraints.tip_box
        band = model.critical.tip_margin + SAFETY
        base = (2.0 * (xb - band), 2.0 * (yb - band), 0.5 * (zb - band), 0.5)
    stride, lateral, height, swing = base
    return GaitParams(
        gait=gait,
        stride=stride,
        lateral_stride=lateral,
        step_height=height,
        cycle_time=round(swing / (1.0 - beta), 9),
    )
