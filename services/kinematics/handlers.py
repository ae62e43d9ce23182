"""Pure request handlers of the kinematics service (thesis §4.5, the KinematicSolver).

Each handler takes a decoded request (common/messages.py FK_REQUEST / IK_REQUEST) and
returns the reply's fields; one it cannot answer raises MessageError with the text of
the error reply (DESIGN.md §4: ``unreachable: legs [2]``). Decoding, encoding and the
error replies for malformed requests are common/wire.py's, as in every service. No
zenoh here, so they are unit-testable and the service's main is a thin shell.
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from typing import Any

import numpy as np

from common.kinematics import ik_body, nominal_joints, tips_in_body
from common.messages import DESCRIPTION, MessageError
from common.model import RobotModel

log = logging.getLogger(__name__)


def description_dict(model: RobotModel, calibration_hash: str = "",
                     robot: str | None = None) -> dict[str, Any]:
    """The description payload of DESIGN.md §4, in SI units; ``calibration_hash`` is that
    of the servo calibration in force ("" when there is none: common/calibration.py).
    ``robot``: the instance's name in the keys (default the model's); ``model`` names the
    model it runs."""
    c = model.constraints
    return {
        "robot": robot or model.name,
        "model": model.name,
        "description": model.description,
        "legs": list(model.legs),
        "links": {"coxa": model.links.coxa, "femur": model.links.femur,
                  "tibia": model.links.tibia},
        "mounts": [[*xyz, yaw] for xyz, yaw in zip(model.mount_xyz, model.mount_yaw,
                                                    strict=True)],
        "joint_limits": [[lo, hi] for lo, hi in model.joint_limits],
        "nominal_joints": nominal_joints(model).tolist(),
        "nominal_tips": [list(p) for p in model.nominal_tips],
        "constraints": {
            "tip_box": list(c.tip_box),  # half-widths around o_i (eq. 6.4)
            "body_height": list(c.body_height),  # (d_l, d_h) (eq. 6.5)
            "orientation": list(c.orientation),  # roll/pitch bounds (eq. 6.6)
            "min_support_margin": c.min_support_margin,
            "critical": asdict(model.critical),  # the band of §6.8
        },
        "servo_ids": list(model.servos.ids),
        # Extras (allowed by the schema rules): let a client check that its cached
        # trees / constraint tables were built for this very model.
        "geometry_hash": model.geometry_hash(),
        "constraints_hash": model.constraints_hash(),
        "calibration_hash": calibration_hash,
    }


class KinematicsHandlers:
    """FK / IK / description for one robot model."""

    def __init__(self, model: RobotModel, calibration_hash: str = "",
                 robot: str | None = None) -> None:
        self.model = model
        # The description never changes while the service runs: checked and packed once.
        self.description_payload = DESCRIPTION.encode(**description_dict(
            model, calibration_hash, robot))

    def fk(self, req: dict[str, Any]) -> dict[str, Any]:
        """``{joints[18]}`` → ``{tips[6][3]}`` in B (eq. 4.3, closed form of 4.5–4.7)."""
        return {"tips": tips_in_body(self.model, np.asarray(req["joints"], dtype=float)).tolist()}

    def ik(self, req: dict[str, Any]) -> dict[str, Any]:
        """``{tips[6][3]}`` in B → ``{joints[18]}`` on the knee-up branch, or
        ``unreachable: legs [i, …]`` naming every leg whose target is out of reach or
        needs a joint beyond its limit (never clipped)."""
        q, ok = ik_body(self.model, np.asarray(req["tips"], dtype=float))
        if not ok.all():
            raise MessageError(f"unreachable: legs {[int(i) for i in np.flatnonzero(~ok)]}")
        return {"joints": q.tolist()}
