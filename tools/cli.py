"""The ``hexapod`` command: one subcommand per service, imported lazily.

Lazy imports keep ``hexapod driver`` on the PandaBoard free of numpy, rerun and
MuJoCo: only the chosen service's module is loaded.
"""

from __future__ import annotations

import importlib
import sys

from common.runtime import die_with_parent

# subcommand -> (module with main(argv) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("services.router.main", "the Zenoh router (laptop)"),
    "kinematics": ("services.kinematics.main", "FK/IK queryables and the robot description"),
    "driver": ("services.driver.main", "AX-18A bus and IG-500N driver (PandaBoard)"),
    "sim": ("services.sim.main", "MuJoCo robot behind emulated serial devices"),
    "monitor": ("services.monitor.main", "state monitor: stable / critical / unstable"),
    "gait": ("services.gait.main", "gait engine, leg agents, trajectory planners"),
    "stabiliser": ("services.stabiliser.main", "real-time RRT*/RRTConnect stabiliser"),
    "trees": ("services.stabiliser.trees_cli", "build / inspect offline RRT* stability trees"),
    "telemetry": ("services.telemetry.main", "rerun telemetry (laptop only)"),
    "up": ("tools.launcher", "one-box: router + sim + every service"),
    "walk": ("tools.walk", "send a walking goal and report progress"),
    "teleop": ("tools.teleop", "drive the robot from the keyboard (velocity and body pose)"),
    "bench": ("tools.bench", "run a benchmark from benchmarks/"),
    "deploy": ("tools.deploy", "per-host bring-up (pandaboard / laptop / onebox)"),
    "experiment": ("experiments.main",
                   "thesis §9 experiments: leg-slip, incline, sensitivity, all"),
    "servo": ("tools.servo", "find, set up and calibrate the AX-18A servos (board side)"),
    "record": ("tools.record", "record every hexapod/** message to an MCAP file"),
    "replay": ("tools.replay", "republish an MCAP recording with its original timing"),
    "model": ("tools.model", "the robot model as a URDF (hexapod model urdf)"),
}


def usage() -> str:
    lines = ["usage: hexapod COMMAND [options]   (hexapod COMMAND --help for its options)",
             "       hexapod --version", ""]
    width = max(len(c) for c in COMMANDS)
    for name, (_mod, text) in COMMANDS.items():
        lines.append(f"  {name:<{width}}  {text}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    if args[0] in ("-V", "--version"):
        from common.paths import version

        print(f"hexapod {version()}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"hexapod: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module_name = COMMANDS[name][0]
    die_with_parent()
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        print(f"hexapod {name}: not available in this installation ({exc})", file=sys.stderr)
        return 2
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
