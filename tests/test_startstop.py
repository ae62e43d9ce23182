"""Start and stop never hang: services waiting for their router, `hexapod walk`'s
deadline, `hexapod up` stopped in every way at every stage, and its loopback-only router.

Real processes and a real router; every wait is on an event (an output line, a process
exit seen through a pidfd), with a generous bound only so that a bug fails instead of
hanging the suite.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path

import pytest

from common.session import close_quietly
from tests.procs import ExitWatch, Proc, children, free_port, group_members, hexapod
from tools.launcher import check_listen, is_loopback_endpoint

pytestmark = pytest.mark.slow

ROBOT = "phantomx"
EXIT_BOUND_S = 20.0  # only so that a hang fails the test (the stop takes well under 1 s)


def _dead_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"  # nothing listens there


def _waiting_line(endpoint: str) -> str:
    return f"waiting for the router at {endpoint}"


def _exit_code(proc: Proc, timeout: float = EXIT_BOUND_S) -> int:
    try:
        return proc.popen.wait(timeout=timeout)
    except Exception:
        proc.kill9()
        raise AssertionError(f"{' '.join(proc.args)} did not exit:\n{proc.output()}") from None


# A signal the kernel hands to a thread other than the main one (here: the main thread
# blocks it, as it may be busy elsewhere when zenoh's threads are not).
SIGNAL_ON_ANOTHER_THREAD = """
import signal, threading
from common.runtime import stop_event
stop = stop_event()
threading.Thread(target=threading.Event().wait, args=(60,), daemon=True).start()
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
print("waiting", flush=True)
stop.wait()
print("stopped", flush=True)
"""


# A process started by a "launcher" whose SIGTERM handler never stops it (a hung clean
# stop), and the launcher, which idles until the test kills it.
STUCK_CHILD = """
import signal
import common.runtime as rt
rt.ORPHAN_GRACE_S = 0.5
rt.die_with_parent()
signal.signal(signal.SIGTERM, lambda *_: print("child got SIGTERM", flush=True))
print("child armed", flush=True)
__import__("threading").Event().wait()
"""
LAUNCHER = """
import os, subprocess, sys, threading
env = dict(os.environ, HEXAPOD_PARENT_PID=str(os.getpid()))
child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], env=env)
print("child pid", child.pid, flush=True)
threading.Event().wait()
"""


def test_a_service_dies_with_its_launcher_even_if_its_stop_hangs() -> None:
    launcher = Proc([sys.executable, "-c", LAUNCHER, STUCK_CHILD])
    try:
        pid = int(launcher.wait_for("child pid", timeout=30).split()[-1])
        launcher.wait_for("child armed", timeout=30)
        watch = ExitWatch([pid])
        try:
            os.kill(launcher.popen.pid, signal.SIGKILL)  # the launcher alone
            assert not watch.wait(EXIT_BOUND_S), launcher.output()
        finally:
            watch.close()
        out = launcher.output()
        assert "child got SIGTERM" in out, out  # first the clean stop is asked for …
        assert "still running after" in out, out  # … then the process is ended
    finally:
        launcher.kill9()


# --- services and their router ---------------------------------------------------------


def test_stop_event_wakes_when_the_signal_lands_on_another_thread() -> None:
    p = Proc([sys.executable, "-c", SIGNAL_ON_ANOTHER_THREAD])
    try:
        p.wait_for("waiting", timeout=30)
        os.kill(p.popen.pid, signal.SIGTERM)
        assert _exit_code(p) == 0, p.output()
        assert "stopped" in p.output()
    finally:
        p.kill9()



# A service whose shutdown blocks after its stop was asked for (here: a sleep where a
# zenoh call might hang), with the dump brought forward so the test is short.
HUNG_STOP = """
import os, signal, time
import common.runtime as rt
rt.STOP_DUMP_S = 0.5
stop = rt.stop_event()
print("waiting", flush=True)
stop.wait()
def shutting_down():
    time.sleep(30)
shutting_down()
"""


def test_a_stop_that_hangs_says_where() -> None:
    p = Proc([sys.executable, "-c", HUNG_STOP])
    try:
        p.wait_for("waiting", timeout=30)
        os.kill(p.popen.pid, signal.SIGTERM)
        out = p.wait_for("in shutting_down", timeout=EXIT_BOUND_S)
        assert "Timeout (0:00:00.500000)!" in p.output(), out
        assert p.popen.poll() is None  # it only says where; the launcher decides
    finally:
        p.kill9()


class _StuckSession:
    """A session whose close blocks, as zenoh's does for a link mid-reconnect."""

    def __init__(self) -> None:
        self.released = threading.Event()

    def close(self) -> None:
        self.released.wait(30)


def test_a_session_close_that_blocks_is_left_after_its_bound() -> None:
    stuck = _StuckSession()
    try:
        assert close_quietly(stuck, timeout=0.2) is False  # type: ignore[arg-type]
    finally:
        stuck.released.set()
    assert close_quietly(None) is True


def test_every_service_says_it_waits_and_stops_on_a_signal(tmp_path: Path) -> None:
    """With no router, each service says so after a second and keeps saying it; SIGTERM
    or SIGINT then ends it cleanly (exit 0, no traceback)."""
    ep = _dead_endpoint()
    env = {"HEXAPOD_RUN_DIR": str(tmp_path), "HOME": str(tmp_path)}
    base = ["--robot", ROBOT, "--connect", ep]
    servo, imu = str(tmp_path / "servo"), str(tmp_path / "imu")
    procs: dict[str, Proc] = {}
    try:
        procs["sim"] = hexapod("sim", *base, "--scene", "flat", "--servo-port", servo,
                               "--imu-port", imu, env=env)
        for name, extra in (("kinematics", []), ("monitor", []), ("gait", []),
                            ("stabiliser", ["--off"]),
                            ("telemetry", ["--record", str(tmp_path / "t.rrd")])):
            procs[name] = hexapod(name, *base, *extra, env=env)
        # The simulator's emulated bus already answers while it waits for the router, so
        # the driver gets as far as its own wait.
        procs["sim"].wait_for(_waiting_line(ep), timeout=60)
        procs["driver"] = hexapod("driver", *base, "--servo-port", servo, "--imu-port", imu,
                                  env=env)
        for p in procs.values():
            p.wait_for(_waiting_line(ep), timeout=60)
        # It keeps saying it (a second line, a few seconds later) while still waiting.
        procs["kinematics"].wait_for_count(_waiting_line(ep), 2, timeout=30)
        for i, (name, p) in enumerate(procs.items()):
            if name != "sim":  # the sim last: it owns the ptys the driver holds
                os.kill(p.popen.pid, signal.SIGTERM if i % 2 else signal.SIGINT)
        for name, p in procs.items():
            if name == "sim":
                continue
            assert _exit_code(p) == 0, (name, p.output())
        os.kill(procs["sim"].popen.pid, signal.SIGTERM)
        assert _exit_code(procs["sim"]) == 0, procs["sim"].output()
        for name, p in procs.items():
            out = p.output()
            assert "Traceback" not in out, (name, out)
            assert f"{name} ready" not in out, (name, out)
            assert f"stopped while waiting for the router at {ep}" in out, (name, out)
    finally:
        for p in procs.values():
            p.kill9()


def test_a_waiting_service_connects_when_the_router_comes() -> None:
    ep = _dead_endpoint()
    svc = hexapod("kinematics", "--robot", ROBOT, "--connect", ep)
    router: Proc | None = None
    try:
        svc.wait_for(_waiting_line(ep), timeout=30)
        router = hexapod("router", "--listen", ep)
        router.wait_for("router ready", timeout=30)
        svc.wait_for("kinematics ready", timeout=30)
        svc.wait_for(f"connected to the router at {ep}", timeout=5)
        assert svc.stop() == 0, svc.output()
    finally:
        svc.kill9()
        if router is not None:
            router.stop()


# --- hexapod walk --------------------------------------------------------------------------


def test_walk_timeout_bounds_the_wait_for_the_router() -> None:
    ep = _dead_endpoint()
    walk = hexapod("walk", "--to", "1", "0", "--timeout", "3", "--connect", ep)
    try:
        walk.wait_for(_waiting_line(ep), timeout=30)
        # 3 s of --timeout: it must end by itself, long before this bound.
        assert _exit_code(walk) == 1, walk.output()
        assert "timeout" in walk.output()
        assert "Traceback" not in walk.output()
    finally:
        walk.kill9()


def test_walk_stops_on_ctrl_c_while_waiting() -> None:
    ep = _dead_endpoint()
    walk = hexapod("walk", "--to", "1", "0", "--connect", ep)  # --timeout 120 s
    try:
        walk.wait_for(_waiting_line(ep), timeout=30)
        os.kill(walk.popen.pid, signal.SIGINT)
        assert _exit_code(walk) == 1, walk.output()
        assert "stopped" in walk.output() and "Traceback" not in walk.output()
    finally:
        walk.kill9()


def test_walk_timeout_with_a_router_but_no_gait(router: str) -> None:
    walk = hexapod("walk", "--to", "1", "0", "--timeout", "2", "--connect", router)
    try:
        assert _exit_code(walk) == 1, walk.output()
        assert "no gait status" in walk.output(), walk.output()
    finally:
        walk.kill9()


# --- hexapod up: the router's address ----------------------------------------------------


@pytest.mark.parametrize("ep,loopback", [
    ("tcp/127.0.0.1:7447", True), ("tcp/127.0.0.2:7000", True), ("tcp/[::1]:7447", True),
    ("tcp/localhost:7447", True), ("udp/127.0.0.1:7447", True),
    ("tcp/0.0.0.0:7447", False), ("tcp/[::]:7447", False), ("tcp/192.168.1.20:7447", False),
    ("tcp/laptop.local:7447", False), ("tcp/127.0.0.1", False), ("127.0.0.1:7447", False),
])
def test_loopback_endpoints(ep: str, loopback: bool) -> None:
    assert is_loopback_endpoint(ep) is loopback
    if not loopback:
        with pytest.raises(ValueError, match="deploy up --host laptop"):
            check_listen(ep)


def test_up_refuses_a_router_the_network_can_reach() -> None:
    up = hexapod("up", "--listen", f"tcp/0.0.0.0:{free_port()}", "--no-telemetry")
    try:
        assert _exit_code(up) == 2, up.output()
        out = up.output()
        assert "not a loopback endpoint" in out and "hexapod deploy up --host laptop" in out
        assert "router ready" not in out and "Traceback" not in out
    finally:
        up.kill9()


# --- hexapod up: stopped in every way ----------------------------------------------------


def _up(tmp_path: Path, *args: str) -> Proc:
    env = {"HEXAPOD_RUN_DIR": str(tmp_path), "HOME": str(tmp_path),
           "HEXAPOD_DATA": str(tmp_path / "data")}
    return hexapod("up", "--robot", ROBOT, "--listen", f"tcp/127.0.0.1:{free_port()}",
                   "--no-telemetry", *args, env=env)


def _stop_and_check(up: Proc, how: signal.Signals, kids: list[int], code: int) -> None:
    """Signal the launcher alone (as a terminal's Ctrl-C does: the services run in their
    own sessions) and check that it and every process it started are gone."""
    assert kids, "the launcher has no children to check"
    groups = set(kids)  # each service leads its own process group
    watch = ExitWatch(kids)
    try:
        os.kill(up.popen.pid, how)
        got = _exit_code(up)
        left = watch.wait(EXIT_BOUND_S)
    finally:
        watch.close()
    assert not left, f"orphans after {how.name}: {left}\n{up.output()}"
    assert not group_members(groups), f"left in the services' groups: {group_members(groups)}"
    if how == signal.SIGKILL:
        assert got == -signal.SIGKILL
    else:
        assert got == code, (got, up.output())
        assert "Traceback" not in up.output(), up.output()


@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGKILL])
def test_up_leaves_no_orphan_however_it_is_stopped(tmp_path: Path, how: signal.Signals) -> None:
    up = _up(tmp_path, "--only", "kinematics,monitor")
    try:
        up.wait_for("system up: router, kinematics, monitor", timeout=90)
        kids = children(up.popen.pid)
        assert len(kids) == 3, (kids, up.output())
        _stop_and_check(up, how, kids, code=0)
    finally:
        up.kill9()


@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGKILL])
def test_up_stops_while_the_stabiliser_grows_its_trees(tmp_path: Path,
                                                       how: signal.Signals) -> None:
    """No cached trees: the stabiliser grows them (minutes) before it is ready; a stop
    then ends it at once and leaves no partial cache."""
    up = _up(tmp_path, "--only", "stabiliser")
    try:
        up.wait_for("building RRT* trees", timeout=90)
        kids = children(up.popen.pid)
        assert len(kids) == 2, (kids, up.output())
        _stop_and_check(up, how, kids, code=1)
        assert "stabiliser ready" not in up.output()
        if how == signal.SIGINT:
            assert "stopped while stabiliser was starting" in up.output(), up.output()
        trees = tmp_path / "data" / "trees"
        assert not trees.exists() or not list(trees.iterdir()), list(trees.iterdir())
    finally:
        up.kill9()


def test_demo_stops_on_ctrl_c_mid_walk(tmp_path: Path) -> None:
    up = _up(tmp_path, "--demo", "--stabiliser", "off",
             "--only", "sim,driver,kinematics,monitor,gait")
    try:
        up.wait_for("[demo] walk: goal", timeout=180)
        kids = children(up.popen.pid)
        assert len(kids) == 6, (kids, up.output())
        _stop_and_check(up, signal.SIGINT, kids, code=1)
        assert "demo stopped" in up.output(), up.output()
        assert "[demo] done" not in up.output()
    finally:
        up.kill9()


def test_hexapod_entry_point_is_the_tools_cli() -> None:
    """The installed `hexapod` script runs tools.cli (and a wrong command says so)."""
    exe = Path(sys.executable).with_name("hexapod")
    if not exe.is_file():
        pytest.skip("no installed hexapod script next to the interpreter")
    p = Proc([str(exe), "no-such-command"])
    assert _exit_code(p) == 2
    assert "unknown command" in p.output()
