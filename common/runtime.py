"""What every service's entry point shares: arguments, logging, clean shutdown.

Pure standard library and common.keys (the board-side driver uses it too).
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence

from common.keys import is_name

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def _model_names() -> str:
    """The models in common/robots/ (listed without importing common.model)."""
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "robots")
    try:
        names = sorted(f[:-5] for f in os.listdir(here) if f.endswith(".toml"))
    except OSError:
        names = []
    return ", ".join(names) or "none found"


class _ServiceParser(argparse.ArgumentParser):
    """Checks ``--robot`` / ``--model`` together once parsed (a bad name is a usage error,
    not a crash at the first key)."""

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        ns, rest = super().parse_known_args(args, namespace)
        if isinstance(getattr(ns, "robot", None), str) and hasattr(ns, "model"):
            try:
                instance_name(ns, "")
            except ValueError as exc:
                self.error(str(exc))
        return ns, rest


def service_parser(
    prog: str, description: str, robot_default: str = "phantomx"
) -> argparse.ArgumentParser:
    p = _ServiceParser(prog=f"hexapod {prog}", description=description)
    p.add_argument("--robot", default=os.environ.get("HEXAPOD_ROBOT", robot_default),
                   metavar="NAME",
                   help="this robot's name in the keys (hexapod/NAME/...), and its model "
                   "unless --model is given (default %(default)s)")
    p.add_argument("--model", default=os.environ.get("HEXAPOD_MODEL") or None, metavar="M",
                   help=f"the robot model: a name ({_model_names()}) or a model file's path "
                   "(default: --robot). Several robots of one model share a router under "
                   "their own names: --robot alpha --model phantomx")
    p.add_argument("--connect", default=None, action="append",
                   help=f"zenoh router endpoint (default {DEFAULT_CONNECT}); repeatable")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a full zenoh JSON5 config instead of the loopback default")
    p.add_argument("--log-level", default=os.environ.get("HEXAPOD_LOG", "INFO"),
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def model_arg(args: argparse.Namespace) -> str:
    """The model a service loads (``load_model``): ``--model``, else ``--robot``."""
    return args.model or args.robot


def instance_name(args: argparse.Namespace, model_name: str) -> str:
    """The robot's name in the keys: ``--robot``, or the model's own name when ``--robot``
    is a model file's path (no ``--model``). ValueError for a name that cannot be a key."""
    robot = args.robot
    if args.model is None and _looks_like_path(robot):
        return model_name
    if not is_name(robot):
        raise ValueError(f"--robot {robot!r}: a robot's name has only letters, digits, '_' "
                         "and '-'" + ("" if args.model is None else
                                      " (with --model, --robot is a name, not a file)"))
    return robot


def _looks_like_path(text: str) -> bool:
    return os.sep in text or "/" in text or text.endswith(".toml")


def setup_logging(level: str, name: str) -> logging.Logger:
    logging.basicConfig(
        level=getattr(logging, level),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )
    return logging.getLogger(name)


class _SignalledEvent(threading.Event):
    """An Event whose untimed ``wait`` wakes up now and then.

    A process-directed signal may land on any thread (zenoh's own threads included);
    Python then runs its handler only when the main thread next executes bytecode, and
    a main thread blocked in an untimed lock wait never does. Waiting in slices makes
    the handler run within ``_SLICE_S`` wherever the signal landed.
    """

    _SLICE_S = 0.2

    def wait(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = self._SLICE_S if deadline is None else deadline - time.monotonic()
            if super().wait(min(self._SLICE_S, max(0.0, left))):
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False


# A thread that wants the GIL waits this long before the holder must let go. Python's
# default 5 ms is a quarter of the gait's period: a tick, or a servo state the monitor
# is to classify, woken while a zenoh callback decodes could go out that late.
SWITCH_INTERVAL_S = 0.0005


def short_gil_switch() -> None:
    """For a service on a deadline whose zenoh callbacks run Python beside its worker."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)


# A launcher kills a service that has not stopped 10 s after SIGTERM; one still running
# this long after its stop was asked for prints every thread's stack to stderr.
STOP_DUMP_S = 6.0


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM, for a clean shutdown of a service loop."""
    ev = _SignalledEvent()

    def _handler(signum: int, _frame: object) -> None:
        if not ev.is_set():
            # A stop that hangs is killed by its launcher without a word: say first
            # where every thread was, so the hang can be found.
            faulthandler.dump_traceback_later(STOP_DUMP_S)
        ev.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return ev


# A launcher puts its pid here for the processes it starts: they then die with it.
PARENT_PID_ENV = "HEXAPOD_PARENT_PID"
# After the launcher died: the time a service gets to stop cleanly before it is ended,
# as the launcher itself would have done (SIGTERM, then SIGKILL after this long).
ORPHAN_GRACE_S = 10.0
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent() -> None:
    """End this process when the launcher that started it dies, however it dies.

    The launcher (``hexapod up``) sets ``$HEXAPOD_PARENT_PID``. The kernel is asked
    (Linux ``prctl(PR_SET_PDEATHSIG)``) to send SIGTERM when that parent exits, even by
    SIGKILL: SIGTERM, not SIGKILL, so the service stops cleanly (the driver holds on its
    way out). A watcher thread then ends the process ``ORPHAN_GRACE_S`` later if that
    clean stop hung. The variable is removed so this process's own children do not
    inherit it. If the launcher already died before this call, exit at once. Elsewhere
    than on Linux this does nothing (the launcher still stops its children itself).
    """
    value = os.environ.pop(PARENT_PID_ENV, None)
    if value is None or not value.isdigit():
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return
    if prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return
    parent = int(value)
    if os.getppid() != parent:  # the parent died before the request took effect
        raise SystemExit(f"launcher {value} is gone: not starting")
    threading.Thread(target=_end_after_parent, args=(parent,), name="orphan-guard",
                     daemon=True).start()


def _end_after_parent(parent: int) -> None:
    try:  # a pidfd becomes readable when the process exits (Linux 5.3+)
        import select

        fd = os.pidfd_open(parent)
        select.select([fd], [], [])
    except (AttributeError, OSError):  # older kernels: watch for the re-parenting
        while os.getppid() == parent:
            time.sleep(1.0)
    time.sleep(ORPHAN_GRACE_S)
    logging.getLogger(__name__).error("launcher %d gone and still running after %.0f s: "
                                      "exiting", parent, ORPHAN_GRACE_S)
    os._exit(1)


class RateLimitedLog:
    """At most one line per key and period; says how many were suppressed meanwhile.

    A flood of bad input must not flood the log (nor cost the hot path a format call).
    """

    def __init__(self, logger: logging.Logger, period: float = 1.0) -> None:
        self._log = logger
        self._period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *args: object) -> None:
        self._emit(logging.WARNING, key, msg, args)

    def error(self, key: str, msg: str, *args: object) -> None:
        self._emit(logging.ERROR, key, msg, args)

    def _emit(self, level: int, key: str, msg: str, args: tuple[object, ...]) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -math.inf) < self._period:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            n = self._suppressed.pop(key, 0)
        if n:
            msg += f" ({n} similar suppressed)"
        self._log.log(level, msg, *args)
