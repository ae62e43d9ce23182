"""``hexapod trees``: build and inspect the offline RRT* trees (thesis §8.3).

    hexapod trees build --robot R [--inclinations -20:20:5] [--roll 0] [--nodes 4000]
                        [--roots 4] [--seed S] [--out FILE] [--quiet]
    hexapod trees info FILE [--robot R] [--json]

Inclinations are in degrees, ``start:stop:step`` (both ends included) or a comma list.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from common.model import ModelError, load_model
from common.paths import robot_help


def parse_degrees(spec: str) -> list[float]:
    """``-20:20:5`` → [-20, -15, …, 20]; ``0,5,-5`` → [0, 5, -5]; ``0`` → [0]."""
    text = spec.strip()
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) not in (2, 3):
                raise ValueError
            start, stop = parts[0], parts[1]
            step = parts[2] if len(parts) == 3 else 1.0
            if step <= 0 or stop < start:
                raise ValueError
            n = int(math.floor((stop - start) / step + 1e-9)) + 1
            values = [round(start + i * step, 9) for i in range(n)]
        else:
            values = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"bad inclination list {spec!r}: use start:stop:step (degrees) or a comma list"
        ) from None
    if not values or any(not math.isfinite(v) or abs(v) >= 60 for v in values):
        raise argparse.ArgumentTypeError(f"inclinations must be finite and within ±60°: {spec!r}")
    return values


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hexapod trees", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="grow the RRT* trees of every inclination and save them")
    b.add_argument("--robot", default=os.environ.get("HEXAPOD_ROBOT", "phantomx"),
                   help=robot_help())
    b.add_argument("--inclinations", type=parse_degrees, default=parse_degrees("-20:20:5"),
                   metavar="DEG", help="ground pitch values, degrees (default -20:20:5)")
    b.add_argument("--roll", type=parse_degrees, default=[0.0], metavar="DEG",
                   help="ground roll values, degrees (default 0); the grid is roll × pitch")
    b.add_argument("--nodes", type=int, default=4000,
                   help="nodes per inclination, all its trees combined (default 4000, §8.4.1)")
    b.add_argument("--roots", type=int, default=4, help="trees per inclination (default 4)")
    b.add_argument("--range", type=float, default=None, help="RRT* range, rad")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--out", type=Path, default=None,
                   help="output file (default $HEXAPOD_DATA/trees/R.npz or var/trees/R.npz)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    i = sub.add_parser("info", help="summarise a tree file")
    i.add_argument("file", type=Path)
    i.add_argument("--robot", default=None,
                   help=f"also check the file against this model ({robot_help()})")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def _build(args: argparse.Namespace) -> int:
    from services.stabiliser import trees as tr

    model = load_model(args.robot)
    params_kw: dict[str, Any] = {"nodes": args.nodes, "roots": args.roots}
    if args.range is not None:
        params_kw["range"] = args.range
    params = tr.TreeParams(**params_kw)
    params.validate()
    try:
        deg = tr.reachable_inclinations(
            model, [(r, p) for r in args.roll for p in args.inclinations],
            lambda fmt, *a: print("warning: " + fmt % a, file=sys.stderr))
    except tr.TreeBuildError as exc:
        print(f"hexapod trees build: {exc}", file=sys.stderr)
        return 2
    incl = [(math.radians(r), math.radians(p)) for r, p in deg]
    out = args.out or tr.default_tree_path(model.name)
    print(f"building RRT* trees for {model.name}: {len(incl)} inclinations × "
          f"{params.nodes} nodes, seed {args.seed}", file=sys.stderr)
    trees = tr.build_trees(model, tr.stability_validity(model), incl, params, seed=args.seed,
                          progress=not args.quiet)
    tr.save(trees, out)
    meta = trees.meta
    print(f"wrote {out}: {len(trees)} nodes in {trees.n_trees} trees, "
          f"{meta['build_time_s']:.1f} s ({len(trees) / max(meta['build_time_s'], 1e-9):.0f} "
          "nodes/s)")
    return 0


def format_summary(summary: dict[str, Any]) -> str:
    meta = summary["meta"]
    lines = [
        f"robot            {meta.get('model')}",
        f"geometry hash    {meta.get('geometry_hash')}",
        f"constraints hash {meta.get('constraints_hash')}",
        f"validity         {meta.get('validity')}",
        f"format           {meta.get('format')} v{meta.get('version')}  (ompl {meta.get('ompl')})",
        f"seed             {meta.get('seed')}",
        f"built            {meta.get('built_at')} in {meta.get('build_time_s')} s",
        f"nodes / trees    {summary['nodes']} / {summary['trees']}",
    ]
    planner = meta.get("planner", {})
    if planner:
        lines.append("planner          " + ", ".join(
            f"{k}={planner[k]}" for k in ("name", "range", "resolution", "goal_bias",
                                          "rewire_factor", "roots", "root_sigma")
            if k in planner))
    lines.append("")
    lines.append(f"{'roll°':>6} {'pitch°':>7} {'nodes':>7} {'roots':>5} {'goals':>5} "
                 f"{'depth max':>9} {'mean':>6} {'cost mean':>9} {'max':>6}")
    for row in summary["inclinations"]:
        lines.append(
            f"{row['roll_deg']:>6.1f} {row['pitch_deg']:>7.1f} {row['nodes']:>7} "
            f"{row['roots']:>5} {row['goals_reached']:>5} {row['max_depth']:>9} "
            f"{row['mean_depth']:>6.1f} {row['cost_mean']:>9.3f} {row['cost_max']:>6.3f}")
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    from services.stabiliser import trees as tr

    model = load_model(args.robot) if args.robot else None
    trees = tr.load(args.file, model)
    summary = trees.summary()
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        print(format_summary(summary))
    return 0


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--inclinations -20:20:5`` → ``--inclinations=-20:20:5``: argparse would take a
    value starting with '-' (other than a plain number) for an option."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in ("--inclinations", "--roll"):
            value = next(it, None)
            out.append(a if value is None else f"{a}={value}")
        else:
            out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    raw = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(_join_negative_values(list(raw)))
    from services.stabiliser.trees import TreeBuildError, TreeFileError

    try:
        return _build(args) if args.cmd == "build" else _info(args)
    except (ModelError, TreeFileError, TreeBuildError, ValueError) as exc:
        print(f"hexapod trees {args.cmd}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
