"""The driver's decisions: who commands the servos, which commands are followed, when to hold.

Pure (no zenoh, no serial, no clock of its own): the shell (services/driver/main.py)
feeds it decoded messages, bus readings and ``time.monotonic()``, and carries out what
it decides. Not thread-safe: the shell calls it under one lock.

One writer — the ``servo/owner`` protocol
-----------------------------------------

``hexapod/{robot}/servo/owner`` is a queryable of the driver. A request is
``{v: 1, op, owner}``; the reply ``{v: 1, owner, granted, reason}`` says who owns the
servos after the request (``""``: nobody), whether the request was granted, and why.

* ``acquire``: granted when nobody owns the servos or ``owner`` already does. Refused
  (``granted: false``, the reason says why) when another service owns them; while the
  driver waits for a lost gait, stabiliser or monitor to come back (see below); when
  ``owner`` has no liveliness token ``hexapod/{robot}/alive/{owner}`` (the driver
  could not notice its loss); or while the driver stops.
* ``release``: granted only to the owner; afterwards nobody owns the servos.
* ``status``: changes nothing; ``granted`` says whether ``owner`` is the owner.
* ``hold``: any service may ask (``owner`` names it, optional): every servo is held at
  its present position (torque on, as every hold), the ownership is cleared and the
  request is counted (``hold_requests`` in ``driver/status``); always granted. A
  commander whose hand-over failed uses it to fail closed (the stabiliser).
* A request without ``owner`` for acquire / release, or with a name that is not a
  service name, gets an error reply.

A ``servo/cmd`` is followed only if its ``source`` is the owner (else refused,
``not_owner``). The owner's liveliness loss clears the ownership (and holds). A new
owner starts a new stream: its first goal is compared with the goals the servos hold
(the previous stream's last one, or their present positions after a hold). A goal
accepted from an owner and not yet written when it releases (or another service acquires)
is dropped: after the hand-over nothing of the previous owner's reaches the bus.
Commanders hand over explicitly: the gait releases when it is paused; the stabiliser
pauses the gait, then acquires (retrying until the gait has released), streams, releases,
and resumes the gait, which acquires again.

What a command must satisfy, in this order (the first failure is counted under its
reason in ``driver/status`` ``reasons``; ``rejected`` counts the first three groups,
``refused`` the rest):

1. the schema (``schema``: common/messages.py SERVO_CMD: ``v``, ``position``, ``t``,
   ``seq``, ``source`` required);
2. ``source`` is the owner (``not_owner``);
3. ``seq`` above the last one seen from that source, and ``t`` not before that one's
   (``replay``: a copy, or a command delayed past a newer one — after a hold the next
   goal starts a new stream whose first step has no previous goal to be measured
   against, so its stamp is checked here); a source's seq and t are forgotten when its
   liveliness token goes, so a restarted service is accepted again;
4. nothing is lost: the port is open (``port_lost``), no lost gait / stabiliser /
   monitor is awaited (``waiting``), sensing is live (``sensing``: as of the last bus
   cycle, every servo answered within 0.1 s of the newest poll and, with an IMU, an IMU
   sample arrived within the last 0.1 s), the driver is not stopping (``stopping``);
5. the safety envelope (common/envelope.py): speeds (``speed``), safe ranges
   (``range``), neighbouring legs (``collision``), slew (``slew``). ``t`` is the time the
   goal is meant for on the sender's monotonic clock (its command schedule, not the
   moment it was sent): the slew rule measures ``dt`` between two goals of a stream with
   it, so a sender that falls behind and catches up is not refused.

Holds (every goal := the present position, torque stays on) — after motion only:
commands stop for the watchdog period; the token of a commanding or supervising
service (gait, stabiliser, the owner; monitor, kinematics, telemetry) disappears;
sensing is lost; the driver stops (SIGTERM / SIGINT). After losing the gait, the
stabiliser or the monitor, every command and acquire is refused until its token is
back (a commander that has not learnt of the loss yet must not move the legs again,
and without the monitor nobody watches stability). Pure standard library.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from common import roles
from common.envelope import Envelope, SlewTracker, check_pose, check_speed

# Which services' loss means hold, and which are awaited after it: the role table of
# common/roles.py (an owner of another name is added to the commanders when it acquires).
COMMANDERS = roles.COMMANDERS
SUPERVISORS = roles.SUPERVISORS
NEEDED = roles.DRIVER_REFUSES_AFTER_LOSS
WATCHDOG_S = 0.5
SENSING_TIMEOUT_S = 0.1  # an IMU or a servo silent this long: sensing is lost
MAX_SOURCES = 64  # bounds the per-source seq memory (a flood of names cannot grow it)

ENVELOPE_REASONS = ("schema", "speed", "range", "collision", "slew")
REFUSAL_REASONS = ("not_owner", "replay", "port_lost", "waiting", "sensing", "stopping")

Encode = Callable[[Sequence[float], Sequence[float]], dict[int, bytes]]
ServiceName = Callable[[str], bool]


@dataclass(frozen=True)
class Accepted:
    goal: tuple[float, ...]
    data: dict[int, bytes]  # bus-ready goal bytes per servo id
    received: float
    source: str


@dataclass(frozen=True)
class Refused:
    reason: str  # one of ENVELOPE_REASONS or REFUSAL_REASONS
    text: str

    @property
    def rejected(self) -> bool:
        """Outside the schema or the envelope (rather than valid but not followed)."""
        return self.reason in ENVELOPE_REASONS


@dataclass
class Counters:
    accepted: int = 0
    rejected: int = 0
    refused: int = 0
    applied: int = 0
    holds: int = 0
    hold_requests: int = 0  # servo/owner {op: hold}
    reasons: dict[str, int] = field(default_factory=dict)

    def count(self, r: Refused) -> None:
        if r.rejected:
            self.rejected += 1
        else:
            self.refused += 1
        self.reasons[r.reason] = self.reasons.get(r.reason, 0) + 1


class DriverPolicy:
    """Owner, commands, sensing and holds of one driver (see the module docstring)."""

    def __init__(self, env: Envelope, ids: Sequence[int], encode: Encode, *,
                 has_imu: bool, is_service_name: ServiceName,
                 watchdog: float = WATCHDOG_S,
                 sensing_timeout: float = SENSING_TIMEOUT_S) -> None:
        self.env = env
        self.ids = tuple(ids)
        self.encode = encode
        self.has_imu = has_imu
        self.is_service_name = is_service_name
        self.watchdog = watchdog
        self.sensing_timeout = sensing_timeout
        self.counters = Counters()
        self.owner = ""
        self.alive: set[str] = set()
        self.lost: dict[str, float] = {}  # needed services lost and not back: since when
        self.commanders: set[str] = set(COMMANDERS | SUPERVISORS)
        self.last_seq: dict[str, int] = {}
        self.last_t: dict[str, float] = {}  # the stamp of that command
        self.slew = SlewTracker(env)
        self.stream_start = True  # the next goal is compared with the servos' goals
        self.present: list[float] | None = None
        # The goal the servos were last given by a stream; None when a hold, a torque
        # change, a lost port or start-up last set them (to their present positions).
        self.commanded: list[float] | None = None
        self.servo_seen = [-math.inf] * len(self.ids)
        # Polls in a row each servo has missed since it last answered.
        self.servo_misses = [0] * len(self.ids)
        self.last_poll = -math.inf
        self.imu_seen = -math.inf
        # Sensing as the last tick found it (commands are decided with this: a driver that
        # was itself held up has no evidence that a servo or the IMU went silent).
        self.sensing: str | None = "not started"
        self.port_lost = False
        self.stopping = False
        self.pending: Accepted | None = None
        self.hold_reason: str | None = None
        self.force_hold = False
        self.moved = False  # a goal was written since the last hold
        self.last_applied = -math.inf
        self.sensing_was_ok = False

    # --- liveliness ------------------------------------------------------------------

    def on_alive(self, service: str, present: bool, now: float) -> str | None:
        """A liveliness token appeared or vanished; returns a line worth logging."""
        if present:
            self.alive.add(service)
            if self.lost.pop(service, None) is not None:
                return f"{service!r} is back: commands are accepted again"
            return None
        was_alive = service in self.alive
        self.alive.discard(service)
        self.last_seq.pop(service, None)  # a restarted service counts from 1 again
        self.last_t.pop(service, None)
        note = ""
        if service == self.owner:
            self.owner = ""
            note = " (it owned the servos: nobody does now)"
        if not was_alive or service not in self.commanders:
            return f"{service!r} vanished{note}" if note else None
        if service in NEEDED:
            self.lost[service] = now
        self.request_hold(f"liveliness of {service!r} lost")
        return f"liveliness of {service!r} lost{note}: holding"

    # --- ownership -------------------------------------------------------------------

    def owner_request(self, op: str, owner: str | None, now: float) -> dict[str, Any]:
        """servo/owner: acquire / release / status → the reply's fields. ValueError for a
        request without a usable owner name."""
        if op == "status":
            who = owner or ""
            return self._reply(bool(who) and who == self.owner, self._describe())
        if op == "hold":
            if owner and not self.is_service_name(owner):
                raise ValueError(f"owner: {owner!r} is not a service name (letters, digits, _ -)")
            who = repr(owner) if owner else "an unnamed client"
            had = f"; {self.owner!r} owned them" if self.owner else ""
            self.owner = ""
            self.counters.hold_requests += 1
            self.request_hold(f"asked by {who}", force=True)
            return self._reply(True, f"holding at the present position (asked by {who}): "
                               f"nobody owns the servos{had}")
        if not owner:
            raise ValueError(f"owner: missing field ({op} needs the name of the service)")
        if not self.is_service_name(owner):
            raise ValueError(f"owner: {owner!r} is not a service name (letters, digits, _ -)")
        if op == "release":
            if self.owner != owner:
                return self._reply(False, f"{owner!r} does not own the servos; "
                                   + self._describe())
            self.owner = ""
            self._drop_pending_of_others("")
            return self._reply(True, f"released by {owner!r}: nobody owns the servos")
        if op != "acquire":
            raise ValueError(f"op: {op!r} is not acquire, release, status or hold")
        if self.stopping:
            return self._reply(False, "the driver is stopping")
        if self.lost:
            return self._reply(False, self._waiting_text(now))
        if owner not in self.alive:
            return self._reply(False, f"{owner!r} has no liveliness token: the driver could "
                               "not notice its loss (declare alive/<owner> first)")
        if self.owner and self.owner != owner:
            return self._reply(False, f"owned by {self.owner!r}: it must release first")
        if self.owner == owner:
            return self._reply(True, f"{owner!r} already owns the servos")
        self.owner = owner
        self.commanders.add(owner)
        self.stream_start = True  # a new stream: compared with where the legs are
        self._drop_pending_of_others(owner)
        rep = self._reply(True, f"granted to {owner!r}")
        # What the new writer continues from: the goals the servos hold and where they
        # are (goal − position is the load they carry through the compliance).
        goal = self.commanded if self.commanded is not None else self.present
        if goal is not None and self.present is not None:
            rep.update(goal=list(goal), position=list(self.present))
        return rep

    def _drop_pending_of_others(self, owner: str) -> None:
        if self.pending is not None and self.pending.source != owner:
            self.pending = None

    def _reply(self, granted: bool, reason: str) -> dict[str, Any]:
        return {"owner": self.owner, "granted": granted, "reason": reason}

    def _describe(self) -> str:
        return f"owned by {self.owner!r}" if self.owner else "nobody owns the servos"

    def _waiting_text(self, now: float) -> str:
        return "holding until " + ", ".join(
            f"{s!r} (lost {now - t:.1f} s ago)" for s, t in sorted(self.lost.items())
        ) + " is back"

    # --- commands --------------------------------------------------------------------

    def on_command(self, m: dict[str, Any], now: float) -> Accepted | Refused:
        """A decoded servo/cmd; an accepted one becomes the pending goal."""
        decision = self._decide(m, now)
        if isinstance(decision, Refused):
            self.counters.count(decision)
        else:
            self.counters.accepted += 1
            self.pending = decision  # only the newest matters: an older goal is stale
        return decision

    def _decide(self, m: dict[str, Any], now: float) -> Accepted | Refused:
        source = m["source"]
        if source != self.owner:
            return Refused("not_owner", f"source {source!r} is not the owner ("
                           + self._describe() + ")")
        seq = m["seq"]
        last = self.last_seq.get(source)
        if last is not None and seq <= last:
            return Refused("replay", f"seq {seq} from {source!r} is not above {last}")
        t, last_t = m["t"], self.last_t.get(source)
        if last_t is not None and t < last_t:
            self._remember_seq(source, seq, last_t)
            return Refused("replay", f"t {t:.3f} from {source!r} is {last_t - t:.3f} s before "
                           "its previous command's: out of order")
        self._remember_seq(source, seq, t)
        if self.port_lost:
            return Refused("port_lost", "the servo port is lost")
        if self.lost:
            return Refused("waiting", self._waiting_text(now))
        if self.sensing is not None:
            return Refused("sensing", self.sensing)
        if self.stopping:
            return Refused("stopping", "the driver is stopping")
        position: list[float] = m["position"]
        speed: list[float] | None = m.get("speed")
        v = check_speed(self.env, speed) or check_pose(self.env, position)
        if v is not None:
            return Refused(v.reason, v.text)
        if self.stream_start:
            # A new stream continues from what the servos were told, not from where they
            # are: a servo sagging under load (or lagging a fast swing) can sit further
            # from its goal than one step allows, and comparing with its position would
            # refuse every goal of the new owner. The servo's Moving Speed (v_max) still
            # bounds how fast it closes that gap.
            reference = self.commanded if self.commanded is not None else self.present
            if reference is None:
                return Refused("sensing", "no servo position read yet")
            self.slew.restart(reference)
        v = self.slew.check(position, m["t"])
        if v is not None:
            return Refused(v.reason, v.text)
        self.stream_start = False
        speeds = speed if speed is not None else [self.env.v_max] * len(position)
        try:
            data = self.encode(position, speeds)
        except ValueError as exc:  # a calibration offset puts it beyond the servo's 300°
            self.stream_start = True  # the tracker took it as the reference: start again
            return Refused("range", f"position: {exc}")
        return Accepted(tuple(position), data, now, source)

    def _remember_seq(self, source: str, seq: int, t: float) -> None:
        if source not in self.last_seq and len(self.last_seq) >= MAX_SOURCES:
            oldest = next(iter(self.last_seq))
            self.last_seq.pop(oldest)
            self.last_t.pop(oldest, None)
        self.last_seq[source] = seq
        self.last_t[source] = t

    def count_schema_rejection(self) -> None:
        self.counters.count(Refused("schema", "not a servo/cmd"))

    # --- sensing and the port --------------------------------------------------------

    def on_poll(self, position: Sequence[float], valid: Sequence[bool], now: float) -> None:
        self.last_poll = now
        for i, ok in enumerate(valid):
            if ok:
                self.servo_seen[i] = now
                self.servo_misses[i] = 0
            else:
                self.servo_misses[i] += 1
        if all(math.isfinite(t) for t in self.servo_seen):
            self.present = list(position)

    def on_imu(self, now: float) -> None:
        self.imu_seen = now

    def sensing_problem(self, now: float) -> str | None:
        """Why sensing is not live at ``now`` (None: it is). A servo is silent when it
        has not answered for the timeout as of the newest poll (not of ``now``: a driver
        held up by its host has not polled, which says nothing about the servos) and
        missed at least two polls in a row: one reply missed after such a gap is not a
        silence of the whole gap. One that never answered is silent from its
        first missed poll."""
        if not math.isfinite(self.last_poll):
            return "no servo position read yet"
        silent = [ident for ident, seen, misses in zip(
                      self.ids, self.servo_seen, self.servo_misses, strict=True)
                  if misses >= 1 and (seen == -math.inf or (
                      misses >= 2 and self.last_poll - seen > self.sensing_timeout))]
        if silent:
            return f"servo ids {silent} silent for more than {self.sensing_timeout:g} s"
        if self.has_imu and now - self.imu_seen > self.sensing_timeout:
            if not math.isfinite(self.imu_seen):
                return "no IMU sample yet"
            return f"IMU silent for {now - self.imu_seen:.2f} s"
        return None

    def on_port(self, lost: bool, now: float) -> None:
        if lost and not self.port_lost:
            self.pending = None
            self.commanded = None  # the servos may come back from a power cycle
            self.request_hold("servo port lost")  # carried out once it is back
        self.port_lost = lost
        if not lost:
            self.stream_start = True

    # --- the bus thread --------------------------------------------------------------

    def request_hold(self, reason: str, force: bool = False) -> None:
        """Hold at the next bus cycle (``force``: even if nothing moved since the last)."""
        self.hold_reason = reason
        self.force_hold = self.force_hold or force
        self.pending = None  # a goal from before the hold must not follow it

    def begin_stop(self) -> None:
        self.stopping = True
        self.request_hold("stopping")

    def tick(self, now: float) -> tuple[str | None, str | None]:
        """Once per bus cycle: (a hold to carry out now, a line worth logging)."""
        note = None
        problem = self.sensing = self.sensing_problem(now)
        ok = problem is None
        if ok != self.sensing_was_ok:
            note = "sensing is live" if ok else f"sensing lost: {problem}"
            if not ok and self.hold_reason is None:
                self.request_hold(f"sensing lost: {problem}")
        self.sensing_was_ok = ok
        reason, self.hold_reason = self.hold_reason, None
        if (reason is None and self.pending is None and self.moved
                and now - self.last_applied > self.watchdog):
            reason = f"no servo command for {self.watchdog:.1f} s"
        if reason is not None:
            self.pending = None
        return reason, note

    def held(self, written: bool, goals: Sequence[float] | None = None) -> None:
        """The shell carried out a hold (``written``: goals went to the bus) or rewrote the
        goals (a re-arm); ``goals``: what every servo was told (rad), None if unknown.

        The next stream is measured from those goals, as after any other write: from the
        newest present position instead, a leg that sagged since the hold would let the
        first goal land farther from the hold's goal than one step allows."""
        if written:
            self.counters.holds += 1
        self.commanded = list(goals) if goals is not None else None
        self.moved = False
        self.force_hold = False
        self.stream_start = True

    def should_hold(self) -> bool:
        """Whether a hold has anything to stop (a goal was written since the last one), or
        was asked for (servo/owner hold)."""
        return self.moved or self.force_hold

    def take_pending(self, now: float) -> Accepted | None:
        """The newest accepted goal, to be written now (then it counts as applied)."""
        cmd, self.pending = self.pending, None
        if cmd is not None:
            self.commanded = list(cmd.goal)
            self.moved = True
            self.last_applied = now
            self.counters.applied += 1
        return cmd

    # --- status ----------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        c = self.counters
        return {"accepted": c.accepted, "rejected": c.rejected, "refused": c.refused,
                "applied": c.applied, "holds": c.holds, "hold_requests": c.hold_requests,
                "reasons": dict(c.reasons),
                "waiting_for": sorted(self.lost), "owner": self.owner,
                "port_lost": self.port_lost}
