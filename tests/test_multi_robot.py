"""Two simulated robots of one model on one router, each under its own name.

``hexapod up --robot alpha --model phantomx --connect R`` and the same for ``beta`` join
one router (the test's); ``hexapod walk --robot alpha`` walks alpha only. Every zenoh
call of every service is recorded (tests/zenoh_tap) and each process is told by its own
liveliness token: no service of one robot may declare, publish, query or serve a key of
the other (nor a wildcard over robots). Beta's ground truth must not move while alpha
walks; ``hexapod record --robot alpha`` records alpha's keys only.

Heavy (two sims and ten services): the stabilisers only observe (``--stabiliser off``,
no trees), no kinematics or telemetry, and the walk is short.
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import pytest

from common import messages as msg
from common.keys import Keys
from common.runtime import instance_name, model_arg, service_parser
from tests.acl_flows import tap_env
from tests.procs import hexapod
from tools import record
from tools.launcher import main as up_main
from tools.launcher import system_specs

ROBOTS = ("alpha", "beta")
SERVICES = ("sim", "driver", "monitor", "gait", "stabiliser")


class Truth:
    """The newest sim/truth and gait/status of each robot, and every gait mode seen."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.position: dict[str, list[float]] = {}
        self.modes: dict[str, set[str]] = {r: set() for r in ROBOTS}
        self.subs = []
        for robot in ROBOTS:
            keys = Keys(robot)
            self.subs.append(session.declare_subscriber(
                keys.sim_truth, lambda s, r=robot: self._truth(r, s)))
            self.subs.append(session.declare_subscriber(
                keys.gait_status, lambda s, r=robot: self._status(r, s)))

    def _truth(self, robot: str, sample) -> None:
        m = msg.SIM_TRUTH.decode(sample.payload.to_bytes())
        with self.lock:
            self.position[robot] = m["position"]

    def _status(self, robot: str, sample) -> None:
        m = msg.GAIT_STATUS.decode(sample.payload.to_bytes())
        with self.lock:
            self.modes[robot].add(m["mode"])

    def xy(self, robot: str) -> tuple[float, float]:
        with self.lock:
            p = self.position[robot]
        return p[0], p[1]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def tapped(directory: Path) -> dict[int, list[dict]]:
    """Every recorded zenoh call, by process id."""
    out: dict[int, list[dict]] = {}
    for f in directory.glob("*.jsonl"):
        out[int(f.stem)] = [json.loads(line) for line in f.read_text().splitlines() if line]
    return out


def owner(calls: list[dict]) -> tuple[str, str] | None:
    """(robot, service) of the process that declared these calls, by its liveliness token."""
    for c in calls:
        if c["kind"] == "liveliness_token":
            _, robot, _alive, service = c["key"].split("/")
            return robot, service
    return None


def test_robot_is_the_instance_and_model_the_model() -> None:
    p = service_parser("x", "")
    a = p.parse_args(["--robot", "alpha", "--model", "phantomx"])
    assert (instance_name(a, "phantomx"), model_arg(a)) == ("alpha", "phantomx")
    a = p.parse_args(["--robot", "phantomx_long"])
    assert (instance_name(a, "phantomx_long"), model_arg(a)) == ("phantomx_long",
                                                                "phantomx_long")
    # a model file's path as --robot: the keys take the model's own name
    a = p.parse_args(["--robot", "common/robots/phantomx.toml"])
    assert instance_name(a, "phantomx") == "phantomx"
    assert model_arg(a) == "common/robots/phantomx.toml"
    for bad in (["--robot", "a b"], ["--robot", "x/y.toml", "--model", "phantomx"],
                ["--robot", "a*", "--model", "phantomx"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)


def test_a_second_system_joins_the_first_ones_router() -> None:
    specs = system_specs("beta", "flat", "tcp/127.0.0.1:7447", 0.0, model="phantomx",
                         router=False)
    assert "router" not in [s.name for s in specs]
    for s in specs:
        i = s.args.index("--robot")
        assert s.args[i:i + 4] == ["--robot", "beta", "--model", "phantomx"], s
    sim = next(s for s in specs if s.name == "sim")
    assert sim.args[sim.args.index("--servo-port") + 1].endswith("beta-servo")
    assert [s.name for s in system_specs("phantomx", "flat", "tcp/127.0.0.1:1", 0.0)][0] == \
        "router"


@pytest.mark.parametrize("args, says", [
    (["--robot", "alpha"], "--model M"),  # no model named alpha
    (["--robot", "a b", "--model", "phantomx"], "only letters"),
    (["--robot", "alpha", "--model", "nosuch"], "unknown robot 'nosuch'"),
])
def test_up_refuses_a_robot_it_cannot_build(args: list[str], says: str, capsys) -> None:
    assert up_main([*args, "--only", "monitor"]) == 2
    assert says in capsys.readouterr().err


@pytest.mark.slow
def test_two_robots_share_a_router_and_keep_to_their_own_keys(router: str, zsession,
                                                              tmp_path: Path) -> None:
    tap = tmp_path / "tap"
    env = {**tap_env(tap), "HEXAPOD_RUN_DIR": str(tmp_path / "run")}
    truth = Truth(zsession)
    systems = {robot: hexapod("up", "--robot", robot, "--model", "phantomx", "--connect", router,
                              "--stabiliser", "off", "--no-telemetry",
                              "--only", ",".join(SERVICES), env=env)
               for robot in ROBOTS}
    rec_path = tmp_path / "alpha.mcap"
    rec = walk = None
    try:
        for proc in systems.values():
            line = proc.wait_for("system up", timeout=300)
            assert line.strip().endswith(", ".join(SERVICES)), line  # no router of its own
        rec = hexapod("record", str(rec_path), "--robot", "alpha", "--connect", router,
                      env=env)
        rec.wait_for("record ready", timeout=30)
        beta_before = truth.xy("beta")
        alpha_before = truth.xy("alpha")
        for attempt in (1, 2):
            walk = hexapod("walk", "--robot", "alpha", "--to", "0.12", "0", "--connect",
                           router, "--timeout", "120")
            rc = walk.popen.wait(timeout=150)
            if rc == 0 and "reached" in walk.output():
                break
            # Two robots' systems on a small host: the emulated bus can fall silent for
            # 0.1 s, and the driver holds and the gait pauses, as they must. A new goal
            # walks again; once.
            lost = "sensing lost" in walk.output()
            assert lost and attempt == 1, (
                walk.output() + "\nalpha's system:\n" + "\n".join(systems["alpha"].lines[-80:]))
            print("sensing lost on this host: the walk once more")
            walk.stop()
        alpha_after, beta_after = truth.xy("alpha"), truth.xy("beta")
        assert math.dist(alpha_before, alpha_after) > 0.06, (alpha_before, alpha_after)
        assert math.dist(beta_before, beta_after) < 0.01, (beta_before, beta_after)
        with truth.lock:
            assert "walking" in truth.modes["alpha"]
            assert "walking" not in truth.modes["beta"], truth.modes["beta"]
        for proc in systems.values():
            assert proc.alive(), proc.output()
    finally:
        truth.close()
        if walk is not None:
            walk.stop()
        if rec is not None:
            assert rec.stop() == 0, rec.output()
        for proc in systems.values():
            proc.stop(timeout=30)

    calls = tapped(tap)
    found: dict[tuple[str, str], list[dict]] = {}
    for pid, cs in calls.items():
        who = owner(cs)
        if who is not None:
            found[who] = cs
        elif rec is not None and pid == rec.popen.pid:  # hexapod record --robot alpha
            assert {(c["kind"], c["key"]) for c in cs} == {
                ("declare_subscriber", "hexapod/alpha/**")}, cs
        else:
            pytest.fail(f"process {pid}: zenoh calls but no liveliness token: {cs}")
    # every service of both robots was recorded (the tap saw them)
    assert set(found) == {(r, s) for r in ROBOTS for s in SERVICES}, sorted(found)
    for (robot, service), cs in sorted(found.items()):
        for c in cs:
            assert c["key"].startswith(f"hexapod/{robot}/"), (robot, service, c)
    for robot in ROBOTS:
        puts = {c["key"] for c in found[(robot, "monitor")] if c["kind"] == "put"}
        assert puts == {f"hexapod/{robot}/state"}, puts
        driver = {c["key"] for c in found[(robot, "driver")] if c["kind"] == "put"}
        assert f"hexapod/{robot}/servo/state" in driver

    keys = {r.key for r in record.read_messages(rec_path)}
    assert {"hexapod/alpha/state", "hexapod/alpha/sim/truth"} <= keys, keys
    assert all(k.startswith("hexapod/alpha/") for k in keys), keys
