"""``hexapod up``: the one-box system — router, simulated robot, driver, every service.

Each service is its own process (as on the real robot's split deployment); the
launcher starts them in dependency order, waits for each one's ``<name> ready`` line,
prefixes their output, and stops them in reverse order on Ctrl-C / SIGTERM / SIGHUP.
With ``--demo`` it runs the README's scenario against the running system and then exits.

Stopping never hangs and leaves nothing behind: a signal is honoured at every stage
(while a service starts, e.g. the stabiliser growing its trees, and during the demo);
each service runs in its own process group, which is signalled as a whole (SIGTERM,
SIGKILL after 10 s, at once on a second Ctrl-C); and every service asks the kernel for
SIGTERM when the launcher dies (``common.runtime.die_with_parent``), so even a
``kill -9`` of the launcher leaves no orphan.

The one-box router has no access control, so it listens on loopback only; a router
the network can reach is ``hexapod deploy up --host laptop`` (ACL, passwords, mTLS).

Several robots share one router under their own names (``--robot`` is the name in the
keys, ``--model`` the model): ``hexapod up --robot alpha --model phantomx`` starts the
router, ``hexapod up --robot beta --model phantomx --connect tcp/127.0.0.1:7447`` joins it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import ipaddress
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.keys import is_name
from common.messages import SCENES
from common.model import ModelError, load_model
from common.paths import is_checkout, robot_help, var_dir
from common.runtime import DEFAULT_CONNECT, PARENT_PID_ENV, setup_logging

REPO = Path(__file__).resolve().parents[1]
STOP_GRACE_S = 10.0  # SIGTERM, then SIGKILL for a service that has not stopped
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_ENDPOINT_HOST = re.compile(r"^[a-z0-9+-]+/(\[(?P<v6>[^\]]+)\]|(?P<host>[^:/#?]+)):\d+")


class Interrupted(RuntimeError):
    """A stop (signal) arrived before the system was up, or while the demo ran."""


def is_loopback_endpoint(endpoint: str) -> bool:
    """True if a zenoh endpoint (``tcp/HOST:PORT``, ``tcp/[V6]:PORT``) binds loopback only.

    A host name other than ``localhost`` counts as reachable: it may resolve to any
    interface, and the point is to never expose a router without access control.
    """
    m = _ENDPOINT_HOST.match(endpoint.strip())
    if m is None:
        return False
    host = m.group("v6") or m.group("host")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_listen(endpoint: str) -> None:
    """Refuse (ValueError) a one-box router endpoint reachable from the network."""
    if not is_loopback_endpoint(endpoint):
        raise ValueError(
            f"--listen {endpoint}: not a loopback endpoint. The one-box router has no "
            "access control, so anyone who can reach it could command the servos. For a "
            "router the network can reach use `hexapod deploy up --host laptop` (ACL, a "
            "password per service, mutual TLS for the board; see deploy/README.md).")


@dataclass
class ServiceSpec:
    name: str
    args: list[str]
    ready: str
    module: str
    timeout: float = 60.0


@dataclass
class Running:
    spec: ServiceSpec
    popen: subprocess.Popen[str]
    lines: list[str] = field(default_factory=list)
    ready: threading.Event = field(default_factory=threading.Event)


def run_dir() -> Path:
    d = Path(os.environ.get("HEXAPOD_RUN_DIR", var_dir() / "run"))
    d.mkdir(parents=True, exist_ok=True)
    return d


# `hexapod up` flag → `hexapod sim` flag: the physics of the simulated robot (the sim
# validates the values; docs/SIMULATION.md gives each one's source or sweep).
SIM_PHYSICS_FLAGS = {
    "overload_time": "--overload-time",
    "compliance_slope": "--compliance-slope",
    "payload_kg": "--payload-kg",
    "floor_friction": "--floor-friction",
}


def _non_negative(text: str) -> float:
    """A finite number ≥ 0 (the simulator checks each flag's own range)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0.0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return v


def telemetry_args(record: str | None, live: bool = False, viewer: str | None = None
                   ) -> list[str]:
    """``hexapod telemetry`` arguments: record to ``record`` (if given), and show it live in
    a spawned viewer or one at ``viewer``."""
    out = ["--record", record] if record else []
    if live:
        out.append("--live")
    if viewer:
        out += ["--viewer", viewer]
    return out


def sim_physics_args(values: dict[str, float | int | None]) -> list[str]:
    """``hexapod sim`` arguments for the physics values given (None: the model's own)."""
    unknown = sorted(set(values) - set(SIM_PHYSICS_FLAGS))
    if unknown:
        raise ValueError(f"unknown physics parameter(s): {', '.join(unknown)}")
    out: list[str] = []
    for name, flag in SIM_PHYSICS_FLAGS.items():
        v = values.get(name)
        if v is not None:
            out += [flag, str(v)]
    return out


def system_specs(robot: str, scene: str, endpoint: str, slope_deg: float,
                 stabiliser: str = "on", telemetry: list[str] | None = None,
                 sim_args: list[str] | None = None, model: str | None = None,
                 router: bool = True) -> list[ServiceSpec]:
    """The one-box system's services in start order; ``sim_args`` go to ``hexapod sim``
    (e.g. :func:`sim_physics_args`). ``robot`` is the instance name in the keys, ``model``
    its model (None: ``robot``); ``router=False`` joins the router at ``endpoint`` that
    another system started (several robots on one router)."""
    rd = run_dir()
    servo_port, imu_port = str(rd / f"{robot}-servo"), str(rd / f"{robot}-imu")
    common = ["--robot", robot, *(["--model", model] if model else []), "--connect", endpoint]
    specs = [
        *([ServiceSpec("router", ["--listen", endpoint], "router ready",
                       "services.router.main")] if router else []),
        ServiceSpec("sim", [*common, "--scene", scene, "--slope-deg", str(slope_deg),
                            "--servo-port", servo_port, "--imu-port", imu_port,
                            *(sim_args or [])],
                    "sim ready", "services.sim.main"),
        # The simulator is assembled exactly: no servo calibration (var/calibration/ is a
        # real robot's).
        ServiceSpec("driver", [*common, "--servo-port", servo_port, "--imu-port", imu_port,
                               "--calibration", "none"],
                    "driver ready", "services.driver.main"),
        ServiceSpec("kinematics", [*common, "--calibration", "none"], "kinematics ready",
                    "services.kinematics.main"),
        ServiceSpec("monitor", common, "monitor ready", "services.monitor.main"),
        ServiceSpec("gait", common, "gait ready", "services.gait.main"),
        ServiceSpec("stabiliser", [*common] + (["--off"] if stabiliser == "off" else []),
                    "stabiliser ready", "services.stabiliser.main", timeout=900.0),
    ]
    if telemetry is not None:
        specs.append(ServiceSpec("telemetry", [*common, *telemetry], "telemetry ready",
                                 "services.telemetry.main"))
    return specs


def available(spec: ServiceSpec) -> bool:
    return importlib.util.find_spec(spec.module) is not None


class System:
    """Start / stop a list of services as child processes.

    ``stop_event`` (set by :meth:`handle_signals`' handlers, or by the caller) makes a
    start in progress raise :class:`Interrupted`.
    """

    def __init__(self, specs: list[ServiceSpec], quiet: bool = False,
                 stop_event: threading.Event | None = None) -> None:
        self.specs = specs
        self.quiet = quiet
        self.running: list[Running] = []
        self.stop_event = stop_event or threading.Event()
        self.log = setup_logging("INFO", "up")

    def handle_signals(self) -> None:
        """SIGINT / SIGTERM / SIGHUP set ``stop_event``; a second one while stopping
        kills every service at once (the main thread must call this)."""

        def on_signal(signum: int, _frame: object) -> None:
            if self.stop_event.is_set():
                self.log.warning("%s again: killing every service now",
                                 signal.Signals(signum).name)
                self.kill()
            self.stop_event.set()

        for sig in STOP_SIGNALS:
            signal.signal(sig, on_signal)

    def _pump(self, r: Running) -> None:
        assert r.popen.stdout is not None
        for line in r.popen.stdout:
            line = line.rstrip("\n")
            r.lines.append(line)
            if r.spec.ready in line:
                r.ready.set()
            if not self.quiet:
                print(f"[{r.spec.name:>10}] {line}", flush=True)

    def start(self) -> None:
        for spec in self.specs:
            if not available(spec):
                self.log.warning("%s: not part of this installation yet, skipped", spec.name)
                continue
            self.start_one(spec)

    def start_one(self, spec: ServiceSpec) -> Running:
        """Start one service and wait for its ready line (RuntimeError with its output
        if it exits or times out first, :class:`Interrupted` on a stop)."""
        if self.stop_event.is_set():
            raise Interrupted(f"stopped before {spec.name} started")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # The kernel's parent-death signal follows the thread that forks: only a child
        # of the main thread, which lives as long as this process, may ask for it.
        if threading.current_thread() is threading.main_thread():
            env[PARENT_PID_ENV] = str(os.getpid())
        popen = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", spec.name, *spec.args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
            # A checkout's code runs from its root (`-m` finds it there); an installed
            # package's from the caller's folder, where relative paths were meant.
            cwd=str(REPO) if is_checkout(REPO) else None, start_new_session=True,
        )
        r = Running(spec, popen)
        threading.Thread(target=self._pump, args=(r,), daemon=True).start()
        self.running.append(r)
        deadline = time.monotonic() + spec.timeout
        while not r.ready.wait(0.1):
            if self.stop_event.is_set():
                raise Interrupted(f"stopped while {spec.name} was starting")
            if popen.poll() is not None or time.monotonic() > deadline:
                tail = "\n".join(r.lines[-30:])
                raise RuntimeError(f"{spec.name} did not become ready "
                                   f"(exit code {popen.poll()}):\n{tail}")
        self.log.info("%s ready (pid %d)", spec.name, popen.pid)
        return r

    def names(self) -> list[str]:
        return [r.spec.name for r in self.running]

    def check_alive(self) -> list[str]:
        return [r.spec.name for r in self.running if r.popen.poll() is not None]

    def supervise(self) -> int:
        """Watch the running services until a stop (0) or until one exits (1: the
        others are then stopped by the caller's :meth:`stop`, as a half system must not
        go on driving a robot)."""
        while not self.stop_event.wait(1.0):
            dead = self.check_alive()
            if dead:
                self.log.error("service(s) exited: %s; stopping", ", ".join(dead))
                return 1
        return 0

    def stop(self) -> None:
        """Stop the services in reverse start order, each before the next: the driver
        lets go of the emulated devices before the simulator removes them, and the
        router goes last so every service can say goodbye. Each service's whole process
        group is signalled, so what it started goes too."""
        for r in reversed(self.running):
            if r.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(r.popen.pid, signal.SIGTERM)
                try:
                    r.popen.wait(timeout=STOP_GRACE_S)
                except subprocess.TimeoutExpired:
                    self.log.warning("%s did not stop in %.0f s: killed", r.spec.name,
                                     STOP_GRACE_S)
            # Whatever is left in its group (it, or a child it started) is killed.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(r.popen.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                r.popen.wait(timeout=5)
        self.running.clear()

    def kill(self) -> None:
        """SIGKILL every service's process group at once (a second Ctrl-C)."""
        for r in self.running:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(r.popen.pid, signal.SIGKILL)


def select(specs: list[ServiceSpec], only: str) -> list[ServiceSpec]:
    """The specs named in ``only`` (comma-separated), in start order; the router always."""
    names = {n.strip() for n in only.split(",") if n.strip()}
    unknown = sorted(names - {s.name for s in specs})
    if unknown:
        raise ValueError(f"--only: unknown service(s) {', '.join(unknown)} (this system has "
                         f"{', '.join(s.name for s in specs)})")
    return [s for s in specs if s.name == "router" or s.name in names]


def check_robot(robot: str, model: str | None) -> None:
    """ValueError unless ``robot`` is a key-safe name and its model (``model``, default
    the robot's name) loads."""
    if not is_name(robot):
        raise ValueError(f"--robot {robot!r}: a robot's name has only letters, digits, '_' "
                         "and '-' (a model file goes in --model)")
    try:
        load_model(model or robot)
    except ModelError as exc:
        hint = "" if model else f" (robot {robot!r} of a model: --model M)"
        raise ValueError(f"{exc}{hint}") from None


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="hexapod up", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="phantomx", metavar="NAME",
                   help="the robot's name in the keys (hexapod/NAME/...), and its model "
                   "unless --model (default %(default)s)")
    p.add_argument("--model", default=None, metavar="M",
                   help=f"{robot_help('the robot model')} (default: --robot)")
    p.add_argument("--scene", default="flat", choices=list(SCENES))
    p.add_argument("--slope-deg", type=float, default=0.0)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--listen", default=DEFAULT_CONNECT,
                       help="router endpoint: loopback only (default %(default)s)")
    where.add_argument("--connect", default=None, metavar="EP",
                       help="start no router: join the one at EP (another `hexapod up`'s), "
                       "for a second robot under its own --robot name")
    p.add_argument("--stabiliser", choices=["on", "off"], default="on")
    tel = p.add_argument_group("telemetry (rerun)")
    tel.add_argument("--record", default=str(var_dir() / "recordings" / "{robot}.rrd"),
                     metavar="FILE",
                     help="write the telemetry to this .rrd (default %(default)s)")
    tel.add_argument("--live", action="store_true",
                     help="also open a rerun viewer (records only when there is no display)")
    tel.add_argument("--viewer", default=None, metavar="URL",
                     help="also stream to a running rerun viewer at URL")
    tel.add_argument("--no-telemetry", action="store_true", help="start no telemetry service")
    p.add_argument("--only", default=None, metavar="NAME,...",
                   help="start only these services (and the router), e.g. kinematics,monitor")
    p.add_argument("--demo", action="store_true",
                   help="run the README scenario against the system, then stop it")
    p.add_argument("--quiet", action="store_true", help="do not echo the services' output")
    phys = p.add_argument_group("physics of the simulated robot (passed to hexapod sim; "
                                "default: the robot model file's)")
    phys.add_argument("--overload-time", type=_non_negative, default=None, metavar="S",
                      help="seconds a servo's output may sit at its Torque Limit before the "
                           "overload alarm")
    phys.add_argument("--compliance-slope", type=int, default=None, metavar="N",
                      help="the AX Compliance Slope the physics uses, whatever is written")
    phys.add_argument("--payload-kg", type=_non_negative, default=None, metavar="KG",
                      help="extra mass at the body's CoM")
    phys.add_argument("--floor-friction", type=_non_negative, default=None, metavar="MU",
                      help="μ foot–floor")
    args = p.parse_args(argv)
    telemetry = None if args.no_telemetry else telemetry_args(
        args.record.format(robot=args.robot), live=args.live, viewer=args.viewer)
    endpoint = args.connect or args.listen
    try:
        check_robot(args.robot, args.model)
        if args.connect is None:
            check_listen(args.listen)
        sim_args = sim_physics_args({k: getattr(args, k) for k in SIM_PHYSICS_FLAGS})
        specs = system_specs(args.robot, args.scene, endpoint, args.slope_deg,
                             args.stabiliser, telemetry, sim_args=sim_args, model=args.model,
                             router=args.connect is None)
        if args.only is not None:
            specs = select(specs, args.only)
    except ValueError as exc:
        print(f"hexapod up: {exc}", file=sys.stderr)
        return 2
    system = System(specs, quiet=args.quiet)
    system.handle_signals()
    try:
        system.start()
        print(f"system up: {', '.join(system.names())}", flush=True)
        if args.demo:
            from tools import demo

            return demo.run(args.robot, endpoint, stop=system.stop_event, model=args.model)
        return system.supervise()
    except Interrupted as exc:
        system.log.info("%s; stopping", exc)
        return 1
    except RuntimeError as exc:
        system.log.error("%s", exc)
        return 1
    finally:
        system.stop()
