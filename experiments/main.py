"""``hexapod experiment``: the experiments of thesis §9, run against the whole system.

The harness is a *client* of the distributed system, like the demo: it starts the
one-box system (tools.launcher — router, sim, driver, kinematics, monitor, gait,
stabiliser on or off, telemetry recording) and talks to it over Zenoh only
(experiments.rig). The services are black boxes; the gait's timing is measured from
its status and the physics in force read from the simulator's status, which every
results file carries (``physics``).

Subcommands::

    leg-slip     §9.2's second series (experiments.legslip): each leg in turn steps onto
                 the low-friction plate (Tables 9.1, 9.2, Fig. 9.5); ``--events N``: a
                 randomised campaign instead, with 95 % confidence intervals.
    incline      §9.2's first series (experiments.incline): body pitch walking onto a slope.
    terrain      every terrain scene once (experiments.terrain): slopes onto and off
                 again, rough ground, a step; reach, tilt, losses, recoveries per scene.
    sensitivity  the protocol and a short campaign over the grid of unsourced physics
                 (experiments.grid: plate × overload time × compliance slope × payload),
                 both arms, one file per cell and arm, resumable.
    all          every table and figure into docs/results/ and docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import tempfile
from pathlib import Path
from typing import Any

from common.model import N_LEGS
from common.paths import checkout_root, robot_help, var_dir
from common.runtime import setup_logging
from experiments import grid, legslip, report, sensitivity
from experiments.incline import SLOPE_WALK, run_incline
from experiments.results import load_results, store_result
from tools.launcher import REPO, SIM_PHYSICS_FLAGS, sim_physics_args

log = logging.getLogger("experiment")
EXPERIMENTS = var_dir() / "experiments"
# `all` regenerates a checkout's docs; an installed package keeps them under var/.
_CHECKOUT = checkout_root()
DOCS = _CHECKOUT / "docs" if _CHECKOUT is not None else EXPERIMENTS / "all"


def _arms(value: str) -> list[str]:
    return ["off", "on"] if value == "both" else [value]


def _command(argv: list[str]) -> str:
    return ("hexapod experiment " + " ".join(argv)).replace(f"{REPO}/", "")


def _sim_args(args: argparse.Namespace) -> list[str]:
    return sim_physics_args({k: getattr(args, k, None) for k in SIM_PHYSICS_FLAGS})


def _write_report(out: Path, results: dict[str, Any]) -> None:
    try:
        report.write_report(out, results)
    except Exception:  # the data is safe; `hexapod experiment all --report-only` redoes it
        log.exception("report.md not written (the results are)")


def cmd_leg_slip(args: argparse.Namespace, argv: list[str]) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.events is not None:
        plans = legslip.campaign_plans(args.events, args.seed)
        section, tag = "campaign", f"campaign-{args.robot}"
    else:
        legs = args.legs if args.legs is not None else list(range(N_LEGS))
        plans = legslip.protocol_plans(args.repeats, args.friction, legs)
        section, tag = "leg_slip", "leg-slip"
    # Both arms run exactly the same events: the same measured gait defaults.
    defaults = legslip.measure_defaults(args.robot, plans)
    results: dict[str, Any] = {}
    failed = []
    for arm in _arms(args.stabiliser):
        res = legslip.run_leg_slip(args.robot, arm, plans, out, args.observe_cycles, tag,
                                   plate=args.plate, sim_args=_sim_args(args),
                                   defaults=defaults)
        res.update(command=_command(argv), seed=args.seed if args.events is not None else None)
        results = store_result(out, ("campaign", args.robot, arm) if section == "campaign"
                               else (section, arm), res)
        if res.get("error"):
            failed.append(arm)
    _write_report(out, results)
    print(f"experiment leg-slip: report in {out / 'report.md'}"
          + (f" (arm(s) {', '.join(failed)} stopped early)" if failed else ""), flush=True)
    return 1 if failed else 0


def cmd_incline(args: argparse.Namespace, argv: list[str]) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {}
    for arm in _arms(args.stabiliser):
        for angle in args.slope_deg:
            res = run_incline(args.robot, arm, angle, out, args.distance, _sim_args(args))
            res["command"] = _command(argv)
            log.info("incline %s %g°: σpitch %.2f° (on the slope %.2f°), reached x %.2f m",
                     arm, angle, res["sigma_pitch_truth_deg"],
                     res["sigma_pitch_truth_on_slope_deg"], res["reached_x"])
            results = store_result(out, ("incline", arm, f"{angle:g}"), res)
    _write_report(out, results)
    print(f"experiment incline: report in {out / 'report.md'}", flush=True)
    return 0


def cmd_terrain(args: argparse.Namespace, argv: list[str]) -> int:
    from experiments import terrain

    try:
        for spec in args.scenes:
            terrain.parse_scene(spec)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    results = terrain.run_all(args.robot, args.stabiliser, args.scenes, Path(args.out),
                              args.terrain_seed, _sim_args(args), _command(argv))
    print(terrain.table(results), flush=True)
    print(f"experiment terrain: {Path(args.out) / f'terrain-{args.robot}.md'}", flush=True)
    return 1 if any(r.get("error") for r in results) else 0


def cmd_sensitivity(args: argparse.Namespace, argv: list[str]) -> int:
    out = Path(args.out)
    cells_spec = args.cells if args.cells is not None else (
        sensitivity.QUICK_CELLS if args.quick else None)
    try:
        cells = grid.select(cells_spec)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    repeats = 1 if args.repeats is None else args.repeats
    campaign = 0 if args.quick and args.campaign is None else (
        sensitivity.DEFAULT_CAMPAIGN if args.campaign is None else args.campaign)
    legs = args.legs if args.legs is not None else list(range(N_LEGS))
    settings = sensitivity.settings_of(args.robot, repeats, legs, campaign, args.seed,
                                       args.friction, args.observe_cycles)
    log.info("sensitivity: %d cell(s) × %s, %d protocol + %d campaign event(s) each",
             len(cells), "/".join(_arms(args.stabiliser)), repeats * len(legs), campaign)
    sensitivity.run_grid(out, cells, _arms(args.stabiliser), settings, args.force,
                         _command(argv))
    _write_report(out, load_results(out))
    print(f"experiment sensitivity: report in {out / 'report.md'}", flush=True)
    return 0


def all_plan(quick: bool) -> dict[str, Any]:
    """The runs behind docs/RESULTS.md: the published campaign, or a short version of it."""
    if quick:
        sens = ["sensitivity", "--robot", "phantomx_long", "--quick"]
        slip = ["leg-slip", "--robot", "phantomx_long", "--stabiliser", "both", "--repeats", "1"]
        camp = ["leg-slip", "--robot", "phantomx_long", "--stabiliser", "both", "--events", "4",
                "--seed", "1"]
        inc = ["incline", "--robot", "phantomx", "--stabiliser", "both", "--slope-deg", "10"]
        return {"commands": [sens, slip, camp, inc], "quick": quick}
    sens = ["sensitivity", "--robot", "phantomx_long"]
    slip = ["leg-slip", "--robot", "phantomx_long", "--stabiliser", "both", "--repeats", "3"]
    camps = [["leg-slip", "--robot", robot, "--stabiliser", "both", "--events", "100",
              "--seed", "1"] for robot in ("phantomx_long", "phantomx")]
    inc = ["incline", "--robot", "phantomx", "--stabiliser", "both", "--slope-deg", "5",
           "10", "15", "20"]
    return {"commands": [sens, slip, *camps, inc], "quick": quick}


def cmd_all(args: argparse.Namespace, argv: list[str]) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = all_plan(args.quick)
    for cmd in [] if args.report_only else plan["commands"]:
        sub = [*cmd, "--out", str(out)]
        log.info("all: %s", _command(sub))
        rc = main(sub)
        if rc:
            return rc
    results = load_results(out)
    report.write_report(out, results)
    report.write_results_md(Path(args.results_md), out, results, plan, all_plan(False),
                            _command([a for a in argv if a != "--report-only"]))
    print(f"experiment all: {args.results_md} and {out}/", flush=True)
    return 0


def _physics_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("physics of the simulated robot (hexapod sim's flags; default: "
                             "the robot model file's)")
    g.add_argument("--overload-time", type=float, default=None, metavar="S")
    g.add_argument("--compliance-slope", type=int, default=None, metavar="N")
    g.add_argument("--payload-kg", type=float, default=None, metavar="KG")
    g.add_argument("--floor-friction", type=float, default=None, metavar="MU")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hexapod experiment", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--log-level", default=os.environ.get("HEXAPOD_LOG", "INFO"),
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = p.add_subparsers(dest="what", required=True)
    ls = sub.add_parser("leg-slip", help="§9.2 leg-slip experiment (Tables 9.1, 9.2, Fig. 9.5)")
    ls.add_argument("--robot", default="phantomx_long", help=robot_help())
    ls.add_argument("--stabiliser", choices=["on", "off", "both"], default="both")
    ls.add_argument("--events", type=int, default=None,
                    help="a randomised campaign of N events instead of the protocol")
    ls.add_argument("--seed", type=int, default=1, help="the campaign's random draws")
    ls.add_argument("--repeats", type=int, default=3, help="protocol: events per leg (§9.2: 3)")
    ls.add_argument("--legs", type=int, nargs="+", default=None, choices=range(N_LEGS),
                    help="protocol: these legs only (default all six, front-left first)")
    ls.add_argument("--friction", type=float, default=legslip.PLATE_FRICTION,
                    help=f"protocol: μ of the plate's low-friction interface (default "
                         f"{legslip.PLATE_FRICTION})")
    ls.add_argument("--plate", choices=legslip.PLATES, default="fixed",
                    help="fixed: the foot slides on it; free: the foot carries it away")
    ls.add_argument("--observe-cycles", type=float, default=legslip.OBSERVE_CYCLES,
                    help="gait cycles recorded after each touchdown on the plate")
    ls.add_argument("--out", default=str(EXPERIMENTS / "leg-slip"))
    _physics_flags(ls)
    inc = sub.add_parser("incline", help="§9.2 inclination experiment (body pitch per angle)")
    inc.add_argument("--robot", default="phantomx", help=robot_help())
    inc.add_argument("--slope-deg", type=float, nargs="+", default=[10.0])
    inc.add_argument("--stabiliser", choices=["on", "off", "both"], default="both")
    inc.add_argument("--distance", type=float, default=SLOPE_WALK,
                     help="m to walk from the start (the slope begins 0.2 m ahead of the feet)")
    inc.add_argument("--out", default=str(EXPERIMENTS / "incline"))
    _physics_flags(inc)
    te = sub.add_parser("terrain", help="slopes, rough ground and a step, once each")
    te.add_argument("--robot", default="phantomx", help=robot_help())
    te.add_argument("--scenes", nargs="+", default=["slope:20", "rough", "step"],
                    metavar="SCENE", help="slope:DEG (negative: down), rough, step "
                    "(default slope:20 rough step)")
    te.add_argument("--stabiliser", choices=["on", "off"], default="on")
    te.add_argument("--terrain-seed", type=int, default=1, help="the rough field's seed")
    te.add_argument("--out", default=str(EXPERIMENTS / "terrain"))
    _physics_flags(te)
    se = sub.add_parser("sensitivity", help="protocol + campaign over the grid of unsourced "
                        "physics, both arms (one table)")
    se.add_argument("--robot", default="phantomx_long", help=robot_help())
    se.add_argument("--stabiliser", choices=["on", "off", "both"], default="both")
    se.add_argument("--cells", nargs="+", default=None, metavar="P:O:S:M",
                    help="only these cells: plate:overload_s:slope:payload_kg, each a grid "
                         "value or * (e.g. fixed:0.2:16:0 '*:0.1:*:0.5'); default the whole grid")
    se.add_argument("--repeats", type=_positive_int, default=None,
                    help="protocol events per leg (default 1)")
    se.add_argument("--legs", type=int, nargs="+", default=None, choices=range(N_LEGS),
                    help="protocol legs (default all six)")
    se.add_argument("--campaign", type=_positive_int, default=None, metavar="N",
                    help=f"randomised events per cell and arm after the protocol (default "
                         f"{sensitivity.DEFAULT_CAMPAIGN}; 0 with --quick)")
    se.add_argument("--seed", type=int, default=1, help="the campaign's draws (every cell alike)")
    se.add_argument("--friction", type=float, default=legslip.PLATE_FRICTION,
                    help="protocol: μ of the plate's low-friction interface")
    se.add_argument("--observe-cycles", type=float, default=legslip.OBSERVE_CYCLES)
    se.add_argument("--quick", action="store_true",
                    help=f"a short plan: cells {' '.join(sensitivity.QUICK_CELLS)}, one slip "
                         "per leg, no campaign (unless --cells / --repeats / --campaign say "
                         "otherwise)")
    se.add_argument("--force", action="store_true",
                    help="re-run cells already finished with the same settings")
    se.add_argument("--out", default=str(EXPERIMENTS / "sensitivity"))
    al = sub.add_parser("all", help="every table and figure into docs/results/, docs/RESULTS.md")
    al.add_argument("--quick", action="store_true", help="a short run (labelled as such)")
    al.add_argument("--report-only", action="store_true",
                    help="only rewrite the reports from the results already there")
    al.add_argument("--out", default=str(DOCS / "results"))
    al.add_argument("--results-md", default=str(DOCS / "RESULTS.md"))
    return p


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_level, "experiment")
    if args.what == "leg-slip" and args.events is not None and args.events < 1:
        parser.error("--events must be at least 1")
    if args.what == "incline" and any(not 0.0 <= a <= 30.0 for a in args.slope_deg):
        parser.error("--slope-deg: angles within 0..30° (§9.2 uses 5–20°)")
    if args.what == "sensitivity" and args.repeats == 0 and args.campaign == 0:
        parser.error("--repeats 0 and --campaign 0: no events to run")
    # SIGTERM unwinds like Ctrl-C, so the system's processes are stopped (Rig.__exit__).
    signal.signal(signal.SIGTERM, _interrupt)
    # The emulated devices' ptys go into a private run directory unless one is given.
    if "HEXAPOD_RUN_DIR" not in os.environ:
        os.environ["HEXAPOD_RUN_DIR"] = tempfile.mkdtemp(prefix="hexapod-experiment-")
    try:
        if args.what == "leg-slip":
            return cmd_leg_slip(args, argv)
        if args.what == "incline":
            return cmd_incline(args, argv)
        if args.what == "sensitivity":
            return cmd_sensitivity(args, argv)
        if args.what == "terrain":
            return cmd_terrain(args, argv)
        return cmd_all(args, argv)
    except RuntimeError as exc:
        log.error("%s", exc)
        return 1
