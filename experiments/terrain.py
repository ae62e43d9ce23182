"""``hexapod experiment terrain``: the robot walks each terrain scene once, scored on the truth.

Scenes (services/sim/mjcf.py): ``slope:A`` — flat floor, an incline of A degrees (negative:
down) over SLOPE_RUN m of horizontal run, flat ground again at its top (onto the slope
and off it again); ``rough`` — a seeded height field within ±3 cm; ``step`` — 3 cm up,
1 m of plateau, 3 cm down. The gait walks with terrain-aware footholds from the start
(``--level-footholds``: the least-tilt rule and touchdown sensing; a stabiliser would
turn them on at its first hand-over anyway) straight ahead for the scene's distance, or
until it stalls (no rig.STALL_DX of progress in rig.STALL_S).

Per run, from ``sim/truth`` (W) and the monitor's states: distance reached (x of the
body), time, |pitch| and |roll| max and σ about zero (§9.3) — over the whole walk and,
on a slope, from the start of the incline to 1 m past it — losses of static stability
(experiments.scoring: the CoM outside the feet in contact for ≥ 0.1 s, or the body on
the ground, here measured above the ground under the feet), the monitor's classes, the
stabiliser's critical states, recoveries and failures. The model's least tilt for the
slope (the deliberate, relaxed pitch) is reported beside the pitch.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.model import load_model
from common.rotations import quat_to_rpy
from experiments import scoring
from experiments.results import write_json
from experiments.rig import GaitConfig, Rig, now, walk_until_stalled

SLOPE_RUN = 1.2  # m of incline (horizontal) in the slope scenes, then flat again
SLOPE_WINDOW = 1.0  # m past the start of the incline the slope's own figures cover
DISTANCES = {"slope": 2.6, "rough": 2.3, "step": 2.3}  # m walked from the origin
DEFAULT_SCENES = ("slope:5", "slope:10", "slope:15", "slope:20", "slope:25", "slope:-20",
                  "rough", "step")


@dataclass(frozen=True)
class TerrainGait(GaitConfig):
    """The gait with terrain-aware footholds from the start."""

    def args(self) -> list[str]:
        return [*super().args(), "--level-footholds"]


def parse_scene(text: str) -> tuple[str, float]:
    """``slope:20`` → ("slope", 20.0); ``rough`` / ``step`` → (name, 0)."""
    name, _, arg = text.partition(":")
    if name == "slope":
        try:
            angle = float(arg)
        except ValueError:
            raise ValueError(f"scene {text!r}: expected slope:DEGREES") from None
        if not (math.isfinite(angle) and abs(angle) <= 30.0):
            raise ValueError(f"scene {text!r}: a slope within ±30°")
        return name, angle
    if name in ("rough", "step") and not arg:
        return name, 0.0
    raise ValueError(f"scene {text!r}: expected slope:DEGREES, rough or step")


def score_walk(truth: list[tuple[float, dict]], states: list[tuple], events: list[tuple],
               half_size: tuple[float, float, float], start: float, scene: str
               ) -> dict[str, Any]:
    """The figures of one walk (module docstring) from what the rig recorded."""
    t = np.array([x[0] for x in truth], dtype=float)
    if len(t) < 2:
        return {"error": "no ground truth recorded"}
    t = t - t[0]
    pos = np.array([m["position"] for _, m in truth], dtype=float)
    quat = np.array([m["quat"] for _, m in truth], dtype=float)
    feet = np.array([m.get("feet") or [[math.nan] * 3] * 6 for _, m in truth], dtype=float)
    ground = np.array([m.get("ground") or [0.0] * 6 for _, m in truth], dtype=float)
    contacts = np.array([m["contacts"] for _, m in truth], dtype=bool)
    rpy = np.degrees(quat_to_rpy(quat))
    # a foot within SUPPORT_Z_TOL of the ground under it supports too (scoring's rule)
    support = contacts | (np.abs(feet[:, :, 2] - ground) < scoring.SUPPORT_Z_TOL)
    margin = scoring.margins(pos, feet, support)
    body_low = scoring.body_lowest_z(pos, quat, half_size) - np.mean(ground, axis=1)
    losses = scoring.stability_losses(t, margin, body_low)
    out: dict[str, Any] = {
        "reached_x": float(pos[-1, 0]), "duration_s": float(t[-1]),
        "max_abs_pitch_deg": float(np.max(np.abs(rpy[:, 1]))),
        "max_abs_roll_deg": float(np.max(np.abs(rpy[:, 0]))),
        "sigma_pitch_deg": scoring.sigma_about_zero(rpy[:, 1]),
        "sigma_roll_deg": scoring.sigma_about_zero(rpy[:, 0]),
        "losses": len(losses), "loss_kinds": [e.kind for e in losses],
        "com_outside_s": scoring.outside_seconds(t, margin),
    }
    if scene == "slope":
        on = (pos[:, 0] >= start) & (pos[:, 0] <= start + SLOPE_WINDOW)
        out["slope_window_reached"] = bool(np.any(pos[:, 0] >= start + SLOPE_WINDOW))
        if np.any(on):
            out["slope_max_abs_pitch_deg"] = float(np.max(np.abs(rpy[on, 1])))
            out["slope_mean_pitch_deg"] = float(np.mean(rpy[on, 1]))
            out["slope_max_abs_roll_deg"] = float(np.max(np.abs(rpy[on, 0])))
    st_rpy = np.degrees(np.array([s[1][:2] for s in states], dtype=float)).reshape(-1, 2)
    out["sigma_pitch_imu_deg"] = scoring.sigma_about_zero(st_rpy[:, 1])
    out["sigma_roll_imu_deg"] = scoring.sigma_about_zero(st_rpy[:, 0])
    classes: dict[str, int] = {}
    for s in states:
        classes[s[2]] = classes.get(s[2], 0) + 1
    out["classes"] = classes
    kinds: dict[str, int] = {}
    for _, e in events:
        kinds[e["event"]] = kinds.get(e["event"], 0) + 1
    out["critical_states"] = kinds.get("critical", 0)
    out["recoveries"] = kinds.get("recovered", 0)
    out["failed_recoveries"] = kinds.get("failed", 0)
    out["stabiliser_events"] = kinds
    return out


def run_terrain(robot: str, stabiliser: str, scene_spec: str, out: Path,
                terrain_seed: int = 1, sim_args: list[str] | None = None,
                distance: float | None = None) -> dict[str, Any]:
    """One walk over one scene (module docstring)."""
    scene, angle = parse_scene(scene_spec)
    extra = list(sim_args or [])
    if scene == "slope":
        extra += ["--slope-length", f"{SLOPE_RUN:g}"]
    if scene == "rough":
        extra += ["--terrain-seed", str(int(terrain_seed))]
    dist = DISTANCES[scene] if distance is None else float(distance)
    tag = scene_spec.replace(":", "")
    rrd = out / f"terrain-{robot}-{stabiliser}-{tag}.rrd"
    model = load_model(robot)
    t0 = time.time()
    with Rig(robot, scene, angle, stabiliser, TerrainGait(), rrd, extra) as rig:
        st = rig.control(op="status")
        start = float(st["slope_start"])
        r = rig.r
        t_start = now()
        rig.walk(dist)
        t_end, stalled = walk_until_stalled(r, t_start, 30.0 + 4.0 * dist / 0.05)
        win = r.window(t_start, t_end)
        physics = dict(st.get("physics") or {})
        with r.lock:  # how the walk ended, as the gait says (why a stalled walk stopped)
            gait_end = {k: r.status.get(k) for k in ("mode", "reason", "owner")}
    res = score_walk(win["truth"], win["states"], win["events"],
                     tuple(0.5 * v for v in model.masses.body_size), start, scene)
    roll_t, pitch_t = model.terrain.least_tilt(math.radians(angle), 0.0)
    res.update(robot=robot, stabiliser=stabiliser, scene=scene, scene_spec=scene_spec,
               slope_deg=angle, slope_start=start, distance_goal=dist, stalled=stalled,
               least_tilt_deg=math.degrees(abs(pitch_t)),
               pitch_target_deg=max(5.0, math.degrees(abs(pitch_t)) + 2.0),
               terrain_seed=terrain_seed if scene == "rough" else None,
               physics=physics, recording=rrd.name, wall_s=time.time() - t0,
               gait_at_end=gait_end)
    return res


def table(results: list[dict[str, Any]]) -> str:
    """The per-scene table (markdown)."""
    head = ("| robot | scene | reached x m | time s | max abs pitch / roll | σ pitch / roll | "
            "on the slope: max abs pitch (target) | losses | critical | recoveries | failed |"
            " stalled (the gait then) |")
    rows = [head, "|" + "---|" * 12]
    for r in results:
        if r.get("error"):
            rows.append(f"| {r.get('robot')} | {r.get('scene_spec')} | {r['error']} |"
                        + " |" * 9)
            continue
        slope = "–"
        if "slope_max_abs_pitch_deg" in r:
            slope = (f"{r['slope_max_abs_pitch_deg']:.1f}° (≤ {r['pitch_target_deg']:.1f}°)"
                     + ("" if r.get("slope_window_reached") else ", 1 m not reached"))
        rows.append(
            f"| {r['robot']} | {r['scene_spec']} | {r['reached_x']:.2f} | "
            f"{r['duration_s']:.0f} | {r['max_abs_pitch_deg']:.1f}° / "
            f"{r['max_abs_roll_deg']:.1f}° | {r['sigma_pitch_deg']:.2f}° / "
            f"{r['sigma_roll_deg']:.2f}° | {slope} | {r['losses']} | {r['critical_states']} | "
            f"{r['recoveries']} | {r['failed_recoveries']} | {_stalled(r)} |")
    return "\n".join(rows) + "\n"


def _stalled(r: dict[str, Any]) -> str:
    if not r["stalled"]:
        return "no"
    end = r.get("gait_at_end") or {}
    why = ", ".join(str(end[k]) for k in ("mode", "reason") if end.get(k))
    return f"yes ({why})" if why else "yes"


def run_all(robot: str, stabiliser: str, scenes: list[str], out: Path, terrain_seed: int,
            sim_args: list[str] | None, command: str) -> list[dict[str, Any]]:
    """Every scene in turn; ``terrain-<robot>.json`` and ``terrain-<robot>.md`` in ``out``
    rewritten after each."""
    out.mkdir(parents=True, exist_ok=True)
    results: list[dict[str, Any]] = []
    for spec in scenes:
        try:
            res = run_terrain(robot, stabiliser, spec, out, terrain_seed, sim_args)
        except RuntimeError as exc:
            res = {"robot": robot, "scene_spec": spec, "error": str(exc)}
        res["command"] = command
        results.append(res)
        write_json(out / f"terrain-{robot}.json", {"runs": results})
        (out / f"terrain-{robot}.md").write_text(table(results))
    return results
