"""Slip detector: latency after a slip's true onset and false alarms in normal walking.

Run: ``hexapod bench slip [--robot R ...] [--seeds N] [--walk-s S] [--record DIR]``.

Uses the in-process rig (benchmarks/slip_rig.py: the MuJoCo robot walked by the
GaitGenerator, servo positions quantised to AX ticks) and the monitor's detector
(services/monitor/slip.py) fed exactly as the monitor feeds it: FK tips of the measured
joints and the gait's stance legs.

* Slips: for every leg and seed, the low-friction plate (μ 0.05) is laid where the leg
  lands next. True onset: the first truth sample where that foot is in contact, in the
  gait's stance and moving faster than 0.05 m/s over ground, in a contact run in which
  it slides at least 10 mm (a foot already sliding when the gait puts it down is in
  its swing until then: a scuff, not a slip). Latency: first detection of that leg
  after the plate was laid, minus the onset.
* False alarms: in ``--walk-s`` seconds of walking with each gait (no plate), a
  detection whose foot moved no faster than 0.05 m/s in the truth within 100 ms before
  to 50 ms after it. Every verdict is counted as well: a foot that really skids in normal
  walking (feet hopping under a payload at Compliance Slope 32) is no false alarm, but a
  stabiliser would be called to it.

``--record DIR`` also writes the recordings the tests replay (tests/data/slips/).
Prints a Markdown table (p50 / p90 / max latency, false alarms per minute).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.slip_rig import PlateAt, Recording, SlipRig  # noqa: E402
from common.kinematics import tips_in_body  # noqa: E402
from common.model import load_model  # noqa: E402
from services.monitor.logic import StateMonitor  # noqa: E402
from services.monitor.slip import SlipDetector, SlipParams  # noqa: E402

ONSET_SPEED = 0.05  # m/s (the definition of a slip in sim/truth)
ONSET_SLIDE = 0.010  # m a contact run must slide to count as a slip


def detect(rec: Recording, params: SlipParams | None = None,
           cost: list[float] | None = None) -> np.ndarray:
    """(n, 6) bool: the detector's verdict per state, fed as the monitor feeds it (tips
    and quaternions as Python lists, as the monitor has them); ``cost`` collects the
    seconds of each call."""
    model = load_model(rec.robot)
    tips = tips_in_body(model, rec.joints).tolist()
    quats = rec.quat.tolist()
    stance = rec.stance.tolist()
    det = SlipDetector(params or SlipParams())
    out = np.zeros((len(rec.t), 6), dtype=bool)
    clock = time.perf_counter
    for k in range(len(rec.t)):
        t0 = clock()
        out[k] = det.update(float(rec.t[k]), tips[k], stance[k], quats[k])[0]
        if cost is not None:
            cost.append(clock() - t0)
    return out


def true_onset(rec: Recording, leg: int, after: float) -> float | None:
    dt = np.diff(rec.t, prepend=rec.t[0])
    down = rec.contacts[:, leg] & rec.stance[:, leg]
    moving = down & (rec.foot_speed[:, leg] > ONSET_SPEED) & (rec.t >= after)
    for k in np.flatnonzero(moving):
        e = k
        while e < len(down) and down[e]:
            e += 1
        if float(np.sum(rec.foot_speed[k:e, leg] * dt[k:e])) >= ONSET_SLIDE:
            return float(rec.t[k])
    return None


def latency(rec: Recording, slipping: np.ndarray) -> float | None:
    """Detection time minus true onset for the plate leg (None: no onset or missed)."""
    leg = rec.plate_leg
    onset = true_onset(rec, leg, rec.plate_at)
    hit = np.flatnonzero(slipping[:, leg] & (rec.t > rec.plate_at))
    if onset is None or not len(hit):
        return None
    return float(rec.t[hit[0]]) - onset


def false_alarms(rec: Recording, slipping: np.ndarray, t_from: float = 1.0,
                 t_to: float = np.inf) -> list[tuple[int, float]]:
    out = []
    for leg in range(6):
        starts = np.flatnonzero(slipping[1:, leg] & ~slipping[:-1, leg]) + 1
        for k in starts:
            t = float(rec.t[k])
            if not t_from <= t <= t_to or (rec.plate_leg == leg and t >= rec.plate_at):
                continue
            near = (rec.t >= t - 0.1) & (rec.t <= t + 0.05)
            if rec.foot_speed[near, leg].max() < ONSET_SPEED:
                out.append((leg, t))
    return out


def verdicts(slipping: np.ndarray, t: np.ndarray, t_from: float = 1.0) -> int:
    """Every start of a ``slip.<leg>`` verdict after ``t_from``, false or not (in normal
    walking: how often a stabiliser would be called to a foot that skids)."""
    starts = slipping[1:] & ~slipping[:-1] & (t[1:, None] >= t_from)
    return int(np.sum(starts))


def saturations(rec: Recording, t_from: float = 1.0) -> int:
    """How often the monitor would call a servo at its Torque Limit in this walk (starts of
    a ``servo.<id>.saturated`` violation), fed the recorded loads as the monitor is."""
    mon = StateMonitor(load_model(rec.robot))
    n, before = 0, set()
    for k in range(len(rec.t)):
        now = set(mon.saturation_violations({"t": float(rec.t[k]),
                                             "load": rec.load[k].tolist()}))
        if rec.t[k] >= t_from:
            n += len(now - before)
        before = now
    return n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hexapod bench slip", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", action="append", default=None)
    p.add_argument("--seeds", type=int, default=3, help="slips per leg and robot")
    p.add_argument("--walk-s", type=float, default=60.0, help="s of walking per gait")
    p.add_argument("--gait", action="append", default=None)
    p.add_argument("--record", type=Path, default=None, help="write recordings here")
    p.add_argument("--compliance-slope", type=int, default=None, help="as hexapod sim's")
    p.add_argument("--payload-kg", type=float, default=None, help="as hexapod sim's")
    args = p.parse_args(argv)
    if args.seeds < 1 or args.walk_s <= 2.0:
        p.error("--seeds ≥ 1, --walk-s > 2")
    robots = args.robot or ["phantomx_long", "phantomx"]
    from services.sim.physics import Overrides

    try:  # the simulator's own checks of the flags
        sim_kwargs = {"overrides": Overrides(compliance_slope=args.compliance_slope,
                                             payload_kg=args.payload_kg)}
    except ValueError as exc:
        p.error(str(exc))
    gaits = args.gait or ["tripod", "ripple", "wave"]
    if args.record:
        args.record.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print(f"\nSlip detector ({SlipParams()}), in-process rig\n")
    print(f"compliance slope {args.compliance_slope or 'of the model file'}, payload "
          f"{args.payload_kg or 0:g} kg\n")
    print("| robot | slips | detected | latency p50 / p90 / max (ms) | gait | false alarms "
          "/ min | every slip verdict / min | walked s | at the Torque Limit "
          "(servo.<id>.saturated) / min |")
    print("|---|---|---|---|---|---|---|---|---|")
    costs: list[float] = []
    for robot in robots:
        lat: list[float] = []
        n_slips = 0
        for seed in range(args.seeds):
            for leg in range(6):
                rig = SlipRig(robot, seed=seed, sim_kwargs=sim_kwargs)
                rec = rig.walk(6.5, plate=PlateAt(leg=leg, after_s=2.5 + 0.37 * seed))
                n_slips += true_onset(rec, leg, rec.plate_at) is not None
                v = latency(rec, detect(rec))
                if v is not None:
                    lat.append(v)
                if args.record and seed == 0:
                    rec.save(args.record / f"{robot}-plate-{leg}.npz")
        q = np.percentile(lat, [50, 90, 100]) * 1e3 if lat else [np.nan] * 3
        first = True
        for gait in gaits:
            rig = SlipRig(robot, gait=gait, sim_kwargs=sim_kwargs)
            rec = rig.walk(args.walk_s)
            cost: list[float] = []
            slipping = detect(rec, cost=cost)
            costs.extend(cost)
            fa = false_alarms(rec, slipping)
            every = verdicts(slipping, rec.t)
            sat = saturations(rec)
            if args.record and gait == "tripod":
                rec.save(args.record / f"{robot}-walk-{gait}.npz")
            head = (f"| {robot} | {n_slips} | {len(lat)} | {q[0]:.0f} / {q[1]:.0f} / {q[2]:.0f} "
                    if first else "| | | | ")
            first = False
            print(f"{head}| {gait} | {60.0 * len(fa) / (args.walk_s - 1.0):.2f} "
                  f"({len(fa)}) | {60.0 * every / (args.walk_s - 1.0):.2f} ({every}) | "
                  f"{args.walk_s - 1.0:.0f} | "
                  f"{60.0 * sat / (args.walk_s - 1.0):.2f} ({sat}) |", flush=True)
    print(f"\ndetector cost per state (normal walking, Python floats): median "
          f"{np.median(costs) * 1e6:.0f} µs, p99 {np.percentile(costs, 99) * 1e6:.0f} µs over "
          f"{len(costs)} states")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
