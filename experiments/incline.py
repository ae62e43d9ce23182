"""The inclination experiment of thesis §9.2: the standard robot walks from flat ground
onto a slope with the task "keep the body level"; body pitch over time, per angle."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.rotations import quat_to_rpy
from experiments import gaitinfo, scoring
from experiments.rig import GaitConfig, Rig, now, walk_until_stalled

SLOPE_WALK = 2.0  # m the incline run walks (from flat ground onto the slope)
SERIES_HZ = 25.0


def run_incline(robot: str, stabiliser: str, angle: float, out: Path,
                distance: float = SLOPE_WALK, sim_args: list[str] | None = None
                ) -> dict[str, Any]:
    rrd = out / f"incline-{stabiliser}-{angle:g}.rrd"
    t0 = time.time()
    with Rig(robot, "slope", angle, stabiliser, GaitConfig(), rrd, sim_args) as rig:
        st = rig.control(op="status")
        physics = dict(st.get("physics") or {})
        slope_start = float(st["slope_start"])
        r = rig.r
        t_start = now()
        rig.walk(distance)
        tm = rig.timing(min_cycles=2.0)  # a whole steady cycle: the commanded stride
        # Until the gait idles at the goal, the time-out (3× the measured walking time), or
        # no progress for rig.STALL_S (e.g. recoveries that keep the gait from advancing).
        budget = 20.0 + 3.0 * distance / max(tm.speed, 0.02)
        t_end, stalled = walk_until_stalled(r, t_start, budget - (now() - t_start))
        win = r.window(t_start, t_end)
    tr = [(t, m) for t, m in win["truth"]]
    t = np.array([x[0] for x in tr]) - t_start
    pos = np.array([m["position"] for _, m in tr]).reshape(-1, 3)
    rp = np.degrees(quat_to_rpy(np.array([m["quat"] for _, m in tr]).reshape(-1, 4))[:, :2])
    feet = [m.get("feet") for _, m in tr]
    feet_x = np.array([min(f[0] for f in fs) if fs else m["position"][0]
                       for fs, (_, m) in zip(feet, tr, strict=True)])
    on_slope = feet_x > slope_start  # every foot beyond the start of the incline
    # The swing's apex on the flat floor before the slope (the gait's step height, seen).
    apex: list[float] = []
    flat = [(fs, m["contacts"]) for fs, (_, m) in zip(feet, tr, strict=True)
            if fs and max(f[0] for f in fs) < slope_start]
    for leg in range(6):
        apex += gaitinfo.swing_apexes([fs[leg][2] for fs, _ in flat], [c[leg] for _, c in flat])
    st_t = np.array([s[0] for s in win["states"]]) - t_start
    st_pitch = np.degrees(np.array([s[1][1] for s in win["states"]]))
    st_x = np.interp(st_t, t, pos[:, 0]) if len(t) else np.zeros(0)
    feet_on = np.interp(st_t, t, on_slope.astype(float)) > 0.5 if len(t) else np.zeros(0, bool)
    classes: dict[str, int] = {}
    for s in win["states"]:
        classes[s[2]] = classes.get(s[2], 0) + 1
    dec = max(1, int(len(t) / (SERIES_HZ * max(t[-1], 1.0)))) if len(t) else 1
    return {
        "robot": robot, "stabiliser": stabiliser, "slope_deg": angle,
        "slope_start": slope_start, "distance_goal": distance, "stalled": stalled,
        "budget_s": budget, "physics": physics, "timing": tm.as_dict(),
        "swing_apex_m": float(np.median(apex)) if apex else None,
        "reached_x": float(pos[-1, 0]) if len(pos) else math.nan,
        "duration_s": float(t[-1]) if len(t) else 0.0,
        "on_slope_s": float(np.sum(np.diff(t)[on_slope[1:]])) if len(t) > 1 else 0.0,
        "sigma_pitch_truth_deg": scoring.sigma_about_zero(rp[:, 1]),
        "sigma_pitch_imu_deg": scoring.sigma_about_zero(st_pitch),
        "sigma_pitch_truth_on_slope_deg": scoring.sigma_about_zero(rp[on_slope, 1]),
        "sigma_pitch_imu_on_slope_deg": scoring.sigma_about_zero(st_pitch[feet_on]),
        "mean_pitch_on_slope_deg": float(np.mean(rp[on_slope, 1])) if np.any(on_slope)
        else math.nan,
        "max_abs_pitch_deg": float(np.max(np.abs(rp[:, 1]))) if len(rp) else math.nan,
        "sigma_roll_truth_deg": scoring.sigma_about_zero(rp[:, 0]),
        "classes": classes,
        "stabiliser_events": [{**{k: v for k, v in e.items() if k not in ("v", "path")},
                               "at_s": tt - t_start} for tt, e in win["events"]],
        "series": {"t": [round(float(v), 3) for v in t[::dec]],
                   "x": [round(float(v), 4) for v in pos[::dec, 0]],
                   "pitch": [round(float(v), 3) for v in rp[::dec, 1]],
                   "t_imu": [round(float(v), 3) for v in st_t[::dec]],
                   "x_imu": [round(float(v), 4) for v in st_x[::dec]],
                   "pitch_imu": [round(float(v), 3) for v in st_pitch[::dec]]},
        "recording": rrd.name, "wall_s": time.time() - t0,
    }
