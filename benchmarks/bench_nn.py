"""Nearest neighbour on the RRT* trees: exact brute force vs LSH (thesis §8.4.1, §2.8).

Run: ``hexapod bench nn [--robot R] [--nodes 4000 20000 100000] [--trees-dir DIR]
[--queries 400] [--grid small|full]``. For each node count it loads
``DIR/{robot}-{nodes}.npz`` (``bench_trees.py --save DIR`` writes them; a missing one is
built here, pitch 0°, 4 roots, seed 0), draws the queries from critical configurations
around c_init (two sets: hit-and-run in C_S, and Gaussian around c_init; another seed
than the trees'), and measures per
method: build time, median time of one query, recall@1 (the exact nearest distance is
found) and the distance ratio d_method / d_exact (mean and max). Prints Markdown tables
and the recommended default: the fastest method that is exact or has recall ≥ 0.99.

A last table measures the default LSH on the clustered synthetic data of
tests/test_nn.py (the figure that test asserts). Timings include the machine's other
load; compare runs on a quiet machine.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from common.model import RobotModel, load_model  # noqa: E402
from common.paths import var_dir  # noqa: E402
from services.stabiliser import trees as tr  # noqa: E402
from services.stabiliser.nn import LSH, ExactNN, LSHStats  # noqa: E402


@dataclass
class Result:
    method: str
    build_s: float
    query_us: float  # median of single queries
    recall: float
    ratio_mean: float
    ratio_max: float
    candidates: float
    fallbacks: int


def timed_queries(nn: ExactNN | LSH, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                     float]:
    idx = np.empty(len(queries), dtype=np.int64)
    dist = np.empty(len(queries))
    times = []
    nn.query(queries[0])  # warm up
    if isinstance(nn, LSH):
        nn.stats = LSHStats()
    for j, q in enumerate(queries):
        t0 = time.perf_counter()
        idx[j], dist[j] = nn.query(q)
        times.append(time.perf_counter() - t0)
    return idx, dist, statistics.median(times)


def evaluate(name: str, nn: ExactNN | LSH, points: np.ndarray, queries: np.ndarray,
             exact_d: np.ndarray) -> Result:
    t0 = time.perf_counter()
    nn.build(points)
    build = time.perf_counter() - t0
    _idx, dist, med = timed_queries(nn, queries)
    ratio = dist / np.maximum(exact_d, 1e-300)
    found = np.abs(dist - exact_d) <= 1e-12 * np.maximum(1.0, exact_d)
    stats = nn.stats if isinstance(nn, LSH) else None
    return Result(name, build, med * 1e6, float(found.mean()), float(ratio.mean()),
                  float(ratio.max()), stats.mean_candidates if stats else float(len(points)),
                  stats.fallbacks if stats else 0)


def lsh_grid(grid: str) -> list[tuple[str, dict]]:
    if grid == "small":
        ps = [(8, 4, 2.0), (8, 4, 1.5), (16, 4, 2.0), (16, 6, 1.5), (32, 6, 2.0), (8, 6, 1.0)]
        hp = [(8, 4), (16, 4), (32, 6), (16, 8)]
    else:
        ps = [(l, k, w) for w in (1.0, 1.5, 2.0, 3.0) for k in (4, 6) for l in (8, 16, 32)]
        hp = [(l, k) for k in (4, 6, 8, 10) for l in (8, 16, 32)]
    out = [(f"lsh p-stable l={l} k={k} w={w}", {"l": l, "k": k, "w": w}) for l, k, w in ps]
    out += [(f"lsh k-bit l={l} k={k}", {"l": l, "k": k, "family": "hyperplane"})
            for l, k in hp]
    return out


def load_or_build(model: RobotModel, nodes: int, directory: Path) -> tr.TreeSet:
    path = directory / f"{model.name}-{nodes}.npz"
    if path.exists():
        return tr.load(path, model)
    print(f"building {path} ({nodes} nodes) ...", file=sys.stderr)
    trees = tr.build_trees(model, tr.stability_validity(model), [(0.0, 0.0)],
                           tr.TreeParams(nodes=nodes), seed=0)
    tr.save(trees, path)
    return trees


def critical_queries(model: RobotModel, trees: tr.TreeSet, n: int, seed: int,
                     kind: str) -> np.ndarray:
    """Critical configurations (eq. 8.1) at the trees' inclination: ``boundary`` from a
    hit-and-run through C_S (far out, near the edge of the stable set), ``near`` from
    N(c_init, 0.1²) (the perturbations a walking robot meets first)."""
    roll, pitch = (float(v) for v in trees.inclinations[0])
    codes_fn = tr.stability_validity(model)(roll, pitch)
    rng = np.random.default_rng(seed)
    centre = trees.c_init[0]
    if kind == "boundary":
        pool = tr.explore_valid_set(codes_fn, centre, tr.TreeParams(), rng).critical
    else:
        cand = centre + 0.1 * rng.standard_normal((20 * n, centre.shape[0]))
        pool = cand[np.asarray(codes_fn(cand)) == tr.CRITICAL]
    return pool[rng.choice(len(pool), min(n, len(pool)), replace=False)]


def table(title: str, results: list[Result]) -> str:
    lines = [f"\n{title}\n",
             "| method | build s | query µs (median) | recall@1 | dist ratio mean | max | "
             "candidates | fallbacks |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        lines.append(f"| {r.method} | {r.build_s:.3f} | {r.query_us:.1f} | {r.recall:.3f} | "
                     f"{r.ratio_mean:.4f} | {r.ratio_max:.3f} | {r.candidates:.0f} | "
                     f"{r.fallbacks} |")
    return "\n".join(lines)


def recommend(results: list[Result]) -> Result:
    ok = [r for r in results if r.recall >= 0.99]
    return min(ok, key=lambda r: r.query_us)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hexapod bench nn", description=__doc__.split("\n")[0])
    p.add_argument("--robot", default="phantomx")
    p.add_argument("--nodes", type=int, nargs="+", default=[4000, 20000, 100000])
    p.add_argument("--trees-dir", type=Path, default=var_dir() / "bench")
    p.add_argument("--queries", type=int, default=400)
    p.add_argument("--grid", choices=["small", "full"], default="small")
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--query-sets", nargs="+", choices=["boundary", "near"],
                   default=["boundary", "near"])
    args = p.parse_args(argv)

    model = load_model(args.robot)
    verdicts = []
    for nodes in args.nodes:
        trees = load_or_build(model, nodes, args.trees_dir)
        pts = trees.nodes[trees.nodes_of(0)]
        for kind in args.query_sets:
            qs = critical_queries(model, trees, args.queries, args.seed, kind)
            exact = ExactNN().build(pts)
            _ei, exact_d = exact.query_many(qs)
            results = [evaluate("exact (brute force, eq. 8.2)", ExactNN(), pts, qs, exact_d)]
            t0 = time.perf_counter()
            exact.query_many(qs)
            batch_us = (time.perf_counter() - t0) / len(qs) * 1e6
            for name, kw in lsh_grid(args.grid):
                results.append(evaluate(name, LSH(**kw), pts, qs, exact_d))
            best = recommend(results)
            verdicts.append((nodes, kind, best))
            print(table(f"{len(pts)} tree nodes ({model.name}, pitch "
                        f"{math.degrees(trees.inclinations[0, 1]):.0f}°), {len(qs)} {kind} "
                        f"critical queries; median NN distance {np.median(exact_d):.3f} rad; "
                        f"exact batched query_many: {batch_us:.1f} µs/query", results))
            print(f"\nrecommended at {len(pts)} nodes, {kind} queries: {best.method} "
                  f"({best.query_us:.1f} µs, recall {best.recall:.3f})")

    from tests.test_nn import clustered

    pts, qs = clustered(0)
    _ei, exact_d = ExactNN().build(pts).query_many(qs)
    synth = [evaluate("exact", ExactNN(), pts, qs, exact_d),
             evaluate("lsh default " + repr(LSH()).split(", stats")[0] + ")", LSH(seed=0), pts,
                      qs, exact_d)]
    print(table("clustered synthetic data of tests/test_nn.py (4000 points, 300 queries, "
                "seed 0)", synth))
    print("\nsummary: " + "; ".join(f"{n} nodes, {k} → {b.method}" for n, k, b in verdicts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
