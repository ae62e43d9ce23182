"""How much room the tip box leaves a body kept level over a slope (pure; model in).

With the body level over a slope of angle α, a foot x metres ahead of the body origin
stands tan(α)·x higher than one under it: from the rear of the rear legs' stride to the
front of the front legs' the feet span tan(α)·Δx in height, and that span has to fit in
the tip boxes (eq. 6.4) minus the critical band (eq. 6.8) — plus the swing's lift above
the higher end. This computes, for the gait's own stride bounds, the worst stance margin
(how far the lowest / highest stance tip stays inside its box) and the worst swing
clearance (how high a foot standing anywhere in its stride can still be lifted inside
its box and its leg's reach). It is the geometry behind the inclination experiment's
result: where the clearance falls to a few millimetres, a level body cannot step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.kinematics import ik_body
from common.model import N_LEGS, RobotModel

CLEARANCE_STEP = 0.001  # m: resolution of the swing clearance scan
CLEARANCE_MAX = 0.08  # m: scan no higher (far above any step height)


@dataclass(frozen=True)
class SlopeRoom:
    slope_deg: float
    pitch_deg: float  # body pitch towards the slope (nose up), reducing the tilt to span
    stance_margin: float  # m: worst distance of a stance tip inside its box (< 0: outside)
    reachable: bool  # every stance tip at the stride's ends within the legs' reach
    swing_clearance: float  # m: worst lift available above a stance tip (0 if none)


def slope_room(model: RobotModel, box_lo: np.ndarray, box_hi: np.ndarray,
               stride_lo: np.ndarray, stride_hi: np.ndarray, slope_deg: float,
               pitch_deg: float = 0.0, safety: float = 0.0) -> SlopeRoom:
    """The room for a body at the nominal height over a slope rising along +x.

    ``box_lo``/``box_hi`` (6, 3): the tip boxes minus the critical band in B;
    ``stride_lo``/``stride_hi`` (6, 2): the gait's stride rectangles; ``pitch_deg``: the
    body pitched up the slope by this much (the ground then rises at α − pitch in B);
    ``safety``: m kept inside the boxes, as the gait does.
    """
    if not (-60.0 < slope_deg < 60.0 and abs(pitch_deg) < 30.0):
        raise ValueError(f"slope {slope_deg}° / pitch {pitch_deg}° out of range")
    lo = np.asarray(box_lo, dtype=float).reshape(N_LEGS, 3)
    hi = np.asarray(box_hi, dtype=float).reshape(N_LEGS, 3)
    s_lo = np.asarray(stride_lo, dtype=float).reshape(N_LEGS, 2)
    s_hi = np.asarray(stride_hi, dtype=float).reshape(N_LEGS, 2)
    nominal = np.asarray(model.nominal_tips, dtype=float)
    c0 = float(np.mean(nominal[:, 2]))
    k = math.tan(math.radians(slope_deg - pitch_deg))
    margin = math.inf
    reachable = True
    clearance = math.inf
    for xs in (s_lo[:, 0], s_hi[:, 0]):
        tips = np.column_stack([xs, nominal[:, 1], c0 + k * xs])
        m = np.minimum(tips[:, 2] - (lo[:, 2] + safety), (hi[:, 2] - safety) - tips[:, 2])
        margin = min(margin, float(np.min(m)))
        ok = np.asarray(ik_body(model, tips)[1], dtype=bool)
        reachable &= bool(np.all(ok))
        for i in range(N_LEGS):
            clearance = min(clearance, _lift_room(model, tips, i, hi[i, 2] - safety)
                            if ok[i] else 0.0)
    return SlopeRoom(float(slope_deg), float(pitch_deg), margin, reachable,
                     max(0.0, clearance))


def _lift_room(model: RobotModel, tips: np.ndarray, leg: int, z_max: float) -> float:
    """How far tip ``leg`` can rise from ``tips`` inside z_max and its reach."""
    n = int(round(CLEARANCE_MAX / CLEARANCE_STEP))
    trial = np.repeat(tips[None], n + 1, axis=0)
    h = np.arange(n + 1) * CLEARANCE_STEP
    trial[:, leg, 2] += h
    ok = np.asarray(ik_body(model, trial)[1], dtype=bool)[:, leg] & (trial[:, leg, 2] <= z_max)
    bad = np.flatnonzero(~ok)
    if len(bad) and bad[0] == 0:
        return 0.0
    last = (bad[0] - 1) if len(bad) else n
    return float(h[last])
