"""The stabiliser's decisions (thesis §8.4): states, replies and liveliness in, actions out.

Pure: no Zenoh, no threads, no clock of its own. The shell (services/stabiliser/main.py)
feeds it decoded messages with ``time.monotonic()``, carries out what it returns —
:class:`Query` (``gait/control``, ``servo/owner``, ``servo/torque``), :class:`Command`
(``servo/cmd``), :class:`Event` (``stabiliser/event``), :class:`PlanPath` (p_s, planned on
a thread of the shell's) and :class:`Log` — and calls :meth:`StabiliserPolicy.tick` by
:meth:`StabiliserPolicy.next_deadline`. Not thread-safe: one worker thread drives it.

The hand-over (one writer, services/driver/policy.py)
-----------------------------------------------------

::

    critical ──▶ pause the gait ──▶ acquire ──▶ stream ──▶ [re-arm ──▶ re-place] ──▶ stable
             (gait/control;      (servo/owner;  (servo/cmd,   (servo/torque)
              acknowledged)       retried 5 ms   50 Hz)
                                  apart, 0.5 s)
    stable ──▶ release ──▶ set_nominal ──▶ resume

The pause is skipped only when no gait is alive (its liveliness token): nothing can
own the servos then but the stabiliser. The recovery is planned right after the pause
is sent (plans.py, a few ms), so the two overlap; p_s is planned meanwhile on the
shell's thread and reported (``planned``) when it is ready. A command goes out only
while the servos are granted and the gait has acknowledged its pause, and only inside
the safety envelope (common/envelope.py, checked here before each one); samples are
stamped with the time they are due on the caller's clock (the driver's slew rule
measures with it).

Any failed step — no reply, an error reply, no reply within its time, not granted, a
pause reply that does not say ``paused`` — fails closed: nothing more is streamed, the
driver is asked to hold (``servo/owner {op: "hold"}``: every servo at its present
position, nobody owns them), ``failed`` is published once with the step and the reason,
and the gait stays paused (an operator's ``resume`` or a new goal continues). Losing the
driver or the monitor during a recovery does the same. A recovery that runs but leaves
no stable state is reported ``failed`` (step ``settle``) after a second attempt, and the
servos are handed back.

What a critical state calls for
-------------------------------

* ``slip.<leg>`` in the violations: that foot is unloaded and re-placed (``slip``); so is
  a leg with ``servo.<id>.saturated`` (a femur or tibia at its Torque Limit: the AX
  latches its overload alarm once that lasts the overload time);
* either of them, or a lost leg, during a recovery that keeps that leg loaded: the
  recovery is planned again at once from that state, the servos kept;
* ``servo.<id>.overload`` / ``.overheating`` / ``.input_voltage`` / ``.limp``: the leg of
  that servo is lost. The body is recovered on the other legs and the lost leg is never
  commanded to carry load (``limp``); then ``servo/torque {enable: true}`` re-arms it
  (``rearmed``; a servo still in alarm fails closed), and once a state shows it holding
  again it is lifted and re-placed;
* otherwise the feet-fixed recovery, re-stepping, or p_s (plans.py).

A cause that comes back right after the hand-back (RECUR_S) on a leg the last recovery
unloaded or lost is recovered again; after MAX_RECURRENCES in a row the gait is left
paused (``recovered`` says ``resumed: false``) rather than paused and resumed forever.

Every command of a recovery goes out through the load governor
(common.compliance.LoadGovernor): a joint the newest servo/state shows at its Torque Limit,
pushed further the way it pushes, yields towards where it stands instead of holding the
overload alarm's condition until the AX shuts it down.

Every servo limp with no alarm is torque off (power-on, before the gait's first goal, or
an operator's ``servo/torque {enable: false}``), not a fault: it is not acted on.

``--off`` (no recoveries): ``critical`` and ``observed`` are reported, nothing is asked
or commanded. Every event is a STABILISER_EVENT (common/messages.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

import numpy as np

from common import compliance, envelope
from common.model import LEG_NAMES, RobotModel
from common.trajectory import limit_step
from services.stabiliser.plans import Recovery

NAME = "stabiliser"
COMMAND_RATE = 50.0  # Hz, as the gait
SPEED_FRACTION = 0.8  # of the model's joint_speed_max (the driver's v_max): 4 rad/s at 5
PAUSE_TIMEOUT_S = 1.0  # the gait answers once the driver acknowledged its release
ACQUIRE_TIMEOUT_S = 0.5  # the paused gait releases the servos within one of its ticks
ACQUIRE_RETRY_S = 0.005
OWNER_TIMEOUT_S = 0.5  # release, hold
TORQUE_TIMEOUT_S = 1.0  # the driver re-arms and reads back 18 servos from its bus thread
HANDBACK_TIMEOUT_S = 1.0  # set_nominal, resume
REARM_STATE_TIMEOUT_S = 0.5  # after re-arming, a state must show the servos holding
SETTLE_TIMEOUT_S = 2.0  # after the last command, the state must be stable by then
BODY_SETTLE_S = 0.6  # the same after a feet-fixed recovery: it ends where the robot stands
COOLDOWN_S = 0.5  # after handing back, states need this long to reflect the new stance
FAIL_BACKOFF_S = 2.0  # after a failed hand-over, before acting on a state again
STALE_S = 0.2  # only act on fresh states: older ones are a backlog
SERVO_STALE_S = 0.1  # the load governor judges by servo states this fresh (≈ 10 polls)
GOVERN_TAIL_S = 0.5  # a stream's last sample repeated this long while the governor holds it
MAX_ATTEMPTS = 2
# A critical state this soon after a hand-back, naming a leg the last recovery unloaded or
# lost, is that cause come back (a stance the gait cannot walk on from, say): recovered
# again, but after MAX_RECURRENCES of them in a row the gait is left paused where the
# recovery made it stable, instead of pausing and resuming it without end.
RECUR_S = 3.0
MAX_RECURRENCES = 2
MAX_REPLANS = 4  # a slip, a saturation or a lost leg during a recovery: plans from that state
PLAN_WAIT_S = 2.0  # owning the servos, the samples must be there by then (p_s: ≤ 0.5 s)
ALARMS = ("overload", "overheating", "input_voltage")  # with "limp": the leg is lost
QUERY_GRACE_S = 0.1  # the policy's deadline over the query's own timeout

Fields = dict[str, Any]


# --- actions ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Query:
    """A query to make: ``key`` "gait" (gait/control), "owner" (servo/owner) or "torque"
    (servo/torque), with its request's fields; the answer goes to :meth:`on_reply`."""

    id: int
    key: str
    fields: Fields
    timeout: float


@dataclass(frozen=True)
class Command:
    position: tuple[float, ...]
    t: float  # when the goal is due (the caller's monotonic clock)
    seq: int
    source: str = NAME


@dataclass(frozen=True)
class Event:
    fields: Fields  # a STABILISER_EVENT payload without "v": t, event, …


@dataclass(frozen=True)
class PlanPath:
    """Plan p_s for this state on a thread; the result goes to :meth:`on_path`."""

    id: int
    joints: np.ndarray
    inclination: tuple[float, float]
    support: list[bool]


@dataclass(frozen=True)
class Log:
    level: str  # "info" or "warning"
    text: str


Action = Query | Command | Event | PlanPath | Log


class Recoveries(Protocol):
    """What the policy asks of the planners (plans.TreeRecoveries; fakes in tests)."""

    def first(self, m: Fields, slipping: list[int], lost: list[int], why: list[str]
              ) -> Recovery | None: ...

    def replace(self, m: Fields, legs: list[int], why: list[str]) -> Recovery | None: ...

    def with_path(self, rec: Recovery, plan: Any) -> None: ...

    def planned_fields(self, rec: Recovery, plan: Any, support: list[bool]) -> Fields: ...


# --- what a state calls for ------------------------------------------------------------


@dataclass(frozen=True)
class Trigger:
    slipping: list[int]  # legs with slip.<leg>
    lost: list[int]  # legs with a servo in alarm or limp
    lost_ids: list[int]  # those servos' bus ids
    torque_off: bool  # every servo limp, none in alarm
    saturated: list[int] = field(default_factory=list)  # legs with servo.<id>.saturated

    @property
    def unload(self) -> list[int]:
        """The legs to unload and re-place: slipping, or with a femur or tibia at its
        Torque Limit (before the AX latches its overload); a lost leg is left alone."""
        return sorted((set(self.slipping) | set(self.saturated)) - set(self.lost))

    @property
    def legs(self) -> list[int]:
        """Every leg the recovery acts on: unloaded and re-placed, or lost."""
        return sorted(set(self.unload) | set(self.lost))


def analyse(model: RobotModel, violations: list[str]) -> Trigger:
    """The slipping and lost legs a state's violations name (unknown names are ignored)."""
    joint_of = {ident: j for j, ident in enumerate(model.servos.ids)}
    slipping: set[int] = set()
    saturated: set[int] = set()
    lost_ids: set[int] = set()
    limp_ids: set[int] = set()
    alarmed = False
    for v in violations:
        parts = v.split(".")
        if len(parts) == 2 and parts[0] == "slip" and parts[1] in LEG_NAMES:
            slipping.add(LEG_NAMES.index(parts[1]))
        elif len(parts) == 3 and parts[0] == "servo" and parts[1].isdigit():
            ident = int(parts[1])
            if ident in joint_of and parts[2] == "saturated":
                saturated.add(joint_of[ident] // 3)
                continue
            if ident not in joint_of or parts[2] not in (*ALARMS, "limp"):
                continue
            lost_ids.add(ident)
            if parts[2] == "limp":
                limp_ids.add(ident)
            else:
                alarmed = True
    lost = sorted({joint_of[i] // 3 for i in lost_ids})
    torque_off = not alarmed and len(limp_ids) == len(joint_of)
    return Trigger(sorted(slipping), lost, sorted(lost_ids), torque_off, sorted(saturated))


def servos_holding(model: RobotModel, violations: list[str], ids: list[int]) -> bool:
    """No alarm or limp violation left for any of ``ids``."""
    names = {f"servo.{i}.{k}" for i in ids for k in (*ALARMS, "limp")}
    return not names.intersection(violations)


# --- the policy ------------------------------------------------------------------------


class Phase(Enum):
    IDLE = "idle"
    PAUSING = "pausing"
    ACQUIRING = "acquiring"
    READY = "ready"  # servos granted, waiting for the samples (p_s in path mode)
    STREAMING = "streaming"
    REARMING = "rearming"
    REARMED = "rearmed"  # waiting for a state that shows the servos holding
    SETTLING = "settling"
    RELEASING = "releasing"
    NOMINAL = "set_nominal"
    RESUMING = "resuming"


@dataclass
class Episode:
    """One critical state's recovery, from the trigger to the hand-back."""

    state: Fields
    rx: float  # when this attempt's state arrived (the reaction latency's start)
    trigger: Trigger
    first_rx: float = math.nan  # when the first attempt's trigger arrived
    attempt: int = 1
    rec: Recovery | None = None
    plan_due: bool = True
    plan_id: int = 0
    t_plan: float = math.nan
    gait: bool = False  # a gait was paused (and must be handed back)
    paused_t: float = math.nan
    acquired_t: float = math.nan
    owned: bool = False
    acquire_until: float = math.nan
    retry_at: float = math.inf
    samples: np.ndarray | None = None
    sent: int = 0
    t0: float = math.nan  # when the stream's first sample is due
    first_sent: bool = False
    stream_end: float = math.nan
    settle_until: float = math.nan
    rearmed: list[int] = field(default_factory=list)
    rearm_t: float = math.nan
    replaced: bool = False
    placed: list[int] = field(default_factory=list)
    outcome: str = ""  # "recovered" or the settle failure, for the log
    # the acquire reply's goals the servos hold and their positions (common/compliance)
    held: tuple[np.ndarray, np.ndarray] | None = None
    carried: np.ndarray = field(default_factory=lambda: np.zeros(18))
    last: np.ndarray | None = None  # the last goal streamed in this recovery (as planned)
    sent_q: np.ndarray | None = None  # that goal as sent (the load governor's, if it acted)
    governed: set[int] = field(default_factory=set)  # joints the governor held back
    last_t: float = -math.inf  # the time that goal was stamped with
    replans: int = 0  # times a state during the recovery made it plan again
    recurrence: int = 0  # the recoveries before it in a row whose cause came back (RECUR_S)


class StabiliserPolicy:
    """See the module docstring. ``recoveries`` None: observe only (``--off``)."""

    def __init__(self, model: RobotModel, recoveries: Recoveries | None, *,
                 level: bool = True, rate: float = COMMAND_RATE) -> None:
        self.model = model
        self.recoveries = recoveries
        self.level = level  # set_nominal with footholds on the observed ground
        self.rate = rate
        self.env = envelope.of_model(model)
        self.load_bound = compliance.full_error(model.servos.compliance_margin)
        self.range_lo, self.range_hi = np.asarray(self.env.ranges, dtype=float).T
        self.alive: set[str] = set()
        self.governor = compliance.LoadGovernor()
        self.phase = Phase.IDLE
        self.ep: Episode | None = None
        self.quiet_until = -math.inf
        self.seq = 0
        self._ids = 0
        self.pending: dict[int, str] = {}  # query id → what it asks (e.g. "pause")
        self.deadline = math.inf  # of the step awaited now
        self.newest: Fields | None = None
        self.newest_rx = -math.inf
        self.servo: Fields | None = None  # the newest servo/state (the load governor's)
        self.servo_rx = -math.inf
        self.counts = {"critical": 0, "observed": 0, "recovered": 0, "failed": 0}
        # the last hand-back to a gait: when, the legs its recovery unloaded or lost, and
        # its episode's recurrence count
        self.handed_back: tuple[float, frozenset[int], int] | None = None

    @staticmethod
    def speed(model: RobotModel) -> float:
        """The joint speed recoveries are streamed at: below the driver's v_max."""
        return SPEED_FRACTION * model.safety.joint_speed_max

    # --- inputs ----------------------------------------------------------------------

    def on_alive(self, service: str, present: bool, now: float) -> list[Action]:
        if present:
            self.alive.add(service)
            return []
        self.alive.discard(service)
        ep = self.ep
        if ep is None:
            return []
        if service == "driver":
            return self._fail("driver", "the driver vanished", now, hold=False)
        if service == "monitor":
            return self._fail("monitor", "the monitor vanished: nobody watches stability",
                              now)
        if service == "gait":
            ep.gait = False  # nothing to hand back to
        return []

    def on_servo_state(self, m: Fields, rx: float, now: float) -> list[Action]:
        """A decoded ``servo/state`` that arrived at ``rx``: its positions, loads and the
        goals the driver wrote are what the load governor judges the next command by."""
        self.servo, self.servo_rx = m, rx
        return []

    def on_state(self, m: Fields, rx: float, now: float) -> list[Action]:
        """A decoded ``state`` that arrived at ``rx``."""
        self.newest, self.newest_rx = m, rx
        if self.phase is Phase.IDLE:
            if (m["class"] not in ("critical", "unstable") or rx < self.quiet_until
                    or now - rx > STALE_S):
                return []
            return self._start(m, rx, now)
        ep = self.ep
        assert ep is not None
        if self.phase is Phase.SETTLING and m["class"] == "stable" and rx > ep.stream_end:
            return self._recovered(m, rx, now)
        if (self.phase is Phase.REARMED and rx > ep.rearm_t
                and m["class"] != "unknown"
                and servos_holding(self.model, m["violations"], ep.trigger.lost_ids)):
            return self._replace(m, now)
        if self.phase in (Phase.STREAMING, Phase.SETTLING) and rx > ep.t0:
            return self._mid_recovery(m, rx, now)
        return []

    def _mid_recovery(self, m: Fields, rx: float, now: float) -> list[Action]:
        """A state during a recovery that names a slipping foot the recovery keeps loaded
        or a leg lost since it began: the recovery would go on loading it (a femur at its
        Torque Limit latches its overload within the overload time), so it is planned
        again at once from this state, the servos kept (at most MAX_REPLANS times)."""
        ep = self.ep
        assert ep is not None and ep.rec is not None
        if not ep.owned or ep.replans >= MAX_REPLANS or ep.trigger.lost:
            return []  # a lost leg's recovery goes on to its re-arming as planned
        new = analyse(self.model, m["violations"])
        if new.torque_off:
            return []
        handled = set(ep.trigger.unload) | set(ep.rec.placed) | set(ep.placed)
        unload = [leg for leg in new.unload if leg not in handled]
        if not unload and not new.lost:
            return []
        what = ", ".join([f"{LEG_NAMES[i]} slipping or at its Torque Limit" for i in unload]
                         + [f"{LEG_NAMES[i]} lost" for i in new.lost])
        self.ep = Episode(state=m, rx=rx, trigger=new, first_rx=ep.first_rx,
                          attempt=ep.attempt, gait=ep.gait, paused_t=now, acquired_t=now,
                          owned=True, held=ep.held, last=ep.last, last_t=ep.last_t,
                          sent_q=ep.sent_q, governed=ep.governed, replans=ep.replans + 1)
        self.phase = Phase.READY
        self.deadline = now + PLAN_WAIT_S
        return [Log("warning", f"{what} during the recovery: planned again from state "
                    f"{m['seq']}")]

    def on_reply(self, qid: int, reply: Fields | None, error: str | None,
                 now: float) -> list[Action]:
        """A query's answer: its decoded reply, or None and why (no reply, an error
        reply, a reply that did not decode)."""
        what = self.pending.pop(qid, None)
        if what is None:
            return []  # an answer to a step that is over
        if what == "hold":
            if reply is None:
                return [Log("warning", f"servo/owner hold: {error}")]
            return [Log("info", f"servo/owner hold: {reply.get('reason', '')}")]
        if reply is None:
            return self._fail(what, error or "no reply", now)
        if what == "pause":
            return self._paused(reply, now)
        if what == "acquire":
            return self._acquired(reply, now)
        if what == "torque":
            return self._rearmed(reply, now)
        if what == "release":
            if not reply["granted"]:
                return self._fail("release", f"not granted: {reply['reason']}", now)
            assert self.ep is not None
            self.ep.owned = False
            return self._after_release(now)
        if what == "set_nominal":
            return self._resume(now)
        if what == "resume":
            out: list[Action] = []
            if reply.get("mode") == "paused":
                out.append(Log("warning", "the gait stays paused after resume: "
                               + (reply.get("reason") or "no reason given")))
            ep = self.ep
            assert ep is not None
            self.handed_back = (now, frozenset(ep.trigger.legs), ep.recurrence)
            return out + self._done(now)
        return []

    def on_path(self, pid: int, plan: Any, error: str | None, now: float) -> list[Action]:
        """p_s planned (or why not) for the PlanPath ``pid``."""
        ep = self.ep
        if ep is None or pid != ep.plan_id or ep.rec is None:
            return []
        if plan is None:
            out: list[Action] = [Log("warning", f"p_s not planned: {error}")]
            if ep.rec.samples is None:
                out += self._fail("plan", f"p_s not planned: {error}", now)
            return out
        assert self.recoveries is not None
        out = []
        if ep.rec.samples is None:
            self.recoveries.with_path(ep.rec, plan)
            problem = self._check_samples(ep.rec.samples)
            if problem is not None:
                return self._fail("plan", problem, now)
            if ep.owned and self.phase is Phase.READY:
                out += self._start_stream(ep.rec.samples, now)
        fields = self.recoveries.planned_fields(ep.rec, plan, ep.state["support"])
        fields.update(self._legs(ep))
        out.insert(0, self._event("planned", now, attempt=ep.attempt, **fields))
        return out

    def tick(self, now: float) -> list[Action]:
        ep = self.ep
        if ep is None:
            return []
        out: list[Action] = []
        if ep.plan_due:
            out += self._plan(now)
            if self.ep is None:
                return out
        if now >= self.deadline and self.phase is Phase.READY:
            return out + self._fail("plan", f"no recovery to stream within {PLAN_WAIT_S} s "
                                    "of owning the servos", now)
        if now >= self.deadline:
            what = ", ".join(sorted(set(self.pending.values()))) or self.phase.value
            return out + self._fail(what, f"no reply within {self._step_timeout():.1f} s",
                                    now)
        if self.phase is Phase.ACQUIRING and now >= ep.retry_at:
            ep.retry_at = math.inf
            out += self._ask("owner", "acquire", {"op": "acquire"}, now, OWNER_TIMEOUT_S,
                             Phase.ACQUIRING, keep_deadline=True)
        elif self.phase is Phase.STREAMING:
            out += self._stream(now)
        elif self.phase is Phase.SETTLING and now >= ep.settle_until:
            out += self._unsettled(now)
        elif self.phase is Phase.REARMED and now >= ep.rearm_t + REARM_STATE_TIMEOUT_S:
            out += self._fail("torque", f"servo ids {ep.trigger.lost_ids} not holding "
                              f"{REARM_STATE_TIMEOUT_S} s after re-arming", now)
        return out

    def next_deadline(self) -> float:
        """When :meth:`tick` has something to do (math.inf: nothing until an input)."""
        ep = self.ep
        if ep is None:
            return math.inf
        if ep.plan_due:
            return -math.inf
        t = self.deadline
        if self.phase is Phase.ACQUIRING:
            t = min(t, ep.retry_at)
        elif self.phase is Phase.STREAMING and ep.samples is not None:
            t = min(t, ep.t0 + ep.sent / self.rate)
        elif self.phase is Phase.SETTLING:
            t = min(t, ep.settle_until)
        elif self.phase is Phase.REARMED:
            t = min(t, ep.rearm_t + REARM_STATE_TIMEOUT_S)
        return t

    def on_error(self, what: str, exc: Exception, now: float) -> list[Action]:
        """The policy (or a planner it called) raised on ``what``: a bug, but the servos
        must not be left streaming or owned. Fails closed if a recovery is under way."""
        text = f"internal error on {what}: {type(exc).__name__}: {exc}"
        if self.ep is None:
            return [Log("warning", text)]
        return self._fail("internal", text, now)

    @property
    def owned(self) -> bool:
        return self.ep is not None and self.ep.owned

    # --- the steps -------------------------------------------------------------------

    def _start(self, m: Fields, rx: float, now: float) -> list[Action]:
        trig = analyse(self.model, m["violations"])
        if trig.torque_off:
            return []
        self.counts["critical"] += 1
        base = {"class": m["class"], "violations": m["violations"], "state_seq": m["seq"],
                "margin": m["margin"], "slipping": trig.slipping, "lost": trig.lost,
                "state_t": m["t"]}
        for k in ("slip", "servo_seq"):
            if k in m:
                base[k] = m[k]
        log = Log("warning", f"{m['class']} state {m['seq']}: {', '.join(m['violations'])}")
        if self.recoveries is None:
            self.counts["observed"] += 1
            self.quiet_until = now + COOLDOWN_S
            return [self._event("critical", now, **base), self._event("observed", now, **base),
                    log]
        self.ep = ep = Episode(state=m, rx=rx, trigger=trig, first_rx=rx,
                               recurrence=self._recurrence(trig, rx))
        self.governor.reset()
        out: list[Action] = []
        # The pause goes first: it is on its way while the recovery is planned (tick).
        if "gait" in self.alive:
            ep.gait = True
            out += self._ask("gait", "pause", {"op": "pause"}, now, PAUSE_TIMEOUT_S,
                             Phase.PAUSING)
        else:
            out += self._begin_acquire(now)
        return out + [self._event("critical", now, **base), log]

    def _recurrence(self, trig: Trigger, rx: float) -> int:
        """How many recoveries in a row the cause of ``trig`` came back after (RECUR_S)."""
        if self.handed_back is None:
            return 0
        t, legs, n = self.handed_back
        if rx - t > RECUR_S or not legs.intersection(trig.legs):
            return 0
        return n + 1

    def _plan(self, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None and self.recoveries is not None
        ep.plan_due = False
        ep.t_plan = now
        m = ep.state
        why: list[str] = []
        try:
            rec = self.recoveries.first(m, ep.trigger.unload, ep.trigger.lost, why)
        except ValueError as exc:  # a state the planners cannot work with
            rec, why = None, [*why, str(exc)]
        if rec is None:
            return self._fail("plan", "no recovery: " + ("; ".join(why[-3:]) or "none found"),
                              now)
        if rec.samples is not None:
            problem = self._check_samples(rec.samples)
            if problem is not None:
                return self._fail("plan", problem, now)
        ep.rec = rec
        self._ids += 1
        ep.plan_id = self._ids
        out: list[Action] = [PlanPath(ep.plan_id, np.asarray(m["joints"], dtype=float),
                                      rec.inclination, list(m["support"]))]
        if self.phase is Phase.READY and rec.samples is not None:
            out += self._start_stream(rec.samples, now)
        return out

    def _paused(self, reply: Fields, now: float) -> list[Action]:
        if reply.get("mode") != "paused":
            return self._fail("pause", f"the gait did not pause (mode {reply.get('mode')!r})",
                              now)
        assert self.ep is not None
        self.ep.paused_t = now
        return self._begin_acquire(now)

    def _begin_acquire(self, now: float) -> list[Action]:
        assert self.ep is not None
        self.ep.acquire_until = now + ACQUIRE_TIMEOUT_S
        out = self._ask("owner", "acquire", {"op": "acquire"}, now, OWNER_TIMEOUT_S,
                        Phase.ACQUIRING)
        self.deadline = self.ep.acquire_until + OWNER_TIMEOUT_S + QUERY_GRACE_S
        return out

    def _acquired(self, reply: Fields, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None
        if not reply["granted"]:
            if reply.get("owner") == "gait" and not ep.gait:
                # A gait this stabiliser had not seen yet (its liveliness can arrive after
                # the first state): it owns the servos, so it is paused first.
                ep.gait = True
                self.alive.add("gait")  # the driver watches its liveliness
                return self._ask("gait", "pause", {"op": "pause"}, now, PAUSE_TIMEOUT_S,
                                 Phase.PAUSING)
            if now < ep.acquire_until:
                ep.retry_at = now + ACQUIRE_RETRY_S  # the gait may not have released yet
                return []
            return self._fail("acquire", f"not granted: {reply['reason']}", now)
        ep.owned = True
        ep.acquired_t = now
        if reply.get("goal") is not None and reply.get("position") is not None:
            ep.held = (np.asarray(reply["goal"], dtype=float),
                       np.asarray(reply["position"], dtype=float))
        self.phase = Phase.READY
        self.deadline = now + PLAN_WAIT_S
        if ep.rec is not None and ep.rec.samples is not None:
            return self._start_stream(ep.rec.samples, now)
        return []  # the recovery is planned at the next tick (or p_s is still being planned)

    def _start_stream(self, samples: np.ndarray, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None and ep.owned
        # A stream that follows another within one recovery (a re-plan from a state that
        # came mid-stream) starts a command period after the last goal, never sooner: the
        # driver's slew rule measures each step over the stamps' difference.
        ep.samples, ep.sent, ep.t0 = samples, 0, max(now, ep.last_t + 1.0 / self.rate)
        if ep.held is not None:
            ep.carried = self.carried_load(ep)
        self.phase = Phase.STREAMING
        self.deadline = math.inf
        return self._stream(now)

    def _stream(self, now: float) -> list[Action]:
        """The newest due sample (a late worker skips, it never bursts: each goal is
        stamped with its own due time, so the driver's slew rule still holds)."""
        ep = self.ep
        assert ep is not None and ep.samples is not None
        if not ep.owned:  # never without the servos (the policy's invariant)
            return self._fail("stream", "streaming without the servos", now)
        n = len(ep.samples)
        tick = int(math.floor((now - ep.t0) * self.rate + 1e-9))
        due = min(n - 1, tick)
        out: list[Action] = []
        caught_up = False
        if tick >= ep.sent:
            target = compliance.apply(ep.samples[due], ep.carried, self.range_lo,
                                      self.range_hi)
            # A later stream of the same recovery (another attempt, the re-placing)
            # starts where the last one left the servos: an offset that changed between
            # them is caught up at the stream's speed, never in one step.
            step = self.speed(self.model) / self.rate
            qa = limit_step(ep.last, target, step)
            qg, note = self._governed(qa, now)
            if note is not None:
                out.append(note)
            if ep.sent_q is not None:  # a yielding joint keeps the stream's speed too
                qg = limit_step(ep.sent_q, qg, step)
            q = [float(v) for v in qg]
            bad = envelope.check_pose(self.env, q)
            if bad is not None:
                return self._fail("stream", f"a recovery sample leaves the safety envelope: "
                                  f"{bad.text}", now)
            self.seq += 1
            out.append(Command(tuple(q), ep.t0 + tick / self.rate, self.seq))
            ep.sent = tick + 1
            ep.last = qa
            ep.sent_q = np.asarray(q)
            ep.last_t = ep.t0 + tick / self.rate
            # Done once the plan's last sample went out as planned; a joint the governor
            # still holds back gets the last sample again each period, for at most
            # GOVERN_TAIL_S (a push that has ended lets it catch up; one at its limit for
            # good does not hold the recovery forever).
            caught_up = (ep.sent >= n and bool(np.allclose(qa, target, atol=1e-12))
                         and (bool(np.allclose(qg, qa, atol=1e-9))
                              or now - (ep.t0 + (n - 1) / self.rate) > GOVERN_TAIL_S))
            if not ep.first_sent:
                ep.first_sent = True
                out.append(self._executing(now))
        if caught_up:
            out += self._stream_done(now)
        return out

    def _governed(self, q: np.ndarray, now: float) -> tuple[np.ndarray, Log | None]:
        """``q`` as the load governor lets it out (common.compliance.LoadGovernor): a
        joint at its Torque Limit yields instead of latching its overload. Needs the goals
        the servos hold (the last command sent, or those the driver last wrote) and a fresh
        servo state (its positions and loads); without them ``q`` goes out as planned."""
        ep = self.ep
        assert ep is not None
        m = self.servo
        if m is None or now - self.servo_rx > SERVO_STALE_S:
            return q, None
        held = ep.sent_q if ep.sent_q is not None else m.get("goal")
        if held is None:
            return q, None
        out = self.governor.apply(q, np.asarray(held, dtype=float),
                                  np.asarray(m["position"], dtype=float),
                                  np.asarray(m["load"], dtype=float))
        new = {int(j) for j in np.flatnonzero(out != q)} - ep.governed
        if not new:
            return out, None
        ep.governed |= new
        ids = [self.model.servos.ids[j] for j in sorted(new)]
        return out, Log("warning", f"servos {ids} at their Torque Limit: the recovery's "
                        "commands yield there")

    def carried_load(self, ep: Episode) -> np.ndarray:
        """(18,): the load the servos carry through their compliance on the support legs
        the recovery keeps down (goal − position at the acquire): kept in every sample,
        so the stream starts at the goals already held and the body does not drop when
        the stabiliser takes over (common/compliance.py). The legs it lifts or puts down,
        slipping or lost, carry none."""
        assert ep.held is not None
        keep = np.asarray(ep.state["support"], dtype=bool).copy()
        moved = set(ep.trigger.legs)
        if ep.rec is not None:
            moved |= set(ep.rec.placed)
        keep[sorted(moved)] = False
        goal, position = ep.held
        return compliance.carried(goal, position, keep, self.load_bound).reshape(18)

    def _stream_done(self, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None and ep.rec is not None
        ep.stream_end = now
        if ep.trigger.lost_ids and not ep.rearmed:
            return self._ask("torque", "torque", {"enable": True}, now, TORQUE_TIMEOUT_S,
                             Phase.REARMING)
        self.phase = Phase.SETTLING
        self.deadline = math.inf
        settle = BODY_SETTLE_S if ep.rec.execution in ("body", "slip", "limp") else \
            SETTLE_TIMEOUT_S
        ep.settle_until = now + settle
        return []

    def _rearmed(self, reply: Fields, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None
        ids = ep.trigger.lost_ids
        still = sorted(set(reply.get("alarmed_ids", [])) & set(ids))
        ev = self._event("rearmed", now, attempt=ep.attempt, ids=ids,
                         alarmed_ids=list(reply.get("alarmed_ids", [])),
                         unconfirmed_ids=list(reply.get("unconfirmed_ids", [])))
        if still:
            return [ev, *self._fail("torque", f"servo ids {still} still in alarm after "
                                    "re-arming", now)]
        ep.rearmed = list(ids)
        ep.rearm_t = now
        self.phase = Phase.REARMED
        self.deadline = math.inf
        return [ev]

    def _replace(self, m: Fields, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None and self.recoveries is not None
        legs = ep.trigger.lost
        why: list[str] = []
        try:
            rec = self.recoveries.replace(m, legs, why)
        except ValueError as exc:
            rec, why = None, [*why, str(exc)]
        if rec is None:
            return self._fail("replace", f"legs {legs} cannot be re-placed: "
                              + ("; ".join(why[-3:]) or "no way found"), now)
        problem = self._check_samples(rec.samples)
        if problem is not None:
            return self._fail("replace", problem, now)
        ep.replaced = True
        ep.placed += rec.placed
        assert ep.rec is not None
        ep.rec.here = rec.here
        return self._start_stream(rec.samples, now)

    def _recovered(self, m: Fields, rx: float, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None and ep.rec is not None
        self.counts["recovered"] += 1
        ev = self._event("recovered", now, attempt=ep.attempt, recovery_s=rx - ep.first_rx,
                         fallback=False, margin=m["margin"], execution=ep.rec.execution,
                         placed=sorted(set(ep.rec.placed + ep.placed)), rearmed=ep.rearmed,
                         recurrence=ep.recurrence,
                         **({"resumed": not self._leave_paused(ep)} if ep.gait else {}))
        log = Log("info", f"recovered in {rx - ep.first_rx:.2f} s (attempt {ep.attempt}, "
                  f"{ep.rec.execution})")
        return [ev, log, *self._hand_back(now)]

    def _unsettled(self, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None and ep.rec is not None
        settle = ep.settle_until - ep.stream_end
        if ep.attempt < MAX_ATTEMPTS and self.newest is not None and not ep.trigger.lost:
            # Try again from the newest state: a feet-fixed recovery ends where the robot
            # already stands, so waiting longer would not make it stable.
            state = self.newest
            self.ep = Episode(state=state, rx=now,
                              trigger=analyse(self.model, state["violations"]),
                              first_rx=ep.first_rx, attempt=ep.attempt + 1, gait=ep.gait,
                              paused_t=now, acquired_t=now, owned=True, held=ep.held,
                              last=ep.last, last_t=ep.last_t, sent_q=ep.sent_q,
                              governed=ep.governed)
            self.phase = Phase.READY
            self.deadline = now + PLAN_WAIT_S
            return [Log("warning", f"not stable within {settle:.1f} s of the last command: "
                        f"attempt {ep.attempt + 1}")]
        self.counts["failed"] += 1
        last = self.newest or {}
        ev = self._event("failed", now, attempt=ep.attempt, step="settle",
                         reason=f"not stable within {settle:.1f} s of the last command",
                         execution=ep.rec.execution, hold=False,
                         last_class=last.get("class", ""),
                         violations=last.get("violations", []))
        return [ev, *self._hand_back(now)]

    def _hand_back(self, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None
        if ep.owned:
            return self._ask("owner", "release", {"op": "release"}, now, OWNER_TIMEOUT_S,
                             Phase.RELEASING)
        return self._after_release(now)

    def _after_release(self, now: float) -> list[Action]:
        ep = self.ep
        assert ep is not None
        if not ep.gait or "gait" not in self.alive:
            return self._done(now)
        rec = ep.rec
        if rec is not None and rec.here is not None:
            req: Fields = {"op": "set_nominal", "joints": [float(v) for v in rec.here],
                           "nominal": [float(v) for v in rec.nominal], "level": self.level}
            if any(rec.tilt):
                req["tilt"] = [float(v) for v in rec.tilt]
            if ep.trigger.unload:
                # The re-placed foot is on the ground it slipped on (or that overloaded
                # it): walking resumes with its swing, so it steps off before bearing the
                # body there again.
                req["swing_first"] = list(ep.trigger.unload)
            return self._ask("gait", "set_nominal", req, now, HANDBACK_TIMEOUT_S,
                             Phase.NOMINAL)
        return self._resume(now)

    @staticmethod
    def _leave_paused(ep: Episode) -> bool:
        return ep.recurrence >= MAX_RECURRENCES

    def _resume(self, now: float) -> list[Action]:
        """The hand-back's last step: resume the gait, unless the cause of this recovery
        came back after each of the last MAX_RECURRENCES (the gait is left paused, standing
        where the recovery made it stable, for an operator's resume or new goal)."""
        ep = self.ep
        assert ep is not None
        if not self._leave_paused(ep):
            return self._ask("gait", "resume", {"op": "resume"}, now, HANDBACK_TIMEOUT_S,
                             Phase.RESUMING)
        legs = ", ".join(LEG_NAMES[i] for i in ep.trigger.legs)
        self.handed_back = None  # an operator's resume starts the count again
        return [Log("warning", f"{legs}: critical again within {RECUR_S:g} s of each of the "
                    f"last {ep.recurrence} hand-backs; the gait is left paused where the "
                    "recovery made it stable (resume or a new goal walks on)"),
                *self._done(now)]

    def _done(self, now: float) -> list[Action]:
        self._reset()
        self.quiet_until = now + COOLDOWN_S
        return []

    def _fail(self, step: str, reason: str, now: float, hold: bool = True) -> list[Action]:
        """Fail closed (module docstring): stop, ask the driver to hold, report once."""
        ep = self.ep
        out: list[Action] = []
        asked = hold and "driver" in self.alive
        fields: Fields = {"attempt": ep.attempt if ep else 1, "step": step,
                          "reason": f"{step}: {reason}", "hold": asked}
        if ep is not None and ep.rec is not None:
            fields["execution"] = ep.rec.execution
        self._reset()
        if asked:
            out += self._ask("owner", "hold", {"op": "hold"}, now, OWNER_TIMEOUT_S, None)
        self.counts["failed"] += 1
        self.quiet_until = now + FAIL_BACKOFF_S
        out.append(self._event("failed", now, **fields))
        out.append(Log("warning", f"recovery failed, {'holding' if asked else 'not held'}: "
                       f"{fields['reason']}"))
        return out

    def _reset(self) -> None:
        self.ep = None
        self.phase = Phase.IDLE
        self.pending.clear()  # answers to anything asked so far are ignored from now on
        self.deadline = math.inf

    # --- helpers ---------------------------------------------------------------------

    def _ask(self, key: str, what: str, fields: Fields, now: float, timeout: float,
             phase: Phase | None, keep_deadline: bool = False) -> list[Action]:
        self._ids += 1
        self.pending[self._ids] = what
        if phase is not None:
            self.phase = phase
            if not keep_deadline:
                self.deadline = now + timeout + QUERY_GRACE_S
        return [Query(self._ids, key, fields, timeout)]

    def _step_timeout(self) -> float:
        return {Phase.PAUSING: PAUSE_TIMEOUT_S, Phase.ACQUIRING: ACQUIRE_TIMEOUT_S,
                Phase.REARMING: TORQUE_TIMEOUT_S, Phase.RELEASING: OWNER_TIMEOUT_S
                }.get(self.phase, HANDBACK_TIMEOUT_S)

    def _check_samples(self, samples: np.ndarray | None) -> str | None:
        """Samples that are not 18 finite angles within the safe ranges are not used."""
        if samples is None or samples.ndim != 2 or samples.shape[1] != 18 or not len(samples):
            return "the recovery has no samples"
        if not np.all(np.isfinite(samples)):
            return "the recovery has a sample that is not finite"
        lo = np.array([r[0] for r in self.env.ranges])
        hi = np.array([r[1] for r in self.env.ranges])
        out = (samples < lo) | (samples > hi)
        if out.any():
            j = int(np.flatnonzero(out.any(axis=0))[0])
            return f"the recovery leaves joint {j}'s safe range"
        return None

    def _executing(self, now: float) -> Event:
        ep = self.ep
        assert ep is not None and ep.rec is not None and ep.samples is not None
        m = ep.state
        fields: Fields = {
            "attempt": ep.attempt, "latency_s": now - ep.rx,
            "plan_total_s": max(0.0, now - ep.t_plan) if math.isfinite(ep.t_plan) else 0.0,
            "duration_s": (len(ep.samples) - 1) / self.rate, "fallback": False,
            "execution": ep.rec.execution, "trigger_seq": m["seq"], "trigger_t": m["t"],
            "trigger_rx_t": ep.rx,
            "acquired_s": max(0.0, ep.acquired_t - ep.rx),
        }
        if math.isfinite(ep.paused_t):
            fields["paused_s"] = max(0.0, ep.paused_t - ep.rx)
        if "servo_seq" in m:
            fields["trigger_servo_seq"] = m["servo_seq"]
        fields.update(self._legs(ep))
        return self._event("executing", now, **fields)

    @staticmethod
    def _legs(ep: Episode) -> Fields:
        return {"slipping": ep.trigger.slipping, "lost": ep.trigger.lost}

    @staticmethod
    def _event(kind: str, now: float, **fields: Any) -> Event:
        return Event({"t": now, "event": kind, **fields})
