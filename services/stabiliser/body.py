"""Feet-fixed body recovery: level the body over the feet, then put the loose feet down.

The thesis reaches a tree root by executing p_s node by node (§8.4.1). In simulation that
drags the support feet by 40–280 mm on slips and slopes (``recovery.support_drag``),
and the roots themselves are Gaussian samples around c_init (σ² = 0.01 rad², §8.3) whose
feet lie up to 0.1 m apart in height: a gait that resumes from one walks on with a
tilted body. What a critical state calls for is smaller: the stable configuration
nearest in the *task* space. With the support feet where they stand (they cannot move
without sliding), the body is turned level, brought to the nominal height above the
ground plane of those feet and shifted towards the centre of their support polygon
(the static margin of §5.1); then the legs in the air, and a support leg whose tip ends
in the critical band of its box's x or y faces (eq. 6.8 — the foot that slipped), are put
down on that plane at their c_init positions, one support leg at a time and only when
the others keep the state statically stable. The gait then resumes from there with
c_init(β) as its nominal stance and walks each foot back to it in one cycle.

A foot that the monitor sees slipping (``slip.<leg>``) is unloaded before its femur
saturates (:func:`plan_unload`): the legs in the air go down first, so that the body
has support without it; the slipping foot is lifted as soon as the others hold the
body (statically, §5.1), the body is levelled and shifted over those other feet, and
the foot is put down again at its c_init position. A leg that is lost (a servo in
alarm or limp) is an explicit input too: it is never counted as support and its joints
are left where they are, so nothing asks it to carry load; once its servos are re-armed
it is re-placed the same way as a slipping foot.

Pure functions of the measured state: joints, roll/pitch of the IMU, support legs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from common import stability
from common.kinematics import ik_body, tips_in_body
from common.model import LEG_NAMES, N_LEGS, RobotModel
from common.rotations import rpy_to_matrix
from services.stabiliser.timing import sample_path

SHIFT_FRACTIONS = (0.0, 0.35, 0.7, 1.0)  # of the way to the support polygon's centroid
MAX_SHIFT = 0.05  # m: the body moves at most this far over its feet
BODY_STEPS = 6  # waypoints of the body motion (IK at each: the tips move on a curve in B)
CLEARANCE = 0.025  # m a placed foot is lifted above its start and its target
FEMUR_LIFT = 0.3  # rad a femur is raised to lift a foot the IK cannot lift


@dataclass
class BodyRecovery:
    samples: np.ndarray  # (M, 18) joint targets at the command rate, from q
    final: np.ndarray  # (18,) the last of them: every foot on the ground, body level
    shift: np.ndarray  # (3,) body translation over the feet, m (level frame)
    placed: list[int]  # legs put down at their c_init position (swing legs, slipped feet)
    cls: str  # class of the final stance (level body, every foot in support)
    margin: float  # its static margin, m
    duration: float
    notes: list[str] = field(default_factory=list)


def _plane(points: np.ndarray) -> np.ndarray:
    """Least-squares z = a·x + b·y + c through (k ≥ 3, 3) points: (a, b, c)."""
    a = np.column_stack([points[:, 0], points[:, 1], np.ones(len(points))])
    coef, *_ = np.linalg.lstsq(a, points[:, 2], rcond=None)
    return coef


def _leg_path(start: np.ndarray, goal: np.ndarray, lift: float, lead: float = 0.0
              ) -> np.ndarray:
    """Lift, carry, place: four tip positions (B). A foot already in the air at least
    ``lift`` above the goal is carried at its height straight away. ``lead``: the fraction
    of the way the lift already moves towards the goal (a leg folded in under the body
    may only rise while it unfolds, as in restep.py)."""
    top = max(start[2], goal[2] + lift)
    if start[2] < goal[2] + lift:
        top = max(start[2], goal[2]) + lift
    x, y = start[0] + lead * (goal[0] - start[0]), start[1] + lead * (goal[1] - start[1])
    return np.array([start, [x, y, top], [goal[0], goal[1], top], goal])


def _reachable_leg_path(model: RobotModel, tips: np.ndarray, legs: np.ndarray,
                        goals: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Tip paths (4, 6, 3) moving ``legs`` to ``goals`` with the highest clearance the IK
    allows (the standard legs reach little above the stance), and their joints (4, 18)."""
    for lift in (CLEARANCE, 0.6 * CLEARANCE, 0.3 * CLEARANCE):
        for lead in (0.0, 0.3, 0.5, 0.7):
            paths = np.repeat(tips[None], 4, axis=0)
            for leg in legs:
                paths[:, leg] = _leg_path(tips[leg], goals[leg], lift, lead)
            qs, ok = ik_body(model, paths)
            if np.all(ok[:, legs]):
                return paths, qs
    return None


def plan_body_recovery(model: RobotModel, q: np.ndarray, rpy: np.ndarray | list[float],
                       support: np.ndarray | list[bool], targets: np.ndarray, v_max: float,
                       rate_hz: float, why: list[str] | None = None,
                       tilt: Sequence[float] = (0.0, 0.0)) -> BodyRecovery | None:
    """The feet-fixed recovery from the measured state (module docstring), or None.

    ``targets``: (6, 3) tips in B of the stance the gait resumes with (c_init(β)); their
    x, y are where placed feet go, onto the estimated ground plane. None when no body
    pose over the current feet is reachable and leaves a stance that is not unstable;
    ``why`` then collects the reasons, one per candidate pose. ``tilt``: the deliberate
    (roll, pitch) the monitor takes the orientation limits about (``state.tilt``, the
    gait's least tilt on a steep slope): "level" is that attitude, and every stance is
    judged with the limits relaxed by it, as the monitor judges it.
    """
    why = [] if why is None else why
    q = q0 = np.asarray(q, dtype=float).reshape(18)
    sup = np.asarray(support, dtype=bool).reshape(N_LEGS)
    if sup.sum() < 3:
        why.append("fewer than three support legs")
        return None
    roll, pitch = float(rpy[0]), float(rpy[1])
    r_lb = rpy_to_matrix((roll, pitch, 0.0))  # B → the level frame L (yaw-free)
    tips_b = tips_in_body(model, q)
    tips_l = tips_b @ r_lb.T
    a, b, c = _plane(tips_l[sup])
    if abs(a) > 0.6 or abs(b) > 0.6:  # steeper than ~31°: not a ground we can stand on
        why.append("support feet on a plane steeper than 31°")
        return None
    relax = (float(tilt[0]), float(tilt[1]))
    aim = np.array([relax[0], relax[1], 0.0])  # the body's attitude at the end
    r_t = rpy_to_matrix(tuple(aim))  # B' (the body at the end) → L
    height = -float(np.mean(np.asarray(model.nominal_tips)[:, 2]))
    targets = np.asarray(targets, dtype=float).reshape(N_LEGS, 3)
    # Phase 0: a support foot that slid out of its box, or so far that its leg cannot
    # reach it under a level body, is put back first — lifted from where it is and set
    # down at its target on the ground plane, under the body as it is now — when the
    # other support feet hold the body meanwhile.
    first: list[np.ndarray] = []
    pre_placed: list[int] = []
    lo, hi = _boxes(model, critical=True)
    blo, bhi = _boxes(model, critical=False)
    level_tips = (tips_l - np.array([0.0, 0.0, c + height])) @ r_t
    reach = np.asarray(ik_body(model, level_tips)[1]).reshape(N_LEGS)
    loose = sup & (~reach | np.any((tips_b < blo) | (tips_b > bhi), axis=1))
    for leg in np.flatnonzero(loose):
        rest = sup.copy()
        rest[leg] = False
        if rest.sum() < 3:
            why.append(f"leg {int(leg)} slid: fewer than three other support legs")
            return None
        hold = stability.classify(model, q, (roll, pitch, 0.0), rest, tilt=relax)
        own = f"tip_box.{LEG_NAMES[leg]}."
        if hold.cls == "unstable" and not all(v.startswith(own) for v in hold.violations):
            why.append(f"leg {int(leg)} slid: the others cannot hold the body "
                       f"({', '.join(hold.violations)})")
            return None
        goal_l = np.array([targets[leg, 0], targets[leg, 1],
                           a * targets[leg, 0] + b * targets[leg, 1] + c])
        goals = tips_b.copy()
        goals[leg] = r_lb.T @ goal_l  # in B as the body is now
        found = _reachable_leg_path(model, tips_b, np.array([leg]), goals)
        if found is None:
            why.append(f"leg {int(leg)} slid: it cannot be put back under the body")
            return None
        steps = np.repeat(q[None], 4, axis=0)
        steps[:, 3 * leg:3 * leg + 3] = found[1][:, 3 * leg:3 * leg + 3]
        first.append(sample_path(np.vstack([q, steps]), v_max, rate_hz)[1][1:])
        q = steps[-1].copy()
        tips_b = tips_in_body(model, q)
        tips_l[leg] = goal_l
        pre_placed.append(int(leg))
    centroid = tips_l[sup, :2].mean(axis=0)
    toward = centroid * min(1.0, MAX_SHIFT / max(float(np.linalg.norm(centroid)), 1e-9))

    best = None
    for frac in SHIFT_FRACTIONS:
        txy = frac * toward
        t = np.array([txy[0], txy[1], a * txy[0] + b * txy[1] + c + height])
        body_tips = (tips_l - t) @ r_t  # B' = L shifted by t, turned to aim; feet fixed
        q_body, ok = ik_body(model, np.where(sup[:, None], body_tips, tips_b))
        if not np.all(ok[sup]):
            why.append(f"shift {frac}: support legs {np.flatnonzero(sup & ~ok).tolist()} "
                       "cannot reach under a level body")
            continue
        q_body = q_body.reshape(N_LEGS, 3)
        q_body[~sup] = q.reshape(N_LEGS, 3)[~sup]  # legs in the air keep their joints
        q_body = q_body.reshape(18)
        mid = stability.classify(model, q_body, aim, sup, tilt=relax)
        if mid.cls == "unstable":
            why.append(f"shift {frac}: level body unstable: {', '.join(mid.violations)}")
            continue
        # Where placed feet land: their target x, y on the ground plane (in B').
        ground = targets.copy()
        ground[:, 2] = _ground_z((a, b, c), r_t, t, targets[:, :2])
        # Support tips outside their box, or in the critical band of its x or y faces (a
        # foot that slid), are re-placed. A tip high or low in its box is where the ground
        # is (a slope, a step): it stays.
        # (Judged where the tips are now and where levelling takes them: a tip the state
        # calls critical stays so on the robot even if levelling nudges it just inside.)
        bad = sup & (_banded(body_tips, lo, hi) | _banded(tips_b, lo, hi)
                     | np.any((body_tips < blo) | (body_tips > bhi), axis=1))
        final_tips = np.where(sup[:, None] & ~bad[:, None], body_tips, ground)
        q_final, ok = ik_body(model, final_tips)
        if not np.all(ok):
            why.append(f"shift {frac}: legs {np.flatnonzero(~ok).tolist()} cannot be put down")
            continue
        fin = stability.classify(model, q_final, aim, np.ones(N_LEGS, dtype=bool),
                                 tilt=relax)
        if fin.cls == "unstable":
            why.append(f"shift {frac}: final stance unstable: {', '.join(fin.violations)}")
            continue
        key = (fin.cls == "stable", fin.margin)
        if best is None or key > best[0]:
            best = (key, t, q_body, final_tips, bad, fin)
    if best is None:
        return None
    (_, margin), t, q_body, final_tips, bad, fin = best

    # Phase A: the body turns level (to aim) and moves by t; support feet stay put in L.
    way = [q]
    for k in range(1, BODY_STEPS + 1):
        s = k / BODY_STEPS
        r_s = rpy_to_matrix(((1 - s) * roll + s * aim[0], (1 - s) * pitch + s * aim[1], 0.0))
        tips_s = (tips_l - s * t) @ r_s  # R_sᵀ (p_L − s·t), row-wise
        qs, ok = ik_body(model, np.where(sup[:, None], tips_s, tips_b))
        if not np.all(ok[sup]):
            why.append(f"body motion unreachable at {s:.2f}")
            return None
        qs = qs.reshape(N_LEGS, 3)
        qs[~sup] = q.reshape(N_LEGS, 3)[~sup]
        way.append(qs.reshape(18))
    way[-1] = q_body
    chunks = [np.asarray(q0)[None], *first, sample_path(np.array(way), v_max, rate_hz)[1][1:]]
    notes: list[str] = []
    cur = q_body.copy()
    cur_tips = tips_in_body(model, cur)
    down = sup & ~bad

    # Phase B: the legs in the air go down together (they carry no load).
    air = np.flatnonzero(~sup)
    if len(air):
        found = _reachable_leg_path(model, cur_tips, air, final_tips)
        if found is None:
            why.append("a leg in the air cannot be put down")
            return None
        qs = found[1].reshape(4, N_LEGS, 3)
        qs[:, down] = cur.reshape(N_LEGS, 3)[down]
        qs = qs.reshape(4, 18)
        chunks.append(sample_path(np.vstack([cur, qs]), v_max, rate_hz)[1][1:])
        cur = qs[-1].copy()
        down[air] = True
    # Phase C: support feet in their critical band, one at a time, if the rest holds.
    placed = pre_placed + [int(i) for i in air]
    for leg in np.flatnonzero(bad):
        rest = down.copy()
        rest[leg] = False
        if (rest.sum() < 3
                or stability.classify(model, cur, aim, rest, tilt=relax).cls == "unstable"):
            notes.append(f"leg {int(leg)} left in its critical band: lifting it is unstable")
            continue
        found = _reachable_leg_path(model, tips_in_body(model, cur), np.array([leg]),
                                    final_tips)
        if found is None:
            notes.append(f"leg {int(leg)} left in its critical band: step unreachable")
            continue
        qs = found[1]
        steps = np.repeat(cur[None], 4, axis=0)
        steps[:, 3 * leg:3 * leg + 3] = qs[:, 3 * leg:3 * leg + 3]
        chunks.append(sample_path(np.vstack([cur, steps]), v_max, rate_hz)[1][1:])
        cur = steps[-1].copy()
        down[leg] = True
        placed.append(int(leg))
    samples = np.vstack(chunks)
    final_cls = stability.classify(model, cur, aim, np.ones(N_LEGS, dtype=bool), tilt=relax)
    return BodyRecovery(samples=samples, final=cur, shift=t,
                        placed=placed, cls=final_cls.cls, margin=float(final_cls.margin),
                        duration=(len(samples) - 1) / rate_hz, notes=notes)


def plan_unload(model: RobotModel, q: np.ndarray, rpy: np.ndarray | list[float],
                support: np.ndarray | list[bool], targets: np.ndarray, v_max: float,
                rate_hz: float, unload: Sequence[int], lost: Sequence[int] = (),
                why: list[str] | None = None,
                tilt: Sequence[float] = (0.0, 0.0)) -> BodyRecovery | None:
    """Unload the feet in ``unload`` (slipping) and put them down again, with the legs in
    ``lost`` left alone (module docstring), or None (``why`` says why).

    1. The legs in the air go down at their ``targets``' x, y on the ground plane of the
       support feet, under the body as it is (they carry nothing yet, so this is quick).
    2. The ``unload`` feet are lifted straight up as soon as the feet that stay down hold
       the body (not unstable under ``common.stability.classify``).
    3. The body turns level at the nominal height and shifts towards the centre of those
       feet (feet fixed on the ground, lifted feet fixed in the air).
    4. The ``unload`` feet are put down at their targets on the ground plane.

    A ``lost`` leg is neither support nor moved: its joints stay at ``q`` in every
    sample. The final stance is judged on every other leg, and also on the support legs
    of the measured state (the set the monitor keeps counting while the gait is paused):
    the body shift is chosen to make both stable where it can. ``tilt``: as in
    :func:`plan_body_recovery`.
    """
    why = [] if why is None else why
    q0 = np.asarray(q, dtype=float).reshape(18)
    cur = q0.copy()
    lost_m = _mask(lost)
    sup = np.asarray(support, dtype=bool).reshape(N_LEGS) & ~lost_m
    unl = _mask(unload) & sup  # a slipping leg already in the air is put down with the others
    air = ~sup & ~lost_m
    if not (unl | air | lost_m).any():
        why.append("nothing to unload or put down")
        return None
    roll, pitch = float(rpy[0]), float(rpy[1])
    now_rpy = np.array([roll, pitch, 0.0])
    relax = (float(tilt[0]), float(tilt[1]))
    aim = np.array([relax[0], relax[1], 0.0])  # the body's attitude at the end
    r_t = rpy_to_matrix(tuple(aim))  # B' (the body at the end) → L
    r_lb = rpy_to_matrix((roll, pitch, 0.0))  # B → the level frame L (yaw-free)
    tips_l = tips_in_body(model, cur) @ r_lb.T
    plane_legs = sup & ~unl
    if plane_legs.sum() < 3:  # a sliding foot, or a lost leg's, is still on the ground
        plane_legs = np.asarray(support, dtype=bool).reshape(N_LEGS)
    if plane_legs.sum() < 3:
        why.append("fewer than three feet on the ground besides the lost legs")
        return None
    a, b, c = _plane(tips_l[plane_legs])
    if abs(a) > 0.6 or abs(b) > 0.6:
        why.append("support feet on a plane steeper than 31°")
        return None
    height = -float(np.mean(np.asarray(model.nominal_tips)[:, 2]))
    targets = np.asarray(targets, dtype=float).reshape(N_LEGS, 3)
    ground_l = np.column_stack([targets[:, 0], targets[:, 1],
                                a * targets[:, 0] + b * targets[:, 1] + c])
    chunks = [q0[None]]
    placed: list[int] = []
    notes: list[str] = []

    # 1. The legs in the air go down: from then on the body has support without the
    # slipping feet.
    air_idx = np.flatnonzero(air)
    if len(air_idx):
        goals = tips_in_body(model, cur)
        goals[air_idx] = ground_l[air_idx] @ r_lb  # L → B, row-wise
        moved = _move_legs(model, cur, air_idx, goals, v_max, rate_hz)
        if moved is None:
            why.append(f"legs {air_idx.tolist()} in the air cannot be put down")
            return None
        chunks.append(moved[0])
        cur = moved[1]
        placed += [int(i) for i in air_idx]
    down = ~lost_m  # every leg that is not lost stands on the ground now
    rest = down & ~unl
    if rest.sum() < 3:
        why.append(f"fewer than three legs to stand on (lost {np.flatnonzero(lost_m).tolist()})")
        return None
    view = sup | unl  # the measured state's support legs (lost ones left out)

    # 2. Lift the slipping feet at once if the others hold the body.
    lifted = False
    if unl.any() and _judge(model, cur, now_rpy, rest, unl | lost_m, relax)[0]:
        up = _lift(model, cur, np.flatnonzero(unl), r_lb.T @ np.array([0.0, 0.0, 1.0]),
                   v_max, rate_hz)
        if up is not None:
            chunks.append(up[0])
            cur = up[1]
            lifted = True
    tips_l = tips_in_body(model, cur) @ r_lb.T  # feet (down or lifted) fixed in L from here

    # 3. Where the body goes: level, nominal height, towards the centre of the feet that
    # hold it (or, when that leaves the measured support legs unstable, of those), the
    # best final stance.
    dirs = [tips_l[rest, :2].mean(axis=0), ground_l[view, :2].mean(axis=0)]
    best = None
    for d in dirs:
        if best is not None and best[0][0]:
            break
        toward = d * min(1.0, MAX_SHIFT / max(float(np.linalg.norm(d)), 1e-9))
        for frac in SHIFT_FRACTIONS:
            txy = frac * toward
            t = np.array([txy[0], txy[1], a * txy[0] + b * txy[1] + c + height])
            body_tips = (tips_l - t) @ r_t
            q_body, ok = ik_body(model, body_tips)
            if not np.all(ok[rest]):
                why.append(f"shift {frac}: legs {np.flatnonzero(rest & ~ok).tolist()} cannot "
                           "reach under a level body")
                continue
            # A lifted foot the level body cannot hold where it is (a leg that folded in)
            # is carried along with its joints as they are.
            carried = unl & ~ok
            q_body = _keep(q_body, cur, lost_m | carried)
            if unl.any() and not _judge(model, q_body, aim, rest, unl | lost_m, relax)[0]:
                why.append(f"shift {frac}: the other feet cannot hold the level body")
                continue
            # The unloaded feet go down at their targets in the level body (x, y of c_init
            # in B'), on the ground plane.
            final_tips = body_tips.copy()
            final_tips[unl, :2] = targets[unl, :2]
            final_tips[unl, 2] = _ground_z((a, b, c), r_t, t, targets[unl, :2])
            q_final, ok = ik_body(model, final_tips)
            if not np.all(ok[down]):
                why.append(f"shift {frac}: legs {np.flatnonzero(down & ~ok).tolist()} cannot "
                           "be put down")
                continue
            q_final = _keep(q_final, cur, lost_m)
            ok_fin, stable_fin, margin_fin = _judge(model, q_final, aim, down, lost_m, relax)
            if not ok_fin:
                why.append(f"shift {frac}: final stance unstable")
                continue
            ok_seen, stable_seen, margin_seen = (
                _judge(model, q_final, aim, view, lost_m, relax)
                if view.sum() >= 3 and not np.array_equal(view, down)
                else (ok_fin, stable_fin, margin_fin))
            key = (stable_fin and stable_seen, stable_fin, min(margin_fin, margin_seen))
            if best is None or key > best[0]:
                best = (key, t, q_body, final_tips, carried)
    if best is None:
        return None
    _, t, q_body, final_tips, carried = best
    way = [cur]
    for k in range(1, BODY_STEPS + 1):
        s = k / BODY_STEPS
        r_s = rpy_to_matrix(((1 - s) * roll + s * aim[0], (1 - s) * pitch + s * aim[1], 0.0))
        qs, ok = ik_body(model, (tips_l - s * t) @ r_s)  # R_sᵀ (p_L − s·t), row-wise
        if not np.all(ok[rest]):
            why.append(f"body motion unreachable at {s:.2f}")
            return None
        way.append(_keep(qs, cur, lost_m | carried | (unl & ~ok)))
    way[-1] = q_body
    chunks.append(sample_path(np.array(way), v_max, rate_hz)[1][1:])
    cur = q_body.copy()

    # 4. The slipping feet go down at their c_init positions.
    unl_idx = np.flatnonzero(unl)
    if len(unl_idx):
        moved = _move_legs(model, cur, unl_idx, final_tips, v_max, rate_hz)
        if moved is None:
            why.append(f"legs {unl_idx.tolist()} cannot be put down again")
            return None
        chunks.append(moved[0])
        cur = moved[1]
        placed += [int(i) for i in unl_idx]
        if not lifted:
            notes.append(f"legs {unl_idx.tolist()} lifted only after the body shift")
    samples = np.vstack(chunks)
    if lost_m.any():
        notes.append(f"lost legs {np.flatnonzero(lost_m).tolist()} left alone")
        # Exactly where they were (interpolation must not nudge them by a rounding error).
        keep = np.repeat(lost_m, 3)
        samples[:, keep] = q0[keep]
        cur[keep] = q0[keep]
    fin = stability.classify(model, cur, aim, down, tilt=relax)
    return BodyRecovery(samples=samples, final=cur, shift=t, placed=placed, cls=fin.cls,
                        margin=float(fin.margin), duration=(len(samples) - 1) / rate_hz,
                        notes=notes)


def _mask(legs: Sequence[int]) -> np.ndarray:
    m = np.zeros(N_LEGS, dtype=bool)
    for leg in legs:
        m[int(leg)] = True
    return m


def _keep(q_new: np.ndarray, q_old: np.ndarray, legs: np.ndarray) -> np.ndarray:
    """``q_new`` with the joints of ``legs`` (a (6,) mask) taken from ``q_old``."""
    out = np.asarray(q_new, dtype=float).reshape(N_LEGS, 3).copy()
    out[legs] = np.asarray(q_old, dtype=float).reshape(N_LEGS, 3)[legs]
    return out.reshape(18)


def _judge(model: RobotModel, q: np.ndarray, rpy: np.ndarray, rest: np.ndarray,
           ignore: np.ndarray, relax: tuple[float, float] = (0.0, 0.0)
           ) -> tuple[bool, bool, float]:
    """(whether the feet in ``rest`` alone hold the body — the state is not unstable —,
    whether it is stable, its margin), where the tip boxes of the legs in ``ignore`` do
    not count: a foot that slid out of its box is what is being put right, and a lost
    leg is where it fell."""
    if rest.sum() < 3:
        return False, False, -math.inf
    c = stability.classify(model, q, rpy, rest, tilt=relax)
    if c.cls != "unstable":
        return True, c.cls == "stable", float(c.margin)
    own = tuple(f"tip_box.{LEG_NAMES[i]}." for i in np.flatnonzero(ignore))
    holds = bool(own) and all(v.startswith(own) for v in c.violations)
    return holds, False, float(c.margin)


def _move_legs(model: RobotModel, q: np.ndarray, legs: np.ndarray, goals: np.ndarray,
               v_max: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Lift, carry and place ``legs`` to their ``goals`` (B), the others still: (samples
    after ``q``, the joints at the end), or None when the IK cannot do it."""
    found = _reachable_leg_path(model, tips_in_body(model, q), legs, goals)
    if found is not None:
        steps = np.repeat(q[None], 4, axis=0)
        for leg in legs:
            steps[:, 3 * leg:3 * leg + 3] = found[1][:, 3 * leg:3 * leg + 3]
        return sample_path(np.vstack([q, steps]), v_max, rate_hz)[1][1:], steps[-1].copy()
    # A leg folded beyond what the IK reaches from where it is: raise its femur first,
    # then go to above the goal and down (the IK only at those two).
    up = _lift(model, q, legs, np.array([0.0, 0.0, 1.0]), v_max, rate_hz)
    if up is None:
        return None
    above = np.asarray(goals, dtype=float).copy()
    above[legs, 2] += CLEARANCE
    qs, ok = ik_body(model, np.stack([above, goals]))
    if not np.all(ok[:, legs]):
        return None
    steps = np.repeat(up[1][None], 2, axis=0)
    for leg in legs:
        steps[:, 3 * leg:3 * leg + 3] = qs[:, 3 * leg:3 * leg + 3]
    rest = sample_path(np.vstack([up[1], steps]), v_max, rate_hz)[1][1:]
    return np.vstack([up[0], rest]), steps[-1].copy()


def _lift(model: RobotModel, q: np.ndarray, legs: np.ndarray, up_b: np.ndarray,
          v_max: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Lift ``legs`` straight up (``up_b``: the world's up in B) by the most of
    CLEARANCE the IK allows, or else by raising their femurs (a leg folded beyond what
    the IK reaches): (samples after ``q``, the joints at the end), or None."""
    tips = tips_in_body(model, q)
    top = q.copy()
    for h in (CLEARANCE, 0.6 * CLEARANCE, 0.3 * CLEARANCE):
        goal = tips.copy()
        goal[legs] += h * up_b
        qs, ok = ik_body(model, goal)
        if np.all(ok[legs]):
            for leg in legs:
                top[3 * leg:3 * leg + 3] = qs[3 * leg:3 * leg + 3]
            return sample_path(np.vstack([q, top]), v_max, rate_hz)[1][1:], top
    for leg in legs:
        j = 3 * leg + 1
        top[j] = min(q[j] + FEMUR_LIFT, model.safety.joint_ranges[j][1] - 0.01)
    risen = (tips_in_body(model, top)[legs] - tips[legs]) @ up_b
    if np.all(risen > 0.3 * CLEARANCE):
        return sample_path(np.vstack([q, top]), v_max, rate_hz)[1][1:], top
    return None


def _ground_z(plane: tuple[float, float, float], r_t: np.ndarray, t: np.ndarray,
              xy: np.ndarray) -> np.ndarray:
    """Heights in B' (the body at ``t`` in L, turned by ``r_t``: B' → L) of the points
    on the ground plane z = a·x + b·y + c (L) above (x', y') in B': n·(R_t p' + t) = c
    with n = (−a, −b, 1), solved for z'."""
    a, b, c = plane
    n = np.array([-a, -b, 1.0])
    nr = n @ r_t  # n·R_t[:, k]
    return (c - float(n @ t) - np.asarray(xy) @ nr[:2]) / nr[2]


def _banded(tips: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(6,) tips outside [lo, hi] in x or y."""
    return np.any((tips[:, :2] < lo[:, :2]) | (tips[:, :2] > hi[:, :2]), axis=1)


def _boxes(model: RobotModel, critical: bool) -> tuple[np.ndarray, np.ndarray]:
    """Tip boxes of eq. 6.4 in B, (6, 3) low and high; ``critical``: shrunk by eq. 6.8's band."""
    o = np.asarray(model.nominal_tips, dtype=float)
    half = np.asarray(model.constraints.tip_box, dtype=float)
    if critical:
        half = half - model.critical.tip_margin
    return o - half, o + half
