"""Leg kinematics of thesis §4.5, vectorised over legs and over batches (N×18).

Frames (REP 103, thesis §4.1/§4.2)::

          x (forward)                 leg frame F_L,i: origin at the coxa joint,
          ^                           x along the coxa's zero direction (mount yaw
   FL  .--|--.  FR                    about B's z: front ±45°, middle ±90°,
      /   |   \\                      rear ±135°, left positive), z up.
  ML |    B----|---> -y   (y left)
      \\       /                      side view of one leg (angles as DH 4.5–4.7):
   RL  '-----'  RR
                                         coxa  femur (θf > 0 lifts it)
                                      o----o
                                            \\  tibia (θt relative to the femur,
                                             \\ negative bends it down)
                                              * tip

Joint angles follow the DH matrices of eq. 4.5–4.7 exactly: all zero is the leg
stretched out straight and horizontal along its coxa direction. With α1 = +90° in
D1, the femur and tibia axes are horizontal and a positive angle lifts the link.

The analytic inverse of §4.5.2 is re-derived (the printed eq. 4.13–4.16 mix up the
angle conventions: with eq. 4.16 the tibia angle would be measured from the
stretched leg with the opposite sign). For a tip (x, y, z) in the leg frame:

    θc = atan2(y, x)
    r  = √(x² + y²) − l_c            horizontal distance femur joint → tip
    D² = r² + z²
    cos θt = (D² − l_f² − l_t²) / (2 l_f l_t),  θt = −acos(·)   (knee above the foot,
                                                              the nominal stance's branch)
    θf = atan2(z, r) − atan2(l_t sin θt, l_f + l_t cos θt)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.model import N_LEGS, RobotModel
from common.transforms import dh, rot_z, translation


@dataclass(frozen=True)
class LegGeometry:
    """The model's numbers as arrays, made once per model (the hot paths use these)."""

    coxa: float
    femur: float
    tibia: float
    mount_xyz: np.ndarray  # (6, 3) coxa joint in B
    mount_yaw: np.ndarray  # (6,)
    cos_yaw: np.ndarray
    sin_yaw: np.ndarray
    lower: np.ndarray  # (18,) joint limits
    upper: np.ndarray
    safe_lower: np.ndarray  # (18,) the driver's safe ranges (inside the limits)
    safe_upper: np.ndarray
    mount_yaw_list: tuple[float, ...]  # the same as floats, for one state at a time
    mount_xyz_list: tuple[tuple[float, float, float], ...]

    @classmethod
    def of(cls, model: RobotModel) -> LegGeometry:
        yaw = np.asarray(model.mount_yaw, dtype=float)
        lim = np.asarray(model.joint_limits, dtype=float)
        safe = np.asarray(model.safety.joint_ranges, dtype=float)
        return cls(
            coxa=model.links.coxa,
            femur=model.links.femur,
            tibia=model.links.tibia,
            mount_xyz=np.asarray(model.mount_xyz, dtype=float),
            mount_yaw=yaw,
            cos_yaw=np.cos(yaw),
            sin_yaw=np.sin(yaw),
            lower=lim[:, 0].copy(),
            upper=lim[:, 1].copy(),
            safe_lower=safe[:, 0].copy(),
            safe_upper=safe[:, 1].copy(),
            mount_yaw_list=tuple(float(v) for v in yaw),
            mount_xyz_list=tuple((float(x), float(y), float(z)) for x, y, z in model.mount_xyz),
        )


# Keyed by id() for speed (hashing the whole model per call costs more than the FK);
# the entry keeps the model alive, so its id cannot be reused by another model while
# cached, and the identity check guards the lookup all the same.
_GEOMETRY: dict[int, tuple[RobotModel, LegGeometry]] = {}


def geometry(model: RobotModel) -> LegGeometry:
    entry = _GEOMETRY.get(id(model))
    if entry is None or entry[0] is not model:
        entry = _GEOMETRY[id(model)] = (model, LegGeometry.of(model))
    return entry[1]


# --- transformation tree (§4.4) --------------------------------------------------------


def body_from_leg(model: RobotModel, leg: int) -> np.ndarray:
    """T_B^{F_L,i}: the leg frame in B (eq. 4.2): translate to the mount, rotate by its yaw."""
    x, y, z = model.mount_xyz[leg]
    return translation(x, y, z) @ rot_z(model.mount_yaw[leg])


def leg_joint_frames(model: RobotModel, leg: int, q_leg: np.ndarray) -> list[np.ndarray]:
    """Frames of the coxa, femur, tibia joints and the tip in B (4×4 each), eq. 4.3/4.8."""
    l = model.links
    t = body_from_leg(model, leg)
    frames = [t]
    for theta, a, alpha in ((q_leg[0], l.coxa, np.pi / 2), (q_leg[1], l.femur, 0.0),
                            (q_leg[2], l.tibia, 0.0)):
        t = t @ dh(theta, 0.0, a, alpha)
        frames.append(t)
    return frames


# --- forward kinematics ----------------------------------------------------------------


def _cos_sin(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(x), np.sin(x)


def _cos_sin_half_tan(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos x, sin x from one tan of the half angle, for batches: numpy's float64 tan is
    vectorised (≈ 1.3 ns an element on x86-64 with AVX-512) where its sin and cos are
    not (≈ 6–8 ns each), so the pair costs ≈ 4 ns instead of 14; within a few ulps of
    cos and sin. Overwrites x."""
    t = np.tan(np.multiply(x, 0.5, out=x), out=x)
    t2 = t * t
    r = np.reciprocal(t2 + 1.0)
    cos = np.subtract(1.0, t2, out=t2)
    cos *= r
    sin = np.multiply(t, 2.0, out=t)
    sin *= r
    return cos, sin


def _tip(g: LegGeometry, ch, sh, cf, sf, ct, st):
    """Eq. 4.5–4.7 closed form from the cosines and sines of the coxa's heading, the
    femur angle and the tibia's angle from the horizontal (femur + tibia): the tip
    (x, y, z) relative to the coxa joint, in the frame the heading is measured in.
    Floats or arrays alike."""
    reach = g.coxa + g.femur * cf + g.tibia * ct
    return reach * ch, reach * sh, g.femur * sf + g.tibia * st


def _tips(g: LegGeometry, heading: np.ndarray, femur: np.ndarray, tibia: np.ndarray,
          cos_sin=_cos_sin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_tip` on arrays of joint angles (the leg frame, or B when the mount yaw is
    added to the heading)."""
    angles = np.empty((3,) + np.shape(heading))
    angles[0] = heading
    angles[1] = femur
    np.add(femur, tibia, out=angles[2])  # the tibia's angle from the horizontal
    cos, sin = cos_sin(angles)
    return _tip(g, cos[0], sin[0], cos[1], sin[1], cos[2], sin[2])


def tips_in_leg(model: RobotModel, joints: np.ndarray) -> np.ndarray:
    """Tip positions in each leg frame: (..., 18) → (..., 6, 3). Eq. 4.5–4.7 closed form."""
    q = np.asarray(joints, dtype=float).reshape(*np.shape(joints)[:-1], N_LEGS, 3)
    return np.stack(_tips(geometry(model), q[..., 0], q[..., 1], q[..., 2]), axis=-1)


def leg_to_body(model: RobotModel, p_leg: np.ndarray) -> np.ndarray:
    """Points (..., 6, 3) in the leg frames → B."""
    g = geometry(model)
    x, y = p_leg[..., 0], p_leg[..., 1]
    out = np.empty(np.shape(p_leg), dtype=float)
    out[..., 0] = g.cos_yaw * x - g.sin_yaw * y + g.mount_xyz[:, 0]
    out[..., 1] = g.sin_yaw * x + g.cos_yaw * y + g.mount_xyz[:, 1]
    out[..., 2] = p_leg[..., 2] + g.mount_xyz[:, 2]
    return out


def body_to_leg(model: RobotModel, p_body: np.ndarray) -> np.ndarray:
    """Points (..., 6, 3) in B → each leg's frame."""
    g = geometry(model)
    d = np.asarray(p_body, dtype=float) - g.mount_xyz
    out = np.empty(d.shape, dtype=float)
    out[..., 0] = g.cos_yaw * d[..., 0] + g.sin_yaw * d[..., 1]
    out[..., 1] = -g.sin_yaw * d[..., 0] + g.cos_yaw * d[..., 1]
    out[..., 2] = d[..., 2]
    return out


# Rows per block of a batched FK: at 8192 rows a call costs ≈ 3× more per row than at
# 512, its temporaries no longer in cache (measured).
_FK_BLOCK = 512


def tips_in_body(model: RobotModel, joints: np.ndarray) -> np.ndarray:
    """Forward kinematics: joint vectors (..., 18) → tips in B (..., 6, 3).

    :func:`tips_in_leg` moved into B (eq. 4.2): the mount's yaw adds to the coxa angle,
    the mount's position to the tip.
    """
    g = geometry(model)
    q = np.asarray(joints, dtype=float)
    flat = q.reshape(-1, N_LEGS, 3)
    out = np.empty(flat.shape)
    for s in range(0, len(flat), _FK_BLOCK):  # blocks: see tips_in_body_rows
        b, o = (flat, out) if len(flat) <= _FK_BLOCK else (flat[s:s + _FK_BLOCK],
                                                          out[s:s + _FK_BLOCK])
        x, y, z = _tips(g, b[..., 0] + g.mount_yaw, b[..., 1], b[..., 2])
        np.add(x, g.mount_xyz[:, 0], out=o[..., 0])
        np.add(y, g.mount_xyz[:, 1], out=o[..., 1])
        np.add(z, g.mount_xyz[:, 2], out=o[..., 2])
    return out.reshape(*q.shape[:-1], N_LEGS, 3)


def tips_in_body_list(model: RobotModel, joints: list[float]) -> list[list[float]]:
    """:func:`tips_in_body` of one configuration (18 floats) on Python floats, as six
    [x, y, z] lists: for code that handles one state at a time, where numpy's per-call
    overhead costs more than the arithmetic."""
    g = geometry(model)
    out = []
    for leg in range(N_LEGS):
        c, f, t = joints[3 * leg], joints[3 * leg + 1], joints[3 * leg + 2]
        h = c + g.mount_yaw_list[leg]
        x, y, z = _tip(g, math.cos(h), math.sin(h), math.cos(f), math.sin(f),
                       math.cos(f + t), math.sin(f + t))
        mx, my, mz = g.mount_xyz_list[leg]
        out.append([x + mx, y + my, z + mz])
    return out


def tips_in_body_rows(model: RobotModel, joints: np.ndarray) -> np.ndarray:
    """:func:`tips_in_body` of a batch (N, 18), laid out leg-major: (6, 3, N), one
    contiguous row per leg and coordinate (what batched per-leg arithmetic reads), with
    cos and sin from the half-angle tan (equal to :func:`tips_in_body` within a few ulps,
    ≈ 2× faster)."""
    g = geometry(model)
    q = np.asarray(joints, dtype=float)
    if q.ndim != 2 or q.shape[1] != 3 * N_LEGS:
        raise ValueError(f"joints: expected (N, {3 * N_LEGS}), got shape {q.shape}")
    out = np.empty((N_LEGS, 3, len(q)))
    for s in range(0, len(q), _FK_BLOCK):  # blocks that keep the temporaries in cache
        qt = q[s:s + _FK_BLOCK].T.reshape(N_LEGS, 3, -1)
        x, y, z = _tips(g, qt[:, 0] + g.mount_yaw[:, None], qt[:, 1], qt[:, 2],
                        _cos_sin_half_tan)
        o = out[:, :, s:s + _FK_BLOCK]
        np.add(x, g.mount_xyz[:, :1], out=o[:, 0])
        np.add(y, g.mount_xyz[:, 1:2], out=o[:, 1])
        np.add(z, g.mount_xyz[:, 2:], out=o[:, 2])
    return out


# --- inverse kinematics ----------------------------------------------------------------


class Unreachable(ValueError):
    """Some legs' targets are out of reach or outside the joint limits."""

    def __init__(self, legs: list[int]) -> None:
        super().__init__(f"unreachable: legs {legs}")
        self.legs = legs


def ik_leg_frame(model: RobotModel, p_leg: np.ndarray,
                 safe: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Analytic IK for tips in the leg frames (..., 6, 3) → (joints (..., 18), ok (..., 6)).

    ``ok`` is False for a leg whose target is out of reach or whose solution breaks a
    joint limit; its joints are then NaN (never clipped silently). With ``safe`` the
    limits are the driver's safe ranges (``model.safety.joint_ranges``): a solution the
    driver would refuse as a goal is no solution for a planner that sends it.
    """
    g = geometry(model)
    p = np.asarray(p_leg, dtype=float)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    theta_c = np.arctan2(y, x)
    r = np.hypot(x, y) - g.coxa
    d2 = r * r + z * z
    cos_t = (d2 - g.femur**2 - g.tibia**2) / (2.0 * g.femur * g.tibia)
    reachable = (cos_t >= -1.0 - 1e-12) & (cos_t <= 1.0 + 1e-12) & np.isfinite(cos_t)
    theta_t = -np.arccos(np.clip(cos_t, -1.0, 1.0))
    theta_f = np.arctan2(z, r) - np.arctan2(g.tibia * np.sin(theta_t),
                                            g.femur + g.tibia * np.cos(theta_t))
    q = np.stack([theta_c, theta_f, theta_t], axis=-1)  # (..., 6, 3)
    lo = (g.safe_lower if safe else g.lower).reshape(N_LEGS, 3)
    hi = (g.safe_upper if safe else g.upper).reshape(N_LEGS, 3)
    within = np.all((q >= lo - 1e-12) & (q <= hi + 1e-12), axis=-1)
    ok = reachable & within
    q = np.where(ok[..., None], q, np.nan)
    return q.reshape(*q.shape[:-2], 3 * N_LEGS), ok


def ik_body(model: RobotModel, tips_body: np.ndarray,
            safe: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Analytic IK for tips in B (..., 6, 3) → (joints (..., 18), ok (..., 6)); ``safe``
    as in :func:`ik_leg_frame`."""
    return ik_leg_frame(model, body_to_leg(model, tips_body), safe)


def ik_body_strict(model: RobotModel, tips_body: np.ndarray) -> np.ndarray:
    """IK for one stance (6, 3); raises :class:`Unreachable` naming the legs that fail."""
    q, ok = ik_body(model, tips_body)
    if not np.all(ok):
        raise Unreachable([int(i) for i in np.flatnonzero(~np.asarray(ok).reshape(-1))])
    return q


def nominal_joints(model: RobotModel) -> np.ndarray:
    """c_init: the joint vector whose tips are the nominal tips o_i (eq. 9.1 / 9.5)."""
    return ik_body_strict(model, np.asarray(model.nominal_tips, dtype=float))
