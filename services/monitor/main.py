"""``hexapod monitor``: the StateMonitor service (thesis §3.3.4).

Subscribes to ``servo/state``, ``imu`` and ``gait/status``; publishes ``state`` for
every servo state it receives. Zenoh callbacks only hand samples over; one worker
thread classifies the newest servo state (a backlog is never worked through: only
the newest state matters to a stabiliser).
"""

from __future__ import annotations

import threading
import time

import zenoh

from common import messages as msg
from common.keys import Keys
from common.model import load_model
from common.runtime import (
    instance_name,
    model_arg,
    service_parser,
    setup_logging,
    short_gil_switch,
    stop_event,
)
from common.session import close_quietly, open_session
from common.wire import Rejections, on_message
from services.monitor.logic import StateMonitor


def main(argv: list[str]) -> int:
    p = service_parser("monitor", __doc__ or "")
    args = p.parse_args(argv)
    log = setup_logging(args.log_level, "monitor")
    stop = stop_event()
    short_gil_switch()
    model = load_model(model_arg(args))
    keys = Keys(instance_name(args, model.name))
    monitor = StateMonitor(model)
    lock = threading.Lock()
    newest: list[dict | None] = [None]
    wake = threading.Event()
    rejections = Rejections(log)

    def on_servo(m: dict) -> None:
        with lock:
            newest[0] = m  # only the newest matters: a backlog is never worked through
        wake.set()

    def on_imu(m: dict) -> None:
        with lock:
            monitor.on_imu(m["quat"], m["_rx"])

    def on_gait(m: dict) -> None:
        with lock:
            monitor.on_gait_status(m.get("stance"), m["_rx"], m.get("tilt"), m["mode"])

    session = open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)
    pub = session.declare_publisher(keys.state, congestion_control=zenoh.CongestionControl.DROP,
                                    express=True)
    subs = [session.declare_subscriber(keys.servo_state,
                                       on_message(msg.SERVO_STATE, on_servo, rejections)),
            session.declare_subscriber(keys.imu, on_message(msg.IMU, on_imu, rejections)),
            session.declare_subscriber(keys.gait_status,
                                       on_message(msg.GAIT_STATUS, on_gait, rejections))]
    token = session.liveliness().declare_token(keys.alive("monitor"))
    published = 0

    def worker() -> None:
        nonlocal published
        while not stop.is_set():
            if not wake.wait(0.5):
                continue
            wake.clear()
            with lock:
                servo, newest[0] = newest[0], None
                if servo is None:
                    continue
                state = monitor.on_servo_state(servo, time.monotonic())
            state["latency_s"] = time.monotonic() - servo["_rx"]
            try:
                pub.put(msg.STATE.encode(**state))
                published += 1
            except msg.MessageError as exc:  # a bug here, not bad input: say so loudly
                log.error("state failed its own schema: %s", exc)

    t = threading.Thread(target=worker, name="monitor", daemon=True)
    t.start()
    log.info("monitoring %s", keys.root)
    print("monitor ready", flush=True)
    stop.wait()
    t.join(timeout=2)
    for s in subs:
        s.undeclare()
    token.undeclare()
    close_quietly(session)
    log.info("monitor stopped: %d states published, rejected %s", published,
             rejections.counts)
    return 0
