"""FK/IK per call (single and batched) and the fk queryable's round trip over zenoh.

Run: ``hexapod bench kinematics [--robot R] [--queries N] [--batch N] [--repeats N]``.
Starts its own router and kinematics service on a free loopback port for the round
trip (target of the design: fk round trip p99 ≤ 2 ms). Prints a Markdown table.
Medians over repeats; the machine's other load shows up in the numbers, so compare
runs on a quiet machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from common.keys import Keys  # noqa: E402
from common.kinematics import ik_body, nominal_joints, tips_in_body  # noqa: E402
from common.messages import FK_REPLY, FK_REQUEST  # noqa: E402
from common.model import RobotModel, load_model  # noqa: E402

Row = tuple[str, str, str, str]  # what, median / p50, p99, note


def per_call(fn: Callable[[], object], calls: int, repeats: int) -> float:
    """Median over repeats of the mean time per call (s)."""
    fn()  # warm caches (geometry, numpy dispatch)
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls)
    return statistics.median(samples)


def fmt_us(seconds: float) -> str:
    return f"{seconds * 1e6:.1f} µs"


def fmt_ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3f} ms"


def bench_local(model: RobotModel, batch: int, repeats: int) -> list[Row]:
    from services.kinematics.handlers import KinematicsHandlers

    rng = np.random.default_rng(0)
    q0 = nominal_joints(model)
    tips0 = tips_in_body(model, q0)
    qs = q0 + rng.uniform(-0.3, 0.3, size=(batch, 18))
    tips_b = tips_in_body(model, qs)
    h = KinematicsHandlers(model)
    request = FK_REQUEST.encode(joints=q0.tolist())

    rows: list[Row] = []
    t = per_call(lambda: tips_in_body(model, q0), 5000, repeats)
    rows.append(("FK, one configuration", fmt_us(t), "", "tips_in_body, (18,)"))
    t = per_call(lambda: ik_body(model, tips0), 5000, repeats)
    rows.append(("IK, one stance", fmt_us(t), "", "ik_body, (6, 3)"))
    t = per_call(lambda: FK_REPLY.encode(**h.fk(FK_REQUEST.decode(request))), 5000, repeats)
    rows.append(("fk handler (decode + FK + encode)", fmt_us(t), "", "no zenoh"))
    t = per_call(lambda: tips_in_body(model, qs), 1, repeats)
    rows.append((f"FK, batch N={batch}", fmt_ms(t), "", f"{t / batch * 1e9:.0f} ns/config"))
    t = per_call(lambda: ik_body(model, tips_b), 1, repeats)
    rows.append((f"IK, batch N={batch}", fmt_ms(t), "", f"{t / batch * 1e9:.0f} ns/config"))
    return rows


def percentile(sorted_s: list[float], p: float) -> float:
    k = min(len(sorted_s) - 1, max(0, round(p / 100.0 * (len(sorted_s) - 1))))
    return sorted_s[k]


def bench_round_trip(model: RobotModel, queries: int) -> list[Row]:
    """p50/p99 of fk queries against the service process, through a router on loopback."""
    from common.session import close_quietly, open_session
    from tests.procs import free_port, hexapod

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = hexapod("router", "--listen", endpoint)
    service = None
    session = None
    rows: list[Row] = []
    try:
        router.wait_for("router ready", timeout=20)
        service = hexapod("kinematics", "--robot", model.source or model.name,
                          "--connect", endpoint)
        service.wait_for("kinematics ready", timeout=30)
        session = open_session(connect=endpoint)
        keys = Keys(model.name)
        seen = threading.Event()
        sub = session.liveliness().declare_subscriber(
            keys.alive("kinematics"), lambda _s: seen.set(), history=True)
        if not seen.wait(20):
            raise RuntimeError("kinematics service's liveliness token not seen")
        sub.undeclare()

        request = FK_REQUEST.encode(joints=nominal_joints(model).tolist())
        querier = session.declare_querier(keys.fk, timeout=2.0)
        for label, get in (("session.get", lambda: session.get(keys.fk, payload=request,
                                                               timeout=2.0)),
                           ("querier.get", lambda: querier.get(payload=request))):
            samples = []
            failures = 0
            for i in range(queries + 100):  # the first 100 warm the path, not counted
                t0 = time.perf_counter()
                replies = list(get())
                dt = time.perf_counter() - t0
                good = len(replies) == 1 and replies[0].ok is not None
                if good and i == 0:
                    FK_REPLY.decode(replies[0].ok.payload.to_bytes())  # answers are valid
                if i >= 100:
                    samples.append(dt)
                    failures += not good
            samples.sort()
            note = f"{queries} queries" + (f", {failures} failed" if failures else "")
            rows.append((f"fk round trip ({label})", fmt_ms(percentile(samples, 50)),
                         fmt_ms(percentile(samples, 99)), note))
        querier.undeclare()
    finally:
        close_quietly(session)
        if service is not None:
            service.stop()
        router.stop()
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hexapod bench kinematics", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="phantomx")
    p.add_argument("--batch", type=int, default=100_000, help="batch size N (default 100000)")
    p.add_argument("--repeats", type=int, default=7, help="repeats for medians (default 7)")
    p.add_argument("--queries", type=int, default=2000, help="fk queries (≥1000; default 2000)")
    p.add_argument("--no-service", action="store_true", help="skip the zenoh round trip")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.batch < 1 or args.repeats < 1 or args.queries < 1:
        p.error("--batch, --repeats and --queries must be positive")
    model = load_model(args.robot)

    rows = bench_local(model, args.batch, args.repeats)
    if not args.no_service:
        rows += bench_round_trip(model, args.queries)

    print(f"\nKinematics benchmark, robot {model.name}, numpy {np.__version__}, "
          f"median of {args.repeats} repeats\n")
    print("| what | median / p50 | p99 | note |")
    print("|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
