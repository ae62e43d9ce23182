"""The kinematics service: pure handlers, then the real process over zenoh on loopback."""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Iterator
from dataclasses import asdict

import msgpack
import numpy as np
import pytest

from common.keys import Keys
from common.kinematics import nominal_joints, tips_in_body
from common.messages import DESCRIPTION, FK_REPLY, FK_REQUEST, IK_REPLY, IK_REQUEST, pack
from common.model import LEG_NAMES, load_model
from common.wire import Rejections, answer
from services.kinematics.handlers import KinematicsHandlers, description_dict
from tests.procs import Proc, free_port, hexapod

ROBOTS = ("phantomx", "phantomx_long")
TIMEOUT = 5.0  # s, for each zenoh get


def _joints(robot: str) -> list[float]:
    return nominal_joints(load_model(robot)).tolist()


def _tips(robot: str) -> list[list[float]]:
    return [list(p) for p in load_model(robot).nominal_tips]


def _far_leg2(robot: str) -> list[list[float]]:
    tips = _tips(robot)
    tips[2] = [0.0, 5.0, -0.1]
    return tips


# (name, key short name, payload, expected fragment of the error text)
BAD_REQUESTS: list[tuple[str, str, bytes | None, str]] = [
    ("no payload", "fk", None, "empty payload"),
    ("empty payload", "ik", b"", "empty payload"),
    ("not msgpack", "fk", b"\xc1\xc1\xc1", "not a msgpack message"),
    ("not a map", "fk", pack([1.0] * 18), "expected a map"),
    ("missing field", "fk", pack({"v": 1}), "joints: missing field"),
    ("missing field ik", "ik", pack({"joints": [0.0] * 18}), "tips: missing field"),
    ("short", "fk", pack({"joints": [0.0] * 17}), "joints: expected 18 finite numbers, got 17"),
    ("long", "fk", pack({"joints": [0.0] * 19}), "joints: expected 18 finite numbers, got 19"),
    ("nan", "fk", pack({"joints": [0.0] * 17 + [math.nan]}), "entry 17 is nan"),
    ("inf tip", "ik", pack({"tips": [[0.1, 0.1, math.inf]] + [[0.1, 0.1, -0.1]] * 5}),
     "tips[0]: expected 3 finite numbers"),
    ("wrong type", "fk", pack({"joints": "straight"}), "joints: expected a list"),
    ("wrong entry type", "fk", pack({"joints": ["0"] * 18}), "entry 0 is '0'"),
    ("bool entry", "fk", pack({"joints": [True] * 18}), "entry 0 is True"),
    ("out of range", "fk", pack({"joints": [4.0] + [0.0] * 17}), "joints[0]: 4 is above"),
    ("tips not vectors", "ik", pack({"tips": [1.0] * 6}), "tips[0]: expected a list"),
    ("tips short", "ik", pack({"tips": [[0.1, 0.1, -0.1]] * 5}), "tips: expected 6 vectors"),
    ("wrong version", "fk", pack({"v": 99, "joints": [0.0] * 18}), "v: schema version 99"),
]


# --- pure handlers ----------------------------------------------------------------------


class _Query:
    """What common.wire.answer needs of a zenoh query."""

    def __init__(self, payload: bytes | None) -> None:
        self.payload = None if payload is None else _Bytes(payload)
        self.key_expr = "hexapod/phantomx/kinematics/fk"
        self.ok: bytes | None = None
        self.err: str | None = None

    def reply(self, _key: str, data: bytes) -> None:
        self.ok = data

    def reply_err(self, data: bytes) -> None:
        self.err = data.decode()


class _Bytes:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


def _ask(h: KinematicsHandlers, kind: str, payload: bytes | None) -> bytes | str:
    """A handler answered as the service answers it: the reply payload, or the error's
    text."""
    request, reply = {"fk": (FK_REQUEST, FK_REPLY), "ik": (IK_REQUEST, IK_REPLY)}[kind]
    q = _Query(payload)
    answer(q, request, getattr(h, kind), reply, Rejections(logging.getLogger("test")))
    assert (q.ok is None) != (q.err is None)
    return q.ok if q.ok is not None else q.err  # type: ignore[return-value]


@pytest.mark.parametrize("robot", ROBOTS)
def test_handlers_good(robot: str) -> None:
    model = load_model(robot)
    h = KinematicsHandlers(model)
    out = _ask(h, "fk", pack({"v": 1, "joints": _joints(robot)}))
    assert isinstance(out, bytes)
    tips = np.array(FK_REPLY.decode(out)["tips"])
    assert np.abs(tips - np.asarray(model.nominal_tips)).max() < 1e-9
    out = _ask(h, "ik", pack({"tips": _tips(robot)}))
    assert isinstance(out, bytes)
    assert np.allclose(IK_REPLY.decode(out)["joints"], _joints(robot), atol=1e-12)
    assert _ask(h, "ik", pack({"tips": _far_leg2(robot)})) == "unreachable: legs [2]"
    desc = DESCRIPTION.decode(h.description_payload)
    assert desc["robot"] == robot and desc["model"] == model.name
    named = DESCRIPTION.decode(KinematicsHandlers(model, robot="beta").description_payload)
    assert named["robot"] == "beta" and named["model"] == model.name


@pytest.mark.parametrize(("name", "kind", "payload", "expected"), BAD_REQUESTS,
                         ids=[b[0] for b in BAD_REQUESTS])
def test_handlers_bad(name: str, kind: str, payload: bytes | None, expected: str) -> None:
    h = KinematicsHandlers(load_model("phantomx"))
    out = _ask(h, kind, payload)
    assert isinstance(out, str), name
    assert expected in out


def test_handler_reply_round_trip_is_consistent() -> None:
    """A batch of random configurations answered one by one equals batched FK."""
    model = load_model("phantomx")
    h = KinematicsHandlers(model)
    rng = np.random.default_rng(5)
    qs = nominal_joints(model) + rng.uniform(-0.2, 0.2, size=(20, 18))
    batched = tips_in_body(model, qs)
    for q, expected in zip(qs, batched, strict=True):
        out = _ask(h, "fk", pack({"joints": q.tolist()}))
        assert isinstance(out, bytes)
        assert np.array_equal(np.array(FK_REPLY.decode(out)["tips"]), expected)


# --- the service process ----------------------------------------------------------------


class Service:
    def __init__(self, robot: str, router: Proc, service: Proc, session: object) -> None:
        self.robot = robot
        self.keys = Keys(robot)
        self.router = router
        self.proc = service
        self.session = session

    def get(self, key: str, payload: bytes | None) -> tuple[bool, bytes]:
        """One query; (True, payload) for an ok reply, (False, text) for an error reply."""
        kwargs = {} if payload is None else {"payload": payload}
        replies = list(self.session.get(key, timeout=TIMEOUT, **kwargs))  # type: ignore[attr-defined]
        assert len(replies) == 1, f"{key}: expected one reply, got {len(replies)}"
        r = replies[0]
        if r.ok is not None:
            return True, r.ok.payload.to_bytes()
        return False, r.err.payload.to_bytes()


@pytest.fixture(scope="module", params=ROBOTS)
def service(request: pytest.FixtureRequest) -> Iterator[Service]:
    """Router + kinematics service, started once per robot for this module's tests."""
    from common.session import close_quietly, open_session

    robot: str = request.param
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = hexapod("router", "--listen", endpoint)
    proc: Proc | None = None
    session = None
    try:
        router.wait_for("router ready", timeout=20)
        proc = hexapod("kinematics", "--robot", robot, "--connect", endpoint)
        proc.wait_for("kinematics ready", timeout=30)
        session = open_session(connect=endpoint)
        # Wait until the service's liveliness token (declared after its queryables)
        # reaches this session through the router: then the queryables are routed too.
        seen = threading.Event()
        sub = session.liveliness().declare_subscriber(
            Keys(robot).alive("kinematics"), lambda _s: seen.set(), history=True)
        assert seen.wait(20), "kinematics liveliness token never seen"
        sub.undeclare()
        yield Service(robot, router, proc, session)
        close_quietly(session)
        session = None
        assert proc.stop() == 0, "SIGTERM should stop the service cleanly:\n" + proc.output()
    finally:
        close_quietly(session)
        if proc is not None:
            proc.stop()
        router.stop()


def test_service_fk_ik(service: Service) -> None:
    model = load_model(service.robot)
    ok, out = service.get(service.keys.fk, pack({"v": 1, "joints": _joints(service.robot)}))
    assert ok, out
    tips = np.array(FK_REPLY.decode(out)["tips"])
    assert np.abs(tips - np.asarray(model.nominal_tips)).max() < 1e-9

    ok, out = service.get(service.keys.ik, pack({"tips": _tips(service.robot)}))
    assert ok, out
    assert np.allclose(IK_REPLY.decode(out)["joints"], _joints(service.robot), atol=1e-12)

    ok, out = service.get(service.keys.ik, pack({"tips": _far_leg2(service.robot)}))
    assert not ok
    assert out.decode() == "unreachable: legs [2]"


def test_service_bad_requests_then_keeps_serving(service: Service) -> None:
    for name, kind, payload, expected in BAD_REQUESTS:
        key = service.keys.fk if kind == "fk" else service.keys.ik
        ok, out = service.get(key, payload)
        assert not ok, f"{name}: accepted"
        assert expected in out.decode(), f"{name}: {out!r}"
    # Still serving, and still the same answers.
    ok, out = service.get(service.keys.fk, pack({"joints": _joints(service.robot)}))
    assert ok, out
    assert service.proc.alive()


def test_service_description_matches_model(service: Service) -> None:
    model = load_model(service.robot)
    ok, out = service.get(service.keys.description, None)
    assert ok, out
    desc = msgpack.unpackb(out, raw=False)
    assert desc == DESCRIPTION.decode(pack(description_dict(model)))
    assert desc["v"] == 1
    assert desc["robot"] == model.name
    assert desc["legs"] == list(LEG_NAMES)
    assert desc["links"] == {"coxa": model.links.coxa, "femur": model.links.femur,
                             "tibia": model.links.tibia}
    assert len(desc["mounts"]) == 6
    for m, xyz, yaw in zip(desc["mounts"], model.mount_xyz, model.mount_yaw, strict=True):
        assert m == [*xyz, yaw]
    assert desc["joint_limits"] == [list(lim) for lim in model.joint_limits]
    assert len(desc["joint_limits"]) == 18
    assert np.allclose(desc["nominal_joints"], nominal_joints(model), atol=1e-15)
    assert np.allclose(tips_in_body(model, np.array(desc["nominal_joints"])),
                       desc["nominal_tips"], atol=1e-12)
    assert desc["nominal_tips"] == [list(p) for p in model.nominal_tips]
    c = desc["constraints"]
    assert c["tip_box"] == list(model.constraints.tip_box)
    assert c["body_height"] == list(model.constraints.body_height)
    assert c["orientation"] == list(model.constraints.orientation)
    assert c["min_support_margin"] == model.constraints.min_support_margin
    assert c["critical"] == asdict(model.critical)
    assert desc["servo_ids"] == list(model.servos.ids)
    assert desc["geometry_hash"] == model.geometry_hash()


def test_unknown_robot_exits_with_error() -> None:
    proc = hexapod("kinematics", "--robot", "no_such_robot", "--connect",
                   f"tcp/127.0.0.1:{free_port()}")
    try:
        assert proc.popen.wait(timeout=30) == 2
        proc.wait_for("unknown robot", timeout=5)
    finally:
        proc.stop()


def test_bench_command_lists_and_runs(capsys: pytest.CaptureFixture[str]) -> None:
    """`hexapod bench` lists benchmarks; the kinematics one runs (local part, tiny sizes)."""
    from tools import bench

    assert bench.main([]) == 2
    assert "kinematics" in capsys.readouterr().out
    assert bench.main(["no_such_bench"]) == 2
    assert "unknown benchmark" in capsys.readouterr().err
    assert bench.main(["kinematics", "--no-service", "--batch", "100", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "| FK, one configuration |" in out
    assert "| IK, batch N=100 |" in out
