"""The leg-slip experiment of thesis §9.2: plans, one event, one arm.

Protocol (Tables 9.1, 9.2, Fig. 9.5): the long-tibia robot walks a tripod gait straight
on flat ground; each leg in turn steps ``repeats`` times onto the low-friction "metal
plate"; walking continues after each event. A randomised campaign draws per event the
leg, the plate's offset and friction, the gait, its stride and its cycle time.

The plate is either **fixed** (a slippery patch on the floor: μ foot–plate is the low
friction, the foot slides on it) or **free** (a loose plate the foot carries away, as
the thesis's "slipped away, along with the leg": μ plate–floor is the low friction,
foot–plate the simulator's default). ``friction`` is always the low-friction interface's
μ, so the two differ only in the mechanism.

Where the plate goes (the "next foothold" of §9.2): when the plate leg lifts off
(``gait/status`` stance true → false) the harness predicts its touchdown in W. In a
periodic gait with body speed v and cycle time T, a foot lifts off at nominal − d/2
and touches down at nominal + d/2 in B (d = v·β·T, the stance stroke), while the body
moves v·(1 − β)·T during the swing: the foothold is v·T ahead of the lift-off point.
v is the speed of the gait's odometry over the last cycle, its direction the body's
heading (ground-truth yaw); T and β are measured from the gait's status
(experiments.gaitinfo); the lift-off point is the foot site in W from ``sim/truth``.
The plate op places the plate relative to the foot's current position, so the request
carries the predicted foothold minus the newest measured foot position. The touchdown
that follows is checked against the plate (``on_plate``).

After each event the plate is moved 1 m aside (a fixed plate of friction 1, which also
parks a free one). A robot that toppled or latched a servo overload is reset before the
next event — the thesis's experimenters righted the robot and replaced broken servos.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.model import LEG_NAMES, N_LEGS
from common.progress import track
from common.rotations import quat_to_rpy
from experiments import scoring
from experiments.gaitinfo import GaitTiming
from experiments.rig import GaitConfig, Rig, now, wait_for

log = logging.getLogger("experiment")

PLATE_FRICTION = 0.05  # μ of the plate's low-friction interface in the protocol
PLATES = ("fixed", "free")
FRICTION_RANGE = (0.03, 0.3)  # campaign: μ drawn uniformly
OFFSET_RANGE = 0.04  # m: campaign plate offset drawn uniformly in ±this (plate ±0.08 m)
STRIDE_RANGE = (0.5, 1.0)  # campaign: stride as a fraction of the gait's default
CYCLE_RANGE = (0.8, 1.25)  # campaign: cycle time as a multiple of the gait's default
CAMPAIGN_GAITS = ("ripple", "tripod", "wave")
OBSERVE_CYCLES = 3.0  # gait cycles recorded after the touchdown (§9.3: topples "after 2 to 3
#                       gait steps")
PRE_S = 0.5  # s of record before the plate is placed (shown in Fig. 9.5)
UPRIGHT_LIMIT_DEG = 30.0  # |roll| or |pitch| beyond this at an event's end: reset
SERIES_HZ = 25.0  # decimation of the per-event series kept in the results
# Events in a row that could not be run (no walk to the plate: the robot cannot walk in
# these conditions) before the arm stops; the rest are recorded as not run.
ABANDON_AFTER = 3


@dataclass(frozen=True)
class EventPlan:
    index: int
    leg: int
    friction: float
    offset: tuple[float, float]
    gait: GaitConfig
    kind: str = "protocol"  # or "campaign"
    # campaign: the draws relative to the gait's own defaults (resolved on the system)
    stride_factor: float | None = None
    cycle_factor: float | None = None


def protocol_plans(repeats: int, friction: float, legs: list[int]) -> list[EventPlan]:
    """§9.2: starting with the front-left leg, each leg steps ``repeats`` times on the plate,
    with the gait's defaults."""
    plans: list[EventPlan] = []
    for leg in legs:
        for _ in range(repeats):
            plans.append(EventPlan(len(plans), leg, friction, (0.0, 0.0), GaitConfig()))
    return plans


def campaign_plans(n: int, seed: int, start: int = 0) -> list[EventPlan]:
    """Randomised events: leg, plate offset, friction, gait and the factors of its default
    stride and cycle time (:func:`resolve` makes them absolute)."""
    rng = np.random.default_rng(seed)
    plans = []
    for i in range(n):
        gait = CAMPAIGN_GAITS[int(rng.integers(len(CAMPAIGN_GAITS)))]
        sf = round(float(rng.uniform(*STRIDE_RANGE)), 4)
        cf = round(float(rng.uniform(*CYCLE_RANGE)), 4)
        plans.append(EventPlan(
            start + i, int(rng.integers(N_LEGS)), round(float(rng.uniform(*FRICTION_RANGE)), 4),
            (round(float(rng.uniform(-OFFSET_RANGE, OFFSET_RANGE)), 4),
             round(float(rng.uniform(-OFFSET_RANGE, OFFSET_RANGE)), 4)),
            GaitConfig(gait), "campaign", sf, cf))
    return plans


def resolve(plans: list[EventPlan], defaults: dict[str, GaitTiming]) -> list[EventPlan]:
    """Campaign plans with absolute strides and cycle times from the gaits' measured
    defaults (:meth:`Rig.probe_gait`); protocol plans unchanged."""
    out = []
    for p in plans:
        if p.stride_factor is None or p.cycle_factor is None:
            out.append(p)
            continue
        d = defaults[p.gait.gait]
        out.append(replace(p, gait=GaitConfig(p.gait.gait, round(d.stride * p.stride_factor, 4),
                                              round(d.cycle_time * p.cycle_factor, 4))))
    return out


def measure_defaults(robot: str, plans: list[EventPlan]) -> dict[str, GaitTiming]:
    """The defaults of every gait the campaign plans use, measured on a system of their
    own: flat floor, the robot model file's physics, no stabiliser (nothing interrupts
    the walks, and no swept physics — a gait's defaults are the gait's, not the cell's)."""
    gaits = sorted({p.gait.gait for p in plans if p.stride_factor is not None})
    if not gaits:
        return {}
    with Rig(robot, "flat", 0.0, "off", GaitConfig(), None) as rig:
        return {g: rig.probe_gait(g) for g in gaits}


def plan_to_dict(p: EventPlan) -> dict[str, Any]:
    d = asdict(p)
    d["offset"] = list(p.offset)
    return d


def plan_from_dict(d: dict[str, Any]) -> EventPlan:
    g = d["gait"]
    return EventPlan(int(d["index"]), int(d["leg"]), float(d["friction"]),
                     (float(d["offset"][0]), float(d["offset"][1])),
                     GaitConfig(g["gait"], g.get("stride"), g.get("cycle_time")),
                     d.get("kind", "protocol"), d.get("stride_factor"), d.get("cycle_factor"))


# --- one event -----------------------------------------------------------------------------


def _series(win: dict[str, Any], t_ref: float) -> dict[str, list[float]]:
    """Roll / pitch (deg) from truth and from the monitor (IMU), decimated, t rel. t_ref."""
    out: dict[str, list[float]] = {"t": [], "roll": [], "pitch": [], "t_imu": [],
                                   "roll_imu": [], "pitch_imu": []}
    last = -math.inf
    for t, m in win["truth"]:
        if t - last < 1.0 / SERIES_HZ:
            continue
        last = t
        rp = quat_to_rpy(m["quat"])
        out["t"].append(round(t - t_ref, 3))
        out["roll"].append(round(math.degrees(rp[0]), 3))
        out["pitch"].append(round(math.degrees(rp[1]), 3))
    last = -math.inf
    for t, rpy, _c, _v in win["states"]:
        if t - last < 1.0 / SERIES_HZ:
            continue
        last = t
        out["t_imu"].append(round(t - t_ref, 3))
        out["roll_imu"].append(round(math.degrees(rpy[0]), 3))
        out["pitch_imu"].append(round(math.degrees(rpy[1]), 3))
    return out


def _score_window(rig: Rig, win: dict[str, Any], leg: int, slip_from: float,
                  slip_to: float) -> scoring.EventScore | None:
    tr = [(t, m) for t, m in win["truth"] if m.get("feet") is not None]
    if len(tr) < 2:
        return None
    ext = [m.get("external_torque") for _, m in tr]
    return scoring.score_event(
        t_truth=np.array([t for t, _ in tr]),
        position=np.array([m["position"] for _, m in tr]),
        quat=np.array([m["quat"] for _, m in tr]),
        feet=np.array([m["feet"] for _, m in tr]),
        contacts=np.array([m["contacts"] for _, m in tr]),
        foot_speed=np.array([m["foot_speed"] for _, m in tr]),
        overload=np.array([m["overload"] for _, m in tr]),
        leg=leg,
        half_size=[0.5 * v for v in rig.model.masses.body_size],
        slip_from=slip_from,
        slip_to=slip_to,
        rpy_imu=np.array([s[1] for s in win["states"]]).reshape(-1, 3),
        classes=[s[2] for s in win["states"]],
        external_torque=np.array(ext) if all(x is not None for x in ext) else None,
    )


def _score_slip(win: dict[str, Any], leg: int, since: float, until: float
                ) -> scoring.SlipScore:
    tr = win["truth"]
    t = np.array([x[0] for x in tr])
    st = [s for s in win["status"] if s.stance is not None]
    stance = scoring.stance_at(t, np.array([s.recv for s in st]),
                               np.array([s.stance[leg] for s in st], dtype=bool))
    return scoring.score_slip(
        t_truth=t, contact=np.array([m["contacts"][leg] for _, m in tr], dtype=bool),
        stance=stance, speed=np.array([m["foot_speed"][leg] for _, m in tr]),
        state_t=[s[0] for s in win["states"]], violations=[s[3] for s in win["states"]],
        leg_name=LEG_NAMES[leg], since=since, until=until,
        command_t=[t for t, e in win["events"] if e["event"] == "executing"])


def _on_plate(foot: list[float], centre: list[float], half: float) -> bool:
    return abs(foot[0] - centre[0]) <= half and abs(foot[1] - centre[1]) <= half


def _rel(v: float | None, t_ref: float) -> float | None:
    return None if v is None else v - t_ref


def _class_changes(states: list, t_ref: float) -> list[list]:
    out: list[list] = []
    last = None
    for t, _rpy, c, v in states:
        if c != last:
            out.append([round(t - t_ref, 3), c, v])
            last = c
    return out[:40]


def _stabiliser(events: list[tuple[float, dict]], t_ref: float) -> list[dict[str, Any]]:
    return [{**{k: v for k, v in e.items() if k not in ("v", "path")}, "at_s": t - t_ref}
            for t, e in events]


def _condition(truth: dict[str, Any]) -> dict[str, Any]:
    """The robot as the plate is laid: servos already in alarm, its tilt (deg) — an event
    that begins with the robot failed is not a slip's doing."""
    rp = np.degrees(np.abs(quat_to_rpy(truth["quat"])[:2]))
    return {"overloads": [i for i, v in enumerate(truth["overload"]) if v],
            "tilt_deg": float(np.max(rp)), "contacts": int(sum(truth["contacts"]))}


def _plate_request(plan: EventPlan, plate: str, offset: list[float]) -> dict[str, Any]:
    if plate == "free":
        return {"op": "plate", "leg": plan.leg, "free": True, "floor_friction": plan.friction,
                "offset": offset}
    return {"op": "plate", "leg": plan.leg, "friction": plan.friction, "offset": offset}


def slip_event(rig: Rig, plan: EventPlan, observe_cycles: float, plate: str,
               plate_half: float) -> dict[str, Any]:
    """One leg-slip event (module docstring): plate at the next foothold, observe, score."""
    r = rig.r
    rig.restart_gait(plan.gait)
    out: dict[str, Any] = {"index": plan.index, "kind": plan.kind, "leg": plan.leg,
                           "leg_name": LEG_NAMES[plan.leg], "plate": plate,
                           "friction": plan.friction, "offset": list(plan.offset),
                           "gait": asdict(plan.gait)}
    if r.mode() != "walking" and not rig.walk():
        out["error"] = f"could not start walking (gait {r.mode()})"
        with r.lock:
            out["reason"] = r.status.get("reason", "")
        out["reset_after"] = ["could not start walking: robot reset, gait restarted"]
        rig.reset(gait_too=True)
        return out
    try:
        tm = rig.timing()
    except RuntimeError as exc:
        out["error"] = str(exc)
        out["reset_after"] = ["no steady walking: robot reset, gait restarted"]
        rig.reset(gait_too=True)
        return out
    cycle = tm.cycle_time
    out["timing"] = tm.as_dict()
    # At speed: the gait accelerates over one cycle.
    wait_for(lambda: now() - rig.walk_started >= 2.0 * cycle, 3.0 * cycle + 1.0)
    # A lift-off after two whole cycles of uninterrupted walking: the odometry speed over
    # the last then predicts the foothold. A stabiliser pause in them would not, and nor
    # would the cycle after it: the gait resumes from rest and takes a cycle to reach its
    # speed again (a speed measured over that cycle put the plate 12 cm short of the foot).
    t_arm = t_wait = now()
    t_lift = None
    deadline = now() + 6.0 * cycle + 5.0
    while t_lift is None and now() < deadline:
        if not wait_for(lambda after=t_arm: r.liftoff_after(plan.leg, after) is not None,
                        deadline - now(), poll=0.005):
            break
        t = r.liftoff_after(plan.leg, t_arm)
        assert t is not None
        if r.walking_throughout(t - 2.0 * cycle, t):
            t_lift = t
        t_arm = t
    if t_lift is None:
        out["error"] = f"no lift-off of leg {plan.leg} after a cycle of walking ({r.mode()})"
        modes = [s.mode for s in r.statuses(t_wait, now())]
        with r.lock:
            out["reason"] = r.status.get("reason", "")
        out["modes"] = {m: modes.count(m) for m in set(modes)}
        out["stabiliser"] = _stabiliser(r.window(t_wait, now())["events"], t_wait)
        # The experimenter's part: stand the robot up again for the next event.
        out["reset_after"] = ["no clean lift-off: robot reset, gait restarted"]
        rig.reset(gait_too=True)
        return out
    speed = r.odometry_speed(cycle)
    m_lift = r.truth_at(t_lift)
    latest = r.latest_truth()
    assert m_lift is not None and latest is not None and m_lift.get("feet") is not None
    yaw = float(quat_to_rpy(m_lift["quat"])[2])
    foot0 = m_lift["feet"][plan.leg]
    step = speed * cycle
    target = (foot0[0] + step * math.cos(yaw) + plan.offset[0],
              foot0[1] + step * math.sin(yaw) + plan.offset[1])
    cur = latest[1]["feet"][plan.leg]
    off = [max(-1.0, min(1.0, target[0] - cur[0])), max(-1.0, min(1.0, target[1] - cur[1]))]
    t_plate = now()
    rep = rig.control(**_plate_request(plan, plate, off))
    centre = rep["centre"]
    out.update(speed=speed, step=step, plate_centre=centre, plate_latency_s=now() - t_lift,
               plate_reply={k: v for k, v in rep.items() if k not in ("v", "ok", "op")},
               at_plate=_condition(latest[1]))
    # The commanded lift-off leads the physical one (driver, bus, servo lag): look for the
    # touchdown only once the swing is well under way, so the lift-off is not mistaken for it.
    t_look = max(t_plate, t_lift + 0.4 * tm.swing_time)
    got = None
    if wait_for(lambda: r.touchdown_after(plan.leg, t_look) is not None, 2.0 * cycle + 1.0):
        got = r.touchdown_after(plan.leg, t_look)
    t_td = got[0] if got is not None else t_plate
    if got is not None:
        foot = got[1]["feet"][plan.leg]
        where = got[1].get("plate") or centre
        out.update(touchdown_foot=foot, on_plate=_on_plate(foot, where, plate_half),
                   touchdown_s=t_td - t_lift)
    else:
        out.update(on_plate=False, touchdown_s=None)
    t_end = t_td + observe_cycles * cycle
    wait_for(lambda: now() >= t_end, observe_cycles * cycle + 1.0)
    # Park the plate 1 m outward of the leg's side, friction back to the floor's.
    side = 1.0 if LEG_NAMES[plan.leg].endswith("left") else -1.0
    rig.control(op="plate", leg=plan.leg, friction=1.0, offset=[0.0, side])
    win = r.window(t_plate - PRE_S, t_end)
    score_win = r.window(t_plate, t_end)
    others = set()
    for _, m in score_win["truth"]:
        where = m.get("plate") or centre
        for lg in range(N_LEGS):
            if lg != plan.leg and m["contacts"][lg] and m.get("feet") is not None \
                    and _on_plate(m["feet"][lg], where, plate_half):
                others.add(lg)
    out["other_legs_on_plate"] = sorted(others)
    # Control: the same leg's slip in its stance before, on the floor (the gait's own slip).
    pre = r.window(t_lift - tm.stance_time, t_lift)["truth"]
    if len(pre) > 1:
        out["slip_floor_m"] = scoring.slip_distance(
            np.array([t for t, _ in pre]), np.array([m["foot_speed"][plan.leg] for _, m in pre]),
            np.array([m["contacts"][plan.leg] for _, m in pre]))
    sc = _score_window(rig, score_win, plan.leg, t_td, t_td + tm.stance_time)
    out["score"] = sc.as_dict() if sc is not None else None
    if sc is not None:
        for key in ("episodes", "topples"):
            for e in out["score"][key]:
                e["start"] -= t_td
                e["end"] -= t_td
    ss = _score_slip(score_win, plan.leg, t_td, t_end)
    out["slip"] = {**ss.as_dict(), "onset": _rel(ss.onset, t_td),
                   "detected": _rel(ss.detected, t_td),
                   "first_command": _rel(ss.first_command, t_td)}
    out["stabiliser"] = _stabiliser(score_win["events"], t_td)
    out["series"] = _series(win, t_td)
    out["class_changes"] = _class_changes(score_win["states"], t_td)
    # The experimenter's part: right a toppled robot, "replace" overloaded servos.
    last = r.latest_truth()
    reason = []
    if sc is not None and sc.topple:
        reason.append("toppled")
    if last is not None:
        rp = np.degrees(quat_to_rpy(last[1]["quat"])[:2])
        if np.any(np.abs(rp) > UPRIGHT_LIMIT_DEG) and "toppled" not in reason:
            reason.append(f"tilted beyond {UPRIGHT_LIMIT_DEG:g}°")
        if any(last[1]["overload"]):
            reason.append("servo overload latched")
    if reason:
        log.info("event %d: %s: resetting the robot", plan.index, ", ".join(reason))
        rig.reset()
    out["reset_after"] = reason
    r.trim(now() - 30.0)
    return out


# --- one arm ------------------------------------------------------------------------------


def unrun_streak(events: list[dict[str, Any]]) -> int:
    """How many of the latest events in a row could not be run (an error, no score)."""
    n = 0
    for e in reversed(events):
        if e.get("score") is not None or "error" not in e:
            break
        n += 1
    return n


def run_leg_slip(robot: str, stabiliser: str, plans: list[EventPlan], out: Path,
                 observe_cycles: float, tag: str, plate: str = "fixed",
                 sim_args: list[str] | None = None, record: bool = True,
                 defaults: dict[str, GaitTiming] | None = None) -> dict[str, Any]:
    """One arm: the system started once, every planned event in turn. If a service exits
    or the system stops answering, the events done so far are returned with ``error``.

    Campaign plans (stride / cycle factors) are resolved with the gaits' measured
    ``defaults`` (:func:`measure_defaults`; kept in the result as ``gait_defaults``).
    """
    if plate not in PLATES:
        raise ValueError(f"plate: expected one of {PLATES}, got {plate!r}")
    missing = {p.gait.gait for p in plans if p.stride_factor is not None} - set(defaults or {})
    if missing:
        raise ValueError(f"campaign plans need the measured defaults of "
                         f"{', '.join(sorted(missing))}")
    rrd = out / f"{tag}-{stabiliser}.rrd" if record else None
    t0 = time.time()
    events: list[dict[str, Any]] = []
    error = None
    abandoned = None
    with Rig(robot, "plate", 0.0, stabiliser, GaitConfig(), rrd, sim_args) as rig:
        # The plate scene starts with the plate under front_left: park it first.
        rig.control(op="plate", leg=0, friction=1.0, offset=[0.0, 1.0])
        physics = rig.physics()
        half = 0.5 * float(physics["plate"]["size_m"][0])
        plans = resolve(plans, defaults or {})
        for plan in track(plans, len(plans), f"{tag} {stabiliser}", "event"):
            dead = rig.dead()
            if dead:
                error = f"service(s) exited: {', '.join(dead)}"
                break
            try:
                ev = slip_event(rig, plan, observe_cycles, plate, half)
            except RuntimeError as exc:  # the system stopped answering: keep what was done
                error = f"event {plan.index}: {exc}"
                break
            sc = ev.get("score") or {}
            sl = ev.get("slip") or {}
            log.info("%s %s event %d leg %s μ %.2f: on plate %s, slip %.3f m, overloads %s, "
                     "topple %s, lost stability %s, slip detected %s, stabiliser %s", tag,
                     stabiliser, plan.index, LEG_NAMES[plan.leg], plan.friction,
                     ev.get("on_plate"), sc.get("slip_m", math.nan), sc.get("overloads"),
                     sc.get("topple"), sc.get("lost_static_stability"),
                     sl.get("detection_latency"),
                     [e["event"] for e in ev.get("stabiliser", [])] or "-")
            events.append(ev)
            unrun = unrun_streak(events)
            if unrun >= ABANDON_AFTER and len(events) < len(plans):
                abandoned = (f"{unrun} events in a row could not be run "
                             f"({events[-1]['error']}): the arm stopped")
                events += [{"index": p.index, "kind": p.kind, "leg": p.leg,
                            "leg_name": LEG_NAMES[p.leg], "plate": plate,
                            "friction": p.friction, "offset": list(p.offset),
                            "gait": asdict(p.gait), "error": "not run: the arm stopped"}
                           for p in plans[len(events):]]
                log.warning("%s %s: %s", tag, stabiliser, abandoned)
                break
    if error is not None:
        log.error("%s %s: %s (stopped after %d of %d events)", tag, stabiliser, error,
                  len(events), len(plans))
    return {"robot": robot, "stabiliser": stabiliser, "plate": plate, "events": events,
            "error": error, "abandoned": abandoned,
            "plans": [plan_to_dict(p) for p in plans], "physics": physics,
            "gait_defaults": {g: d.as_dict() for g, d in (defaults or {}).items()},
            "wall_s": time.time() - t0, "recording": rrd.name if rrd is not None else None,
            "observe_cycles": observe_cycles, "started": time.strftime("%Y-%m-%d %H:%M:%S")}
