"""Offline generation of RRT* trees inside the stability manifold (thesis §8.2, §8.3).

For every discretised ground inclination β (§8.3, fig. 8.1)::

    c_init(β)   nominal stance with the feet moved onto the inclined plane, body level
      │
      ├─ explore C_S around c_init (hit-and-run inside the valid set)  → bounding box
      │                                                                 + critical pool
      ├─ n roots r_i ~ N(c_init, σ² = 0.01), kept only if stable (C_R, §8.2)
      ├─ one goal c_i ∈ C_C per root (a critical configuration, eq. 8.1)
      └─ RRT* (§7, OMPL) from r_i towards c_i inside C_S until the trees of this
         inclination hold at least ``nodes`` nodes combined (§8.4.1: ≥ 4000)

The state space is ``RealVectorStateSpace(18)`` bounded by the bounding box of the
valid configurations found around c_init plus a margin — not the ±150° joint range,
where the stable set is a vanishing fraction of the volume (DESIGN §5). A state is
valid when the stability model calls it stable or critical (§6.7, §6.8); motions are
checked by one batched call of the stability model over the states interpolated at the
planner's resolution.

The validity model is passed in: a factory ``(roll, pitch) -> codes_fn`` where
``codes_fn(joints (N, 18)) -> int8 codes (N,)`` (0 stable, 1 critical, 2 unstable).
:func:`stability_validity` makes the real one from ``common.stability``.

The result, a :class:`TreeSet`, is stored as one ``.npz`` per robot with metadata that
ties it to the robot model (geometry and constraint hashes); :func:`load` refuses a
file made for another model or constraint set.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from common.kinematics import ik_body, nominal_joints
from common.model import N_JOINTS, RobotModel
from common.progress import Progress  # rate and ETA (tqdm); re-exported
from common.rotations import inclination_matrix

CodesFn = Callable[[np.ndarray], np.ndarray]
ValidityFactory = Callable[[float, float], CodesFn]  # (roll, pitch) rad -> codes_fn

STABLE, CRITICAL, UNSTABLE = 0, 1, 2
FORMAT = "hexapod-rrtstar-trees"
VERSION = 1

_ARRAYS = (
    "nodes",
    "parent",
    "cost",
    "tree",
    "roots",
    "goals",
    "goal_reached",
    "tree_inclination",
    "inclinations",
    "c_init",
    "bounds_low",
    "bounds_high",
)


class TreeFileError(ValueError):
    """A tree file is unreadable, corrupt, or made for another model / constraint set."""


class TreeBuildError(RuntimeError):
    """The trees cannot be built (no stable roots, no critical goal, stuck planner)."""


# --- parameters ------------------------------------------------------------------------


@dataclass(frozen=True)
class TreeParams:
    """Parameters of the offline generator. Angles and distances in rad (18-D Euclidean)."""

    nodes: int = 4000  # at least this many nodes per inclination, all its trees (§8.4.1)
    roots: int = 4  # n roots per inclination (§8.3)
    root_sigma: float = 0.1  # σ of N(c_init, σ²), σ² = 0.01 (§8.2)
    range: float = 0.1  # RRT* growth factor Δq (§7.1), explicit (DESIGN §5)
    resolution: float = 0.02  # motion checking step
    goal_bias: float = 0.05  # §7.1.2, p in [0.01, 0.1]
    goal_threshold: float = 0.01
    rewire_factor: float = 1.1
    bbox_margin: float = 0.15  # fraction of each joint's valid extent added on both sides
    bbox_min_margin: float = 0.05  # rad, at least this on both sides
    explore_chains: int = 32  # hit-and-run chains exploring the valid set
    explore_steps: int = 120
    explore_line: float = 1.0  # half-length of each hit-and-run line, rad
    explore_points: int = 49  # points evaluated along each line (odd: includes the start)
    max_iterations_per_node: int = 400  # a tree that needs more is reported as stuck

    def validate(self) -> None:
        checks = {
            "nodes": self.nodes >= 1,
            "roots": self.roots >= 1,
            "root_sigma": self.root_sigma > 0,
            "range": self.range > 0,
            "resolution": 0 < self.resolution <= self.range,
            "goal_bias": 0 <= self.goal_bias <= 1,
            "goal_threshold": self.goal_threshold >= 0,
            "rewire_factor": self.rewire_factor > 0,
            "bbox_margin": self.bbox_margin >= 0,
            "bbox_min_margin": self.bbox_min_margin >= 0,
            "explore_chains": self.explore_chains >= 1,
            "explore_steps": self.explore_steps >= 1,
            "explore_line": self.explore_line > 0,
            "explore_points": self.explore_points >= 3 and self.explore_points % 2 == 1,
            "max_iterations_per_node": self.max_iterations_per_node >= 1,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"TreeParams: invalid {', '.join(bad)} ({self})")


# --- the ground inclination and c_init(β) ----------------------------------------------


def c_init(model: RobotModel, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """c_init(β): the nominal stance on ground inclined by (roll, pitch), body level.

    Thesis fig. 8.1: the feet stand on the inclined plane, the body stays level. With
    the body level, B is aligned with the world, so the ground plane's normal in B is
    n = R_world_ground·e_z; the plane passes below the body centre at the nominal
    height. Each nominal tip keeps its x, y and moves along z onto that plane; IK
    (common.kinematics) gives the joints.
    """
    tips = np.asarray(model.nominal_tips, dtype=float).copy()
    height = float(np.mean(tips[:, 2]))  # nominal tips share one z (eq. 9.1)
    n = inclination_matrix(roll, pitch)[:, 2]
    if n[2] <= 0.2:
        raise ValueError(f"inclination roll={roll:.3f}, pitch={pitch:.3f} rad is too steep")
    tips[:, 2] = height - (n[0] * tips[:, 0] + n[1] * tips[:, 1]) / n[2]
    if roll == 0.0 and pitch == 0.0:
        return nominal_joints(model)
    q, ok = ik_body(model, tips)
    if not np.all(ok):
        legs = [int(i) for i in np.flatnonzero(~ok)]
        raise ValueError(
            f"c_init: legs {legs} cannot reach the inclined plane at roll "
            f"{math.degrees(roll):.1f}°, pitch {math.degrees(pitch):.1f}°"
        )
    return q


def stability_validity(model: RobotModel) -> ValidityFactory:
    """The real validity model: ``common.stability.classify_configurations``."""
    from common import stability

    lower = np.array([lo for lo, _ in model.joint_limits])
    upper = np.array([hi for _, hi in model.joint_limits])

    def factory(roll: float, pitch: float) -> CodesFn:
        r = inclination_matrix(roll, pitch)

        def codes_fn(joints: np.ndarray) -> np.ndarray:
            res = stability.classify_configurations(model, joints, r)
            codes = np.asarray(res.codes, dtype=np.int8)
            # A configuration beyond a joint limit (§4.3: ±150°) is not one the robot
            # can take, however stable it would be.
            q = np.asarray(joints, dtype=float)
            outside = np.any((q < lower) | (q > upper), axis=1)
            return np.where(outside, np.int8(UNSTABLE), codes)

        return codes_fn

    return factory


# --- exploring the valid set: bounding box and critical pool ---------------------------


@dataclass
class Exploration:
    """Valid configurations found around c_init (hit-and-run, both stable and critical)."""

    points: np.ndarray  # (M, 18) valid configurations seen
    codes: np.ndarray  # (M,) their codes (0 or 1)

    @property
    def critical(self) -> np.ndarray:
        return self.points[self.codes == CRITICAL]


def explore_valid_set(
    codes_fn: CodesFn, start: np.ndarray, params: TreeParams, rng: np.random.Generator
) -> Exploration:
    """Discrete hit-and-run inside the valid set, from ``start``.

    Each chain step picks a direction — a random joint axis or a random unit vector,
    half and half — evaluates ``explore_points`` configurations on the line through the
    chain's point, keeps the contiguous valid run containing it and jumps to one of its
    points. Every valid point evaluated is kept: the run ends trace the boundary of C_S
    (hence the bounding box), and the critical ones are the goals' pool (eq. 8.1).
    """
    dim = start.shape[0]
    m = params.explore_points
    half = m // 2
    t = np.linspace(-params.explore_line, params.explore_line, m)
    chains = np.repeat(start[None, :], params.explore_chains, axis=0)
    kept_points: list[np.ndarray] = []
    kept_codes: list[np.ndarray] = []
    c = params.explore_chains
    for _ in range(params.explore_steps):
        dirs = rng.standard_normal((c, dim))
        axis = rng.random(c) < 0.5
        dirs[axis] = 0.0
        dirs[axis, rng.integers(0, dim, int(axis.sum()))] = 1.0
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        pts = chains[:, None, :] + t[None, :, None] * dirs[:, None, :]  # (c, m, d)
        codes = np.asarray(codes_fn(pts.reshape(-1, dim))).reshape(c, m)
        valid = codes <= CRITICAL
        valid[:, half] = True  # the chain's own point is valid by construction
        # contiguous valid run around the centre: extend while valid on both sides
        left_bad = ~valid[:, :half][:, ::-1]  # from centre outwards
        right_bad = ~valid[:, half + 1 :]
        n_left = np.where(left_bad.any(1), left_bad.argmax(1), half)
        n_right = np.where(right_bad.any(1), right_bad.argmax(1), half)
        lo = half - n_left
        hi = half + n_right
        idx = np.arange(m)[None, :]
        in_run = (idx >= lo[:, None]) & (idx <= hi[:, None])
        kept_points.append(pts[in_run])
        kept_codes.append(np.where(codes[in_run] <= CRITICAL, codes[in_run], 0))
        pick = lo + (rng.random(c) * (hi - lo + 1)).astype(int)
        chains = pts[np.arange(c), pick]
    return Exploration(np.concatenate(kept_points), np.concatenate(kept_codes).astype(np.int8))


def bounding_box(
    points: np.ndarray, params: TreeParams, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint box around ``points`` plus a margin, clipped to the joint limits."""
    lo = points.min(axis=0)
    hi = points.max(axis=0)
    margin = np.maximum(params.bbox_margin * (hi - lo), params.bbox_min_margin)
    return np.maximum(lo - margin, lower), np.minimum(hi + margin, upper)


def sample_roots(
    codes_fn: CodesFn, centre: np.ndarray, params: TreeParams, rng: np.random.Generator
) -> np.ndarray:
    """n roots r_i ∈ C_R: samples of N(c_init, σ²) that the model calls stable (§8.2)."""
    roots: list[np.ndarray] = []
    tried = 0
    batch = max(64, 8 * params.roots)
    while len(roots) < params.roots:
        if tried >= 200 * batch:
            raise TreeBuildError(
                f"only {len(roots)} of {params.roots} Gaussian samples around c_init "
                f"(σ = {params.root_sigma} rad) were stable in {tried} tries"
            )
        cand = centre + params.root_sigma * rng.standard_normal((batch, centre.shape[0]))
        tried += batch
        ok = np.asarray(codes_fn(cand)) == STABLE
        roots.extend(cand[ok][: params.roots - len(roots)])
    return np.array(roots)


# --- OMPL ------------------------------------------------------------------------------


def _ompl() -> tuple[Any, Any, Any]:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    return ob, og, ou


def _state_to_array(state: Any, dim: int) -> np.ndarray:
    return np.array(state[0:dim], dtype=np.float64)


def _set_state(state: Any, values: np.ndarray) -> None:
    for i, v in enumerate(values.tolist()):
        state[i] = v


def interpolate_edge(a: np.ndarray, b: np.ndarray, resolution: float) -> np.ndarray:
    """States along a → b at ``resolution`` steps, excluding a, including b."""
    n = max(1, math.ceil(float(np.linalg.norm(b - a)) / resolution))
    s = np.arange(1, n + 1, dtype=float) / n
    return a + s[:, None] * (b - a)


class _Counter:
    def __init__(self) -> None:
        self.motions = 0
        self.states = 0


def _make_space_information(
    codes_fn: CodesFn, low: np.ndarray, high: np.ndarray, resolution: float, counter: _Counter
) -> Any:
    ob, _og, _ou = _ompl()
    dim = low.shape[0]
    space = ob.RealVectorStateSpace(dim)
    bounds = ob.RealVectorBounds(dim)
    for i in range(dim):
        bounds.setLow(i, float(low[i]))
        bounds.setHigh(i, float(high[i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)

    def is_valid(state: Any) -> bool:
        counter.states += 1
        return bool(np.asarray(codes_fn(_state_to_array(state, dim)[None, :]))[0] <= CRITICAL)

    class BatchMotionValidator(ob.MotionValidator):
        """One stability-model call over all states of a motion (§6.7: stable or critical)."""

        def checkMotion(self, s1: Any, s2: Any, *_rest: Any) -> bool:  # noqa: N802 (OMPL)
            pts = interpolate_edge(_state_to_array(s1, dim), _state_to_array(s2, dim),
                                   resolution)
            counter.motions += 1
            counter.states += pts.shape[0]
            return bool(np.all(np.asarray(codes_fn(pts)) <= CRITICAL))

    si.setStateValidityChecker(is_valid)
    validator = BatchMotionValidator(si)
    si.setMotionValidator(validator)
    si.setStateValidityCheckingResolution(resolution / max(space.getMaximumExtent(), 1e-9))
    si.setup()
    si._hexapod_keepalive = (validator, is_valid)  # keep the Python objects alive
    return si


def _seed_ompl(seed: int) -> None:
    """Reseed OMPL's seed generator: RNGs made afterwards (planner, samplers) follow it.

    OMPL logs an error when the generator has already handed out seeds ("changing seed
    now will not lead to deterministic sampling"): the generator is reseeded anyway and
    every RNG created after this call draws its seed from it, so a tree whose planner
    is created right after is deterministic. The message is silenced.
    """
    _ob, _og, ou = _ompl()
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    try:
        ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
    finally:
        ou.setLogLevel(level)


@dataclass
class GrownTree:
    nodes: np.ndarray  # (M, 18), the root first
    parent: np.ndarray  # (M,), -1 for the root
    goal_reached: bool
    iterations: int


def grow_tree(
    si: Any,
    root: np.ndarray,
    goal: np.ndarray,
    params: TreeParams,
    target: int,
    seed: int,
    on_progress: Callable[[int], None] | None = None,
) -> GrownTree:
    """Grow one RRT* tree from ``root`` towards ``goal`` until it has ``target`` nodes.

    ``solve`` is called in chunks of iterations (a deterministic stop, unlike a time
    limit); each call keeps growing the same tree (API-NOTES). Nodes are counted on a
    fresh PlannerData after each chunk.
    """
    ob, og, _ou = _ompl()
    dim = root.shape[0]
    _seed_ompl(seed)
    start = si.allocState()
    _set_state(start, root)
    goal_state = si.allocState()
    _set_state(goal_state, goal)
    pdef = ob.ProblemDefinition(si)
    pdef.addStartState(start)
    goals = ob.GoalStates(si)
    goals.addState(goal_state)
    goals.setThreshold(params.goal_threshold)
    pdef.setGoal(goals)
    pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    planner = og.RRTstar(si)
    planner.setRange(params.range)
    planner.setGoalBias(params.goal_bias)
    planner.setRewireFactor(params.rewire_factor)
    planner.setProblemDefinition(pdef)
    planner.setup()

    max_iterations = params.max_iterations_per_node * target
    vertices = 1
    stop_at = 0
    while True:
        done = planner.numIterations()
        # iterations expected for the missing nodes at the acceptance rate so far (an
        # iteration adds at most one node, so the first chunk cannot overshoot)
        rate = (vertices - 1) / done if done else 1.0
        chunk = int(min(max(math.ceil((target - vertices) / max(rate, 1e-3)), 20), 5000))
        stop_at = min(done + chunk, max_iterations)
        planner.solve(ob.PlannerTerminationCondition(
            lambda stop_at=stop_at: planner.numIterations() >= stop_at))
        if planner.numIterations() == done:
            # OMPL refused to plan at all (e.g. the root outside the bounds): no progress
            # will ever come, so say so instead of looping.
            raise TreeBuildError(
                f"RRT* made no progress from root {np.round(root, 3).tolist()} "
                "(outside the planning box or invalid)")
        pd = ob.PlannerData(si)  # a fresh one each time (API-NOTES)
        planner.getPlannerData(pd)
        vertices = pd.numVertices()
        if on_progress is not None:
            on_progress(vertices)
        if vertices >= target:
            break
        if planner.numIterations() >= max_iterations:
            raise TreeBuildError(
                f"RRT* tree stuck at {vertices} of {target} nodes after "
                f"{planner.numIterations()} iterations (range {params.range} rad)"
            )
    pd.decoupleFromPlanner()
    nodes, parent = _export(pd, dim)
    return GrownTree(nodes, parent, bool(pdef.hasExactSolution()), planner.numIterations())


def _export(pd: Any, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """PlannerData → (nodes, parent) in breadth-first order (RRT* edges: parent → child)."""
    n = pd.numVertices()
    nodes = np.empty((n, dim))
    parent = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        nodes[i] = pd.getVertex(i).getState()[0:dim]
        inc = pd.getIncomingEdges(i)
        if len(inc) > 1:
            raise TreeBuildError(f"PlannerData vertex {i} has {len(inc)} parents")
        if inc:
            parent[i] = int(inc[0])
    roots = np.flatnonzero(parent < 0)
    if roots.size != 1 or pd.numStartVertices() != 1 or int(pd.getStartIndex(0)) != roots[0]:
        raise TreeBuildError(f"RRT* export: expected one root, found {roots.size}")
    order = _breadth_first(parent)
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.arange(n)
    new_parent = np.where(parent[order] >= 0, inverse[np.maximum(parent[order], 0)], -1)
    return nodes[order], new_parent


def _depths(parent: np.ndarray) -> np.ndarray:
    """Depth of every node by pointer doubling; raises on a cycle."""
    n = parent.shape[0]
    idx = np.arange(n)
    jump = np.where(parent >= 0, parent, idx)
    depth = (parent >= 0).astype(np.int64)
    for _ in range(64):
        if np.all(parent[jump] < 0):
            return depth
        depth = depth + depth[jump]
        jump = jump[jump]
    raise TreeFileError("parent indices contain a cycle")


def _breadth_first(parent: np.ndarray) -> np.ndarray:
    return np.argsort(_depths(parent), kind="stable")


def path_costs(nodes: np.ndarray, parent: np.ndarray) -> np.ndarray:
    """Cost(q) of eq. 7.1 for every node: path length from its root (parents first)."""
    cost = np.zeros(nodes.shape[0])
    depth = _depths(parent)
    edge = np.zeros(nodes.shape[0])
    child = parent >= 0
    edge[child] = np.linalg.norm(nodes[child] - nodes[parent[child]], axis=1)
    for d in range(1, int(depth.max(initial=0)) + 1):
        at = np.flatnonzero(depth == d)
        cost[at] = cost[parent[at]] + edge[at]
    return cost


# --- the tree set ----------------------------------------------------------------------


@dataclass
class TreeSet:
    """All trees of one robot: nodes of every inclination, in one forest.

    Nodes of one tree are contiguous and breadth-first (a parent comes before its
    children); ``parent`` is -1 at roots. ``tree[i]`` is node i's tree, ``roots[t]``
    tree t's root node, ``tree_inclination[t]`` its inclination index into
    ``inclinations`` ((K, 2) roll, pitch in rad).
    """

    nodes: np.ndarray  # (M, 18) float64
    parent: np.ndarray  # (M,) int64
    cost: np.ndarray  # (M,) float64, path length from the root (eq. 7.1)
    tree: np.ndarray  # (M,) int64
    roots: np.ndarray  # (T,) int64 node indices
    goals: np.ndarray  # (T, 18) the critical goal of each tree (eq. 8.1)
    goal_reached: np.ndarray  # (T,) bool
    tree_inclination: np.ndarray  # (T,) int64
    inclinations: np.ndarray  # (K, 2) (roll, pitch) rad
    c_init: np.ndarray  # (K, 18)
    bounds_low: np.ndarray  # (K, 18) the planning box of each inclination
    bounds_high: np.ndarray  # (K, 18)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_trees(self) -> int:
        return int(self.roots.shape[0])

    def node_inclination(self) -> np.ndarray:
        """Inclination index of every node."""
        return self.tree_inclination[self.tree]

    def nodes_of(self, inclination: int) -> np.ndarray:
        """Indices of the nodes of every tree grown for inclination index ``inclination``."""
        return np.flatnonzero(self.node_inclination() == inclination)

    def nearest_inclination(self, roll: float, pitch: float) -> int:
        """Index of the discretised inclination nearest to (roll, pitch) (§8.3)."""
        d = np.hypot(self.inclinations[:, 0] - roll, self.inclinations[:, 1] - pitch)
        return int(np.argmin(d))

    def depth(self) -> np.ndarray:
        return _depths(self.parent)

    def path_to_root(self, node: int) -> np.ndarray:
        """Node indices from ``node`` to its tree's root: p_near,r of eq. 8.3."""
        if not 0 <= node < len(self):
            raise IndexError(f"node {node} out of range (0..{len(self) - 1})")
        path = [node]
        while self.parent[path[-1]] >= 0:
            path.append(int(self.parent[path[-1]]))
            if len(path) > len(self):
                raise TreeFileError("parent indices contain a cycle")
        return np.array(path, dtype=np.int64)

    def path_states(self, node: int) -> np.ndarray:
        """Configurations (P, 18) from ``node`` to its root (eq. 8.3's p_near,r)."""
        return self.nodes[self.path_to_root(node)]

    def summary(self) -> dict[str, Any]:
        depth = self.depth()
        per: list[dict[str, Any]] = []
        node_incl = self.node_inclination()
        for k, (roll, pitch) in enumerate(self.inclinations):
            sel = node_incl == k
            trees = np.flatnonzero(self.tree_inclination == k)
            per.append({
                "roll_deg": round(math.degrees(float(roll)), 3),
                "pitch_deg": round(math.degrees(float(pitch)), 3),
                "nodes": int(sel.sum()),
                "roots": int(trees.size),
                "goals_reached": int(self.goal_reached[trees].sum()),
                "max_depth": int(depth[sel].max(initial=0)),
                "mean_depth": float(depth[sel].mean()) if sel.any() else 0.0,
                "cost_mean": float(self.cost[sel].mean()) if sel.any() else 0.0,
                "cost_max": float(self.cost[sel].max(initial=0.0)),
            })
        return {"meta": self.meta, "nodes": len(self), "trees": self.n_trees,
                "inclinations": per}


# --- building --------------------------------------------------------------------------


def _sub_seed(seed: int, *parts: int) -> int:
    return int(np.random.SeedSequence([seed, *parts]).generate_state(1)[0])


def build_trees(
    model: RobotModel,
    validity: ValidityFactory,
    inclinations: Sequence[tuple[float, float]],
    params: TreeParams | None = None,
    seed: int = 0,
    progress: bool = True,
    validity_name: str = "common.stability",
) -> TreeSet:
    """Grow the RRT* trees of §8.3 for every inclination (roll, pitch) in rad."""
    params = params or TreeParams()
    params.validate()
    if not inclinations:
        raise ValueError("build_trees: no inclinations")
    _ob, _og, ou = _ompl()
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    t0 = time.perf_counter()
    lower = np.array([lo for lo, _ in model.joint_limits])
    upper = np.array([hi for _, hi in model.joint_limits])
    per_tree = math.ceil(params.nodes / params.roots)
    bar = Progress(per_tree * params.roots * len(inclinations), enabled=progress, unit="node")

    all_nodes: list[np.ndarray] = []
    all_parent: list[np.ndarray] = []
    tree_ids: list[np.ndarray] = []
    roots_idx: list[int] = []
    goals: list[np.ndarray] = []
    reached: list[bool] = []
    tree_incl: list[int] = []
    c_inits: list[np.ndarray] = []
    lows: list[np.ndarray] = []
    highs: list[np.ndarray] = []
    offset = 0
    done_before = 0
    iterations = 0
    motions = 0
    for k, (roll, pitch) in enumerate(inclinations):
        rng = np.random.default_rng(_sub_seed(seed, k))
        codes_fn = validity(float(roll), float(pitch))
        centre = c_init(model, float(roll), float(pitch))
        code0 = int(np.asarray(codes_fn(centre[None, :]))[0])
        if code0 != STABLE:
            raise TreeBuildError(
                f"c_init at roll {math.degrees(roll):.1f}°, pitch {math.degrees(pitch):.1f}° "
                f"is not stable (code {code0}): no trees can be rooted there"
            )
        explored = explore_valid_set(codes_fn, centre, params, rng)
        pool = explored.critical
        if pool.shape[0] == 0:
            raise TreeBuildError(
                f"no critical configuration found around c_init at pitch "
                f"{math.degrees(pitch):.1f}° (eq. 8.1 needs one goal per root)"
            )
        roots = sample_roots(codes_fn, centre, params, rng)
        tree_goals = pool[rng.choice(pool.shape[0], params.roots,
                                     replace=pool.shape[0] < params.roots)]
        low, high = bounding_box(
            np.vstack([explored.points, roots, tree_goals, centre[None, :]]), params,
            lower, upper)
        counter = _Counter()
        si = _make_space_information(codes_fn, low, high, params.resolution, counter)
        label = f"roll {math.degrees(roll):+.0f}° pitch {math.degrees(pitch):+.0f}°"
        for r in range(params.roots):
            def report(v: int, base: int = done_before,
                       text: str = f"{label} tree {r + 1}/{params.roots}") -> None:
                bar.update(base + min(v, per_tree), text)

            grown = grow_tree(si, roots[r], tree_goals[r], params, per_tree,
                              _sub_seed(seed, k, r), report)
            done_before += per_tree
            iterations += grown.iterations
            m = grown.nodes.shape[0]
            all_nodes.append(grown.nodes)
            all_parent.append(np.where(grown.parent >= 0, grown.parent + offset, -1))
            tree_ids.append(np.full(m, len(roots_idx), dtype=np.int64))
            roots_idx.append(offset)
            goals.append(tree_goals[r])
            reached.append(grown.goal_reached)
            tree_incl.append(k)
            offset += m
        motions += counter.motions
        c_inits.append(centre)
        lows.append(low)
        highs.append(high)
    bar.close()
    nodes = np.concatenate(all_nodes)
    parent = np.concatenate(all_parent)
    build_time = time.perf_counter() - t0
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "model": model.name,
        "geometry_hash": model.geometry_hash(),
        "constraints_hash": model.constraints_hash(),
        "validity": validity_name,
        "seed": int(seed),
        "build_time_s": round(build_time, 3),
        "built_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "planner": {"name": "RRTstar", **asdict(params)},
        "inclinations_deg": [[round(math.degrees(r), 6), round(math.degrees(p), 6)]
                             for r, p in inclinations],
        "iterations": int(iterations),
        "motion_checks": int(motions),
        "ompl": _ompl_version(),
    }
    return TreeSet(
        nodes=nodes,
        parent=parent,
        cost=path_costs(nodes, parent),
        tree=np.concatenate(tree_ids),
        roots=np.array(roots_idx, dtype=np.int64),
        goals=np.array(goals),
        goal_reached=np.array(reached, dtype=bool),
        tree_inclination=np.array(tree_incl, dtype=np.int64),
        inclinations=np.array(inclinations, dtype=float).reshape(-1, 2),
        c_init=np.array(c_inits),
        bounds_low=np.array(lows),
        bounds_high=np.array(highs),
        meta=meta,
    )


def _ompl_version() -> str:
    try:
        from importlib.metadata import version

        return version("ompl")
    except Exception:  # pragma: no cover - metadata missing
        return "unknown"


# --- storage ---------------------------------------------------------------------------

def default_tree_path(robot: str) -> Path:
    """Where ``hexapod trees build`` writes and the stabiliser looks: ``$HEXAPOD_DATA/
    trees/{robot}.npz``, else ``trees/{robot}.npz`` under ``var/`` (common/paths.py)."""
    import os

    from common.paths import var_dir

    base = os.environ.get("HEXAPOD_DATA")
    root = Path(base) if base else var_dir()
    return root / "trees" / f"{robot}.npz"


def reachable_inclinations(model: RobotModel, inclinations: Sequence[tuple[float, float]],
                           warn: Any) -> list[tuple[float, float]]:
    """The (roll, pitch) pairs, degrees, whose c_init the legs reach (the long legs cannot
    level the body on every slope); ``warn(fmt, roll, pitch, why)`` for each other one.
    Raises :class:`TreeBuildError` when none is left."""
    out = []
    for r, b in inclinations:
        try:
            c_init(model, math.radians(r), math.radians(b))
            out.append((r, b))
        except ValueError as exc:
            warn("no trees for roll %+.0f°, pitch %+.0f°: %s", r, b, exc)
    if not out:
        raise TreeBuildError("no inclination has a reachable c_init")
    return out


def load_or_build(model: RobotModel, path: Path | None, pitches_deg: Sequence[float],
                  nodes: int, log: Any) -> TreeSet:
    """The stabiliser's trees: ``path`` (explicit: it must be a valid file for ``model``),
    else the cached default file, else built for these pitches (those whose c_init the
    legs can reach), with a progress bar, and cached there."""
    explicit = path is not None
    path = path or default_tree_path(model.name)
    if path.exists():
        try:
            return load(path, model)
        except TreeFileError as exc:
            if explicit:
                raise
            log.warning("%s; rebuilding the cached trees", exc)
    elif explicit:
        raise TreeFileError(f"{path}: no such tree file")
    reachable = [b for _, b in reachable_inclinations(
        model, [(0.0, b) for b in pitches_deg], log.warning)]
    log.info("building RRT* trees for %s (%d inclinations × %d nodes) into %s", model.name,
             len(reachable), nodes, path)
    trees = build_trees(model, stability_validity(model),
                        [(0.0, math.radians(b)) for b in reachable], TreeParams(nodes=nodes),
                        seed=0, progress=True)
    save(trees, path)
    return trees


def save(trees: TreeSet, path: str | Path) -> Path:
    """Write ``trees`` to one ``.npz`` (arrays + JSON metadata); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {name: getattr(trees, name) for name in _ARRAYS}
    # One temporary file per process: two stabilisers of one model (two robots) may grow
    # and save the same cache at once; the last whole file wins.
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, meta=np.array(json.dumps(trees.meta, sort_keys=True)), **arrays)
    tmp.replace(path)
    return path


def load(path: str | Path, model: RobotModel | None = None) -> TreeSet:
    """Read a tree file; with ``model``, refuse one made for another model/constraints."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [n for n in ("meta", *_ARRAYS) if n not in data.files]
            if missing:
                raise TreeFileError(f"{path}: not a tree file (missing {', '.join(missing)})")
            meta = json.loads(str(data["meta"][()]))
            arrays = {n: data[n] for n in _ARRAYS}
    except FileNotFoundError:
        raise TreeFileError(f"{path}: no such tree file") from None
    except TreeFileError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, ValueError, EOFError, JSON errors, ...
        raise TreeFileError(f"{path}: unreadable or corrupt tree file ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise TreeFileError(f"{path}: not a {FORMAT} file")
    if meta.get("version") != VERSION:
        raise TreeFileError(
            f"{path}: tree file version {meta.get('version')} (this code reads {VERSION})")
    trees = TreeSet(**arrays, meta=meta)
    try:
        check_structure(trees)
    except TreeFileError as exc:
        raise TreeFileError(f"{path}: corrupt tree file: {exc}") from None
    if model is not None:
        check_model(trees, model, str(path))
    return trees


def check_model(trees: TreeSet, model: RobotModel, where: str = "trees") -> None:
    """Refuse trees grown for another robot model or constraint set."""
    meta = trees.meta
    problems = []
    if meta.get("model") != model.name:
        problems.append(f"robot {meta.get('model')!r}, not {model.name!r}")
    if meta.get("geometry_hash") != model.geometry_hash():
        problems.append(
            f"geometry hash {meta.get('geometry_hash')} != {model.geometry_hash()} "
            "(links, mounts, limits or nominal tips changed)")
    if meta.get("constraints_hash") != model.constraints_hash():
        problems.append(
            f"constraints hash {meta.get('constraints_hash')} != {model.constraints_hash()} "
            "(task-space constraints or critical band changed)")
    if problems:
        raise TreeFileError(
            f"{where}: made for another model or constraint set: {'; '.join(problems)}. "
            f"Rebuild with: hexapod trees build --robot {model.name}")


def check_structure(t: TreeSet) -> None:
    """Shapes, dtypes, finiteness, a forest rooted at ``roots``, consistent costs."""
    m = t.nodes.shape[0] if t.nodes.ndim == 2 else -1
    if t.nodes.ndim != 2 or t.nodes.shape[1] != N_JOINTS or m < 1:
        raise TreeFileError(f"nodes: expected (M, {N_JOINTS}), got {t.nodes.shape}")
    n_t = t.roots.shape[0]
    n_k = t.inclinations.shape[0]
    expect = {
        "parent": (m,), "cost": (m,), "tree": (m,), "roots": (n_t,), "goals": (n_t, N_JOINTS),
        "goal_reached": (n_t,), "tree_inclination": (n_t,), "inclinations": (n_k, 2),
        "c_init": (n_k, N_JOINTS), "bounds_low": (n_k, N_JOINTS),
        "bounds_high": (n_k, N_JOINTS),
    }
    for name, shape in expect.items():
        arr = getattr(t, name)
        if arr.shape != shape:
            raise TreeFileError(f"{name}: expected shape {shape}, got {arr.shape}")
    for name in ("parent", "tree", "roots", "tree_inclination"):
        if not np.issubdtype(getattr(t, name).dtype, np.integer):
            raise TreeFileError(f"{name}: expected integers")
    for name in ("nodes", "cost", "goals", "inclinations", "c_init", "bounds_low",
                 "bounds_high"):
        arr = getattr(t, name)
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)):
            raise TreeFileError(f"{name}: expected finite floats")
    if n_t < 1 or n_k < 1:
        raise TreeFileError("no trees or no inclinations")
    p = t.parent
    if np.any((p < -1) | (p >= m)):
        raise TreeFileError("parent: index out of range")
    idx = np.arange(m)
    child = p >= 0
    if np.any(p[child] >= idx[child]):
        raise TreeFileError("parent: a parent must come before its child")
    root_nodes = np.flatnonzero(~child)
    if not np.array_equal(root_nodes, np.sort(t.roots)) or np.any(np.diff(t.roots) <= 0):
        raise TreeFileError("roots: do not match the nodes without a parent")
    if np.any((t.tree < 0) | (t.tree >= n_t)) or np.any(t.tree[child] != t.tree[p[child]]):
        raise TreeFileError("tree: a node and its parent are in different trees")
    if not np.array_equal(t.tree[t.roots], np.arange(n_t)):
        raise TreeFileError("tree: root t must start tree t")
    if np.any((t.tree_inclination < 0) | (t.tree_inclination >= n_k)):
        raise TreeFileError("tree_inclination: index out of range")
    if np.any(t.bounds_low > t.bounds_high):
        raise TreeFileError("bounds: low above high")
    cost = path_costs(t.nodes, p)
    if not np.allclose(cost, t.cost, rtol=1e-9, atol=1e-9):
        raise TreeFileError("cost: does not equal the path length from the root")
