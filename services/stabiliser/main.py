"""``hexapod stabiliser``: the real-time stabiliser (thesis §8.4).

A thin shell over services/stabiliser/policy.py (what to do and when: the hand-over with
the gait and the driver, how it fails closed, slips and lost legs) and plans.py (which
recovery: unload a slipping foot, recover on five legs, the feet-fixed recovery,
re-stepping, or p_s node by node with ``--thesis-execution``). One worker thread drives
the policy; zenoh callbacks only queue what they decoded (common/wire.py); queries run
on a small pool and p_s on a planning thread, and both post their answers back to the
worker. ``--off`` only observes and reports (the experiments' baseline).

The trees are loaded from ``--trees`` (default: var/trees/{robot}.npz); when the
default file is missing or was made for another model, they are built first (with a
progress bar) and cached there.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common import messages as msg
from common.keys import Keys, service_of_alive_key
from common.model import load_model
from common.runtime import (
    RateLimitedLog,
    instance_name,
    model_arg,
    service_parser,
    setup_logging,
    stop_event,
)
from common.session import close_quietly, open_session
from common.wire import Rejections, on_message
from services.stabiliser import policy as pol
from services.stabiliser import trees as treelib
from services.stabiliser.plans import TreeRecoveries
from services.stabiliser.recovery import RecoveryPlanner

QUERIES = {  # policy key → (request schema, reply schema, whether it names the owner)
    "gait": (msg.GAIT_CONTROL, msg.GAIT_CONTROL_REPLY, True),
    "owner": (msg.SERVO_OWNER_REQUEST, msg.SERVO_OWNER_REPLY, True),
    "torque": (msg.TORQUE_REQUEST, msg.TORQUE_REPLY, False),
}


class Shell:
    """Carries out the policy's actions on zenoh; feeds it what arrives."""

    def __init__(self, session: zenoh.Session, keys: Keys, policy: pol.StabiliserPolicy,
                 recoveries: TreeRecoveries | None, log: logging.Logger) -> None:
        self.session, self.keys, self.policy, self.recoveries, self.log = (
            session, keys, policy, recoveries, log)
        self.inbox: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=1024)
        self.rlog = RateLimitedLog(log, 5.0)
        self.cmd_pub = session.declare_publisher(
            keys.servo_cmd, express=True, congestion_control=zenoh.CongestionControl.DROP)
        self.event_pub = session.declare_publisher(keys.stabiliser_event)
        self.queries = ThreadPoolExecutor(4, thread_name_prefix="stabiliser-query")
        self.planning = ThreadPoolExecutor(1, thread_name_prefix="stabiliser-plan")
        self.keyexpr = {"gait": keys.gait_control, "owner": keys.servo_owner,
                        "torque": keys.servo_torque}

    def post(self, *item: Any) -> None:
        try:
            self.inbox.put_nowait(item)
        except queue.Full:  # the worker is far behind: what it has not read is history
            self.rlog.warning("inbox", "stabiliser inbox full: %s dropped", item[0])

    def on_state(self, m: dict) -> None:
        self.post("state", m, m["_rx"])

    def on_servo_state(self, m: dict) -> None:
        self.post("servo", m, m["_rx"])

    def on_alive(self, sample: zenoh.Sample) -> None:
        self.post("alive", service_of_alive_key(str(sample.key_expr)),
                  sample.kind != zenoh.SampleKind.DELETE)

    def run(self, stop: threading.Event) -> None:
        p = self.policy
        while not stop.is_set():
            wait = min(max(p.next_deadline() - time.monotonic(), 0.0), 0.5)
            try:
                item = self.inbox.get(timeout=wait) if wait > 0 else self.inbox.get_nowait()
            except queue.Empty:
                item = None
            kind = item[0] if item is not None else "tick"
            try:
                if item is not None:
                    self.execute(self.dispatch(item, time.monotonic()))
                kind = "tick"
                self.execute(p.tick(time.monotonic()))
            except Exception as exc:  # noqa: BLE001 - a bug: fail closed, keep serving
                self.execute(p.on_error(kind, exc, time.monotonic()))

    def dispatch(self, item: tuple[Any, ...], now: float) -> list[pol.Action]:
        kind, *rest = item
        p = self.policy
        if kind == "state":
            return p.on_state(rest[0], rest[1], now)
        if kind == "servo":
            return p.on_servo_state(rest[0], rest[1], now)
        if kind == "alive":
            return p.on_alive(rest[0], rest[1], now)
        if kind == "reply":
            return p.on_reply(*rest, now)
        return p.on_path(*rest, now)

    def execute(self, actions: list[pol.Action]) -> None:
        for a in actions:
            if isinstance(a, pol.Command):
                self.cmd_pub.put(msg.SERVO_CMD.encode(position=list(a.position), t=a.t,
                                                      seq=a.seq, source=a.source))
            elif isinstance(a, pol.Query):
                self.queries.submit(self.query, a)
            elif isinstance(a, pol.Event):
                try:
                    self.event_pub.put(msg.STABILISER_EVENT.encode(**a.fields))
                except msg.MessageError as exc:  # a bug here: say so, keep going
                    self.log.error("event %s not published: %s", a.fields.get("event"), exc)
            elif isinstance(a, pol.PlanPath):
                self.planning.submit(self.plan, a)
            elif isinstance(a, pol.Log):
                (self.log.warning if a.level == "warning" else self.log.info)("%s", a.text)

    def query(self, q: pol.Query) -> None:
        request, reply_schema, named = QUERIES[q.key]
        fields = {**q.fields, "owner": pol.NAME} if named else dict(q.fields)
        reply, error = None, "no reply (nothing answers the query)"
        try:
            for r in self.session.get(self.keyexpr[q.key], payload=request.encode(**fields),
                                      timeout=q.timeout):
                if r.ok is not None:
                    reply, error = reply_schema.decode(r.ok.payload.to_bytes()), None
                else:
                    error = r.err.payload.to_bytes().decode(errors="replace") or "error reply"
                break
        except msg.MessageError as exc:
            reply, error = None, f"bad reply: {exc}"
        except Exception as exc:  # noqa: BLE001 - a closing session; the policy fails closed
            reply, error = None, f"{type(exc).__name__}: {exc}"
        self.post("reply", q.id, reply, error)

    def plan(self, a: pol.PlanPath) -> None:
        assert self.recoveries is not None
        try:
            self.post("path", a.id, self.recoveries.plan_path(a.joints, a.inclination,
                                                               a.support), None)
        except Exception as exc:  # noqa: BLE001 - reported; the policy decides
            self.post("path", a.id, None, f"{type(exc).__name__}: {exc}")

    def close(self) -> None:
        self.queries.shutdown(wait=False, cancel_futures=True)
        self.planning.shutdown(wait=False, cancel_futures=True)


def main(argv: list[str]) -> int:
    p = service_parser("stabiliser", __doc__ or "")
    p.add_argument("--off", action="store_true", help="observe and report only")
    p.add_argument("--trees", type=Path, default=None, help="tree file (hexapod trees build)")
    p.add_argument("--nn", choices=["exact", "lsh"], default="exact",
                   help="nearest-neighbour search (docs/benchmarks.md: exact is faster here)")
    p.add_argument("--build-inclinations", default="-20:20:5",
                   help="pitch degrees lo:hi:step for trees built on first use")
    p.add_argument("--build-nodes", type=int, default=4000)
    p.add_argument("--thesis-execution", action="store_true",
                   help="execute p_s node by node even when it drags feet and hand the gait "
                   "the root (no feet-fixed recovery, no re-stepping)")
    args = p.parse_args(argv)
    log = setup_logging(args.log_level, "stabiliser")
    model = load_model(model_arg(args))
    keys = Keys(instance_name(args, model.name))
    recoveries = None
    if not args.off:
        try:
            lo, hi, step = (float(v) for v in args.build_inclinations.split(":"))
            if step <= 0 or hi < lo:
                raise ValueError
        except ValueError:
            p.error("--build-inclinations: expected lo:hi:step degrees, e.g. -20:20:5")
        try:
            trees = treelib.load_or_build(model, args.trees,
                                          list(np.arange(lo, hi + 1e-9, step)),
                                          args.build_nodes, log)
        except (treelib.TreeFileError, treelib.TreeBuildError, ValueError) as exc:
            log.error("%s", exc)
            return 2
        log.info("trees: %d nodes, %d trees, inclinations %s°", len(trees), trees.n_trees,
                 [round(math.degrees(b), 1) for _, b in trees.inclinations])
        recoveries = TreeRecoveries(model, RecoveryPlanner(model, trees, nn=args.nn),
                                    pol.StabiliserPolicy.speed(model), pol.COMMAND_RATE,
                                    level=not args.thesis_execution)
    # Only now: while the trees grow (minutes, native code) SIGINT / SIGTERM must end the
    # process at once (the default handlers; the cache file is written atomically).
    stop = stop_event()
    session = open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)
    policy = pol.StabiliserPolicy(model, recoveries, level=not args.thesis_execution)
    shell = Shell(session, keys, policy, recoveries, log)
    rejections = Rejections(log)
    token = session.liveliness().declare_token(keys.alive(pol.NAME))
    decls = [session.declare_subscriber(keys.state, on_message(msg.STATE, shell.on_state,
                                                               rejections)),
             session.declare_subscriber(keys.servo_state, on_message(
                 msg.SERVO_STATE, shell.on_servo_state, rejections)),
             session.liveliness().declare_subscriber(keys.alive_all, shell.on_alive,
                                                     history=True)]
    worker = threading.Thread(target=shell.run, args=(stop,), name="stabiliser", daemon=True)
    worker.start()
    shell.execute([pol.Event({"t": time.monotonic(), "event": "ready",
                              "mode": "off" if args.off else "on"})])
    print("stabiliser ready", flush=True)
    stop.wait()
    worker.join(timeout=5)
    for d in decls:
        d.undeclare()
    token.undeclare()
    shell.close()
    close_quietly(session)
    log.info("stabiliser stopped: %s; rejected %s", policy.counts, rejections.counts)
    return 0
