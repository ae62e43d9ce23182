"""``hexapod kinematics``: the KinematicSolver (thesis §4.5) as Zenoh queryables.

Serves, for one robot model (DESIGN.md §4):

- ``hexapod/{robot}/description`` — the model (links, mounts, limits, nominal stance,
  constraints, servo ids), SI units;
- ``hexapod/{robot}/kinematics/fk`` — ``{joints[18]}`` → ``{tips[6][3]}`` in B;
- ``hexapod/{robot}/kinematics/ik`` — ``{tips[6][3]}`` → ``{joints[18]}``, or an error
  reply ``unreachable: legs [i, …]``.

A malformed request gets an error reply saying what was wrong; the service keeps
serving. The handlers live in ``handlers.py``; this is the thin zenoh shell.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable

import zenoh

from common import calibration
from common.keys import Keys
from common.messages import FK_REPLY, FK_REQUEST, IK_REPLY, IK_REQUEST
from common.model import ModelError, load_model
from common.runtime import instance_name, model_arg, service_parser, setup_logging, stop_event
from common.session import close_quietly, open_session
from common.wire import Rejections, on_query
from services.kinematics.handlers import KinematicsHandlers

SERVICE = "kinematics"


def _description(payload: bytes, log: logging.Logger, keys: Keys
                 ) -> Callable[[zenoh.Query], None]:
    """The description takes no arguments: any payload is ignored, and the reply is the
    payload packed once (and checked against its schema) at start, on the concrete key
    (a query may use a wildcard, which is no valid reply key)."""

    def callback(query: zenoh.Query) -> None:
        try:
            query.reply(keys.description, payload)
        except Exception as exc:  # noqa: BLE001 - the querier may be gone
            log.debug("description reply failed: %s", exc)

    return callback


def main(argv: list[str] | None = None) -> int:
    parser = service_parser(SERVICE, "FK/IK queryables and the robot description (§4.5)")
    parser.add_argument("--calibration", default=None, metavar="FILE|none",
                        help="the servo calibration whose hash the description carries "
                             "(default var/calibration/ROBOT.toml if it exists)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    log = setup_logging(args.log_level, SERVICE)
    try:
        model = load_model(model_arg(args))
    except ModelError as exc:
        print(f"hexapod {SERVICE}: {exc}", file=sys.stderr)
        return 2
    try:
        # Joint angles are what FK/IK take: the offsets do not change them, but the
        # description says which calibration the robot's angles were measured with.
        cal = calibration.resolve(args.calibration, instance_name(args, model.name), model)
    except calibration.CalibrationError as exc:
        print(f"hexapod {SERVICE}: {exc}", file=sys.stderr)
        return 2
    handlers = KinematicsHandlers(model, cal.hash if cal is not None else "",
                                  instance_name(args, model.name))
    keys = Keys(instance_name(args, model.name))
    stop = stop_event()

    try:
        session = open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)
    except (FileNotFoundError, ValueError, zenoh.ZError) as exc:
        print(f"hexapod {SERVICE}: cannot open a zenoh session: {exc}", file=sys.stderr)
        return 1
    declared: list[zenoh.Queryable[None] | zenoh.LivelinessToken] = []
    try:
        rejections = Rejections(log)
        declared += [
            session.declare_queryable(keys.description,
                                      _description(handlers.description_payload, log, keys)),
            session.declare_queryable(keys.fk, on_query(FK_REQUEST, handlers.fk, FK_REPLY,
                                                        rejections, key=keys.fk)),
            session.declare_queryable(keys.ik, on_query(IK_REQUEST, handlers.ik, IK_REPLY,
                                                        rejections, key=keys.ik)),
        ]
        declared.append(session.liveliness().declare_token(keys.alive(SERVICE)))
        log.info("serving %s, %s, %s (model %s, geometry %s, calibration %s)",
                 keys.description, keys.fk, keys.ik, model.name, model.geometry_hash(),
                 f"{cal.source} {cal.hash}" if cal is not None else "none")
        print(f"{SERVICE} ready", flush=True)
        stop.wait()
    finally:
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception as exc:  # noqa: BLE001 - shutting down anyway
                log.debug("undeclare: %s", exc)
        close_quietly(session)
        log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
