"""``hexapod teleop``: drive the robot from the keyboard in a terminal.

WASD or the arrows walk, Q / E turn, + / - scale the speed, space stops; R / F raise and
lower the body, I / K pitch it, J / L roll it (within the model's stable band), 0 levels
it; X quits (and stops the robot). The keys and what they send are tools/teleop_keys.py;
this is the terminal and Zenoh around it: velocity goals on ``gait/goal`` republished at
``--rate`` while moving (the gait stops by itself 0.5 s after the last one, so a killed
teleop stops the robot), poses as ``gait/control {op: "pose"}``, and the gait's and the
monitor's status shown as they come.

A held key repeats; an axis moves while its key keeps repeating and stops ``--hold`` s
after it stopped (``--latch``: keys set a direction that holds until the opposite key
or space). Not a terminal (stdin a pipe): keys are read as they come, the status is
printed as lines.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import select
import signal
import sys
import termios
import threading
import time
import tty
from typing import Any, TextIO

from common import messages as msg
from common.keys import Keys
from common.model import ModelError, load_model
from common.runtime import instance_name, model_arg, service_parser, setup_logging, stop_event
from common.session import SessionAborted, close_quietly, open_session
from common.wire import Rejections, on_message
from tools import teleop_keys as tk

POSE_TIMEOUT_S = 2.0
PLAIN_STATUS_S = 1.0  # not a terminal: a status line at most this often


def _positive(name: str, v: float, hi: float) -> str | None:
    if not (math.isfinite(v) and 0.0 < v <= hi):
        return f"{name}: expected a number in (0, {hi:g}], got {v:g}"
    return None


def render(state: tk.Teleop, gait: dict[str, Any] | None, monitor: dict[str, Any] | None,
           robot: str) -> list[str]:
    """The screen: what the teleop asks for, what the gait and the monitor say."""
    vx, vy, wz = state.velocity()
    h, r, p = state.pose
    lines = [
        f"hexapod teleop — {robot}   ({'latch' if state.latch else 'hold'} mode)",
        "  w/s a/d arrows: walk   q/e: turn   +/-: speed   space: stop   x: quit",
        "  r/f: height   i/k: pitch   j/l: roll   0: level",
        "",
        f"asked    vx {vx:+.3f} m/s  vy {vy:+.3f} m/s  wz {wz:+.3f} rad/s   "
        f"speed {state.scale * 100:3.0f} %",
        f"pose     height {h * 1e3:+5.1f} mm  roll {math.degrees(r):+4.1f}°  "
        f"pitch {math.degrees(p):+4.1f}°   (band {state.limits.height[0] * 1e3:+.0f}.."
        f"{state.limits.height[1] * 1e3:+.0f} mm, ±{math.degrees(state.limits.roll):.1f}°)",
    ]
    if gait is None:
        lines.append("gait     no gait/status yet (is the gait running?)")
    else:
        gv = gait.get("velocity", [math.nan] * 3)
        gp = gait.get("pose", [math.nan] * 3)
        ox, oy, oyaw = gait["odometry"]
        lines.append(f"gait     {gait['mode']:<8} v ({gv[0]:+.3f}, {gv[1]:+.3f}, {gv[2]:+.3f})"
                     f"  odometry ({ox:+.3f}, {oy:+.3f}, {math.degrees(oyaw):+.0f}°)"
                     f"  pose ({gp[0] * 1e3:+.1f} mm, {math.degrees(gp[1]):+.1f}°, "
                     f"{math.degrees(gp[2]):+.1f}°)  servos {gait.get('servos', '?')}")
        if gait.get("reason"):
            lines.append(f"         {gait['reason']}")
    if monitor is None:
        lines.append("monitor  no state yet")
    else:
        viol = ", ".join(monitor["violations"][:6])
        lines.append(f"monitor  {monitor['class']:<8} margin {monitor['margin'] * 1e3:+.0f} mm"
                     + (f"  {viol}" if viol else ""))
    if state.note:
        lines.append(f"note     {state.note}")
    return lines


class Screen:
    """A terminal redrawn in place (ANSI), or plain lines when stdout is no terminal."""

    def __init__(self, out: TextIO) -> None:
        self.out = out
        self.tty = out.isatty()
        self.last: list[str] = []
        self.last_plain = -math.inf

    def show(self, lines: list[str], now: float) -> None:
        if self.tty:
            if lines != self.last:
                self.out.write("\x1b[H\x1b[J" + "\r\n".join(lines) + "\r\n")
                self.out.flush()
        elif lines[4:] != self.last[4:] and now - self.last_plain >= PLAIN_STATUS_S:
            self.out.write(" | ".join(s.strip() for s in lines[4:]) + "\n")
            self.out.flush()
            self.last_plain = now
        else:
            return
        self.last = lines


def main(argv: list[str] | None = None) -> int:
    p = service_parser("teleop", __doc__ or "")
    p.add_argument("--max-speed", type=float, default=0.1, metavar="M/S",
                   help="walking speed at 100 %% (default %(default)s; the gait clips it to "
                   "what it can do)")
    p.add_argument("--max-turn", type=float, default=0.5, metavar="RAD/S",
                   help="turning rate at 100 %% (default %(default)s)")
    p.add_argument("--latch", action="store_true",
                   help="keys set a direction that holds (opposite key or space to stop)")
    p.add_argument("--hold", type=float, default=tk.HOLD_S, metavar="S",
                   help="hold mode: an axis stops this long after its key stopped "
                   "repeating (default %(default)s)")
    p.add_argument("--rate", type=float, default=10.0, metavar="HZ",
                   help="velocity goals republished this often while moving (5..50, "
                   "default %(default)s)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    for problem in (_positive("--max-speed", args.max_speed, tk.SCHEMA_SPEED),
                    _positive("--max-turn", args.max_turn, tk.SCHEMA_TURN),
                    _positive("--hold", args.hold, 10.0)):
        if problem:
            p.error(problem)
    if not (math.isfinite(args.rate) and 5.0 <= args.rate <= 50.0):
        p.error("--rate: expected 5..50 Hz (the gait's deadman is 0.5 s)")
    log = setup_logging(args.log_level, "teleop")
    try:
        model = load_model(model_arg(args))
    except ModelError as exc:  # the model sets the pose band
        hint = "" if args.model else f" (robot {args.robot!r} of a model: --model M)"
        print(f"hexapod teleop: {exc}{hint}", file=sys.stderr)
        return 2
    robot = instance_name(args, model.name)
    keys = Keys(robot)
    state = tk.Teleop(tk.limits_of(model, args.max_speed, args.max_turn), latch=args.latch,
                      hold=args.hold)
    stop = stop_event()
    # The terminal closed (ssh dropped): stop the robot on the way out, as on Ctrl-C.
    signal.signal(signal.SIGHUP, lambda _signum, _frame: stop.set())
    try:
        session = open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)
    except SessionAborted as exc:
        print(f"teleop: {exc}", flush=True)
        return int(exc.code or 0)
    rejections = Rejections(log)
    newest: dict[str, dict[str, Any] | None] = {"gait": None, "monitor": None}
    replies: queue.Queue[tuple[tuple[float, float, float], bool, str]] = queue.Queue()
    poses: queue.Queue[dict[str, Any] | None] = queue.Queue()

    def pose_worker() -> None:
        """gait/control pose requests, one at a time, off the key loop (a query waits)."""
        while (req := poses.get()) is not None:
            asked = (req["height"], req["roll"], req["pitch"])
            ok, why = False, "no answer from the gait (gait/control)"
            try:
                for r in session.get(keys.gait_control, payload=msg.GAIT_CONTROL.encode(**req),
                                     timeout=POSE_TIMEOUT_S):
                    if r.ok is not None:
                        ok, why = True, ""
                    else:
                        why = r.err.payload.to_bytes().decode(errors="replace")
                    break
            except Exception as exc:  # noqa: BLE001 - a failed request is shown, not fatal
                why = str(exc)
            replies.put((asked, ok, why))

    subs = [session.declare_subscriber(keys.gait_status, on_message(
                msg.GAIT_STATUS, lambda m: newest.__setitem__("gait", m), rejections)),
            session.declare_subscriber(keys.state, on_message(
                msg.STATE, lambda m: newest.__setitem__("monitor", m), rejections))]
    goal_pub = session.declare_publisher(keys.gait_goal)
    worker = threading.Thread(target=pose_worker, name="teleop-pose", daemon=True)
    worker.start()

    def send(outs: list[tk.Out]) -> None:
        for o in outs:
            if o.kind == "goal":
                goal_pub.put(msg.GAIT_GOAL.encode(**o.payload))
            else:
                poses.put(o.payload)

    fd = sys.stdin.fileno()
    saved = None
    if os.isatty(fd):
        saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)  # keys one by one, no echo; Ctrl-C still signals
    screen = Screen(sys.stdout)
    decoder = tk.KeyDecoder()
    period = 1.0 / args.rate
    next_tick = time.monotonic()
    print("teleop ready", flush=True)
    try:
        while not stop.is_set() and not state.quit:
            now = time.monotonic()
            wait = max(0.0, min(next_tick - now, 0.1))
            readable, _, _ = select.select([fd], [], [], wait)
            now = time.monotonic()
            if readable:
                data = os.read(fd, 256)
                if not data:  # stdin closed: as good as quitting
                    state, outs = tk.press(state, tk.QUIT_KEY, now)
                    send(outs)
                    break
                for key in decoder.feed(data):
                    state, outs = tk.press(state, key, now)
                    send(outs)
            else:
                decoder.flush()
            while not replies.empty():
                state = tk.on_pose_reply(state, *replies.get_nowait())
            if newest["gait"] is not None:
                state = tk.on_status(state, newest["gait"])
            if now >= next_tick:
                state, outs = tk.tick(state, now)
                send(outs)
                next_tick += period
                if next_tick < now:  # fell behind (suspended): no burst
                    next_tick = now + period
            screen.show(render(state, newest["gait"], newest["monitor"], robot), now)
        if not state.quit:  # a signal: stop the robot on the way out
            send([tk.STOP])
    finally:
        if saved is not None:
            with contextlib.suppress(termios.error):
                termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        poses.put(None)
        worker.join(timeout=POSE_TIMEOUT_S + 0.5)
        for s in subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        with contextlib.suppress(Exception):
            goal_pub.undeclare()
        close_quietly(session)
    print("teleop: stopped (stop sent)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
