"""Stability of a hexapod state: support polygon, CoM projection, margins, class.

Thesis §5, §6.6–6.8. One model, two entry points on one kernel
(:func:`~common.stability.classification.evaluate`):

* :func:`classify` — one measured *state* (18 joints + body orientation + which legs are
  in support), as the state monitor sees it, on Python floats;
* :func:`classify_configurations` — a batch of candidate *configurations* for the
  planners, on numpy arrays (one row each). The orientation is not measured there, so
  it is predicted quasi-statically (DESIGN.md §6): the support feet stay on a ground
  plane, the body's orientation relative to the ground is the minimal (yaw-free)
  rotation taking the plane of its support tips to the body's xy plane, and the ground
  itself is inclined by ``R_world_ground`` (:func:`estimate_inclination` gives it from
  the IMU online).

Frames and quantities::

        side view, ground inclined by β                  top view along gravity
                                                         (the level frame)
               z_B   x_B                                     FL o---------o FR
                 \\  /        B: body frame (x forward,         /     ^ x   \\
           ,------\\/-----.      y left, z up), CoM at o_B      /      |      \\
           |      o_B     |   W: z opposite to gravity     ML o   y <-O       o MR
           '----/-|--\\---'   G: ground frame, z along the   \\     margin   /
               /  |g  \\        ground normal, x the         \\      |      /
      z_W     /   |    \\       heading on the ground      RL o---------o RR
       ^     *    v     *                                   (six legs in support:
       |  ----*---d_p----*---- ground (G)                    the hull of the tips)
       |      tips  support
       +--> x_W    plane

* ``u`` — the world's up seen from B, ``R_world_bodyᵀ e_z``; gravity is ``g = −u``.
  Roll and pitch (R = Rz(yaw) Ry(pitch) Rx(roll), :mod:`common.rotations`) depend on
  ``u`` alone, and so does every constraint: yaw has no effect on stability (§6.6.1 (c)).
* support polygon — the convex hull of the support tips seen along gravity (in the
  level frame: B turned so that u is its z), ordered counter-clockwise about ``u``.
* ``d_p`` — the CoM projection (eq. 6.5): where the line through o_B along ``g`` meets
  the plane of the support tips (the exact plane for three tips, the least-squares
  plane for more); O, its place in the polygon's plane.
* margin — signed static stability margin (m): distance from O to the nearest
  support-polygon edge, positive inside, negative outside (−inf without a polygon:
  < 3 tips or zero area); inclusion is decided by Möller–Trumbore over a triangle fan
  of the polygon (§5.2), and the margin must reach ``constraints.min_support_margin``.
* NESM — normalised energy stability margin (Hirose et al. 1998): the least rise of the
  CoM when the body tips over a polygon edge.

Modules: :mod:`.constraints` (names, bits, classes, bounds), :mod:`.plane` (the support
plane), :mod:`.polygon` (hull, margin, MT, NESM), :mod:`.classification` (the kernel and
both entry points), :mod:`.support` (legs on the ground), :mod:`.numbers` (floats or
arrays). Pure: numpy and the robot model only.
"""

from common.rotations import inclination_matrix
from common.stability.classification import (
    BatchClassification,
    Classification,
    Evaluation,
    classify,
    classify_configurations,
    estimate_inclination,
    evaluate,
    predicted_orientation,
)
from common.stability.constraints import (
    BIT_BODY_HEIGHT,
    BIT_GROUND,
    BIT_PITCH,
    BIT_ROLL,
    BIT_SUPPORT,
    CLASS_NAMES,
    CONSTRAINT_NAMES,
    CRITICAL,
    DEFAULT_PLANARITY_TOL,
    STABLE,
    UNSTABLE,
    StabilityClass,
    violation_names,
)
from common.stability.polygon import ray_polygon, ray_triangle
from common.stability.support import GROUND_TOL, STANCE_MEMORY_S, tips_on_ground

__all__ = [
    "BIT_BODY_HEIGHT",
    "BIT_GROUND",
    "BIT_PITCH",
    "BIT_ROLL",
    "BIT_SUPPORT",
    "CLASS_NAMES",
    "CONSTRAINT_NAMES",
    "CRITICAL",
    "DEFAULT_PLANARITY_TOL",
    "GROUND_TOL",
    "STABLE",
    "STANCE_MEMORY_S",
    "UNSTABLE",
    "BatchClassification",
    "Classification",
    "Evaluation",
    "StabilityClass",
    "classify",
    "classify_configurations",
    "estimate_inclination",
    "evaluate",
    "inclination_matrix",
    "predicted_orientation",
    "ray_polygon",
    "ray_triangle",
    "tips_on_ground",
    "violation_names",
]
