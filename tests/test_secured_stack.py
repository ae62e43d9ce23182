"""The whole secured stack as deployed, and the ACL's role table against the code.

``hexapod deploy up --host laptop --sim`` runs the router with its ACL (rendered from
deploy/laptop/acl.toml), user/password logins, the simulated robot and a local driver
that logs in over mutual TLS exactly as the PandaBoard's does, and every laptop service.
Every one of those processes (and a ``hexapod walk``, a ``hexapod deploy status``) runs
with the zenoh tap (tests/zenoh_tap), which records each flow its code uses.

The scenario: the operator walks the robot a little (``hexapod walk``), then does by
hand what a person at a console may do (kinematics, torque, sim and gait/control
queries); the long-tibia robot is stood with its middle-left foot on the low-friction
plate and shoved so that the foot slips and the state turns critical. Then:

- the gait is paused (by the stabiliser) while the stabiliser recovers, publishes no
  command from its pause until ``recovered``, and no goal of the gait reaches the
  emulated bus (its write log) from the stabiliser's first goal until ``recovered``;
  afterwards the gait is handed back;
- every flow a service (or tool) used is in its ACL role, and every flow a role grants
  is used by its code: seen in this run, or, for a path only a fault takes (e.g. the
  stabiliser re-arming servos after an overload), named in the service's source.

Everything waits on events (messages, lines), never on bare sleeps; the RRT* trees are
grown small (as tests/test_stabiliser_e2e.py does) so the whole module takes about a
minute.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import pytest

zenoh = pytest.importorskip("zenoh")

from common import messages as msg  # noqa: E402
from common.keys import SUFFIXES, Keys  # noqa: E402
from common.model import load_model  # noqa: E402
from common.protocol import ax18a  # noqa: E402
from common.session import close_quietly  # noqa: E402
from tests.acl_flows import any_robot, flow_problems, read_tap, tap_env  # noqa: E402
from tests.procs import REPO, Proc, Teleop, free_port, hexapod  # noqa: E402
from tools import deploy  # noqa: E402

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the certificates"),
]

ROBOT = "phantomx_long"
WAIT = 60.0  # generous bound for what must happen (never a timing claim)
PUSHES = 4  # shoves (12 N backwards for 0.6 s) before giving up on a critical state
A_GOAL = ax18a.register("Goal Position").address
BATCH_GAP_S = 0.003  # the goal writes of one SYNC_WRITE (or one hold) land within µs
SERVICES = ("driver", "sim", "kinematics", "monitor", "gait", "stabiliser", "telemetry")


# --------------------------------------------------------------------------- the stack


@dataclass
class Stack:
    dir: Path
    secrets: Path
    tap: Path
    env: dict[str, str]
    up: Proc

    def config(self, user: str) -> Path:
        return self.secrets / "zenoh" / f"{user}.json5"

    def login(self, user: str) -> zenoh.Session:
        return zenoh.open(deploy.client_config(self.config(user), connect_timeout_ms=10000))


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    d = tmp_path_factory.mktemp("secured")
    trees = d / "data" / "trees" / f"{ROBOT}.npz"
    subprocess.run([sys.executable, "-m", "tools.cli", "trees", "build", "--robot", ROBOT,
                    "--inclinations", "0:0:5", "--nodes", "1200", "--quiet", "--out",
                    str(trees)], check=True, timeout=300, cwd=REPO)
    secrets = d / "secrets"
    env = {"HEXAPOD_RUN_DIR": str(d / "run"), "HEXAPOD_DATA": str(d / "data"),
           "HEXAPOD_SECRETS": str(secrets), **tap_env(d / "tap")}
    made = subprocess.run([sys.executable, "-m", "tools.cli", "deploy", "secrets"],
                          env={**os.environ, **env}, cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert made.returncode == 0, made.stdout + made.stderr
    up = hexapod("deploy", "up", "--host", "laptop", "--sim", "--robot", ROBOT,
                 "--tcp", f"tcp/127.0.0.1:{free_port()}",
                 "--tls-listen", f"tls/127.0.0.1:{free_port()}",
                 "--record", str(d / "deploy.rrd"), env=env)
    try:
        up.wait_for("deploy up (laptop)", timeout=300)
        yield Stack(d, secrets, d / "tap", env, up)
    finally:
        code = up.stop(timeout=60)
        assert code == 0, f"deploy up exited with {code}:\n" + up.output()[-4000:]


# --------------------------------------------------------------------------- observing


@dataclass
class Seen:
    """What the test's own logins saw, each item with its arrival time (monotonic)."""

    events: list[tuple[float, dict]] = field(default_factory=list)
    status: list[tuple[float, dict]] = field(default_factory=list)
    cmds: list[tuple[float, dict]] = field(default_factory=list)
    servo: list[tuple[float, dict]] = field(default_factory=list)
    truth: list[tuple[float, dict]] = field(default_factory=list)
    states: list[tuple[float, dict]] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def add(self, into: list, m: dict) -> None:
        with self.cond:
            into.append((time.monotonic(), m))
            self.cond.notify_all()

    def wait(self, what: str, pred: Callable[[], Any], timeout: float = WAIT) -> Any:
        with self.cond:
            got = self.cond.wait_for(pred, timeout)
        assert got, f"timed out waiting for {what}"
        return got

    def event(self, name: str, after: float) -> tuple[float, dict] | None:
        return next(((rx, e) for rx, e in self.events if rx > after and e["event"] == name),
                    None)


def _decoder(schema, seen: Seen, into: list) -> Callable[[zenoh.Sample], None]:
    def cb(sample: zenoh.Sample) -> None:
        with contextlib.suppress(msg.MessageError):
            seen.add(into, schema.decode(sample.payload.to_bytes()))

    return cb


def _query(session: zenoh.Session, key: str, payload: bytes | None,
           timeout: float = 10.0) -> dict:
    for r in session.get(key, payload=payload, timeout=timeout):
        assert r.ok is not None, f"{key}: {r.err.payload.to_bytes().decode(errors='replace')}"
        # Unpacked without the contract's size limit: a write log is larger than a message.
        return msgpack.unpackb(r.ok.payload.to_bytes())
    raise AssertionError(f"{key}: nobody answered (a queryable the ACL does not let through?)")


@dataclass
class Scenario:
    seen: Seen
    t_push: float
    critical: tuple[float, dict]
    executing: tuple[float, dict]
    recovered: tuple[float, dict]
    writelog: dict
    handed_back: dict
    status_text: str


@pytest.fixture(scope="module")
def scenario(stack: Stack) -> Iterator[Scenario]:
    keys = Keys(ROBOT)
    seen = Seen()
    viewer, operator = stack.login("viewer"), stack.login("operator")
    subs = []
    try:
        subs = [viewer.declare_subscriber(keys.stabiliser_event,
                                          _decoder(msg.STABILISER_EVENT, seen, seen.events)),
                viewer.declare_subscriber(keys.gait_status,
                                          _decoder(msg.GAIT_STATUS, seen, seen.status)),
                viewer.declare_subscriber(keys.servo_cmd,
                                          _decoder(msg.SERVO_CMD, seen, seen.cmds)),
                viewer.declare_subscriber(keys.servo_state,
                                          _decoder(msg.SERVO_STATE, seen, seen.servo)),
                viewer.declare_subscriber(keys.sim_truth,
                                          _decoder(msg.SIM_TRUTH, seen, seen.truth)),
                viewer.declare_subscriber(keys.state, _decoder(msg.STATE, seen, seen.states))]
        _gait_commanding(seen, operator, keys, after=0.0)

        t_push, critical = _slip_until_critical(seen, operator, keys)
        done = seen.wait("recovered (or failed)", lambda: seen.event("recovered", t_push)
                         or seen.event("failed", t_push))
        assert done[1]["event"] == "recovered", f"the recovery failed: {done[1]}"
        # The bus's write log now, before its bounded memory moves past the recovery.
        log = _query(operator, keys.sim_control,
                     msg.pack({"op": "writelog", "since": critical[1]["t"] - 1.0,
                               "limit": 20000}))
        executing = seen.event("executing", t_push)
        assert executing is not None, [e["event"] for _, e in seen.events]
        # Handed back: the gait commands again (not paused, owns the servos).
        rec_rx = done[0]
        seen.wait("the gait handed back after recovered", lambda: any(
            rx > rec_rx and st["mode"] != "paused" and st.get("servos") == "owned"
            for rx, st in seen.status))
        back = _query(operator, keys.gait_control,
                      msg.GAIT_CONTROL.encode(op="status", owner="operator"))

        # What a person may do by hand (and what makes each service answer its queries).
        desc = _query(viewer, keys.description, None)
        fk = _query(viewer, keys.fk, msg.FK_REQUEST.encode(joints=desc["nominal_joints"]))
        _query(viewer, keys.ik, msg.IK_REQUEST.encode(tips=fk["tips"]))
        torque = _query(operator, keys.servo_torque, msg.TORQUE_REQUEST.encode(enable=True))
        assert torque["enabled"], torque
        _query(operator, keys.sim_control, msg.pack({"op": "status"}))

        # A person's keyboard teleop with the operator's login: a latched key walks the
        # robot at a velocity, quitting stops it (its flows are the operator's).
        t_tele = time.monotonic()
        tele = Teleop("--robot", ROBOT, "--zenoh-config", str(stack.config("operator")),
                      "--latch", env=stack.env)
        try:
            tele.wait_for("teleop ready", timeout=60)
            tele.type("w")
            seen.wait("the gait walking at the teleop's velocity", lambda: any(
                rx > t_tele and st["mode"] == "walking" and st.get("velocity", [0.0])[0] > 0.0
                for rx, st in seen.status))
            tele.type("x")
            assert tele.popen.wait(timeout=15) == 0, tele.output()
            t_quit = time.monotonic()
            seen.wait("the gait idle after the teleop quit", lambda: any(
                rx > t_quit and st["mode"] == "idle" for rx, st in seen.status))
        finally:
            tele.stop()

        # The operator's tool, `hexapod walk` (its flows are those of a walk: it follows the
        # gait's status and the ground truth, then puts the goal — here: stand).
        walk = hexapod("walk", "--robot", ROBOT, "--zenoh-config",
                       str(stack.config("operator")), "--stop", "--timeout", "60",
                       env=stack.env)
        assert _exit_code(walk, 90) == 0, walk.output()
        # The viewer's tool: who is alive, as the router knows it.
        status = hexapod("deploy", "status", env=stack.env)
        assert _exit_code(status, 60) == 0, status.output()
        result = Scenario(seen, t_push, critical, executing, done, log, back, status.output())
    except AssertionError as exc:
        tail = "\n".join(stack.up.lines[-150:])
        classes = [st["class"] for _, st in seen.states[-100:]]
        raise AssertionError(f"{exc}\nlast states: {classes}\nevents: "
                             f"{[e for _, e in seen.events]}\n--- deploy up:\n{tail}") from None
    finally:
        for sub in subs:
            sub.undeclare()
        close_quietly(viewer)
        close_quietly(operator)
    yield result


def _exit_code(proc: Proc, timeout: float) -> int | None:
    """Wait for a tool to finish by itself (stopped, and None, if it does not)."""
    try:
        return proc.popen.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.stop()
        return None


def _slip_until_critical(seen: Seen, operator: zenoh.Session,
                         keys: Keys) -> tuple[float, tuple[float, dict]]:
    """The slip: the plate under the middle-left foot, the robot settles on it for a
    second of its own states, then a shove backwards — the plate foot slides before the
    body tilts into the critical band — until the stabiliser reports a critical state.
    On a loaded machine the simulator falls behind real time and a slide spread over more
    wall time can stay under the monitor's slip threshold (tests/test_stabiliser_e2e.py
    sees it too), so after three quiet seconds of states the plate is laid again under the
    foot and the robot shoved again."""
    quiet = []
    for _ in range(PUSHES):
        _query(operator, keys.sim_control, msg.pack({"op": "plate", "leg": 2,
                                                     "friction": 0.05}))
        t_plate = time.monotonic()
        seen.wait("a stable state a second after the plate", lambda t=t_plate: any(
            rx > t and st["class"] == "stable" and st["t"] > t + 1.0
            for rx, st in seen.states[-50:]))
        _gait_commanding(seen, operator, keys, after=t_plate)
        t_push = time.monotonic()
        _query(operator, keys.sim_control, msg.pack({"op": "push", "force": [-12.0, 0.0, 0.0],
                                                     "duration": 0.6}))
        seen.wait("a critical event or three quiet seconds", lambda t=t_push: (
            seen.event("critical", t) or any(st["t"] > t + 3.0 for _, st in seen.states[-5:])))
        critical = seen.event("critical", t_push)
        if critical is not None:
            print(f"critical after shove {len(quiet) + 1}: {critical[1]['violations']}")
            return t_push, critical
        quiet.append(_what_the_shove_did(seen, t_push))
    raise AssertionError(f"no shove made a critical state: {quiet}")


def _what_the_shove_did(seen: Seen, t_push: float) -> str:
    """How far and fast the plate foot slid (ground truth), the largest slip the monitor
    saw, and how fast the simulator and the servo states ran meanwhile."""
    with seen.cond:
        feet = [m["feet"][2] for rx, m in seen.truth if rx > t_push and "feet" in m]
        slips = [st["slip"][2] for rx, st in seen.states if rx > t_push and "slip" in st]
        classes = sorted({st["class"] for rx, st in seen.states if rx > t_push})
        truth = [(rx, m["t"]) for rx, m in seen.truth if rx > t_push]
        speed = max((m["foot_speed"][2] for rx, m in seen.truth if rx > t_push),
                    default=math.nan)
        polls = [rx for rx, _ in seen.servo if rx > t_push]
    slid = max((math.dist(f[:2], feet[0][:2]) for f in feet), default=math.nan)
    # The simulator's pace: sim time over wall time (below 1: it fell behind real time,
    # and a slide takes that much longer for the monitor).
    pace = ((truth[-1][1] - truth[0][1]) / (truth[-1][0] - truth[0][0])
            if len(truth) > 1 and truth[-1][0] > truth[0][0] else math.nan)
    rate = (len(polls) - 1) / (polls[-1] - polls[0]) if len(polls) > 1 else math.nan
    return (f"plate foot slid {slid * 1000:.1f} mm at up to {speed:.3f} m/s, the monitor's "
            f"slip up to {max(slips, default=math.nan):.3f} m/s, classes {classes}; sim at "
            f"{pace:.2f}x real time, servo states at {rate:.0f} Hz")


def _gait_commanding(seen: Seen, operator: zenoh.Session, keys: Keys, after: float) -> float:
    """Wait until the gait owns the servos and is not paused (a loaded machine can make
    the driver miss its servos for 0.1 s: the gait then pauses and waits for a resume,
    which the operator sends, as a person would). Returns when it was seen so."""
    deadline = time.monotonic() + WAIT
    while True:
        left = deadline - time.monotonic()
        assert left > 0, f"the gait does not command: {seen.status[-1:] or 'no status'}"

        rx, s = seen.wait("gait/status", lambda since=after: _newest(seen.status, since), left)
        if s["mode"] != "paused" and s.get("servos") == "owned":
            return rx
        if s["mode"] == "paused" and s.get("owner") != "stabiliser":  # its hand-back comes
            _query(operator, keys.gait_control, msg.GAIT_CONTROL.encode(op="resume",
                                                                        owner="operator"))
        after = rx


def _newest(items: list[tuple[float, dict]], after: float) -> tuple[float, dict] | None:
    fresh = [item for item in items if item[0] > after]
    return fresh[-1] if fresh else None


# --------------------------------------------------------------------------- the bus


def goal_batches(entries: list[list[float]]) -> list[tuple[float, dict[int, int]]]:
    """The write log's Goal Position writes as (time, {servo id: ticks}), one batch per
    command or hold: the 18 goals of one land within microseconds."""
    out: list[tuple[float, dict[int, int]]] = []
    for t, ident, address, value in sorted(entries):
        if int(address) != A_GOAL:
            continue
        if not out or t - out[-1][0] > BATCH_GAP_S:
            out.append((float(t), {}))
        out[-1][1][int(ident)] = int(value)
    return out


def ticks_of(position: list[float], model) -> dict[int, int]:
    return {ident: ax18a.joint_to_ticks(model, j, q)
            for j, (ident, q) in enumerate(zip(model.servos.ids, position, strict=True))}


def consistent(batch: dict[int, int], goal: dict[int, int], tolerance: int = 0) -> bool:
    """Every servo of the batch got this goal (within ``tolerance`` ticks)."""
    return all(i in goal and abs(goal[i] - v) <= tolerance for i, v in batch.items())


# --------------------------------------------------------------------------- the tests


def test_gait_paused_and_off_the_bus_while_the_stabiliser_recovers(scenario: Scenario) -> None:
    """From the gait's acknowledged pause (it answers once the driver confirmed its
    release; ``executing`` says when that was) to ``recovered``: the gait's status says
    paused by the stabiliser, the gait publishes no command, and every goal on the bus
    is a stabiliser command or a hold (the present position) — none is the gait's. All
    the times compared are this host's monotonic clock (every process runs here)."""
    seen = scenario.seen
    crit = scenario.critical[1]
    execu = scenario.executing[1]
    rec = scenario.recovered[1]
    t_ack = execu["trigger_rx_t"] + execu["paused_s"]
    assert execu["trigger_rx_t"] <= t_ack <= execu["t"] <= rec["t"], (t_ack, execu, rec)

    statuses = [st for _, st in seen.status if t_ack <= st["t"] <= rec["t"]]
    assert statuses, "no gait status while the stabiliser recovered"
    assert all(st["mode"] == "paused" for st in statuses), [st["mode"] for st in statuses]
    assert {st.get("owner") for st in statuses} == {"stabiliser"}, statuses[-1]

    gait_cmds = [c for _, c in seen.cmds if c["source"] == "gait"]
    late = [c["seq"] for c in gait_cmds if t_ack <= c["t"] <= rec["t"]]
    assert late == [], f"gait commands while it was paused: seq {late}"
    stab_cmds = [c for _, c in seen.cmds if c["source"] == "stabiliser"
                 and crit["t"] <= c["t"] <= rec["t"]]
    assert stab_cmds, "the stabiliser commanded nothing"
    after_crit = sum(1 for c in gait_cmds if crit["t"] < c["t"] < t_ack)
    print(f"critical → pause acknowledged: {t_ack - crit['t']:.3f} s, {after_crit} gait "
          f"commands meanwhile; stabiliser commands: {len(stab_cmds)}")

    log = scenario.writelog
    assert log["lost"] == 0 and log["dropped"] == 0, {k: log[k] for k in ("lost", "dropped")}
    model = load_model(ROBOT)
    ours = [ticks_of(c["position"], model) for c in stab_cmds]
    theirs = [ticks_of(c["position"], model) for c in gait_cmds]
    held = [ticks_of(m["position"], model) for _, m in seen.servo
            if t_ack - 1.0 <= m["t"] <= rec["t"]]
    window = [(t, b) for t, b in goal_batches(log["entries"]) if t_ack <= t <= rec["t"]]
    assert window, "no goal reached the bus during the recovery"
    foreign = [t for t, b in window if not any(consistent(b, c) for c in ours)
               and not any(consistent(b, h, tolerance=1) for h in held)]
    assert foreign == [], f"{len(foreign)} of {len(window)} goal batches neither the " \
        f"stabiliser's nor a hold, at t = {foreign[:5]}"
    # A hold where the robot stands may equal a gait goal tick for tick; the gait sent
    # none meanwhile (above), so such a batch is the driver's hold.
    n_ours = sum(1 for _, b in window if any(consistent(b, c) for c in ours))
    n_like_gait = sum(1 for _, b in window if any(consistent(b, g) for g in theirs)
                      and not any(consistent(b, c) for c in ours))
    print(f"goal batches on the bus during the recovery: {len(window)}: {n_ours} stabiliser "
          f"commands, {len(window) - n_ours} holds ({n_like_gait} equal to a gait goal)")

    back = scenario.handed_back
    assert back["mode"] != "paused" and back.get("owner", "") == "", back


def test_every_flow_is_in_its_acl_role_and_no_more(stack: Stack, scenario: Scenario) -> None:
    """The tap saw every flow of every process of the run; each one must be in its user's
    role (else the router drops it: a service that silently cannot do its job), and each
    flow a service's role grants must be used by that service's code (else the ACL allows
    more than the code needs)."""
    assert re.search(r"alive: .*gait", scenario.status_text), scenario.status_text
    used = read_tap(stack.tap)
    assert "(no user)" not in used, used.get("(no user)")
    assert set(SERVICES) <= set(used), sorted(used)
    roles = deploy.load_acl()
    problems = flow_problems(roles, used)
    # A flow only a fault's path takes (not run here) counts as used when the service's
    # own source names its key; said aloud so it stays visible.
    static_only = []
    for p in list(problems):
        m = re.match(r"(\w+) may (\w+) on (\S+) .*no code of it did", p)
        if m and m.group(1) in SERVICES and _named_in_source(m.group(1), m.group(3)):
            problems.remove(p)
            static_only.append(f"{m.group(1)} {m.group(2)} {m.group(3)}")
    print("flows seen in the run:")
    for user in sorted(used):
        for kind in sorted(used[user]):
            print(f"  {user:<11} {kind:<30} {sorted(any_robot(k) for k in used[user][kind])}")
    print("granted flows named in the source but not run:", static_only or "none")
    assert problems == [], "\n".join(problems)


_ATTR_OF = {suffix: attr for attr, suffix in SUFFIXES.items()}


def _named_in_source(service: str, key: str) -> bool:
    """Does the service's code name this key (``keys.<attr>``)?"""
    attr = "alive_all" if key == "alive/*" else _ATTR_OF.get(key)
    if attr is None:
        return False
    pattern = re.compile(rf"\bkeys\.{attr}\b")
    return any(pattern.search(f.read_text(encoding="utf-8"))
               for f in (REPO / "services" / service).rglob("*.py"))
