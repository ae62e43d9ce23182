"""Classification of a state (the monitor) and of batches of configurations (the
planners): one kernel, :func:`evaluate`, on either kind of numbers."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.kinematics import tips_in_body_list, tips_in_body_rows
from common.model import N_LEGS, RobotModel
from common.rotations import Scalar, min_rotation_to_z
from common.stability.constraints import (
    BIT_BODY_HEIGHT,
    BIT_GROUND,
    BIT_PITCH,
    BIT_ROLL,
    BIT_SUPPORT,
    CLASS_NAMES,
    CRITICAL,
    DEFAULT_PLANARITY_TOL,
    STABLE,
    UNSTABLE,
    Bounds,
    StabilityClass,
    bounds,
    violation_names,
)
from common.stability.numbers import ARRAYS, FLOATS, Num
from common.stability.plane import Point, support_plane
from common.stability.polygon import support_polygon

_CHUNK = 8192  # rows per batch block: per-call overhead amortised, temporaries in L2 (measured)


@dataclass
class Evaluation:
    """What :func:`evaluate` finds for one state or for each row of a batch."""

    violated: Num  # bit mask over CONSTRAINT_NAMES (int or (n,) int64)
    critical: Num  # bit mask of the constraints within their critical band
    margin: Num
    nesm: Num
    com: Point  # d_p in B, eq. 6.5 (NaN without a support plane)
    roll: Num
    pitch: Num
    hull: tuple[int, ...] | None  # one state: support-tip positions counter-clockwise


def evaluate(
    N,
    b: Bounds,
    coords: Sequence[Num],
    pts: Sequence[Point],
    plane: tuple[Point, Point, Num] | None,
    up: Point,
    planarity_tol: float | None,
    roll_pitch: tuple[Num, Num] | None = None,
) -> Evaluation:
    """Every constraint of §6.6.1 and the bands of §6.8 for tips and an orientation.

    ``coords`` are the 18 tip coordinates in B (index 3*leg + axis; a (18, n) array for a
    batch), ``pts`` the support
    tips, ``plane`` their :func:`support_plane` (None below one tip), ``up`` the world's
    up in B (unit; gravity is −up). ``planarity_tol`` None skips "ground_contact".
    ``roll_pitch``: the orientation's roll and pitch when the caller has them (they
    depend on ``up`` alone), else computed from it.
    """
    # (a) tip workspaces, eq. 6.4 (closed box; NaN fails) and the band of eq. 6.8: bits
    # 6*leg + 2*axis + side.
    viol, crit = N.box_bits(coords, b.tip_box)

    # (b) d_p (eq. 6.5): the line t·g (g = −u) meets the support plane n·(p − c) = 0 at
    # t = n·c / n·g (§5.2's line/plane intersection).
    ux, uy, uz = up
    like = ux
    if plane is None or len(pts) < 3:
        com = (N.full(N.nan, like),) * 3
        resid = N.full(N.nan, like)
    else:
        (cx, cy, cz), (nx, ny, nz), resid = plane
        ng = -(nx * ux + ny * uy + nz * uz)
        t = (nx * cx + ny * cy + nz * cz) / N.select(abs(ng) > 1e-12, ng, N.nan)
        com = (-t * ux, -t * uy, -t * uz)
    dz = com[2]
    viol |= (((dz >= b.height[0]) & (dz <= b.height[1])) ^ True) * (1 << BIT_BODY_HEIGHT)
    crit |= ((dz < b.height_crit[0]) | (dz > b.height_crit[1])) * (1 << BIT_BODY_HEIGHT)

    # (c) orientation limits, eq. 6.6 (roll, pitch relative to gravity; yaw is free).
    if roll_pitch is None:
        roll, pitch = N.atan2(uy, uz), N.atan2(-ux, N.sqrt(uy * uy + uz * uz))
    else:
        roll, pitch = roll_pitch
    for a, bit in ((roll, BIT_ROLL), (pitch, BIT_PITCH)):
        viol |= (((a >= b.orientation[0]) & (a <= b.orientation[1])) ^ True) * (1 << bit)
        crit |= ((a < b.orientation_crit[0]) | (a > b.orientation_crit[1])) * (1 << bit)

    # (d) the support polygon along gravity (§5.1, §5.2) and its margin.
    if len(pts) >= 3:
        poly = support_polygon(N, pts, up)
        margin, nesm, inside, hull = poly.margin, poly.nesm, poly.inside, poly.hull
        if N.batch:
            nesm = np.where(np.isfinite(margin), nesm, -math.inf)
    else:
        margin = nesm = N.full(-N.inf, like)
        inside, hull = False, ()
    viol |= ((inside & (margin >= b.min_support_margin)) ^ True) * (1 << BIT_SUPPORT)
    crit |= (margin < b.support_crit) * (1 << BIT_SUPPORT)
    if planarity_tol is not None:
        viol |= ((resid <= planarity_tol) ^ True) * (1 << BIT_GROUND)
    return Evaluation(viol, crit, margin, nesm, com, roll, pitch, hull)


# --- one state ----------------------------------------------------------------------------


@dataclass(slots=True)  # not frozen: that costs ≈ 1 µs a state to build
class Classification:
    """The monitor's verdict on one state (thesis §6.7, §6.8)."""

    cls: StabilityClass
    # Violated constraints when unstable, else the critical ones (CONSTRAINT_NAMES).
    violations: list[str]
    margin: float  # signed static stability margin, m
    nesm: float  # normalised energy stability margin, m
    com_projection: np.ndarray  # d_p (3,) in B, eq. 6.5 (NaN without a support plane)
    tips: np.ndarray  # (6, 3) in B
    rpy: np.ndarray  # (3,) roll, pitch, yaw, rad
    polygon: tuple[int, ...]  # support polygon: leg indices, counter-clockwise about up

    @property
    def code(self) -> int:
        return CLASS_NAMES.index(self.cls)


def _orientation(orientation) -> tuple[Point, tuple[float, float, float]]:
    """(up in B, (roll, pitch, yaw)) of R_world_body (3×3), (roll, pitch, yaw) or a
    quaternion (w, x, y, z), body → world."""
    if isinstance(orientation, (list, tuple)) and len(orientation) == 4:
        # the monitor's quaternion, once per state: no array, one matrix
        R = Scalar.quat_to_matrix(Scalar.quat_normalize(orientation))
        return _up_rpy(R[2], Scalar.matrix_to_rpy(R))
    o = np.asarray(orientation, dtype=float)
    if o.shape == (3, 3):
        R = o.tolist()
        up, rpy = R[2], Scalar.matrix_to_rpy(R)
    elif o.shape == (3,):
        rpy = tuple(o.tolist())
        up = Scalar.rpy_to_up(rpy)
    elif o.shape == (4,):
        R = Scalar.quat_to_matrix(Scalar.quat_normalize(o.tolist()))
        up, rpy = R[2], Scalar.matrix_to_rpy(R)
    else:
        raise ValueError("orientation: expected a 3×3 rotation, (roll, pitch, yaw) or a "
                         f"quaternion (w, x, y, z), got shape {o.shape}")
    return _up_rpy(up, rpy)


def _up_rpy(up: Sequence[float], rpy: Sequence[float]
            ) -> tuple[Point, tuple[float, float, float]]:
    ux, uy, uz = up
    un = math.sqrt(ux * ux + uy * uy + uz * uz)
    if not (math.isfinite(un) and un > 0.0 and all(map(math.isfinite, rpy))):
        raise ValueError("orientation: must be finite")
    return (ux / un, uy / un, uz / un), rpy


def classify(
    model: RobotModel,
    joints: np.ndarray | Sequence[float],
    orientation: np.ndarray | Sequence[float] | Sequence[Sequence[float]],
    support: Sequence[bool] | np.ndarray,
    *,
    planarity_tol: float | None = None,
    tips: np.ndarray | None = None,
    tilt: tuple[float, float] = (0.0, 0.0),
) -> Classification:
    """Classify one state (joints + orientation + support legs) as §6.7/§6.8 define.

    ``orientation`` is R_world_body (3×3), Tait-Bryan (roll, pitch, yaw) in rad, or the
    IMU's quaternion (w, x, y, z), body → world. ``support[i]`` is True for a leg in
    support phase. ``tips`` (6, 3) in B are the joints' forward kinematics when the
    caller has them already (they are not recomputed). With ``planarity_tol`` (m),
    support tips farther than that from their least-squares plane make the state
    unstable ("ground_contact"), as :func:`classify_configurations` does; off by default
    for measured states (uneven ground is allowed there). ``tilt`` (roll, pitch, rad): a
    deliberate body tilt the orientation limits of eq. 6.6 are taken about (a relaxed
    constraint: the gait tilting the body on a steep slope); the reported rpy stays the
    measured one.
    """
    q = np.asarray(joints, dtype=float)
    ql = q.tolist()
    if q.shape != (18,) or not all(map(math.isfinite, ql)):
        raise ValueError(f"joints: expected 18 finite numbers, got shape {q.shape}")
    if isinstance(support, (list, tuple)):
        sup = [bool(s) for s in support]
    else:
        sup = [bool(s) for s in np.asarray(support).reshape(-1).tolist()]
    if len(sup) != N_LEGS:
        raise ValueError(f"support: expected {N_LEGS} booleans, got {len(sup)}")
    up, rpy = _orientation(orientation)
    if tips is None:
        t = tips_in_body_list(model, ql)
        tips_arr = np.array(t)
    else:
        tips_arr = np.asarray(tips, dtype=float)
        if tips_arr.shape != (N_LEGS, 3):
            raise ValueError(f"tips: expected shape ({N_LEGS}, 3), got {tips_arr.shape}")
        t = tips_arr.tolist()
    sel = [i for i in range(N_LEGS) if sup[i]]
    pts = [t[i] for i in sel]
    plane = support_plane(FLOATS, pts, planarity_tol is not None) if pts else None
    ev = evaluate(FLOATS, bounds(model), [v for p in t for v in p], pts, plane, up,
                  planarity_tol, (rpy[0] - tilt[0], rpy[1] - tilt[1]))
    if ev.violated:
        cls: StabilityClass = "unstable"
        mask = ev.violated
    elif ev.critical:
        cls, mask = "critical", ev.critical
    else:
        cls, mask = "stable", 0
    return Classification(
        cls=cls,
        violations=violation_names(mask),
        margin=ev.margin,
        nesm=ev.nesm,
        com_projection=np.array(ev.com),
        tips=tips_arr,
        rpy=np.array(rpy),
        polygon=tuple([sel[i] for i in ev.hull]),
    )


# --- batches ------------------------------------------------------------------------------


@dataclass(frozen=True)
class BatchClassification:
    """Per-configuration results of :func:`classify_configurations` (N rows)."""

    codes: np.ndarray  # (N,) int8: 0 stable, 1 critical, 2 unstable
    margin: np.ndarray  # (N,) signed static stability margin, m
    nesm: np.ndarray  # (N,) m
    rpy: np.ndarray  # (N, 3) predicted roll, pitch, yaw relative to gravity
    com_projection: np.ndarray  # (N, 3) d_p in B
    violated: np.ndarray  # (N,) int64 bit mask over CONSTRAINT_NAMES
    critical: np.ndarray  # (N,) int64 bit mask (meaningful where codes == 1)

    def names(self, i: int) -> list[str]:
        """The violations of row i as :func:`classify` would list them."""
        c = int(self.codes[i])
        if c == UNSTABLE:
            return violation_names(int(self.violated[i]))
        return violation_names(int(self.critical[i])) if c == CRITICAL else []

    @classmethod
    def empty(cls, n: int) -> BatchClassification:
        return cls(np.empty(n, dtype=np.int8), np.empty(n), np.empty(n), np.empty((n, 3)),
                   np.empty((n, 3)), np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64))


def _as_inclination(inclination: np.ndarray | None, n: int) -> np.ndarray:
    if inclination is None:
        return np.eye(3)
    g = np.asarray(inclination, dtype=float)
    if g.shape not in ((3, 3), (n, 3, 3)):
        raise ValueError(f"inclination: expected R_world_ground (3, 3) or ({n}, 3, 3), "
                         f"got shape {g.shape}")
    return g


def _as_support(support: np.ndarray | Sequence[bool] | None, n: int) -> np.ndarray:
    if support is None:
        return np.ones(N_LEGS, dtype=bool)
    s = np.asarray(support, dtype=bool)
    if s.shape not in ((N_LEGS,), (n, N_LEGS)):
        raise ValueError(f"support: expected ({N_LEGS},) or ({n}, {N_LEGS}) booleans, "
                         f"got shape {s.shape}")
    return s


def _as_joints(joints: np.ndarray) -> np.ndarray:
    q = np.asarray(joints, dtype=float)
    if q.ndim != 2 or q.shape[1] != 18:
        raise ValueError(f"joints: expected (N, 18), got shape {q.shape}")
    return q


def _support_sets(w: np.ndarray, n: int):
    """(rows, support legs) for each distinct support set of (6,) or (N, 6) booleans."""
    if w.ndim == 1:
        yield slice(None), [int(i) for i in np.flatnonzero(w)]
        return
    key = w @ (1 << np.arange(N_LEGS))
    for pattern in np.unique(key):
        yield np.flatnonzero(key == pattern), [i for i in range(N_LEGS) if int(pattern) >> i & 1]


def _predicted_up(normal: Point, R_wg: np.ndarray) -> tuple[Point, Num, Num]:
    """u_B, and R_wb's first column's x, y (for the yaw), of the quasi-static model.

    u_B = R_gbᵀ u_G with u_G the world's up in the ground frame (third row of
    R_world_ground) and R_gbᵀ the minimal rotation e_z → n (Rodrigues, v = e_z × n =
    (−n_y, n_x, 0), c = n_z); R_wb e_x = R_wg R_gb e_x with R_gb e_x = (n_z + k n_y²,
    −k n_x n_y, n_x).
    """
    nx, ny, nz = normal
    ugx, ugy, ugz = R_wg[..., 2, 0], R_wg[..., 2, 1], R_wg[..., 2, 2]
    vx, vy, c = -ny, nx, nz
    k = 1.0 / np.maximum(1.0 + c, 1e-12)
    vu = vx * ugx + vy * ugy
    up = (c * ugx + vy * ugz + k * vu * vx, c * ugy - vx * ugz + k * vu * vy,
          c * ugz + (vx * ugy - vy * ugx))
    colx, coly, colz = nz + k * ny * ny, -k * nx * ny, nx
    r00 = R_wg[..., 0, 0] * colx + R_wg[..., 0, 1] * coly + R_wg[..., 0, 2] * colz
    r10 = R_wg[..., 1, 0] * colx + R_wg[..., 1, 1] * coly + R_wg[..., 1, 2] * colz
    return up, r00, r10


def predicted_orientation(
    model: RobotModel,
    joints: np.ndarray,
    inclination: np.ndarray | None = None,
    support: np.ndarray | Sequence[bool] | None = None,
) -> np.ndarray:
    """R_world_body (N, 3, 3) of the quasi-static model: R_world_ground · R_ground_body.

    R_ground_body is the minimal rotation taking the upward normal of the support tips'
    plane (FK in B) to e_z: the feet stand on the ground, the body has no yaw over it.
    ``support`` None means all six legs. NaN rows where fewer than three tips support.
    """
    q = _as_joints(joints)
    n = len(q)
    w = _as_support(support, n)
    rows = tips_in_body_rows(model, q)
    normal = np.full((n, 3), np.nan)
    for idx, sel in _support_sets(w, n):
        if len(sel) >= 3:
            _, nrm, _ = support_plane(ARRAYS, [tuple(rows[i][:, idx]) for i in sel], False)
            normal[idx] = np.stack(nrm, axis=-1)
    return _as_inclination(inclination, n) @ min_rotation_to_z(normal)


def estimate_inclination(
    R_world_body: np.ndarray, tips_body: np.ndarray, support: np.ndarray | Sequence[bool]
) -> np.ndarray:
    """R_world_ground from the IMU orientation and the support tips (online side).

    The ground normal in W is R_world_body n_B (n_B: upward normal of the support tips'
    plane); the returned R_world_body · R_ground_bodyᵀ inverts :func:`predicted_orientation`
    exactly. Its third column is that normal; it carries the body's yaw, which the
    stability model ignores (only its third row, the world's up in the ground frame,
    enters). Raises ValueError with fewer than three support tips.
    """
    w = _as_support(support, 1).reshape(N_LEGS)
    if w.sum() < 3:
        raise ValueError("estimate_inclination: needs at least three support tips")
    t = np.asarray(tips_body, dtype=float).reshape(N_LEGS, 3).tolist()
    _, nrm, _ = support_plane(FLOATS, [t[i] for i in range(N_LEGS) if w[i]], False)
    return np.asarray(R_world_body, dtype=float) @ min_rotation_to_z(nrm).T


def classify_configurations(
    model: RobotModel,
    joints: np.ndarray,
    inclination: np.ndarray | None = None,
    support: np.ndarray | Sequence[bool] | None = None,
    *,
    planarity_tol: float = DEFAULT_PLANARITY_TOL,
) -> BatchClassification:
    """Classify candidate configurations (N, 18) with the quasi-static orientation model.

    ``inclination`` is R_world_ground, (3, 3) or (N, 3, 3) (None: level ground; see
    :func:`common.rotations.inclination_matrix`, :func:`estimate_inclination`).
    ``support`` is (6,) or (N, 6) booleans, None for all six legs. Every constraint of
    :func:`classify` is evaluated on the predicted orientation, plus "ground_contact":
    support tips farther than ``planarity_tol`` (m) from their common plane cannot all
    stand on the ground. Row for row this is :func:`classify` on the orientation
    :func:`predicted_orientation` gives (the same kernel; tested).
    """
    q = _as_joints(joints)
    n = len(q)
    w = _as_support(support, n)
    g_wg = _as_inclination(inclination, n)
    out = BatchClassification.empty(n)
    b = bounds(model)
    for idx, sel in _support_sets(w, n):
        rows = np.arange(n)[idx]
        for s in range(0, len(rows), _CHUNK):
            r = rows[s:s + _CHUNK]
            part = slice(r[0], r[-1] + 1) if r[-1] - r[0] + 1 == len(r) else r
            _classify_block(model, b, q[part], sel, g_wg if g_wg.ndim == 2 else g_wg[part],
                            planarity_tol, out, part)
    return out


def _classify_block(model: RobotModel, b: Bounds, q: np.ndarray, sel: list[int],
                    R_wg: np.ndarray, planarity_tol: float, out: BatchClassification,
                    part: slice | np.ndarray) -> None:
    """One block of rows with the same support legs ``sel``; writes ``out[part]``."""
    rows = tips_in_body_rows(model, q)  # (6, 3, n)
    pts = [(rows[i, 0], rows[i, 1], rows[i, 2]) for i in sel]
    coords = rows.reshape(3 * N_LEGS, -1)
    if len(pts) >= 3:
        plane = support_plane(ARRAYS, pts)
        up, r00, r10 = _predicted_up(plane[1], R_wg)
    else:  # no support plane: no predicted orientation
        plane, nan = None, np.full(len(q), np.nan)
        up, r00, r10 = (nan, nan, nan), nan, nan
    ev = evaluate(ARRAYS, b, coords, pts, plane, up, planarity_tol)
    out.codes[part] = np.where(ev.violated != 0, UNSTABLE,
                               np.where(ev.critical != 0, CRITICAL, STABLE))
    out.margin[part] = ev.margin
    out.nesm[part] = ev.nesm
    out.rpy[part] = np.stack([ev.roll, ev.pitch, np.arctan2(r10, r00)], axis=-1)
    out.com_projection[part] = np.stack(ev.com, axis=-1)
    out.violated[part] = ev.violated
    out.critical[part] = ev.critical


__all__ = [
    "BatchClassification",
    "Classification",
    "Evaluation",
    "classify",
    "classify_configurations",
    "estimate_inclination",
    "evaluate",
    "predicted_orientation",
]
