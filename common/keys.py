"""Key expressions of the public contract (DESIGN.md §4), built in one place."""

from __future__ import annotations

import re

PREFIX = "hexapod"
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")

# Every key below the robot's prefix, by its short name.
SUFFIXES = {
    "description": "description",
    "servo_state": "servo/state",
    "servo_cmd": "servo/cmd",
    "servo_torque": "servo/torque",
    "servo_owner": "servo/owner",
    "imu": "imu",
    "state": "state",
    "fk": "kinematics/fk",
    "ik": "kinematics/ik",
    "gait_goal": "gait/goal",
    "gait_status": "gait/status",
    "gait_control": "gait/control",
    "stabiliser_event": "stabiliser/event",
    "sim_truth": "sim/truth",
    "sim_control": "sim/control",
    "driver_status": "driver/status",
}


def is_name(text: str) -> bool:
    """Whether ``text`` can be a robot's or a service's name in a key."""
    return bool(_NAME.match(text))


class Keys:
    """The key expressions of one robot: ``Keys("phantomx").servo_state``.

    ``robot`` is the robot's instance name (``--robot``), not its model's: several robots
    of one model (``--robot alpha --model phantomx``) share a router under their own keys.
    """

    def __init__(self, robot: str) -> None:
        if not _NAME.match(robot):
            raise ValueError(f"robot name {robot!r}: only letters, digits, '_' and '-' allowed")
        self.robot = robot
        self.root = f"{PREFIX}/{robot}"
        for attr, suffix in SUFFIXES.items():
            setattr(self, attr, f"{self.root}/{suffix}")

    def alive(self, service: str) -> str:
        if not _NAME.match(service):
            raise ValueError(f"service name {service!r}: only letters, digits, '_' and '-'")
        return f"{self.root}/alive/{service}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/*"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"

    # Attributes set in __init__, declared for type checkers.
    description: str
    servo_state: str
    servo_cmd: str
    servo_torque: str
    servo_owner: str
    imu: str
    state: str
    fk: str
    ik: str
    gait_goal: str
    gait_status: str
    gait_control: str
    stabiliser_event: str
    sim_truth: str
    sim_control: str
    driver_status: str


def service_of_alive_key(key: str) -> str:
    """``hexapod/phantomx/alive/gait`` → ``gait``."""
    return key.rsplit("/", 1)[-1]
