"""Recovery planning against tree size (thesis fig. 8.2) and the stabiliser's reaction.

Part 1 (planner): for trees of 1k … 20k nodes (level ground), the RRTConnect time from
100 critical states to their nearest node (0.5 s limit), the success rate within the
limit, and the whole plan (nearest neighbour + RRTConnect + tree path). Writes a PNG
like the thesis's fig. 8.2 and prints a Markdown table.

Part 2 (latency): the running system (hexapod up, stabiliser on) shoved N times with a
foot on the metal plate; the stabiliser's own ``executing.latency_s`` is the time from
the critical state's arrival to its first recovery command.

    hexapod bench recovery --robot phantomx --sizes 1000 2000 5000 10000 20000
    hexapod bench recovery --part latency --robot phantomx_long --trials 20
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import stability  # noqa: E402
from common.model import load_model  # noqa: E402
from services.stabiliser import trees as treelib  # noqa: E402
from services.stabiliser.recovery import RecoveryPlanner  # noqa: E402
from services.stabiliser.trees import CRITICAL  # noqa: E402


def critical_states(model, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centre = treelib.c_init(model)
    out: list[np.ndarray] = []
    while len(out) < n:
        x = centre + rng.normal(0.0, 0.12, (4000, 18))
        out.extend(x[stability.classify_configurations(model, x).codes == CRITICAL])
    return np.array(out[:n])


def part_planner(args) -> None:
    model = load_model(args.robot)
    states = critical_states(model, args.states, seed=7)
    rows = []
    for size in args.sizes:
        t0 = time.perf_counter()
        trees = treelib.build_trees(model, treelib.stability_validity(model), [(0.0, 0.0)],
                                    treelib.TreeParams(nodes=size), seed=size, progress=False)
        build_s = time.perf_counter() - t0
        planner = RecoveryPlanner(model, trees)
        connect, total, fallbacks, direct = [], [], 0, 0
        for q in states:
            plan = planner.plan(q, (0.0, 0.0))
            connect.append(plan.plan_s)
            total.append(plan.nn_s + plan.plan_s)
            fallbacks += plan.fallback
            direct += plan.connect_len == 2 and not plan.fallback
        c = np.array(connect)
        rows.append((len(trees), build_s, float(c.mean()), float(np.median(c)),
                     float(np.percentile(c, 99)), 1 - fallbacks / len(states),
                     direct / len(states), float(np.median(total))))
        print(f"{len(trees)} nodes: mean {c.mean() * 1e3:.1f} ms", file=sys.stderr)
    print(f"\n{args.robot}, {len(states)} critical states, level ground\n")
    print("| tree nodes | build s | RRTConnect mean ms | median ms | p99 ms | success ≤ 0.5 s "
          "| direct line | whole plan median ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, b, mean, med, p99, ok, direct, tot in rows:
        print(f"| {n} | {b:.1f} | {mean * 1e3:.2f} | {med * 1e3:.2f} | {p99 * 1e3:.2f} | "
              f"{100 * ok:.0f} % | {100 * direct:.0f} % | {tot * 1e3:.2f} |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot([r[0] for r in rows], [r[2] * 1e3 for r in rows], "o-")
        ax.set_xlabel("nodes in the RRT* trees")
        ax.set_ylabel("mean p_c planning time (ms)")
        ax.set_title(f"fig. 8.2 reproduced ({args.robot}, {len(states)} critical states)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)
        print(f"\nplot: {args.plot}")


def part_latency(args) -> None:
    from common import messages as msg
    from common.keys import Keys
    from common.session import close_quietly, open_session
    from tests.procs import free_port, hexapod

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"HEXAPOD_RUN_DIR": tempfile.mkdtemp()}
    if args.data:
        env["HEXAPOD_DATA"] = args.data
    up = hexapod("up", "--robot", args.robot, "--listen", endpoint, "--telemetry", "",
                 env=env)
    up.wait_for("system up", timeout=1200)
    keys = Keys(args.robot)
    s = open_session(connect=endpoint)
    events: list[dict] = []
    s.declare_subscriber(keys.stabiliser_event,
                         lambda x: events.append(msg.unpack(x.payload.to_bytes())))

    def ctl(**req):
        list(s.get(keys.sim_control, payload=msg.pack(req), timeout=5.0))

    try:
        time.sleep(2.0)
        for k in range(args.trials):
            ctl(op="reset")
            time.sleep(2.0)
            ctl(op="plate", leg=2, friction=0.05)
            time.sleep(1.0)
            # 15, 20, 25 N in turn, alternating sides: how hard a shove must be for the
            # plate foot to slide far enough depends on how it sits, so mix them.
            f = (15.0, 20.0, 25.0)[(k // 2) % 3] * (-1.0 if k % 2 else 1.0)
            ctl(op="push", force=[0.0, f, 0.0], duration=0.4)
            time.sleep(6.0)
    finally:
        close_quietly(s)
        up.stop()
    lat = np.array([e["latency_s"] for e in events if e["event"] == "executing"])
    for e in events:  # what did not go the fast way, and why
        if e["event"] == "planned" and e.get("execution") != "body":
            print(f"planned as {e.get('execution')}: feet-fixed recovery refused: "
                  f"{e.get('body_why')}")
        elif e["event"] == "failed":
            print(f"failed ({e.get('execution')}): {e.get('reason')}; last "
                  f"{e.get('last_class')} {e.get('violations')}")
    rec = [e for e in events if e["event"] == "recovered"]
    crit = [e for e in events if e["event"] == "critical"]
    print(f"\n{args.robot}: {args.trials} shoves, {len(crit)} critical events, "
          f"{len(lat)} recoveries executed, {len(rec)} recovered\n")
    if len(lat):
        print("| reaction latency (critical state → first command) | p50 | p99 | max |")
        print("|---|---:|---:|---:|")
        print(f"| {len(lat)} recoveries | {np.median(lat) * 1e3:.1f} ms | "
              f"{np.percentile(lat, 99) * 1e3:.1f} ms | {lat.max() * 1e3:.1f} ms |")
    if rec:
        r = np.array([e["recovery_s"] for e in rec])
        how = {}
        for e in rec:
            how[e.get("execution", "?")] = how.get(e.get("execution", "?"), 0) + 1
        print(f"\nrecovery time (critical → stable): median {np.median(r):.2f} s, p90 "
              f"{np.percentile(r, 90):.2f} s, max {r.max():.2f} s; within 2 s: "
              f"{int(np.sum(r <= 2.0))}/{len(crit)} critical events; executed as {how}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--part", choices=["planner", "latency"], default="planner")
    p.add_argument("--robot", default="phantomx")
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000, 5000, 10000, 20000])
    p.add_argument("--states", type=int, default=100)
    p.add_argument("--plot", default="docs/fig_8_2.png")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--data", default=os.environ.get("HEXAPOD_DATA"),
                   help="HEXAPOD_DATA for the system's cached trees")
    args = p.parse_args(argv)
    if args.part == "planner":
        part_planner(args)
    else:
        part_latency(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
