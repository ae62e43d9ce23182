"""A robot standing on a steep slope, for the recovery tests (no I/O)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.kinematics import ik_body
from common.model import RobotModel
from common.rotations import rpy_to_matrix


@dataclass(frozen=True)
class SlopeStance:
    slope: float  # rad, the ground rising along x (level frame)
    tilt: tuple[float, float]  # the gait's least tilt there (roll, pitch), rad
    rpy: tuple[float, float, float]  # the body's attitude: the tilt, rolled by ``roll``
    tips_l: np.ndarray  # (6, 3) the feet in the level frame, on the slope
    joints: np.ndarray  # (18,)


def mid_stride_on_a_slope(model: RobotModel, slope_deg: float = 20.0, stride: float = 0.03,
                          roll_deg: float = 3.5) -> SlopeStance:
    """A tripod's feet at the ends of their strides (FL, MR, RL forward by ``stride``, the
    others back) on a slope rising ahead, the body at the gait's least tilt and rolled by
    ``roll_deg`` (a critical state the gait's tilt does not excuse)."""
    slope = math.radians(slope_deg)
    tilt = model.terrain.least_tilt(slope, 0.0)
    tips_l = np.asarray(model.nominal_tips, dtype=float).copy()
    tips_l[[0, 3, 4], 0] += stride
    tips_l[[1, 2, 5], 0] -= stride
    height = -float(np.mean(np.asarray(model.nominal_tips)[:, 2]))
    tips_l[:, 2] = -height + math.tan(slope) * tips_l[:, 0]
    rpy = (tilt[0] + math.radians(roll_deg), tilt[1], 0.0)
    q, ok = ik_body(model, tips_l @ np.asarray(rpy_to_matrix(rpy)), safe=True)
    if not np.all(ok):
        raise ValueError(f"legs {np.flatnonzero(~ok).tolist()} cannot stand there")
    return SlopeStance(slope, tilt, rpy, tips_l, q)
