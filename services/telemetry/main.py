"""``hexapod telemetry``: the system's keys shown in rerun (laptop only).

Follows servo state and commands, the driver's status, the IMU, the monitor's state,
the gait's status, the stabiliser's events and the simulator's ground truth, and shows
the robot walking on its odometry beside its ground-truth ghost, servo health, joints
measured against commanded, driver counters, the stabiliser's steps and planned path,
the gait — on the messages' own clock (services/telemetry/logic.py says what goes
where).

Output: ``--live`` spawns a viewer on this machine, ``--viewer URL`` streams to a
running one, ``--record FILE`` writes an .rrd; ``--live --record FILE`` does both.
With neither (or ``--live`` where there is no display), a recording under
var/recordings/.

Zenoh callbacks decode (common.wire: a bad payload is counted and logged, never
passed on) and enqueue; one thread turns messages into log calls.
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

import rerun as rr

from common.keys import Keys
from common.model import load_model
from common.paths import var_dir
from common.runtime import instance_name, model_arg, service_parser, setup_logging, stop_event
from common.session import close_quietly, open_session
from common.wire import Rejections, on_message
from services.telemetry.layout import blueprint
from services.telemetry.logic import SUBSCRIPTIONS, Telemetry, emit

DEFAULT_VIEWER_PORT = 9876
QUEUE_SIZE = 10_000
VIEWER_FLUSH_S = 0.2  # s between chunks sent with a viewer attached (its lag)
RECORD_FLUSH_S = 1.0  # s between chunks when only recording


def parser() -> argparse.ArgumentParser:
    p = service_parser("telemetry", __doc__ or "")
    out = p.add_argument_group("output (any combination of a viewer and a recording)")
    viewer = out.add_mutually_exclusive_group()
    viewer.add_argument("--live", action="store_true", help="spawn a rerun viewer here")
    viewer.add_argument("--viewer", metavar="URL",
                        help="stream to a running viewer, e.g. "
                             f"rerun+http://127.0.0.1:{DEFAULT_VIEWER_PORT}/proxy")
    out.add_argument("--record", metavar="FILE", type=Path,
                     help="write an .rrd recording (the default without a viewer: "
                          "var/recordings/ROBOT-DATE.rrd)")
    out.add_argument("--viewer-port", type=int, default=DEFAULT_VIEWER_PORT, metavar="PORT",
                     help="the spawned viewer's port (default %(default)s)")
    p.add_argument("--scene-hz", type=float, default=30.0,
                   help="3D scene updates per second of message time (0: every message)")
    p.add_argument("--plot-hz", type=float, default=30.0,
                   help="plot points per second per stream (0: every message)")
    return p


def has_display() -> bool:
    """Whether a spawned viewer can open a window (on Linux: an X or Wayland display)."""
    if not sys.platform.startswith("linux"):
        return True
    return any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def sinks(args: argparse.Namespace, robot: str, log: Any) -> tuple[list[Any], list[str]]:
    """The rerun sinks the arguments ask for, and where they go (for the log)."""
    out: list[Any] = []
    where: list[str] = []
    if args.live and not has_display():
        log.warning("--live: no display here (DISPLAY / WAYLAND_DISPLAY unset): no viewer; "
                    "recording instead")
    elif args.live:
        exe = Path(sys.executable).with_name("rerun")
        try:
            rr.spawn(port=args.viewer_port, connect=False,
                     executable_path=str(exe) if exe.exists() else None)
            url = f"rerun+http://127.0.0.1:{args.viewer_port}/proxy"
            out.append(rr.GrpcSink(url))
            where.append(f"a viewer at {url}")
        except Exception as exc:  # noqa: BLE001 - no viewer: still record
            log.error("no viewer: %s", exc)
    elif args.viewer:
        out.append(rr.GrpcSink(args.viewer))
        where.append(args.viewer)
    path = args.record
    if path is None and not out:  # no viewer asked for, or none to be had
        path = var_dir() / "recordings" / f"{robot}-{time.strftime('%Y%m%d-%H%M%S')}.rrd"
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        out.append(rr.FileSink(str(path)))
        where.append(str(path))
    return out, where


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.scene_hz < 0 or args.plot_hz < 0:
        print("hexapod telemetry: --scene-hz and --plot-hz must be 0 or more", file=sys.stderr)
        return 2
    log = setup_logging(args.log_level, "telemetry")
    stop = stop_event()
    model = load_model(model_arg(args))
    keys = Keys(instance_name(args, model.name))
    tel = Telemetry(model, scene_hz=args.scene_hz, plot_hz=args.plot_hz)

    out, where = sinks(args, keys.robot, log)
    if not out:
        log.error("nowhere to send telemetry")
        return 1
    # Larger chunks make a recording a third the size; a viewer gets them sooner.
    live = any(isinstance(s, rr.GrpcSink) for s in out)
    rec = rr.RecordingStream("hexapod", batcher_config=rr.ChunkBatcherConfig(
        flush_tick=VIEWER_FLUSH_S if live else RECORD_FLUSH_S))
    rr.set_sinks(*out, default_blueprint=blueprint(), recording=rec)
    emit(tel.static(), rec)

    rejections = Rejections(log)
    inbox: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue(maxsize=QUEUE_SIZE)
    dropped = [0]

    def enqueue(kind: str):
        def handler(m: dict[str, Any]) -> None:
            try:
                inbox.put_nowait((kind, m))
            except queue.Full:  # the logger fell behind: drop, never block zenoh
                dropped[0] += 1
        return handler

    session = open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)
    subs = [session.declare_subscriber(getattr(keys, kind),
                                       on_message(schema, enqueue(kind), rejections, kind))
            for kind, schema in SUBSCRIPTIONS.items()]
    token = session.liveliness().declare_token(keys.alive("telemetry"))

    def worker() -> None:
        while not stop.is_set() or not inbox.empty():
            try:
                kind, m = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                emit(tel.handle(kind, m), rec)
            except Exception as exc:  # noqa: BLE001 - one bad message must not end telemetry
                rejections.failed(kind, exc)

    t = threading.Thread(target=worker, name="telemetry-log", daemon=True)
    t.start()
    log.info("showing %s in %s", keys.root, " and ".join(where))
    print("telemetry ready", flush=True)
    stop.wait()
    for s in subs:
        s.undeclare()
    t.join(timeout=10)
    token.undeclare()
    close_quietly(session)
    rr.disconnect(rec)  # flushes the recording
    log.info("telemetry stopped: %s messages, rejected %s, %d dropped",
             tel.counts, rejections.counts or "none", dropped[0])
    return 0
