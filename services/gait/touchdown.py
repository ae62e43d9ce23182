"""Touchdown detection from the servos, and the foothold memory (pure numpy, no I/O).

The PhantomX has no foot contact sensors, and the AX-18A's Present Load cannot tell a
hanging foot from a loaded one (it is the PWM duty: measured walking on flat ground in
simulation, the femur reads −0.05 median in contact, 5–95 % −0.20 … 0.05, and −0.01 in the
air, −0.20 … 0.23). What the servo's compliance does show is the ground stopping a foot:
during a swing's descent the goal keeps going down while the foot stands on the ground, so
the measured tip (forward kinematics of the present positions) stays above the goal's tip
(of the goal positions the driver wrote, in the same servo state) by more than a foot in
the air lags it. :class:`TouchdownDetector` calls a watched leg down when that vertical
error exceeds ``TOLERANCE`` plus what the goal's own descent speed explains (``LAG_S`` of
it), in ``CONFIRM`` servo states in a row.

It sees few of the early contacts (the ground well above where the swing aimed: 6 of
23 on the step, 6 of 34 on rough ground, ``hexapod bench touchdown``): a foot that
meets the ground early mostly pushes the light body up and tilts it instead of stopping
in B — on the step the body-frame error stayed within −8 … +5 mm while the goal went on
down 15–30 mm after the contact. Measured and not kept: heights above the plane through
the support feet (52 detections on the step but 13 false, and the walk stalled at
0.55 m: the plane tilts with the support legs' unequal sag, a lever at the swing foot),
the body's rise subtracted as a common offset (4 detected), tolerance 8–12 mm or three
states to confirm (0–7 detected).

:class:`FootholdMemory` keeps where feet found the ground, in the gait's odometry frame,
as the height above (or below) the ground plane the gait had observed then: the legs on
one side step in each other's tracks, so a bump or a step the front foot found is under
the middle and the rear foot a few steps later.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from common.model import N_LEGS

__all__ = ["FootholdMemory", "TouchdownDetector"]

TOLERANCE = 0.005  # m of measured tip above the goal's tip beyond the descent's own lag
LAG_S = 0.01  # s: how far behind the goal a freely moving foot is (servo + poll)
CONFIRM = 2  # servo states in a row
MAX_DT = 0.1  # s: older servo states are not compared with (a gap in the stream)

MEMORY_SIZE = 48  # footholds kept (eight cycles of six feet)
MEMORY_RADIUS = 0.05  # m: footholds this close to a planned one say where its ground is
MEMORY_LIMIT = 0.05  # m: the most a remembered foothold may move a planned one


@dataclass
class TouchdownDetector:
    """Feet stopped by the ground during their descent, from servo states (module doc)."""

    tolerance: float = TOLERANCE
    lag: float = LAG_S
    confirm: int = CONFIRM
    _count: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, dtype=int))
    _prev_goal_z: np.ndarray | None = None
    _prev_t: float = -math.inf

    def update(self, t: float, measured: np.ndarray, goal: np.ndarray, watched: np.ndarray
               ) -> np.ndarray:
        """One servo state: ``measured`` and ``goal`` tips (6, 3) in B, ``watched`` (6,)
        the legs descending onto the ground now (the gait says which); True for each leg
        whose touchdown this state confirms (once per descent)."""
        m = np.asarray(measured, dtype=float).reshape(N_LEGS, 3)
        g = np.asarray(goal, dtype=float).reshape(N_LEGS, 3)
        w = np.asarray(watched, dtype=bool).reshape(N_LEGS)
        dt = t - self._prev_t
        sink = np.zeros(N_LEGS)
        if self._prev_goal_z is not None and 0.0 < dt <= MAX_DT:
            sink = np.maximum(self._prev_goal_z - g[:, 2], 0.0) / dt  # goal descending, m/s
        self._prev_goal_z, self._prev_t = g[:, 2].copy(), t
        above = (m[:, 2] - g[:, 2]) > self.tolerance + self.lag * sink
        self._count = np.where(w & above, self._count + 1, 0)
        hit = self._count == self.confirm
        self._count[~w] = 0
        return hit

    def reset(self) -> None:
        self._count[:] = 0
        self._prev_goal_z = None


@dataclass
class FootholdMemory:
    """Ground heights feet found, in the odometry frame, relative to the ground plane the
    gait had observed when they found them (module docstring)."""

    points: deque = field(default_factory=lambda: deque(maxlen=MEMORY_SIZE))

    def add(self, xy_odometry: np.ndarray, above_plane: float) -> None:
        if not (np.all(np.isfinite(xy_odometry)) and math.isfinite(above_plane)):
            return
        self.points.append((float(xy_odometry[0]), float(xy_odometry[1]),
                            float(np.clip(above_plane, -MEMORY_LIMIT, MEMORY_LIMIT))))

    def height(self, xy_odometry: np.ndarray) -> float:
        """The remembered height above the plane at ``xy_odometry`` (0 where none is near):
        inverse-distance weighted over the footholds within MEMORY_RADIUS."""
        if not self.points:
            return 0.0
        p = np.asarray(self.points, dtype=float)
        d = np.hypot(p[:, 0] - xy_odometry[0], p[:, 1] - xy_odometry[1])
        near = d < MEMORY_RADIUS
        if not np.any(near):
            return 0.0
        w = 1.0 / (d[near] + 0.01)
        return float(np.sum(w * p[near, 2]) / np.sum(w))

    def clear(self) -> None:
        self.points.clear()
