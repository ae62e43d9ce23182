"""Walking the simulated robot 1 m per gait and platform: speed, error, tilt, timing, CPU.

Run: ``hexapod bench walk [--robot R ...] [--gait G ...] [--repeats N] [--goal M]
[--code LABEL=DIR ...]``.

For every platform, gait and repeat it starts the one-box system as
``hexapod up --robot R --listen EP --telemetry "" --stabiliser off`` does (the
launcher's own service specs, every service its own process, a free loopback port, a
temporary run directory), with the gait service given ``--gait G``, waits for the
robot to stand, sends ``gait/goal {x: goal, y: 0}`` and records until the gait is idle
again. Reported:

* speed: ground-truth (``sim/truth``) planar distance from the first ``walking`` to
  the first ``idle`` gait status, over that time (the start and stop included), the
  same over the middle half of that time, and the gait's nominal speed
  (stride / (duty factor × cycle time)) for comparison;
* the final position error (truth, 0.5 s after idle) and max |roll| / |pitch| (truth)
  while walking;
* the monitor's latency, ``state.latency_s`` (servo state received → state published,
  inside the monitor), and the rate of ``state`` messages received here while walking;
* command jitter: the inter-arrival times of ``servo/cmd`` at a subscriber here
  (through the router, as the driver gets them), as |Δt − 1/rate| p50 / p99 at the
  gait's 50 Hz; and, from the gait's own clock (its ``--timing-log``,
  services/gait/timing.py), the same of the moments each command went out, how late
  each tick woke (after its absolute deadline), its work, the ticks whose work did not
  fit the period, and the state → command latency: from the driver's ``t`` of the
  newest servo state the gait had received when it sent a command (the measurement the
  command is the answer to: one host, one monotonic clock) to the sending, and the same
  from the newest monitor ``state``'s ``t``;
* CPU (% of one core: Δ(utime + stime) / Δ wall over the walk) and peak RSS of every
  service process, found in ``/proc`` as children of this process whose command line
  is ``… -m tools.cli <name>``, and their sum with and without the simulator (the robot's
  stand-in);
* the load average at the end of every walk.

``--code LABEL=DIR`` (repeatable) also walks the system of another checkout (``git
archive COMMIT | tar -x -C DIR``), in turn with this one (``new``) within every repeat,
so both see the same machine (a checkout whose gait has no ``--timing-log`` gets the
subscriber's figures only). ``--busy N`` runs N busy-loop processes beside every walk:
a host as loaded as CI's, where the servo polls come late and the gait's ticks jitter.

Prints Markdown tables of medians over the repeats. The machine's other load shows
up in the numbers: compare within one run.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import tools.launcher as launcher  # noqa: E402
from common.keys import Keys  # noqa: E402
from common.messages import GAIT_GOAL, unpack  # noqa: E402
from common.model import load_model  # noqa: E402
from common.rotations import quat_to_rpy  # noqa: E402
from common.session import close_quietly, open_session  # noqa: E402
from services.gait.planners import default_params, gait_schedule  # noqa: E402
from services.gait.timing import read_log  # noqa: E402
from tests.procs import free_port  # noqa: E402
from tools.launcher import System, system_specs  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
GAIT_HZ = 50.0  # the gait service's default --rate
ROBOTS = ("phantomx", "phantomx_long")
GAITS = ("tripod", "ripple", "wave")
NEW = "new"
ROBOT_STAND_IN = "sim"  # not part of the control system: the robot itself


# --- /proc ----------------------------------------------------------------------------

def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all threads), from /proc/<pid>/stat."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return math.nan


def service_children(parent: int) -> dict[str, int]:
    """name → pid of the children of ``parent`` running ``-m tools.cli <name>``."""
    found: dict[str, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid != parent:
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().decode(errors="replace").split("\0")
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
        if "tools.cli" in argv:
            i = argv.index("tools.cli")
            if i + 1 < len(argv):
                found[argv[i + 1]] = int(entry)
    return found


# --- recording ------------------------------------------------------------------------

@dataclass
class Recorder:
    """Timestamps (monotonic, on arrival) and decoded messages of the keys measured."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    truth: list[tuple[float, dict]] = field(default_factory=list)
    states: list[tuple[float, float]] = field(default_factory=list)  # (arrival, latency_s)
    cmds: list[tuple[float, float]] = field(default_factory=list)  # (arrival, sender's t)
    status: list[tuple[float, str]] = field(default_factory=list)  # (arrival, mode)
    reason: str = ""  # the gait's newest reason (why it paused or stopped)

    def subscribe(self, session, keys: Keys) -> list:
        return [
            session.declare_subscriber(keys.sim_truth, self._truth),
            session.declare_subscriber(keys.state, self._state),
            session.declare_subscriber(keys.servo_cmd, self._cmd),
            session.declare_subscriber(keys.gait_status, self._status),
        ]

    def _truth(self, s) -> None:
        now = time.monotonic()
        m = unpack(s.payload.to_bytes())
        with self.lock:
            self.truth.append((now, m))

    def _state(self, s) -> None:
        now = time.monotonic()
        m = unpack(s.payload.to_bytes())
        with self.lock:
            self.states.append((now, float(m.get("latency_s", math.nan))))

    def _cmd(self, s) -> None:
        now = time.monotonic()
        m = unpack(s.payload.to_bytes())
        with self.lock:
            self.cmds.append((now, float(m.get("t", math.nan))))

    def _status(self, s) -> None:
        now = time.monotonic()
        m = unpack(s.payload.to_bytes())
        with self.lock:
            self.status.append((now, str(m.get("mode"))))
            if m.get("reason"):
                self.reason = str(m.get("reason"))

    def last_mode(self) -> str | None:
        with self.lock:
            return self.status[-1][1] if self.status else None


@dataclass
class Walk:
    speed: float  # m/s
    mid_speed: float  # m/s over the middle half of the walk
    duration: float  # s
    error: float  # m
    max_roll: float  # deg
    max_pitch: float  # deg
    latency_p50: float  # s
    latency_p99: float
    state_hz: float
    cmd_hz: float
    jitter_p50: float  # s, |Δt − period| at the subscriber
    jitter_p99: float
    cpu: dict[str, float]  # % of one core
    rss: dict[str, float]  # MiB, peak
    load: str = ""  # load average at the end of the walk
    # From the gait's --timing-log (NaN without one), s:
    send_jitter_p50: float = math.nan  # |Δ(sent) − period|
    send_jitter_p99: float = math.nan
    late_p50: float = math.nan  # woke − deadline
    late_p99: float = math.nan
    work_p99: float = math.nan
    work_max: float = math.nan
    overruns: int = 0
    ticks: int = 0
    servo_to_cmd_p50: float = math.nan  # sent − the newest servo state's t
    servo_to_cmd_p99: float = math.nan
    state_to_cmd_p50: float = math.nan  # sent − the newest monitor state's t
    state_to_cmd_p99: float = math.nan


def pct(xs: np.ndarray, q: float) -> float:
    return float(np.percentile(xs, q)) if xs.size else math.nan


def nominal_speed(robot: str, gait: str) -> float:
    p = default_params(load_model(robot), gait)
    return p.stride / (gait_schedule(gait).duty_factor * p.cycle_time)


def has_timing_log(code: Path) -> bool:
    return "--timing-log" in (code / "services" / "gait" / "main.py").read_text()


def walk_once(robot: str, gait: str, goal: float, timeout: float, code: Path = REPO) -> Walk:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(robot)
    with tempfile.TemporaryDirectory(prefix="bench-walk-") as tmp:
        os.environ["HEXAPOD_RUN_DIR"] = tmp
        timing_log = Path(tmp) / "gait-timing.csv" if has_timing_log(code) else None
        specs = system_specs(robot, "flat", endpoint, 0.0, stabiliser="off", telemetry=None)
        for s in specs:
            if s.name == "gait":
                # (a new list: the specs share their common one)
                s.args = [*s.args, "--gait", gait,
                          *(["--timing-log", str(timing_log)] if timing_log else [])]
        system = System(specs, quiet=True)
        session = None
        # The services run from ``code`` (cwd first on their sys.path: its packages win
        # over the editable install).
        launcher.REPO, repo = code, launcher.REPO
        try:
            system.start()
            pids = service_children(os.getpid())
            session = open_session(connect=endpoint)
            rec = Recorder()
            subs = rec.subscribe(session, keys)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and (len(rec.truth) < 50 or not rec.status):
                time.sleep(0.1)  # standing: a second of truth and a gait status
            if not rec.truth or not rec.status:
                raise RuntimeError("no ground truth / gait status within 30 s")
            session.declare_publisher(keys.gait_goal).put(GAIT_GOAL.encode(x=goal, y=0.0))
            t_goal = time.monotonic()
            t0 = t1 = None
            cpu0: dict[str, float] = {}
            rss: dict[str, float] = {n: 0.0 for n in pids}
            next_rss = 0.0
            while time.monotonic() - t_goal < timeout:
                time.sleep(0.01)
                mode = rec.last_mode()
                now = time.monotonic()
                if t0 is None and mode == "walking":
                    with rec.lock:
                        t0 = next(t for t, m in rec.status if t >= t_goal and m == "walking")
                    cpu0 = {n: cpu_seconds(p) for n, p in pids.items()}
                    w0 = now
                if t0 is not None and now >= next_rss:
                    for n, p in pids.items():
                        rss[n] = max(rss[n], rss_mib(p))
                    next_rss = now + 0.5
                if t0 is not None and mode == "idle":
                    with rec.lock:
                        t1 = next(t for t, m in rec.status if t > t0 and m == "idle")
                    break
            if t0 is None or t1 is None:
                raise RuntimeError(f"{robot}/{gait}: no walk to idle within {timeout:g} s "
                                   f"(last mode {rec.last_mode()}: {rec.reason})")
            w1 = time.monotonic()
            cpu = {n: 100 * (cpu_seconds(p) - cpu0[n]) / (w1 - w0) for n, p in pids.items()}
            dead = system.check_alive()
            if dead:
                raise RuntimeError(f"service(s) exited while walking: {dead}")
            time.sleep(0.5)
            for s in subs:
                s.undeclare()
        finally:
            launcher.REPO = repo
            if session is not None:
                close_quietly(session)
            system.stop()
        ticks = read_log(timing_log) if timing_log and timing_log.exists() else None
    w = summarise(rec, t0, t1, goal, cpu, rss)
    if ticks is not None:
        add_timing(w, ticks, t0, t1)
    return w


def add_timing(w: Walk, ticks: list, t0: float, t1: float) -> None:
    """The gait's own figures over the walk (its ticks between t0 and t1)."""
    walk = [t for t in ticks if t0 <= t.woke <= t1]
    sent = np.array([t.sent for t in walk if math.isfinite(t.sent)])
    period = 1.0 / GAIT_HZ
    jitter = np.abs(np.diff(sent) - period)
    late = np.array([t.late for t in walk])
    work = np.array([t.work for t in walk])
    servo = np.array([t.sent - t.servo_t for t in walk
                      if math.isfinite(t.sent) and math.isfinite(t.servo_t)])
    state = np.array([t.sent - t.state_t for t in walk
                      if math.isfinite(t.sent) and math.isfinite(t.state_t)])
    w.send_jitter_p50, w.send_jitter_p99 = pct(jitter, 50), pct(jitter, 99)
    w.late_p50, w.late_p99 = pct(late, 50), pct(late, 99)
    w.work_p99 = pct(work, 99)
    w.work_max = float(work.max()) if work.size else math.nan
    w.overruns = int((work > period).sum())
    w.ticks = len(walk)
    w.servo_to_cmd_p50, w.servo_to_cmd_p99 = pct(servo, 50), pct(servo, 99)
    w.state_to_cmd_p50, w.state_to_cmd_p99 = pct(state, 50), pct(state, 99)


def summarise(rec: Recorder, t0: float, t1: float, goal: float,
              cpu: dict[str, float], rss: dict[str, float]) -> Walk:
    truth = rec.truth

    def at(t: float) -> np.ndarray:
        i = min(range(len(truth)), key=lambda k: abs(truth[k][0] - t))
        return np.asarray(truth[i][1]["position"], dtype=float)

    before = [m for t, m in truth if t <= t0] or [truth[0][1]]
    start = np.asarray(before[-1]["position"], dtype=float)
    end_walk = at(t1)
    final = np.asarray(truth[-1][1]["position"], dtype=float)
    duration = t1 - t0
    speed = float(np.hypot(*(end_walk - start)[:2])) / duration
    ta, tb = t0 + 0.25 * duration, t1 - 0.25 * duration
    mid_speed = float(np.hypot(*(at(tb) - at(ta))[:2])) / (tb - ta)
    moved = final - start
    error = math.hypot(moved[0] - goal, moved[1])
    walking = [m for t, m in truth if t0 <= t <= t1]
    rpy = np.degrees(np.array([quat_to_rpy(np.asarray(m["quat"]))[:2] for m in walking]))
    lat = np.array([x for t, x in rec.states if t0 <= t <= t1 and math.isfinite(x)])
    n_states = sum(1 for t, _ in rec.states if t0 <= t <= t1)
    cmds = [(a, s) for a, s in rec.cmds if t0 <= a <= t1]
    period = 1.0 / GAIT_HZ
    arr = np.diff([a for a, _ in cmds])
    return Walk(
        speed=speed, mid_speed=mid_speed, duration=duration, error=error,
        max_roll=float(np.abs(rpy[:, 0]).max()), max_pitch=float(np.abs(rpy[:, 1]).max()),
        latency_p50=pct(lat, 50), latency_p99=pct(lat, 99), state_hz=n_states / duration,
        cmd_hz=len(cmds) / duration,
        jitter_p50=pct(np.abs(arr - period), 50), jitter_p99=pct(np.abs(arr - period), 99),
        cpu=cpu, rss=rss, load=" ".join(Path("/proc/loadavg").read_text().split()[:3]),
    )


def med(values: list[float]) -> float:
    v = [x for x in values if math.isfinite(x)]
    return statistics.median(v) if v else math.nan


@contextlib.contextmanager
def busy_loops(n: int) -> Iterator[None]:
    """n processes that spin on a core each while the block runs."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hexapod bench walk", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", action="append", choices=ROBOTS, default=None,
                   help="platform (repeatable; default both)")
    p.add_argument("--gait", action="append", choices=GAITS, default=None,
                   help="gait (repeatable; default all three)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--goal", type=float, default=1.0, help="m straight ahead")
    p.add_argument("--timeout", type=float, default=120.0, help="s per walk")
    p.add_argument("--code", action="append", default=[], metavar="LABEL=DIR",
                   help="also walk the system of the checkout DIR, in turn with this one")
    p.add_argument("--busy", type=int, default=0, metavar="N",
                   help="run N busy-loop processes beside each walk (a loaded host)")
    args = p.parse_args(argv)
    if args.repeats < 1 or not 0 < args.goal <= 5:
        p.error("--repeats must be ≥ 1 and --goal within (0, 5] m")
    if not 0 <= args.busy <= 16:
        p.error("--busy must be within 0..16")
    codes = {NEW: REPO}
    for spec in args.code:
        label, sep, path = spec.partition("=")
        if not sep or not label or label == NEW or not (Path(path) / "tools" / "cli.py").exists():
            p.error(f"--code {spec!r}: expected LABEL=DIR, DIR a checkout, LABEL not {NEW!r}")
        codes[label] = Path(path).resolve()
    robots, gaits = args.robot or list(ROBOTS), args.gait or list(GAITS)
    results: dict[tuple[str, str, str], list[Walk]] = {}
    failed: dict[tuple[str, str, str], list[str]] = {}
    load0 = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    for robot in robots:
        for gait in gaits:
            for _ in range(args.repeats):
                for label, code in codes.items():
                    try:
                        with busy_loops(args.busy):
                            w = walk_once(robot, gait, args.goal, args.timeout, code)
                    except RuntimeError as exc:  # a walk that did not end: an outcome
                        print(f"  {label} {robot} {gait}: FAILED: {exc}", file=sys.stderr,
                              flush=True)
                        failed.setdefault((label, robot, gait), []).append(str(exc))
                        results.setdefault((label, robot, gait), [])
                        continue
                    print(f"  {label} {robot} {gait}: {w.speed:.3f} m/s over {w.duration:.1f} s, "
                          f"error {w.error * 100:.1f} cm, latency p99 "
                          f"{w.latency_p99 * 1e3:.2f} ms, jitter p99 {w.jitter_p99 * 1e3:.2f} "
                          f"ms (sent {w.send_jitter_p99 * 1e3:.2f} ms), CPU "
                          f"{sum(w.cpu.values()):.0f} %, load {w.load}",
                          file=sys.stderr, flush=True)
                    results.setdefault((label, robot, gait), []).append(w)
    load1 = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    if failed:
        print("\nWalks that did not end at the goal (left out of the medians):\n")
        for (label, robot, gait), why in failed.items():
            print(f"- {label} {robot} {gait}: {len(why)} of {args.repeats}: {why[0]}")
    print_tables(args, {k: v for k, v in results.items() if v}, load0, load1)
    return 0


def ms(values: list[float]) -> str:
    return f"{med(values) * 1e3:.2f}"


def print_tables(args: argparse.Namespace, results: dict[tuple[str, str, str], list[Walk]],
                 load0: str, load1: str) -> None:
    print(f"\nWalking {args.goal:g} m on the simulated robots (flat scene, stabiliser off), "
          f"median of {args.repeats}; {os.cpu_count()} CPUs, {args.busy} busy loops beside, "
          f"load average {load0} → {load1}\n")
    print("| code | platform | gait | speed | middle half | nominal | walk time | final error "
          "| max abs roll | max abs pitch |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (label, robot, gait), rs in results.items():
        print(f"| {label} | {robot} | {gait} | {med([r.speed for r in rs]):.3f} m/s "
              f"| {med([r.mid_speed for r in rs]):.3f} m/s "
              f"| {nominal_speed(robot, gait):.3f} m/s | {med([r.duration for r in rs]):.1f} s "
              f"| {med([r.error for r in rs]) * 100:.1f} cm "
              f"| {med([r.max_roll for r in rs]):.2f}° | {med([r.max_pitch for r in rs]):.2f}° |")

    print("\n| code | platform | gait | monitor latency p50 / p99 | state rate "
          "| servo/cmd rate | cmd jitter p50 / p99 (subscriber) | p50 / p99 (gait's send times) "
          "| tick woke late p50 / p99 | tick work p99 / max | overruns | loads |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (label, robot, gait), rs in results.items():
        print(f"| {label} | {robot} | {gait} "
              f"| {ms([r.latency_p50 for r in rs])} / {ms([r.latency_p99 for r in rs])} ms "
              f"| {med([r.state_hz for r in rs]):.1f} /s | {med([r.cmd_hz for r in rs]):.1f} /s "
              f"| {ms([r.jitter_p50 for r in rs])} / {ms([r.jitter_p99 for r in rs])} ms "
              f"| {ms([r.send_jitter_p50 for r in rs])} / {ms([r.send_jitter_p99 for r in rs])} ms "
              f"| {ms([r.late_p50 for r in rs])} / {ms([r.late_p99 for r in rs])} ms "
              f"| {ms([r.work_p99 for r in rs])} / {ms([r.work_max for r in rs])} ms "
              f"| {sum(r.overruns for r in rs)} of {sum(r.ticks for r in rs)} "
              f"| {', '.join(r.load.split()[0] for r in rs)} |")

    print("\nState → command latency (the gait's send time − the t of the newest state it had)\n")
    print("| code | platform | gait | servo state → command p50 / p99 "
          "| monitor state → command p50 / p99 |")
    print("|---|---|---|---|---|")
    for (label, robot, gait), rs in results.items():
        servo = f"{ms([r.servo_to_cmd_p50 for r in rs])} / {ms([r.servo_to_cmd_p99 for r in rs])}"
        state = f"{ms([r.state_to_cmd_p50 for r in rs])} / {ms([r.state_to_cmd_p99 for r in rs])}"
        print(f"| {label} | {robot} | {gait} | {servo} ms | {state} ms |")

    services = sorted({n for rs in results.values() for r in rs for n in r.cpu})
    combos = list(results)
    print("\nCPU (% of one core) / peak RSS (MiB) per service process while walking\n")
    print("| service | " + " | ".join(f"{c} {r} {g}" for c, r, g in combos) + " |")
    print("|---|" + "---|" * len(combos))
    for name in services:
        cells = []
        for c in combos:
            rs = results[c]
            cells.append(f"{med([r.cpu.get(name, math.nan) for r in rs]):.1f} % / "
                         f"{med([r.rss.get(name, math.nan) for r in rs]):.0f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    for title, skip in (("whole system", ()), ("without the sim", (ROBOT_STAND_IN,))):
        cells = []
        for c in combos:
            cpu = med([sum(v for n, v in r.cpu.items() if n not in skip) for r in results[c]])
            rss = med([sum(v for n, v in r.rss.items() if n not in skip) for r in results[c]])
            cells.append(f"{cpu:.1f} % / {rss:.0f}")
        print(f"| **{title}** | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
