"""The GaitEngine (thesis §3.3.4): the gait service's decisions, free of Zenoh.

It takes the user's goals and the stabiliser's hand-over requests, watches the
monitor's states and the other services' liveliness, owns the servos through the
driver's ``servo/owner`` protocol (services/driver/policy.py), and ticks the
:class:`~services.gait.generator.GaitGenerator`. The shell (services/gait/main.py)
feeds it decoded messages and ``time.monotonic()`` and carries out what it returns:
the joints to command this tick (:meth:`GaitEngine.tick`), the ``servo/owner`` request
to make (:meth:`GaitEngine.owner_request`) and the status (:meth:`GaitEngine.status`).
Not thread-safe: the shell calls it under one lock.

One writer
----------

The gait wants the servos whenever it is not paused. It moves only while the driver
has granted them (stand-up included: until then the generator does not advance, so
what it commands is where the legs are), renews the grant every second (a router
restart loses it) and releases them when paused. A ``pause`` is answered once the
driver has acknowledged the release; if it did not, the reply says so
(``servos: "unconfirmed"`` and the reason). ``resume`` acquires them again. Should the
driver report another owner while the gait walks, the gait stops itself.

Pauses
------

* ``pause`` (the stabiliser's hand-over, with its ``owner``) holds until ``resume``;
  goals are refused meanwhile. The owner's liveliness loss turns it into a safety stop.
* Safety stops hold until a new goal or a ``resume``, and neither is taken while the
  cause persists. They stop a gait that walks or stands up (or is paused in the middle
  of it); a standing gait only repeats its stance (the driver holds and refuses on its
  own while sensing is lost), it is not stopped but takes no goal while the cause lasts:

  - a service whose loss pauses the gait (common/roles.py) vanishes while it walks;
  - sensing is lost: the monitor's states are ``unknown`` (IMU or a servo silent) for
    SENSING_GRACE_S after sensing had been live, or no state came for STATE_STALE_S;
  - a state carries a servo alarm (``servo.<id>.overload`` / ``.overheating`` /
    ``.input_voltage``) and no stabiliser runs to handle it (none alive, or the one
    alive said it only observes). ``.limp`` alone is not an alarm here: every servo is
    limp at power-on until its first goal;
  - a command the gait computed is outside the driver's safety envelope (a bug; the
    stand-up is checked whole, the walk's commands against the safe ranges).

  A ``resume`` while the cause persists hands the pause back (no owner) and stays paused,
  the reply says why; a goal then is refused with the reason.

Goals
-----

``{x, y}`` walks there; ``{vx, vy, wz}`` (any of them, the others 0) walks at that body
velocity, clipped to what the gait can do, and stops by itself VELOCITY_TIMEOUT_S after
the last one; ``{stop: true}`` stops. A goal while a required service (common/roles.py)
is lost and not back, or while sensing is lost, or an unhandled servo alarm is reported,
is refused. ``pose`` sets body offsets (services/gait/pose.py); fields left out keep
their present target.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from common import compliance, envelope, roles
from common import messages as msg
from common.kinematics import ik_body, tips_in_body
from common.model import RobotModel
from common.trajectory import limit_step
from services.gait.body_planner import PathBlocked
from services.gait.generator import GaitGenerator
from services.gait.odometry import LegOdometry
from services.gait.pose import BodyPose
from services.gait.touchdown import TouchdownDetector

SELF = "gait"
VELOCITY_TIMEOUT_S = 0.5  # a velocity goal lasts this long after its last message
OWNER_RENEW_S = 1.0  # a granted ownership is renewed this often
OWNER_RETRY_S = 0.1  # an acquire that was not granted is tried again this soon
RELEASE_RETRY_S = 0.5  # an unacknowledged release, likewise
STATE_STALE_S = 0.5  # no monitor state for this long (once there were some): sensing lost
# Unknown states for this long in a row: sensing lost. The monitor says unknown after
# 50 ms without an IMU sample (0.1 s without a servo's answer), the driver holds after
# 0.1 s of silence: with this the gait pauses with the hold, about 0.1–0.15 s after the
# IMU or a servo went silent, and never walks on after it. A single unknown state (one
# late IMU sample at a loaded monitor) does not pause it.
SENSING_GRACE_S = 0.05
STAND_UP_SPEED = 0.6  # rad/s: the slowest joint speed for moving to the nominal stance
# The driver's refusals that can only be of the owner's goals (a non-owner's are
# not_owner first): while the gait owns the servos, a rise in these means its goals are
# not followed — and its dead reckoning would walk on alone. (Holds are not counted:
# each has a cause the gait sees itself — lost sensing, a lost service, or these
# refusals, after which the driver's watchdog holds.)
DRIVER_REFUSALS = ("range", "collision", "slew", "speed")
# No joint steps further in one tick than this share of the driver's v_max · period (its
# slew rule refuses more): a leg whose target was out of reach for a while (its joints
# held) catches up over a few ticks instead of jumping.
STEP_FRACTION = 0.9


# The AX alarms among the monitor's servo violations (common.messages.AX_ERROR_BITS).
_ALARM = re.compile(r"^servo\.\d+\.(overload|overheating|input_voltage)$")
SERVOS = ("owned", "not_owned", "unconfirmed")


def servo_alarms(violations: list[str]) -> list[str]:
    """The servo alarm violations among a state's (``servo.13.overload``, …)."""
    return [v for v in violations if _ALARM.match(v)]


def validate_nominal(model: RobotModel, joints: list[float], walk_on: bool = False
                     ) -> np.ndarray:
    """A stance handed over must be within the joint limits and reproducible by IK; the
    stance to walk on (``walk_on``) inside the driver's safety envelope too."""
    msg.check_joint_limits(joints, model.joint_limits)
    if walk_on:
        v = envelope.check_pose(envelope.of_model(model), [float(q) for q in joints])
        if v is not None:
            raise msg.MessageError(f"the stance to walk on is outside the safety envelope: "
                                   f"{v.text}")
    q = np.asarray(joints, dtype=float)
    tips = tips_in_body(model, q)
    if np.any(tips[:, 2] > -0.01):
        raise msg.MessageError("joints: a tip is not below the body (not a standing stance)")
    _, ok = ik_body(model, tips, safe=True)
    if not np.all(ok):
        raise msg.MessageError(f"joints: legs {np.flatnonzero(~ok).tolist()} not reachable by IK")
    return q


class GaitEngine:
    """Goals, control, liveliness and states in; commands, owner requests, status out."""

    def __init__(self, model: RobotModel, generator: GaitGenerator, rate: float,
                 odometry: LegOdometry | None = None) -> None:
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f"rate must be positive, got {rate}")
        self.model = model
        self.generator = generator
        self.period = 1.0 / rate
        self.odometry = odometry if odometry is not None else LegOdometry()
        self.touchdown = TouchdownDetector()
        self.touchdowns = 0  # feet the servos told on the ground (early or lowered)
        self.envelope = envelope.of_model(model)
        self.owner: str | None = None  # who paused the gait for a hand-over
        self.safety: str | None = None  # why the gait stopped itself
        self.alive: set[str] = set()
        self.lost: set[str] = set()  # required services that vanished and are not back
        self.servos = "not_owned"  # as the driver last said (SERVOS)
        self.servo_note = "not acquired yet"  # the driver's reason, or why no answer
        self.next_owner_request = -math.inf
        self._wanted: bool | None = None  # whether the gait wanted the servos last time
        self.stand_up: list[np.ndarray] = []
        self.measured: np.ndarray | None = None  # the newest valid servo positions
        self.goal_held: np.ndarray | None = None  # the goals the driver last wrote
        # the load the servos carried at a hand-over (common/compliance.py)
        self.carried = compliance.CarriedLoad(
            compliance.full_error(model.servos.compliance_margin),
            ranges=np.asarray(self.envelope.ranges))
        self.rejoin = False  # after the driver did not follow: rejoin from `measured`
        self.sent: np.ndarray | None = None  # the last joints commanded in this stream
        self.stream = 0  # counts stream ends: a command computed ahead belongs to one
        self._driver_counts: dict[str, int] | None = None
        self.velocity_until: float | None = None
        self.sensing: str | None = None  # why the newest state is unknown (None: known)
        self.unknown_since: float | None = None
        self.sensing_was_live = False
        self.state_time = -math.inf
        self.alarms: list[str] = []
        self.stabiliser_observes_only = False
        self.notes: list[str] = []  # safety stops decided in a tick, for the shell's log

    # --- start-up ----------------------------------------------------------------------

    def plan_stand_up(self, start: Sequence[float] | None) -> None:
        """From the measured joints ``start`` to the nominal stance at a gentle speed, so
        a robot that starts anywhere does not jump (None: nothing measured, the nominal
        stance directly)."""
        nominal = self.generator.commanded_joints
        q0 = None if start is None else np.asarray(start, dtype=float).reshape(18)
        if q0 is None or not np.all(np.isfinite(q0)):
            self.stand_up = [nominal]
            return
        # A leg standing past its safe range (pushed there, folded for transport) starts
        # from the nearest safe angle: the driver refuses any goal outside the ranges, so
        # a stand-up from there could never begin.
        lo, hi = np.asarray(self.envelope.ranges, dtype=float).T
        q0 = np.clip(q0, lo, hi)
        span = float(np.max(np.abs(nominal - q0)))
        n = max(1, math.ceil(span / STAND_UP_SPEED / self.period))
        self.stand_up = [q0 + (nominal - q0) * (k / n) for k in range(1, n + 1)]

    # --- inputs ------------------------------------------------------------------------

    def on_goal(self, m: dict[str, Any], now: float) -> str:
        """A decoded gait/goal; what it did (MessageError: refused, and why)."""
        g = self.generator
        if m.get("stop"):
            g.stop()
            self.velocity_until = None
            return "stopping"
        position = "x" in m or "y" in m
        velocity = any(k in m for k in ("vx", "vy", "wz"))
        if position == velocity:
            raise msg.MessageError("goal: expected {x, y}, {vx, vy, wz} or {stop: true}"
                                   + (", not both" if position else ""))
        if position and ("x" not in m or "y" not in m):
            raise msg.MessageError("goal: {x, y} needs both x and y")
        if self.owner is not None:
            raise msg.MessageError(f"gait is paused by {self.owner}; resume it first")
        why = self.blocked()
        if why is not None:
            raise msg.MessageError(f"goal refused: {why}")
        if position:
            try:
                g.set_goal(m["x"], m["y"])
            except PathBlocked as exc:
                raise msg.MessageError(f"goal: {exc}") from None
            self.velocity_until = None
            result = "walking"
        else:
            v = g.set_velocity(m.get("vx", 0.0), m.get("vy", 0.0), m.get("wz", 0.0))
            self.velocity_until = now + VELOCITY_TIMEOUT_S
            result = "walking at ({:.3f}, {:.3f}, {:.3f})".format(*v)
        if self.rejoin:
            # The servos were held where they stood, away from the gait's last goals: it
            # moves back onto them from there instead of jumping (the driver would refuse).
            self.plan_stand_up(self.measured)
            self.rejoin = False
        self.safety = None
        g.resume()  # paused by a safety stop whose cause is gone: a new goal resumes
        return result

    def on_control(self, m: dict[str, Any], now: float) -> dict[str, Any]:
        """A decoded gait/control; the status to reply with (MessageError: refused). The
        shell carries out :meth:`owner_request` before replying, so a pause's reply tells
        whether the release was acknowledged."""
        op = m["op"]
        g = self.generator
        if op == "pause":
            self.owner = m.get("owner") or "unknown"
            g.pause()
            self.sent = None  # the stream ends here; the next one starts from the servos
            self.stream += 1
        elif op == "resume":
            self.owner = None
            if self.safety is not None and self.blocked() is None:
                self.safety = None
            if self.safety is None:
                g.resume()
        elif op == "set_nominal":
            if "joints" not in m:
                raise msg.MessageError("joints: missing field (set_nominal needs joints[18])")
            if g.mode != "paused":
                raise msg.MessageError("set_nominal: pause the gait first")
            # Only the one who paused it hands a stance back: a safety stop is nobody's
            # hand-over, and a second commander must not move the stance under the first.
            who = m.get("owner") or "unknown"
            if self.owner is None:
                raise msg.MessageError(
                    "set_nominal: nobody paused the gait for a hand-over"
                    + (f" (it stopped itself: {self.safety})" if self.safety else ""))
            if who != self.owner:
                raise msg.MessageError(
                    f"set_nominal: the gait is paused by {self.owner}, not by {who}")
            nominal = m.get("nominal")
            tilt = m.get("tilt")
            if tilt is not None:
                max_pitch, max_roll = self.model.terrain.max_tilt
                if abs(tilt[0]) > max_roll + 1e-9 or abs(tilt[1]) > max_pitch + 1e-9:
                    raise msg.MessageError(
                        f"tilt: ({math.degrees(tilt[0]):.1f}°, {math.degrees(tilt[1]):.1f}°) "
                        f"beyond the model's largest deliberate tilt (roll "
                        f"{math.degrees(max_roll):.1f}°, pitch {math.degrees(max_pitch):.1f}°)")
            joints = validate_nominal(self.model, m["joints"], walk_on=nominal is None)
            walk_on = None if nominal is None else validate_nominal(self.model, nominal,
                                                                    walk_on=True)
            try:
                g.set_nominal(joints, walk_on, level=m.get("level"),
                              swing_first=m.get("swing_first") or (), tilt=tilt)
            except ValueError as exc:  # no stride the legs reach around it
                raise msg.MessageError(f"set_nominal: the stance to walk on: {exc}") from exc
            self.stand_up = []  # it stands where it was told
        elif op == "pose":
            t = g.pose_target
            pose = BodyPose(m.get("height", t.height), m.get("roll", t.roll),
                            m.get("pitch", t.pitch))
            problem = g.set_pose(pose)
            if problem is not None:
                raise msg.MessageError(f"pose refused: {problem}")
        return self.status(now)

    def on_state(self, m: dict[str, Any], now: float) -> str | None:
        """A decoded monitor state; a line worth logging, if any."""
        self.state_time = now
        if m["class"] == "unknown":
            self.sensing = ", ".join(m["violations"]) or "state unknown"
            if self.unknown_since is None:
                self.unknown_since = now
            return self._sensing_check(now)
        note = ("sensing is back" if self.sensing is not None and self.safety is not None
                and self.safety.startswith("sensing lost") else None)
        self.sensing = None
        self.unknown_since = None
        self.sensing_was_live = True
        self.alarms = servo_alarms(m["violations"])
        if self.alarms and not self.stabiliser_handles() and self.would_move():
            note = self._safety_stop(f"servo alarm: {', '.join(self.alarms)}") or note
        g = self.generator
        if g.params is not None and g.params.terrain:  # else nobody uses it
            g.observe_ground(m["tips"], m["rpy"], m["support"])
        return note

    def on_driver_status(self, m: dict[str, Any], now: float) -> str | None:
        """A decoded driver/status; a line worth logging, if any. Refusals of the gait's
        goals (DRIVER_REFUSALS) while it owns the servos and moves stop it (a safety
        stop: a new goal rejoins from the measured joints, where the driver's watchdog
        held them)."""
        reasons = m.get("reasons") or {}
        counts = {r: int(reasons.get(r, 0)) for r in DRIVER_REFUSALS}
        prev, self._driver_counts = self._driver_counts, counts
        if prev is None or m.get("owner") != SELF or self.generator.mode == "paused":
            return None
        rose = {k: v - prev[k] for k, v in counts.items() if v > prev[k]}
        if not rose:
            return None
        self.rejoin = True
        what = ", ".join(f"{k} {n}" for k, n in rose.items())
        return self._safety_stop(f"the driver did not follow the gait's goals ({what})")

    def on_stabiliser_ready(self, mode: str) -> None:
        """The stabiliser's ``ready`` event: ``off`` means it only observes."""
        self.stabiliser_observes_only = mode == "off"

    def on_alive(self, service: str, present: bool, now: float) -> str | None:
        """A liveliness token appeared or vanished; a line worth logging, if any."""
        if service == SELF:
            return None
        if present:
            self.alive.add(service)
            back = service in self.lost
            self.lost.discard(service)
            return f"{service} is back" if back else None
        self.alive.discard(service)
        if service == "stabiliser":
            self.stabiliser_observes_only = False
        if service == "monitor":
            self.sensing_was_live = False  # a new monitor starts without an IMU sample
        if service in roles.REQUIRED:
            self.lost.add(service)
        if self.owner is not None and service == self.owner:
            # Nobody holds the servos but the driver's hold: paused until told otherwise.
            self.owner = None
            return self._safety_stop(f"{service} vanished")
        if service in roles.GAIT_PAUSES_ON_LOSS and self.would_move():
            return self._safety_stop(f"{service} vanished")
        return None

    def on_servo_state(self, position: list[float], valid: list[bool] | None, t_servo: float,
                       now: float, goal: list[float] | None = None) -> None:
        """A decoded servo/state: leg odometry, and touchdowns (the measured tips against
        the goals the driver wrote, services/gait/touchdown.py) for the legs the gait
        watches."""
        if valid is not None and not all(valid):
            return
        self.measured = np.asarray(position, dtype=float)
        self.goal_held = None if goal is None else np.asarray(goal, dtype=float)
        g = self.generator
        tips = tips_in_body(self.model, np.asarray(position, dtype=float))
        walking = g.mode == "walking" and not self.stand_up
        self.odometry.on_measured_tips(tips, now, t_servo, g.velocity, walking,
                                       self.goal_held)
        watched = g.watching() if walking else np.zeros(6, dtype=bool)
        if goal is None or not np.any(watched):
            self.touchdown.update(t_servo, tips, tips, np.zeros(6, dtype=bool))
            return
        goal_tips = tips_in_body(self.model, np.asarray(goal, dtype=float))
        for leg in np.flatnonzero(self.touchdown.update(t_servo, tips, goal_tips, watched)):
            if g.contact(int(leg)):
                self.touchdowns += 1

    def on_owner_reply(self, op: str, reply: dict[str, Any] | None, why: str,
                       now: float) -> str | None:
        """The driver's answer to :meth:`owner_request` (None: none, ``why`` says why)."""
        if reply is None:
            self.servo_note = why
            if op == "release":
                self.servos = "unconfirmed"
                self.next_owner_request = now + RELEASE_RETRY_S
            else:  # a renewal that got no answer: the driver has not said otherwise
                self.next_owner_request = now + OWNER_RETRY_S
            return None
        had = self.servos == "owned"
        self.servos = "owned" if reply["owner"] == SELF else "not_owned"
        if op == "acquire" and self.servos == "owned" and not had and "goal" in reply:
            # What the driver compares the new stream's first goal with: fresher than
            # the last servo state (a hold or a re-arm may have rewritten the goals since).
            self.goal_held = np.asarray(reply["goal"], dtype=float)
        self.servo_note = reply["reason"]
        renew = op == "acquire" and self.servos == "owned"
        self.next_owner_request = now + (OWNER_RENEW_S if renew else OWNER_RETRY_S)
        taken = reply["owner"] not in ("", SELF)
        if op == "acquire" and had and taken and self.generator.mode != "paused":
            return self._safety_stop(f"the servos were taken by {reply['owner']!r}")
        return None

    # --- decisions ---------------------------------------------------------------------

    def would_move(self) -> bool:
        """Walking or standing up, or paused in the middle of it. A standing gait only
        repeats its stance: it is not stopped, but takes no goal while a cause lasts."""
        g = self.generator
        if g.mode == "paused":
            return g.paused_from == "walking" or bool(self.stand_up)
        return g.mode == "walking" or bool(self.stand_up)

    def stabiliser_handles(self) -> bool:
        return "stabiliser" in self.alive and not self.stabiliser_observes_only

    def blocked(self) -> str | None:
        """Why the gait must not walk now (None: it may)."""
        if self.lost:
            return f"{', '.join(sorted(self.lost))} lost and not back"
        if self.sensing is not None:
            return f"sensing lost ({self.sensing})"
        if self.alarms and not self.stabiliser_handles():
            return (f"servo alarm ({', '.join(self.alarms)}); re-arm the servos "
                    "(servo/torque enable) first")
        return None

    def _sensing_check(self, now: float) -> str | None:
        if (self.sensing_was_live and self.unknown_since is not None
                and now - self.unknown_since >= SENSING_GRACE_S and self.would_move()):
            return self._safety_stop(f"sensing lost: {self.sensing}")
        return None

    def _safety_stop(self, reason: str) -> str | None:
        g = self.generator
        first = self.safety is None
        if first:
            self.safety = reason
        g.pause()
        self.velocity_until = None
        return f"{reason}: gait paused, it will not resume by itself" if first else None

    def owner_request(self, now: float) -> str | None:
        """The servo/owner request to make now: "acquire", "release" or None. A change of
        what the gait wants (paused or not) is acted on at once; renewals and retries
        wait for their time."""
        want = self.generator.mode != "paused"
        if want != self._wanted:
            self._wanted = want
            self.next_owner_request = -math.inf
        if now < self.next_owner_request:
            return None
        if want:
            return "acquire"
        return "release" if self.servos != "not_owned" else None

    def tick(self, now: float) -> np.ndarray | None:
        """One command period: the joints to command now, or None."""
        g = self.generator
        if self.velocity_until is not None and now >= self.velocity_until:
            self.velocity_until = None
            if g.velocity_command is not None:
                g.stop()
        if (self.sensing_was_live and now - self.state_time > STATE_STALE_S
                and g.mode != "paused" and self.would_move()):
            self._note(self._safety_stop(f"sensing lost: no monitor state for "
                                         f"{STATE_STALE_S:g} s"))
        self._note(self._sensing_check(now))
        if g.mode == "paused" or self.servos != "owned":
            self.sent = None  # the next stream starts where the servos are told to be
            self.stream += 1
            return None
        if self.sent is None:
            # A new stream continues from the goals the servos hold: on the legs that
            # stand, their offset from the joints the gait stands in (the stabiliser's
            # carried load after a hand-back; the sag when it rejoins from the legs).
            here = self.measured if self.stand_up else g.commanded_joints
            self.carried.start_from(self.goal_held, here, g.stance)
        stance = np.ones(6, dtype=bool)
        if self.stand_up:
            joints = self.carried.command(self.stand_up.pop(0), stance, self.period)
            # from wherever the robot stood: the whole envelope
            v = envelope.check_pose(self.envelope, [float(q) for q in joints])
        else:
            before = g.odometry.copy()
            out = g.tick(self.period)
            stance = out.stance
            g.odometry = self.odometry.corrected(before, g.odometry, now, g.mode == "walking")
            joints = self.carried.command(out.joints, out.stance, self.period)
            # inside the tip boxes the legs cannot meet (the fuzz tests check it): the
            # ranges are enough here, and cost the tick little
            v = envelope.check_ranges(self.envelope, [float(q) for q in joints])
        if v is not None:
            self._note(self._safety_stop(f"command outside the safety envelope: {v.text}"))
            return None
        # A new stream catches up from the goals the driver holds, not from the gait's
        # own last goals: those it sent while the link was down never arrived, and a swing
        # leg carries no offset (common/compliance.py), so it could be far ahead.
        previous = self.sent if self.sent is not None else self._held_goals()
        joints = limit_step(previous, np.asarray(joints, dtype=float),
                            STEP_FRACTION * self.envelope.v_max * self.period)
        self.sent = joints
        self.odometry.on_sent(joints, stance)
        return joints

    def _held_goals(self) -> np.ndarray | None:
        g = self.goal_held
        if g is None or g.shape != (18,) or not np.all(np.isfinite(g)):
            return None
        return g

    def may_send(self, stream: int) -> bool:
        """Whether joints :meth:`tick` returned in ``stream`` may still go out: the stream
        has not ended since (a pause, the servos lost), the gait is not paused."""
        return (stream == self.stream and self.generator.mode != "paused"
                and self.servos == "owned")

    def _note(self, line: str | None) -> None:
        if line and len(self.notes) < 16:
            self.notes.append(line)

    def take_notes(self) -> list[str]:
        """Lines worth logging that :meth:`tick` produced (emptied)."""
        out, self.notes = self.notes, []
        return out

    # --- status --------------------------------------------------------------------------

    def reason(self) -> str:
        g = self.generator
        if g.mode != "paused":
            return "" if self.servos == "owned" else f"waiting for the servos: {self.servo_note}"
        parts = [f"paused by {self.owner}"] if self.owner is not None else []
        if self.safety is not None:
            parts.append(self.safety)
        if self.servos == "not_owned":
            parts.append("servos released")
        elif self.servos == "owned":
            parts.append("releasing the servos")
        else:
            parts.append(f"servo release not acknowledged: {self.servo_note}")
        return "; ".join(parts)

    def status(self, now: float) -> dict[str, Any]:
        """The gait/status fields (also the gait/control reply)."""
        g = self.generator
        return {
            "t": now,
            "mode": g.mode,
            "gait": g.schedule.name,
            "phase": float(g.phase),
            "odometry": [float(v) for v in g.odometry],
            "stance": [bool(s) for s in g.stance],
            "owner": self.owner or "",
            "reason": self.reason()[:512],
            "remaining": g.remaining,
            "velocity": [float(v) for v in g.velocity],
            "pose": g.pose.as_list(),
            "tilt": [float(v) for v in g.tilt],
            "servos": self.servos,
        }
