"""Smooth trajectories of thesis §2.7: cubic polynomials and C² cubic splines.

Both are vectorised over dimensions: a "point" is a scalar or an array of any shape
(a tip ``(3,)``, six tips ``(6, 3)``, a joint vector ``(18,)``), and evaluating at an
array of times ``t`` of shape ``S`` returns shape ``S + point_shape``.

* :class:`Cubic` — eq. 2.15–2.19: the cubic through ``q0 → q1`` in time ``T`` with end
  velocities ``v0, v1``.
* :class:`CubicSpline` — eq. 2.20–2.22: piecewise cubics through via points with
  position, velocity and acceleration continuous at every knot (C²), and clamped
  (given) end velocities. The unknown knot velocities solve a tridiagonal system
  (Thomas algorithm, numpy over dimensions); each segment is then the cubic of eq. 2.19.

Times outside the definition interval are clamped to it (the trajectory holds its end
state in position; velocity and acceleration are those at the end point).

Pure numpy (``common/`` rule: no planning or device imports).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["Cubic", "CubicSpline", "cubic_coefficients"]


def cubic_coefficients(
    q0: ArrayLike, q1: ArrayLike, v0: ArrayLike, v1: ArrayLike, T: float
) -> np.ndarray:
    """Coefficients ``(a0, a1, a2, a3)`` of eq. 2.15, stacked on a leading axis of 4.

    From the four constraints of eq. 2.17: ``a0 = q0``, ``a1 = v0`` and (eq. 2.18)
    ``a2 = (3(q1 − q0) − (2 v0 + v1) T) / T²``, ``a3 = (2(q0 − q1) + (v0 + v1) T) / T³``.
    Inputs broadcast together; ``T`` must be positive.
    """
    if not (np.isfinite(T) and T > 0.0):
        raise ValueError(f"cubic duration must be positive and finite, got {T}")
    q0, q1, v0, v1 = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (q0, q1, v0, v1)))
    a2 = (3.0 * (q1 - q0) - (2.0 * v0 + v1) * T) / T**2  # eq. 2.18
    a3 = (2.0 * (q0 - q1) + (v0 + v1) * T) / T**3  # eq. 2.18
    return np.stack([q0, v0, a2, a3])


def _eval_cubic(a: np.ndarray, rho: np.ndarray, order: int) -> np.ndarray:
    """Evaluate coefficients ``a`` (4, *shape) at local times ``rho`` (broadcastable)."""
    a0, a1, a2, a3 = a[0], a[1], a[2], a[3]
    if order == 0:
        return a0 + rho * (a1 + rho * (a2 + rho * a3))  # eq. 2.15 (Horner)
    if order == 1:
        return a1 + rho * (2.0 * a2 + 3.0 * a3 * rho)  # eq. 2.16
    if order == 2:
        return 2.0 * a2 + 6.0 * a3 * rho
    raise ValueError(f"derivative order must be 0, 1 or 2, got {order}")


class Cubic:
    """The cubic trajectory polynomial of eq. 2.19 from ``q0`` to ``q1`` over ``[0, T]``.

    ``q(0) = q0``, ``q(T) = q1``, ``q̇(0) = v0``, ``q̇(T) = v1`` hold exactly (eq. 2.17).
    ``q0``, ``q1``, ``v0``, ``v1`` broadcast to the point shape.
    """

    def __init__(
        self,
        q0: ArrayLike,
        q1: ArrayLike,
        T: float,
        v0: ArrayLike = 0.0,
        v1: ArrayLike = 0.0,
    ) -> None:
        self.T = float(T)
        self.coefficients = cubic_coefficients(q0, q1, v0, v1, self.T)
        self.shape: tuple[int, ...] = self.coefficients.shape[1:]

    def _at(self, t: ArrayLike, order: int) -> np.ndarray:
        tt = np.clip(np.asarray(t, dtype=float), 0.0, self.T)
        rho = tt.reshape(tt.shape + (1,) * len(self.shape))
        a = self.coefficients.reshape((4,) + (1,) * tt.ndim + self.shape)
        return _eval_cubic(a, rho, order)

    def position(self, t: ArrayLike) -> np.ndarray:
        """q(t), eq. 2.15; shape ``t.shape + point_shape``."""
        return self._at(t, 0)

    def velocity(self, t: ArrayLike) -> np.ndarray:
        """q̇(t), eq. 2.16."""
        return self._at(t, 1)

    def acceleration(self, t: ArrayLike) -> np.ndarray:
        """q̈(t) = 2 a2 + 6 a3 t."""
        return self._at(t, 2)

    __call__ = position


class CubicSpline:
    """C² cubic spline through via points (eq. 2.20–2.22) with clamped end velocities.

    ``times``: strictly increasing knot times ``t_1 … t_n`` (n ≥ 2); ``points``: the via
    points ``q_k``, shape ``(n, *point_shape)``; ``v_start``/``v_end``: the end
    velocities (broadcast to the point shape; default zero).

    Each segment k is the cubic of eq. 2.19 between ``q_k`` and ``q_{k+1}`` over
    ``T_k = t_{k+1} − t_k`` with knot velocities ``v_k``, ``v_{k+1}``; the interior knot
    velocities are chosen so that accelerations match (eq. 2.22, last row), which
    gives for k = 2 … n−1 the tridiagonal system

        T_k v_{k−1} + 2 (T_{k−1} + T_k) v_k + T_{k−1} v_{k+1}
            = 3 / (T_{k−1} T_k) · (T_{k−1}² (q_{k+1} − q_k) + T_k² (q_k − q_{k−1}))

    (with ``T_{k−1} = t_k − t_{k−1}``), solved by the Thomas algorithm over all
    dimensions at once.
    """

    def __init__(
        self,
        times: Sequence[float] | np.ndarray,
        points: ArrayLike,
        v_start: ArrayLike = 0.0,
        v_end: ArrayLike = 0.0,
    ) -> None:
        t = np.asarray(times, dtype=float)
        q = np.asarray(points, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError("spline needs at least two knot times")
        if q.shape[:1] != t.shape:
            raise ValueError(f"spline: {t.size} knot times but {q.shape[:1]} points")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise ValueError("spline knots and points must be finite")
        h = np.diff(t)
        if np.any(h <= 0.0):
            raise ValueError("spline knot times must be strictly increasing")
        self.times = t
        self.points = q
        self.shape: tuple[int, ...] = q.shape[1:]
        self.velocities = self._knot_velocities(h, q, v_start, v_end)
        v = self.velocities
        # Segment k: eq. 2.19 with the knot velocities (eq. 2.21 with ρ ∈ [0, T_k]).
        hh = h.reshape((-1,) + (1,) * len(self.shape))
        dq = q[1:] - q[:-1]
        a2 = (3.0 * dq - (2.0 * v[:-1] + v[1:]) * hh) / hh**2
        a3 = (-2.0 * dq + (v[:-1] + v[1:]) * hh) / hh**3
        self.coefficients = np.stack([q[:-1], v[:-1], a2, a3], axis=1)  # (n−1, 4, *shape)

    @staticmethod
    def _knot_velocities(
        h: np.ndarray, q: np.ndarray, v_start: ArrayLike, v_end: ArrayLike
    ) -> np.ndarray:
        n = q.shape[0]
        shape = q.shape[1:]
        v = np.empty_like(q)
        v[0] = np.broadcast_to(np.asarray(v_start, dtype=float), shape)
        v[-1] = np.broadcast_to(np.asarray(v_end, dtype=float), shape)
        m = n - 2  # unknown interior velocities
        if m == 0:
            return v
        expand = (1,) * len(shape)
        h0 = h[:-1]  # T_{k−1}
        h1 = h[1:]  # T_k
        lower = h1.copy()  # coefficient of v_{k−1}
        diag = 2.0 * (h0 + h1)
        upper = h0.copy()  # coefficient of v_{k+1}
        h0e = h0.reshape((-1,) + expand)
        h1e = h1.reshape((-1,) + expand)
        rhs = 3.0 / (h0e * h1e) * (h0e**2 * (q[2:] - q[1:-1]) + h1e**2 * (q[1:-1] - q[:-2]))
        rhs[0] = rhs[0] - lower[0] * v[0]
        rhs[-1] = rhs[-1] - upper[-1] * v[-1]
        # Thomas algorithm: the matrix is strictly diagonally dominant (2(T_{k−1}+T_k) >
        # T_k + T_{k−1}), so no pivoting is needed.
        c = np.empty(m)
        d = np.empty_like(rhs)
        c[0] = upper[0] / diag[0]
        d[0] = rhs[0] / diag[0]
        for i in range(1, m):
            denom = diag[i] - lower[i] * c[i - 1]
            c[i] = upper[i] / denom
            d[i] = (rhs[i] - lower[i] * d[i - 1]) / denom
        x = np.empty_like(rhs)
        x[-1] = d[-1]
        for i in range(m - 2, -1, -1):
            x[i] = d[i] - c[i] * x[i + 1]
        v[1:-1] = x
        return v

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def _at(self, t: ArrayLike, order: int) -> np.ndarray:
        tt = np.clip(np.asarray(t, dtype=float), self.times[0], self.times[-1])
        k = np.clip(np.searchsorted(self.times, tt, side="right") - 1, 0, len(self.times) - 2)
        rho = (tt - self.times[k]).reshape(tt.shape + (1,) * len(self.shape))
        a = np.moveaxis(self.coefficients[k], tt.ndim, 0)  # (4, *t.shape, *shape)
        return _eval_cubic(a, rho, order)

    def position(self, t: ArrayLike) -> np.ndarray:
        """q(t), eq. 2.20; shape ``t.shape + point_shape``."""
        return self._at(t, 0)

    def velocity(self, t: ArrayLike) -> np.ndarray:
        """q̇(t)."""
        return self._at(t, 1)

    def acceleration(self, t: ArrayLike) -> np.ndarray:
        """q̈(t)."""
        return self._at(t, 2)

    __call__ = position


def limit_step(previous: np.ndarray | None, joints: np.ndarray, max_step: float) -> np.ndarray:
    """``joints`` moved no further than ``max_step`` (rad) per joint from ``previous``
    (None: ``joints`` as they are) — a stream catching up with a target at its speed."""
    if previous is None:
        return joints
    return previous + np.clip(joints - previous, -max_step, max_step)
