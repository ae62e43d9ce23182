"""Leg-slip detection from proprioception: a support foot that moves over the ground.

Nothing the PhantomX lacks: the measured joint angles (FK → tips in B), the IMU's
orientation and which legs are in support. Rotated by the IMU's orientation, the tips are
the feet's positions in a frame with W's axes and the body's origin: a foot that stands
moves there only with the body, by the same −Δb as every other standing foot. So a
support foot i whose horizontal displacement over the last :attr:`SlipParams.horizon` H
(or since both feet settled, if later) differs from its partners' is moving over the
ground::

        Δ(p_i − p_j) = δ_i − δ_j        δ: a foot's own motion over the ground

and where the other support feet kept their mutual vectors (their δ agree: they stand),
the mean of Δ(p_i − p_j) over them is δ_i. A foot is slipping when |δ_i| exceeds
:attr:`SlipParams.displacement` and the other feet's mutual vectors stayed put (the change
is i's, not theirs).

Vectors, not distances: the distance between two feet is free of the orientation, but it
does not change when a foot moves about its partner, and two feet skidding together can
leave a standing foot's partners at their distances, so that the standing foot is blamed
(the long robot's ripple gait at Compliance Slope 32 with a payload: 31 such verdicts a
minute in the rig, none with vectors; ``hexapod bench slip``). Horizontal only: a slip is
a slide, and the feet's heights carry the legs' compliance under load.

Displacement over a short horizon decides, not a velocity: a velocity from positions
quantised to the AX's 0.29° (≈ 2 mm at a long tibia's tip) over a few polls is noise
of several cm/s, while 10 mm is clear of it; and the horizon keeps the slow creep of a
loaded leg out (the long robot's middle feet splay ≈ 10 mm outward over a stance at
≈ 12–30 mm/s, a few mm per horizon), which a displacement since touchdown would add up
over a wave gait's 4 s stance. ``slip[6]`` reports |δ_i| / H, the foot's mean speed over
ground across the horizon (m/s).

Pure Python floats; one call per state (services/monitor/logic.py).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from common.model import N_LEGS
from common.rotations import Scalar


@dataclass(frozen=True)
class SlipParams:
    """Detector parameters (SI), measured on recorded slips and normal walking with
    ``hexapod bench slip`` (docs/benchmarks.md)."""

    # A foot counts once it has been in support this long (touchdown transients, and the
    # gait's stance flag leading or trailing the foot's physical contact by a poll).
    settle: float = 0.02  # s
    # The slowest slip it sees is ≈ D / (H − smooth_s) = 0.1 m/s: plate slips run at
    # 0.15–0.5 m/s; a 0.2 s horizon (0.07 m/s) let the long robot's creep through
    # (2.8 false alarms a minute in the whole system, hexapod bench slip).
    horizon: float = 0.15  # s, H above
    # Above the tips' quantisation (≈ 2 mm) and a horizon's creep; reached within
    # ≈ 50 ms by a plate slip (0.15–0.5 m/s).
    displacement: float = 0.010  # m
    # The other support feet's mutual vectors must agree to within this, or i's change be
    # three times theirs (else the change is not attributable to one foot).
    consistency: float = 0.004  # m
    # A faster path for a foot that is clearly under way: a smaller displacement that
    # grew at every one of the last `rising` states by `rising_speed` on average.
    fast_displacement: float = 0.006  # m
    rising: int = 3
    rising_speed: float = 0.15  # m/s
    # A foot in the last part of its stance is left out: as the other feet take the load
    # it unloads and scuffs (10–16 mm on the long robot, truth speeds up to 0.2 m/s)
    # just before it lifts — harmless, and a reaction to it would stop every step. The
    # stance's length is learnt from the leg's previous stance.
    end_guard: float = 0.08  # s before the expected lift-off
    # The states within this span are averaged at both ends of the horizon: a servo at
    # the edge of its compliance margin dithers by a tick (≈ 2 mm at a long tip) from
    # poll to poll. A span, not a count: on a loaded host the states come at 30 Hz, not
    # 100, and four of them would blur 130 ms.
    smooth_s: float = 0.05
    # A state that came this much later than the states before it (a host stalled while
    # the driver read the 18 servos one after the other) holds positions read tens of ms
    # apart: a moving leg's tip from before the stall and its partners' from after. It
    # is kept out of the history.
    stall_factor: float = 2.5  # × the median interval of the recent states
    stall_min: float = 0.025  # s


_HISTORY = 64  # states kept (≥ horizon at the bus's 130 Hz)


@dataclass
class SlipDetector:
    """Feed :meth:`update` every state; it returns (slipping, speed m/s, displacement m)
    per leg (zero for legs not settled in support).

    Written on Python floats: at most six feet and fifteen pairs, where numpy's per-call
    overhead would cost ten times the arithmetic (the monitor runs it at the bus's rate;
    ``hexapod bench monitor``).
    """

    params: SlipParams = field(default_factory=SlipParams)
    _since: list[float | None] = field(default_factory=lambda: [None] * N_LEGS)
    _stance_s: list[float | None] = field(default_factory=lambda: [None] * N_LEGS)
    _times: deque = field(default_factory=lambda: deque(maxlen=_HISTORY))
    _tips: deque = field(default_factory=lambda: deque(maxlen=_HISTORY))
    _disp: deque = field(default_factory=lambda: deque(maxlen=8))
    _last_t: float | None = None

    def reset(self) -> None:
        self._since = [None] * N_LEGS
        self._stance_s = [None] * N_LEGS
        self._times.clear()
        self._tips.clear()
        self._disp.clear()
        self._last_t = None

    def update(self, t: float, tips: np.ndarray | list, support: np.ndarray | list,
               quat: Sequence[float] | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One state: the tips in B (6, 3), the legs in support, the IMU's orientation
        body → world (w, x, y, z; None: B's axes are taken for W's, as for a body that
        does not turn)."""
        p = self.params
        rows = tips.tolist() if isinstance(tips, np.ndarray) else [list(r) for r in tips]
        if quat is not None:
            rows = _rotated(quat, rows)
        sup = [bool(v) for v in support]
        since, stance_s = self._since, self._stance_s
        for i in range(N_LEGS):
            if sup[i]:
                if since[i] is None:
                    since[i] = t
            elif since[i] is not None:
                stance_s[i] = t - since[i]
                since[i] = None
        if self._stalled(t):
            self._last_t = t
            self._disp.append((t, [math.nan] * N_LEGS))
            zero = np.zeros(N_LEGS)
            return np.zeros(N_LEGS, dtype=bool), zero, zero.copy()
        self._last_t = t
        self._times.append(t)
        self._tips.append(rows)
        # A leg whose stance length is not known yet (the first steps) takes the longest
        # stance seen on any leg.
        known = [v for v in stance_s if v is not None]
        longest = max(known) if known else math.inf
        legs = [i for i in range(N_LEGS) if since[i] is not None
                and t - since[i] >= p.settle
                and t - since[i] <= (stance_s[i] if stance_s[i] is not None else longest)
                - p.end_guard]
        disp = [0.0] * N_LEGS
        # Each settled leg's own change (nan: not settled), whoever is the culprit now:
        # the fast path looks for one that keeps growing, and a culprit that changes from
        # one state to the next must not look like a jump from zero.
        own: list[float] = [math.nan] * N_LEGS
        if len(legs) >= 3:
            r, mag, mags = self._culprit(t, legs)
            for i in legs:
                own[i] = mags[i]
            if r is not None:
                disp[r] = mag
        self._disp.append((t, own))
        slipping = [d > p.displacement for d in disp]
        if len(self._disp) > p.rising:
            recent = list(self._disp)[-(p.rising + 1):]
            span = recent[-1][0] - recent[0][0]
            for i in range(N_LEGS):
                ds = [d[i] for _, d in recent]
                if (disp[i] > p.fast_displacement and not any(math.isnan(x) for x in ds)
                        and all(b > a for a, b in zip(ds, ds[1:], strict=False))
                        and ds[-1] - ds[0] >= p.rising_speed * span):
                    slipping[i] = True
        speed = [0.0] * N_LEGS
        for i in legs:
            speed[i] = disp[i] / min(max(t - since[i] - p.settle, 1e-3), p.horizon)
        return np.array(slipping), np.array(speed), np.array(disp)

    def _stalled(self, t: float) -> bool:
        prev = self._last_t
        if prev is None or len(self._times) < 4:
            return False
        times = list(self._times)[-8:]
        typical = sorted(b - a for a, b in zip(times, times[1:], strict=False))
        median = typical[len(typical) // 2]
        return t - prev > max(self.params.stall_min, self.params.stall_factor * median)

    def _culprit(self, t: float, legs: list[int]
                 ) -> tuple[int | None, float, dict[int, float]]:
        """The leg whose partners stood together, and its displacement, if it explains
        the changes of the feet's mutual vectors (module docstring); and every leg's own
        change."""
        p = self.params
        times, hist = self._times, self._tips
        last = len(times) - 1
        recent = [k for k in range(last, -1, -1) if times[k] >= t - p.smooth_s] or [last]
        now = {i: _mean([hist[k][i] for k in recent]) for i in legs}
        settled = {i: self._since[i] + p.settle for i in legs}  # type: ignore[operator]
        cache: dict[tuple[int, int], list[float]] = {}

        def ref(k: int, i: int) -> list[float]:
            key = (k, i)
            if key not in cache:
                span = [k]
                while span[-1] < last and times[span[-1] + 1] <= times[k] + p.smooth_s:
                    span.append(span[-1] + 1)
                cache[key] = _mean([hist[j][i] for j in span])
            return cache[key]

        # Δ(p_i − p_j), horizontal, over the pair's horizon: H, or since the later of the
        # two settled.
        change: dict[tuple[int, int], tuple[float, float]] = {}
        for a_, i in enumerate(legs):
            for j in legs[a_ + 1:]:
                k = min(bisect.bisect_left(times, max(settled[i], settled[j], t - p.horizon)
                                           - 1e-9), last)
                ri, rj = ref(k, i), ref(k, j)
                dx = (now[i][0] - now[j][0]) - (ri[0] - rj[0])
                dy = (now[i][1] - now[j][1]) - (ri[1] - rj[1])
                change[i, j] = (dx, dy)
                change[j, i] = (-dx, -dy)
        best: tuple[float, float, int] | None = None  # (mutual, −mag, leg)
        mags: dict[int, float] = {}
        for i in legs:
            others = [j for j in legs if j != i]
            n = len(others)
            mag = math.hypot(sum(change[i, j][0] for j in others) / n,
                             sum(change[i, j][1] for j in others) / n)
            mutual = max((math.hypot(*change[j, k]) for a_, j in enumerate(others)
                          for k in others[a_ + 1:]), default=0.0)
            mags[i] = mag
            cand = (mutual, -mag, i)
            if best is None or cand < best:
                best = cand
        assert best is not None
        mutual, neg_mag, leg = best
        if mutual <= p.consistency or -neg_mag > 3.0 * mutual:
            return leg, -neg_mag, mags
        return None, 0.0, mags


def _mean(points: list[list[float]]) -> list[float]:
    k = len(points)
    return [sum(q[0] for q in points) / k, sum(q[1] for q in points) / k,
            sum(q[2] for q in points) / k]


def _rotated(q: Sequence[float], rows: list[list[float]]) -> list[list[float]]:
    """R(q)·p for each row (q = w, x, y, z, body → world)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = Scalar.quat_to_matrix(
        Scalar.quat_normalize(q))
    return [[r00 * a + r01 * b + r02 * c, r10 * a + r11 * b + r12 * c,
             r20 * a + r21 * b + r22 * c] for a, b, c in rows]
