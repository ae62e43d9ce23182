"""The room a level body has over a slope (experiments/workspace.py): the geometry behind
the inclination experiment's 20° result."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.model import load_model
from experiments.workspace import slope_room
from services.gait.planners import SAFETY, GaitGenerator


@pytest.fixture(scope="module")
def standard() -> tuple:
    model = load_model("phantomx")
    g = GaitGenerator(model)
    return model, g


def _room(standard: tuple, slope: float, pitch: float = 0.0):
    model, g = standard
    return slope_room(model, g.box_lo, g.box_hi, g.stride_lo, g.stride_hi, slope, pitch,
                      SAFETY)


def test_on_flat_ground_the_gait_has_its_step_height(standard: tuple) -> None:
    _, g = standard
    r = _room(standard, 0.0)
    assert r.reachable
    assert r.swing_clearance >= g.step_height - 1e-9  # the gait checked that itself
    # the stance tips sit at the nominal height: the margin is the box's lower half
    lo = float(np.min(np.asarray(g.model.nominal_tips)[:, 2] - g.box_lo[:, 2])) - SAFETY
    assert r.stance_margin == pytest.approx(lo, abs=1e-9)


def test_room_shrinks_with_the_slope_and_a_level_body_cannot_step_at_20_degrees(
        standard: tuple) -> None:
    rooms = [_room(standard, a) for a in (0.0, 5.0, 10.0, 15.0, 20.0)]
    clear = [r.swing_clearance for r in rooms]
    margin = [r.stance_margin for r in rooms]
    assert all(a >= b for a, b in zip(clear, clear[1:], strict=False)), clear
    assert all(a > b for a, b in zip(margin[1:], margin[2:], strict=False)), margin
    # feet ±0.225 m along the slope: tan 20° · 0.45 m = 16 cm of height, more than the
    # tip boxes minus their critical band hold
    assert rooms[-1].swing_clearance < 0.005
    assert rooms[-1].stance_margin < 0.0 or not rooms[-1].reachable
    assert rooms[3].swing_clearance >= 0.005  # 15°: a low step still fits


def test_pitching_up_the_slope_gives_back_room(standard: tuple) -> None:
    level = _room(standard, 15.0)
    pitched = _room(standard, 15.0, 3.0)
    assert pitched.swing_clearance > level.swing_clearance
    assert pitched.stance_margin > level.stance_margin
    # pitching by the slope itself is walking parallel to it: as on flat ground
    parallel = _room(standard, 15.0, 15.0)
    flat = _room(standard, 0.0)
    assert parallel.swing_clearance == pytest.approx(flat.swing_clearance)
    assert math.isclose(parallel.stance_margin, flat.stance_margin, abs_tol=1e-9)


def test_bad_angles_are_refused(standard: tuple) -> None:
    with pytest.raises(ValueError, match="out of range"):
        _room(standard, 75.0)
