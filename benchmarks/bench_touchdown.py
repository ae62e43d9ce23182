"""Touchdown sensing from the servos: latency and false touchdowns against the sim's contacts.

In process, no bus and no Zenoh: the MuJoCo robot walked by the GaitGenerator with
terrain-aware footholds, the servos polled at 100 Hz (positions quantised to AX ticks),
and services/gait/touchdown.py's TouchdownDetector fed the measured positions and the
goals written, for the legs the gait watches (descending swings); each detection ends
the swing as in the service. Scored per watched descent against ``SimRobot.truth``
contacts:

* latency: detection time − the first truth contact of that foot in the descent;
* false touchdown: a detection while the truth foot is not in contact;
* missed: a descent whose foot touched the ground (truth) before the swing's end but was
  not detected (the swing then ends as planned), split by how far the goal still went
  down after the first contact: ``early`` (≥ EARLY_M: the ground was well above where
  the swing aimed — a step, a bump — the case the detector is for) and ``late`` (the
  ground where planned, met in the last millimetres of the descent; ending the swing
  there changes nothing).

Usage: ``hexapod bench touchdown [--robot R] [--scenes flat step rough slope:20]
[--seconds S]``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from common.kinematics import tips_in_body  # noqa: E402
from common.model import N_JOINTS, N_LEGS, load_model  # noqa: E402
from common.rotations import quat_to_rpy  # noqa: E402
from services.gait.generator import GaitGenerator  # noqa: E402
from services.gait.params import default_params  # noqa: E402
from services.gait.touchdown import TouchdownDetector  # noqa: E402
from services.sim.physics import SimRobot  # noqa: E402

AX_TICK = math.radians(300.0) / 1023.0
GAIT_DT = 0.02
POLLS_PER_TICK = 2  # 100 Hz servo states
EARLY_M = 0.01  # m of goal descent left after the first contact: an early contact


def walk(robot: str, scene: str, seconds: float, seed: int = 1) -> dict:
    name, _, arg = scene.partition(":")
    model = load_model(robot)
    sim = SimRobot(model, scene=name, slope_deg=float(arg or 0.0), slope_length=1.2,
                   terrain_seed=seed)
    gen = GaitGenerator(model, params=replace(default_params(model), terrain=True))
    det = TouchdownDetector()
    gen.set_goal(100.0, 0.0)
    steps = int(round(GAIT_DT / POLLS_PER_TICK / sim.dt))
    # per leg: the open descent (start time, first truth contact) while watched
    open_: list[dict | None] = [None] * N_LEGS
    latencies: list[float] = []
    false_td = missed = early_missed = descents = detected = 0
    for _ in range(int(seconds / GAIT_DT)):
        out = gen.tick(GAIT_DT)
        for j in range(N_JOINTS):
            sim.servo_set_goal(j, float(out.joints[j]))
        goal_tips = tips_in_body(model, out.joints)
        for _ in range(POLLS_PER_TICK):
            sim.step(steps)
            t = sim.time
            q = np.round(sim.joints() / AX_TICK) * AX_TICK
            tips = tips_in_body(model, q)
            contacts = sim.truth()["contacts"]
            watched = gen.watching()
            hits = det.update(t, tips, goal_tips, watched)
            for i in range(N_LEGS):
                d = open_[i]
                if watched[i] and d is None:
                    d = open_[i] = {"first": t if contacts[i] else None,
                                    "z_first": goal_tips[i, 2] if contacts[i] else None}
                    descents += 1
                if d is not None and d["first"] is None and contacts[i]:
                    d["first"], d["z_first"] = t, goal_tips[i, 2]
                if d is not None:
                    d["z_last"] = goal_tips[i, 2]
                if hits[i] and gen.contact(i):
                    detected += 1
                    if not contacts[i]:
                        false_td += 1
                    elif d is not None and d["first"] is not None:
                        latencies.append(t - d["first"])
                    open_[i] = None
                elif d is not None and not watched[i]:  # the swing ended undetected
                    if d["first"] is not None:
                        missed += 1
                        early_missed += d["z_first"] - d["z_last"] >= EARLY_M
                    open_[i] = None
        rpy = np.asarray(quat_to_rpy(np.asarray(sim.imu_quaternion())))
        gen.observe_ground(tips, rpy, out.stance)
    lat = np.asarray(latencies)
    return {"scene": scene, "descents": descents, "detected": detected,
            "false": false_td, "missed": missed, "early_missed": early_missed,
            "latency_ms": (np.percentile(lat * 1e3, [50, 90, 100]).round(1).tolist()
                           if len(lat) else None),
            "reached_x": float(sim.truth()["position"][0])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="phantomx")
    p.add_argument("--scenes", nargs="+", default=["flat", "step", "rough", "slope:20"])
    p.add_argument("--seconds", type=float, default=16.0)
    args = p.parse_args(argv)
    print(f"touchdown sensing, {args.robot}, {args.seconds:g} s per scene (sim time)")
    print("| scene | watched descents | detected | false | missed (truth contact, not "
          f"detected): early (≥ {EARLY_M * 1e3:g} mm of descent left) / late | latency p50 / "
          "p90 / max ms | reached x m |")
    print("|---|---|---|---|---|---|---|")
    for scene in args.scenes:
        t0 = time.perf_counter()
        r = walk(args.robot, scene, args.seconds)
        lat = "–" if r["latency_ms"] is None else " / ".join(f"{v:g}" for v in r["latency_ms"])
        late = r["missed"] - r["early_missed"]
        print(f"| {scene} | {r['descents']} | {r['detected']} | {r['false']} | "
              f"{r['early_missed']} / {late} |"
              f" {lat} | {r['reached_x']:.2f} |  ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
