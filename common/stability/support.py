"""Which legs stand on the ground in a measured state."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.model import N_LEGS
from common.stability.numbers import FLOATS
from common.stability.plane import support_plane

GROUND_TOL = 0.010  # m: a tip this far above the plane of the other support tips is up
# A servo state shows the robot some tens of ms after the commands (driver loop, bus
# poll, zenoh; more on a loaded machine): a leg commanded into swing this recently may
# still be on the ground in it. Its tip's height decides (tips_on_ground).
STANCE_MEMORY_S = 0.15


def tips_on_ground(tips: np.ndarray, candidates: np.ndarray | Sequence[bool],
                   tol: float = GROUND_TOL) -> np.ndarray:
    """Candidates whose tips (6, 3 in B) lie on the ground plane.

    Fits the least-squares plane (:func:`common.stability.plane.support_plane`) through
    the candidate tips, drops the highest while it is more than ``tol`` above the plane
    and more than three remain, refits. Used with the
    gait's (recent) stance legs to find the legs really on the ground: one just lifted
    is still down, one just put down may not have landed yet.
    """
    t = np.asarray(tips, dtype=float).reshape(N_LEGS, 3)
    cand = np.asarray(candidates, dtype=bool).reshape(N_LEGS)
    idx = [int(i) for i in np.flatnonzero(cand)]
    if len(idx) < 3:
        return cand.copy()
    pts = t.tolist()
    while True:
        (cx, cy, cz), (nx, ny, nz), _ = support_plane(FLOATS, [pts[i] for i in idx], False)
        # Height of every tip above the plane, along its upward normal.
        resid = (t - (cx, cy, cz)) @ (nx, ny, nz)
        worst = max(idx, key=lambda i: resid[i])
        if len(idx) <= 3 or resid[worst] <= tol:
            break
        idx.remove(worst)
    return cand & (resid <= tol)
