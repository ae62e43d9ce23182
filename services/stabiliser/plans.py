"""Which recovery to run from a critical state, and what the ``planned`` event says about it.

Pure (numpy, OMPL through services/stabiliser/recovery.py; no Zenoh, no clock): the
stabiliser's policy (services/stabiliser/policy.py) calls :meth:`TreeRecoveries.first`
at once when a state turns critical, and the shell runs :meth:`TreeRecoveries.plan_path`
(the thesis's p_s, up to 0.5 s) on a thread of its own meanwhile.

In order of preference (``execution`` in the events):

``limp``
    a leg is lost (a servo in alarm or limp, ``servo.<id>.…`` in the violations): the
    body is recovered on the other legs with the lost one left alone
    (body.plan_unload); nothing else is tried, since every other motion would command
    the lost leg to carry load. After the servos are re-armed the leg is re-placed
    (:meth:`TreeRecoveries.replace`).
``slip``
    a support foot slips (``slip.<leg>``): it is unloaded and re-placed
    (body.plan_unload).
``body``
    the feet-fixed recovery: the body levelled over the feet where they stand, the loose
    feet put down (body.plan_body_recovery).
``restep``
    no feet-fixed recovery exists: each leg steps to the root p_s will end at
    (restep.py; the root from the nearest-neighbour search alone).
``path``
    ``--thesis-execution``: p_s node by node (§8.4.1), once it is planned.

Every recovery ends with the gait's nominal stance c_init(β) of the trees' inclination
nearest the estimated ground (§8.3), except ``path``, which hands the gait the root as the
thesis does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import envelope, rotations, stability
from common.kinematics import tips_in_body
from common.model import RobotModel
from services.stabiliser import trees as treelib
from services.stabiliser.body import BodyRecovery, plan_body_recovery, plan_unload
from services.stabiliser.recovery import RecoveryPlan, RecoveryPlanner, support_drag
from services.stabiliser.restep import plan_restep
from services.stabiliser.timing import sample_path

REARM_NUDGE = 0.2  # rad: how far past its safe range a re-armed leg may start from
PATH_ROWS = 256  # p_s rows at most in the planned event (telemetry draws it)


def _thinned(path: np.ndarray, rows: int) -> np.ndarray:
    """At most ``rows`` of ``path``, evenly spread, the first and the last kept."""
    if len(path) <= rows:
        return path
    return path[np.unique(np.linspace(0, len(path) - 1, rows).round().astype(int))]


def ground_roll_pitch(rpy: list[float], tips: list[list[float]], support: list[bool],
                      quat: list[float] | None = None) -> tuple[float, float]:
    """The ground's inclination (roll, pitch) from the body orientation (the state's
    quaternion when it has one, else its rpy) and the support tips
    (common.stability.estimate_inclination), yaw removed."""
    r_wb = rotations.quat_to_matrix(quat) if quat is not None else rotations.rpy_to_matrix(rpy)
    r_wg = stability.estimate_inclination(r_wb, np.asarray(tips, dtype=float), support)
    roll, pitch, _ = rotations.matrix_to_rpy(r_wg)  # from the world's up in G: yaw-free
    return float(roll), float(pitch)


@dataclass
class Recovery:
    """One planned recovery: what to stream and where it leaves the robot."""

    execution: str  # limp / slip / body / restep / path (module docstring)
    samples: np.ndarray | None  # (M, 18) at the command rate; None until p_s is planned
    here: np.ndarray | None  # (18,) where the robot stands at the end
    nominal: np.ndarray  # (18,) the stance the gait walks on afterwards
    inclination: tuple[float, float]  # estimated ground (roll, pitch), rad
    fields: dict[str, Any] = field(default_factory=dict)  # for the planned event
    placed: list[int] = field(default_factory=list)  # legs put down at c_init
    # (roll, pitch) rad the body stands tilted by at the end (the state's deliberate tilt)
    tilt: tuple[float, float] = (0.0, 0.0)


@dataclass
class TreeRecoveries:
    """The recoveries of the real stabiliser: the trees' p_s, the feet-fixed recoveries."""

    model: RobotModel
    planner: RecoveryPlanner
    v_max: float  # rad/s the samples keep every joint under
    rate: float  # Hz, the command rate
    level: bool = True  # False: --thesis-execution (p_s node by node, the root handed back)
    step_height: float = field(init=False)
    _c_init: dict[int, np.ndarray] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.step_height = min(0.045, 0.3 * self.model.constraints.tip_box[2])
        self._env = envelope.of_model(self.model)

    # -- what the policy calls ---------------------------------------------------------

    def inclination(self, m: dict[str, Any]) -> tuple[float, float]:
        try:
            return ground_roll_pitch(m["rpy"], m["tips"], m["support"], m.get("quat"))
        except ValueError:  # fewer than three support tips: no plane to estimate from
            return 0.0, 0.0

    def nominal(self, k: int) -> np.ndarray:
        """c_init(β) of the trees' inclination k (§8.3): the stance the gait walks on with."""
        if k not in self._c_init:
            roll, pitch = (float(v) for v in self.planner.trees.inclinations[k])
            self._c_init[k] = treelib.c_init(self.model, roll, pitch)
        return self._c_init[k]

    def tilted_nominal(self, m: dict[str, Any], incl: tuple[float, float]
                       ) -> tuple[np.ndarray, tuple[float, float]]:
        """The stance the gait walks on after a recovery and the body's tilt in it: c_init(β)
        of the trees' inclination nearest the ground (§8.3), body level — or, where the
        monitor takes the orientation limits about a deliberate tilt (``state.tilt``, the
        gait's least tilt on a steep slope, where a level body cannot walk), the body at
        that tilt and the feet on the ground as it then sees it: c_init(β − tilt)."""
        tilt = m.get("tilt") or (0.0, 0.0)
        tilt = (float(tilt[0]), float(tilt[1]))
        k = self.planner.trees.nearest_inclination(*incl)
        if tilt != (0.0, 0.0):
            try:
                return treelib.c_init(self.model, incl[0] - tilt[0], incl[1] - tilt[1]), tilt
            except ValueError:
                pass  # not even tilted: the nearest tree's, body level
        return self.nominal(k), (0.0, 0.0)

    def first(self, m: dict[str, Any], slipping: list[int], lost: list[int],
              why: list[str]) -> Recovery | None:
        """The recovery to start at once from state ``m`` (None: none; ``why`` says why)."""
        q = np.asarray(m["joints"], dtype=float)
        rpy = np.asarray(m["rpy"], dtype=float)
        sup = np.asarray(m["support"], dtype=bool)
        incl = self.inclination(m)
        if not self.level:
            k = self.planner.trees.nearest_inclination(*incl)
            return Recovery("path", None, None, self.nominal(k), incl)
        nominal, tilt = self.tilted_nominal(m, incl)
        targets = tips_in_body(self.model, nominal)
        if lost:
            body = plan_unload(self.model, q, rpy, sup, targets, self.v_max, self.rate,
                               [i for i in slipping if i not in lost], lost, why, tilt)
            if body is None or not self._in_range(body.samples, "limp", why):
                return None
            return self._from_body("limp", body, nominal, incl, tilt)
        if slipping:
            body = plan_unload(self.model, q, rpy, sup, targets, self.v_max, self.rate,
                               slipping, (), why, tilt)
            if body is not None and self._in_range(body.samples, "slip", why):
                return self._from_body("slip", body, nominal, incl, tilt)
        body = plan_body_recovery(self.model, q, rpy, sup, targets, self.v_max, self.rate, why,
                                  tilt)
        if body is not None and self._in_range(body.samples, "body", why):
            return self._from_body("body", body, nominal, incl, tilt)
        nominal = self.nominal(self.planner.trees.nearest_inclination(*incl))
        # No body pose over these feet holds: step each leg to the root p_s will end at
        # (the nearest node's tree root, a millisecond of search).
        _k, _near, root = self.planner.target(q, incl, sup)
        step = plan_restep(self.model, q, root, rpy, sup, self.step_height, self.v_max,
                           self.rate)
        samples = step.samples
        if step.skipped:  # legs that could not step: finish along the straight line
            _t, tail = sample_path(np.vstack([samples[-1], root]), self.v_max, self.rate)
            samples = np.vstack([samples, tail[1:]])
        if not self._in_range(samples, "restep", why):
            return None
        return Recovery("restep", samples, root, nominal, incl,
                        {"step_order": step.order, "skipped": step.skipped,
                         "body_why": why[-4:]})

    def replace(self, m: dict[str, Any], legs: list[int], why: list[str]) -> Recovery | None:
        """Lift the re-armed ``legs`` from where they are and put them down at c_init."""
        incl = self.inclination(m)
        nominal, tilt = self.tilted_nominal(m, incl)
        # A limp leg can be pushed past its safe range: it starts from the nearest safe
        # angles (a step the driver's slew rule allows from where it is), if that is close.
        q = np.asarray(m["joints"], dtype=float).copy()
        r = np.asarray(self.model.safety.joint_ranges, dtype=float)
        for leg in legs:
            j = slice(3 * leg, 3 * leg + 3)
            safe = np.clip(q[j], r[j, 0] + 0.01, r[j, 1] - 0.01)
            if np.all(np.abs(safe - q[j]) <= REARM_NUDGE):
                q[j] = np.where((q[j] < r[j, 0]) | (q[j] > r[j, 1]), safe, q[j])
        body = plan_unload(self.model, q,
                           np.asarray(m["rpy"], dtype=float),
                           np.asarray(m["support"], dtype=bool),
                           tips_in_body(self.model, nominal), self.v_max, self.rate, legs,
                           (), why, tilt)
        if body is None or not self._in_range(body.samples, "replace", why):
            return None
        return self._from_body("limp", body, nominal, incl, tilt)

    def plan_path(self, joints: np.ndarray, inclination: tuple[float, float],
                  support: list[bool]) -> RecoveryPlan:
        """p_s = p_c ∪ p_near,r (eq. 8.3); up to the planner's 0.5 s."""
        return self.planner.plan(joints, inclination, support)

    def with_path(self, rec: Recovery, plan: RecoveryPlan) -> None:
        """``path`` execution: p_s node by node within the speed limit, the root handed back."""
        rec.samples = sample_path(plan.path, self.v_max, self.rate)[1]
        rec.here = plan.path[-1].copy()
        rec.nominal = plan.path[-1].copy()

    def planned_fields(self, rec: Recovery, plan: RecoveryPlan, support: list[bool]
                       ) -> dict[str, Any]:
        """The ``planned`` event's fields (STABILISER_EVENT) for p_s and the recovery run."""
        trees = self.planner.trees
        return {
            "nn_s": plan.nn_s, "plan_s": plan.plan_s, "fallback": plan.fallback,
            "from_unstable": plan.from_unstable, "nodes": len(trees),
            "path_nodes": len(plan.path), "connect_nodes": plan.connect_len,
            "valid_fraction": plan.valid_fraction,
            "inclination_deg": [math.degrees(v) for v in rec.inclination],
            "tree_inclination_deg": [math.degrees(v) for v in
                                     trees.inclinations[plan.inclination]],
            "drag_m": support_drag(self.model, plan.path, np.asarray(support, dtype=bool)),
            "execution": rec.execution,
            "duration_s": 0.0 if rec.samples is None else (len(rec.samples) - 1) / self.rate,
            "notes": plan.notes, "path": _thinned(plan.path, PATH_ROWS).tolist(),
            **rec.fields,
        }

    # -- helpers -----------------------------------------------------------------------

    def _in_range(self, samples: np.ndarray, what: str, why: list[str]) -> bool:
        """Inside the driver's safety envelope: every sample within the safe joint ranges
        and clear of neighbouring legs (common/envelope.py), else the next kind of
        recovery is tried. (The speed holds by construction: timing.sample_path.)"""
        r = np.asarray(self.model.safety.joint_ranges, dtype=float)
        out = (samples < r[:, 0]) | (samples > r[:, 1])
        if out.any():
            why.append(f"{what}: joint {int(np.flatnonzero(out.any(axis=0))[0])} would leave "
                       "its safe range")
            return False
        for q in samples:
            v = envelope.check_collision(self._env, q.tolist())
            if v is not None:
                why.append(f"{what}: {v.text}")
                return False
        return True

    def _from_body(self, execution: str, body: BodyRecovery, nominal: np.ndarray,
                   incl: tuple[float, float], tilt: tuple[float, float]) -> Recovery:
        return Recovery(execution, body.samples, body.final, nominal, incl,
                        {"body_placed": body.placed,
                         "body_shift_m": [float(v) for v in body.shift],
                         "body_class": body.cls, "body_notes": body.notes,
                         "tilt_deg": [math.degrees(v) for v in tilt]},
                        placed=list(body.placed), tilt=tilt)
