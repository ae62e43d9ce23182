"""The gait generator's work per tick on each scene, in process (terrain footholds on).

The MuJoCo robot walked by the GaitGenerator as the gait service walks it (terrain-aware
footholds, the ground observed from the measured tips and the IMU every tick), without
the bus or Zenoh; timed is the generator's own work per 20 ms tick: ``tick`` plus
``observe_ground``, wall clock, the simulator's steps left out. Reported per scene:
p50 / p90 / p99 / max in ms and the ticks over 20 ms (the service's period: such a tick
makes the service skip periods).

``--code LABEL=DIR`` (repeatable) times the generator of another checkout (``git archive
COMMIT | tar -x -C DIR``) in turn with this one, each in its own process, on the same
walks (its own simulator and generator modules).

Usage: ``hexapod bench gait [--robot R] [--scenes flat slope:20 rough step]
[--seconds S] [--code LABEL=DIR ...]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PERIOD = 0.02


def measure(robot: str, scene: str, seconds: float) -> dict:
    """Runs inside the checkout whose modules are first on ``sys.path``."""
    from dataclasses import replace

    import numpy as np

    from common.kinematics import tips_in_body
    from common.model import N_JOINTS, load_model
    from common.rotations import quat_to_rpy
    from services.gait.generator import GaitGenerator
    from services.gait.params import default_params
    from services.sim.physics import SimRobot

    name, _, arg = scene.partition(":")
    model = load_model(robot)
    sim = SimRobot(model, scene=name, slope_deg=float(arg or 0.0), slope_length=1.2,
                   terrain_seed=1)
    gen = GaitGenerator(model, params=replace(default_params(model), terrain=True))
    gen.set_goal(100.0, 0.0)
    steps = int(round(PERIOD / sim.dt))
    work = []
    for _ in range(int(seconds / PERIOD)):
        t0 = time.perf_counter()
        out = gen.tick(PERIOD)
        spent = time.perf_counter() - t0
        for j in range(N_JOINTS):
            sim.servo_set_goal(j, float(out.joints[j]))
        sim.step(steps)
        tips = tips_in_body(model, sim.joints())
        rpy = np.asarray(quat_to_rpy(np.asarray(sim.imu_quaternion())))
        t0 = time.perf_counter()
        gen.observe_ground(tips, rpy, out.stance)
        work.append(spent + time.perf_counter() - t0)
    ms = np.asarray(work) * 1e3
    return {"scene": scene, "ticks": len(ms),
            "ms": np.percentile(ms, [50, 90, 99, 100]).round(2).tolist(),
            "over": int(np.sum(ms > PERIOD * 1e3)),
            "reached_x": round(float(sim.truth()["position"][0]), 2)}


def _run(code: Path, robot: str, scene: str, seconds: float) -> dict:
    env = dict(os.environ, PYTHONPATH=str(code))
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--worker", str(code), "--robot",
         robot, "--scenes", scene, "--seconds", str(seconds)],
        env=env, cwd=code, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{code}: {scene}: {out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="phantomx")
    p.add_argument("--scenes", nargs="+", default=["flat", "slope:20", "rough", "step"])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--code", action="append", default=[], metavar="LABEL=DIR")
    p.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if not args.seconds > 0:
        p.error("--seconds must be positive")
    if args.worker is not None:
        sys.path.insert(0, str(args.worker))
        import logging

        logging.disable(logging.WARNING)  # the generator's reach warnings
        print(json.dumps(measure(args.robot, args.scenes[0], args.seconds)))
        return 0
    codes = [("new", REPO)]
    for spec in args.code:
        label, sep, path = spec.partition("=")
        if not sep or not Path(path).is_dir():
            p.error(f"--code: expected LABEL=DIR with an existing directory, got {spec!r}")
        codes.append((label, Path(path).resolve()))
    print(f"gait generator work per {PERIOD * 1e3:g} ms tick, {args.robot}, "
          f"{args.seconds:g} s per scene (sim time), load {os.getloadavg()[0]:.1f}")
    print("| scene | code | p50 / p90 / p99 / max ms | ticks over the period | reached x m |")
    print("|---|---|---|---|---|")
    for scene in args.scenes:
        for label, code in codes:
            r = _run(code, args.robot, scene, args.seconds)
            print(f"| {scene} | {label} | {' / '.join(f'{v:g}' for v in r['ms'])} | "
                  f"{r['over']} of {r['ticks']} | {r['reached_x']:.2f} |", flush=True)
    print(f"load at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
