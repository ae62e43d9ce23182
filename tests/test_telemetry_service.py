"""``hexapod telemetry`` end to end: messages over Zenoh in, an .rrd out, read back with
the rerun SDK's reader (entities, values, the messages' own times, the blueprint)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

import services.telemetry.main as telemetry_main
from common import messages as msg
from common.keys import Keys
from common.kinematics import nominal_joints, tips_in_body
from common.model import load_model
from services.telemetry.main import parser, sinks
from tests.procs import hexapod

ROBOT = "phantomx"


def read_rrd(path: Path) -> tuple[dict[str, list[dict[str, Any]]], int]:
    """Entity path → rows (component columns, timelines in seconds), and the number of
    blueprints in the file."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    rows: dict[str, list[dict[str, Any]]] = {}
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        cols = {}
        for name in rb.schema.names:
            col = rb.column(name)
            if pa.types.is_duration(col.type):
                cols[name] = [None if v is None else v / 1e9
                              for v in col.cast(pa.int64()).to_pylist()]
            elif name not in ("rerun.controls.RowId", "log_time"):
                cols[name] = col.to_pylist()
        n = rb.num_rows
        rows.setdefault(chunk.entity_path, []).extend(
            {k: v[i] for k, v in cols.items()} for i in range(n))
    for r in rows.values():
        r.sort(key=lambda row: row.get("time") or 0.0)
    return rows, len(reader.blueprints())


@pytest.mark.slow
def test_recording_has_the_entities_at_the_messages_times(router: str, zsession,
                                                          tmp_path: Path) -> None:
    rrd = tmp_path / "t.rrd"
    proc = hexapod("telemetry", "--robot", ROBOT, "--connect", router, "--record", str(rrd),
                   "--scene-hz", "0", "--plot-hz", "0", env={"HOME": str(tmp_path)})
    keys = Keys(ROBOT)
    m = load_model(ROBOT)
    q = [float(v) for v in nominal_joints(m)]
    tips = tips_in_body(m, q).tolist()
    sent: dict[str, list[float]] = {}

    try:
        proc.wait_for("telemetry ready", timeout=30)
        pubs = {k: zsession.declare_publisher(getattr(keys, k))
                for k in ("servo_state", "servo_cmd", "driver_status", "imu", "state",
                          "gait_status", "stabiliser_event", "sim_truth")}
        deadline = time.monotonic() + 10  # wait for the subscriptions, not a fixed time
        while time.monotonic() < deadline and not all(
                p.matching_status.matching for p in pubs.values()):
            time.sleep(0.02)

        def put(kind: str, schema: msg.Schema | msg.Tagged, **fields: Any) -> None:
            pubs[kind].put(schema.encode(**fields))
            sent.setdefault(kind, []).append(fields["t"])

        error = [0] * 18
        error[4] = msg.AX_ERROR_BITS["overload"]
        for seq in range(20):
            t = time.monotonic()
            put("servo_state", msg.SERVO_STATE, t=t, seq=seq, position=q, speed=[0.0] * 18,
                load=[0.1] * 18, voltage=[12.0] * 18, temperature=[35.0 + seq] * 18,
                error=error if seq >= 10 else [0] * 18, goal=q)
            put("servo_cmd", msg.SERVO_CMD, t=t, seq=seq + 1, position=q, source="gait")
            put("imu", msg.IMU, t=t, seq=seq, quat=[1.0, 0.0, 0.0, 0.0])
            put("gait_status", msg.GAIT_STATUS, t=t, mode="walking", gait="tripod",
                phase=(seq % 10) / 10, odometry=[0.01 * seq, 0.0, 0.0],
                stance=[seq % 2 == 0] * 6)
            put("state", msg.STATE, t=t + 1e-4, seq=seq, joints=q,
                rpy=[0.0, math.radians(seq / 10), 0.0], tips=tips, support=[True] * 6,
                com_projection=[0.0, 0.0, -0.095], margin=0.08, quat=[1.0, 0.0, 0.0, 0.0],
                violations=[] if seq < 10 else ["slip.front_left"], slip=[0.0] * 6,
                **{"class": "stable" if seq < 10 else "critical"})
            put("sim_truth", msg.SIM_TRUTH, t=seq * 0.02, position=[0.012 * seq, 0.0, 0.095],
                quat=[1.0, 0.0, 0.0, 0.0], contacts=[True] * 6, foot_speed=[0.0] * 6,
                overload=[False] * 18)
            time.sleep(0.005)  # a gait's rhythm, shortened
        put("driver_status", msg.DRIVER_STATUS, t=time.monotonic(), poll_rate=130.0,
            polls=20, applied=20, accepted=20, rejected=0, refused=2,
            reasons={"not_owner": 2}, holds=0, waiting_for=[], owner="gait", timeouts=0,
            checksum_errors=0, retries=0, silent_ids=[], alarms=error)
        t0 = time.monotonic()
        put("stabiliser_event", msg.STABILISER_EVENT, t=t0, event="critical",
            violations=["slip.front_left"], state_seq=11, margin=0.01,
            **{"class": "critical"})
        put("stabiliser_event", msg.STABILISER_EVENT, t=t0 + 0.004, event="planned",
            nn_s=0.001, plan_s=0.003, fallback=False, execution="path", duration_s=0.2,
            path_nodes=3, path=[q, q, q])
        put("stabiliser_event", msg.STABILISER_EVENT, t=t0 + 0.005, event="executing",
            latency_s=0.005, execution="path")
        put("stabiliser_event", msg.STABILISER_EVENT, t=t0 + 0.3, event="recovered",
            recovery_s=0.3)
        # Bad payloads: rejected by the wire helper; the last one on each key proves that
        # everything before it arrived (one session: delivered in order).
        for kind in pubs:
            pubs[kind].put(b"\x00garbage")
        proc.wait_for("rejected stabiliser_event", timeout=10)
        proc.wait_for("rejected state", timeout=10)
    finally:
        assert proc.stop() == 0, proc.output()
    out = proc.output()
    assert "handler failed" not in out, out
    rows, blueprints = read_rrd(rrd)
    assert blueprints >= 1

    for entity in ("/world/robot", "/world/robot/legs", "/world/robot/joints",
                   "/world/robot/goal_legs", "/world/robot/tips", "/world/robot/support_polygon",
                   "/world/robot/com_projection", "/world/robot/tip_boxes",
                   "/world/robot/plan/tip_paths", "/world/robot/plan/legs", "/world/truth",
                   "/world/truth/body", "/world/odometry_trail", "/world/truth_trail",
                   "/plots/joints/front_left/servo",
                   "/plots/joints/front_left/cmd", "/plots/servos/temperature",
                   "/plots/servos/load", "/plots/servos/voltage", "/plots/driver/poll_rate",
                   "/plots/driver/commands", "/plots/orientation/monitor",
                   "/plots/orientation/truth", "/plots/margin/static", "/plots/slip/monitor",
                   "/plots/gait/phase", "/plots/gait/stance", "/events/class",
                   "/events/stabiliser", "/events/servos", "/events/driver",
                   "/events/commands", "/states/class", "/states/gait", "/states/stabiliser",
                   "/states/owner", "/states/servo_alarms"):
        assert entity in rows, f"{entity} missing; have {sorted(rows)}"

    # The timeline is the messages' own t, not their arrival.
    ev_times = [r["time"] for r in rows["/events/stabiliser"] if "time" in r]
    assert ev_times == pytest.approx(sent["stabiliser_event"], abs=1e-6)
    phase_times = [r["time"] for r in rows["/plots/gait/phase"] if r.get("time") is not None]
    assert phase_times == pytest.approx(sent["gait_status"], abs=1e-6)

    # The robot walked with its odometry; the ghost with the ground truth on sim time.
    poses = [(r["time"], r["Transform3D:translation"][0])
             for r in rows["/world/robot"] if r.get("Transform3D:translation")]
    t_last = sent["gait_status"][-1]  # the pose logged with it is its own odometry's
    (last_gait,) = [p for t, p in poses if abs(t - t_last) < 1e-6]
    assert last_gait[0] == pytest.approx(0.19, abs=1e-6)
    assert last_gait[2] == pytest.approx(-sum(p[2] for p in tips) / 6, abs=1e-6)
    ghost = [r for r in rows["/world/truth"] if r.get("Transform3D:translation")]
    assert ghost[-1]["Transform3D:translation"][0][0] == pytest.approx(0.228, abs=1e-6)
    assert sorted(r["sim_time"] for r in ghost) == pytest.approx(sent["sim_truth"], abs=1e-6)

    temps = [r["Scalars:scalars"] for r in rows["/plots/servos/temperature"]
             if r.get("Scalars:scalars")]
    assert temps[-1] == [54.0] * 18
    said = [r["TextLog:text"][0] for r in rows["/events/servos"] if r.get("TextLog:text")]
    assert any(f"servo {m.servos.ids[4]} FR femur: overload" in s for s in said)


def test_the_output_flags() -> None:
    p = parser()
    a = p.parse_args(["--live", "--record", "x.rrd"])
    assert a.live and a.record == Path("x.rrd")
    a = p.parse_args(["--viewer", "rerun+http://127.0.0.1:9876/proxy"])
    assert a.viewer and a.record is None and not a.live
    with pytest.raises(SystemExit):
        p.parse_args(["--live", "--viewer", "rerun+http://127.0.0.1:9876/proxy"])


def test_the_sinks_asked_for(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import logging

    import rerun as rr

    log = logging.getLogger("test")
    monkeypatch.chdir(tmp_path)
    out, where = sinks(parser().parse_args(["--viewer", "rerun+http://127.0.0.1:1/proxy",
                                            "--record", "a/b.rrd"]), ROBOT, log)
    assert [type(s) for s in out] == [rr.GrpcSink, rr.FileSink]
    assert where[1] == "a/b.rrd" and (tmp_path / "a").is_dir()
    # --live without a display: no viewer to spawn, so a recording rather than nothing.
    monkeypatch.setattr(telemetry_main.sys, "platform", "linux")
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HEXAPOD_HOME", str(tmp_path / "home"))
    out, where = sinks(parser().parse_args(["--live"]), ROBOT, log)
    assert [type(s) for s in out] == [rr.FileSink]
    assert where[0].startswith(str(tmp_path / "home" / "var" / "recordings" / f"{ROBOT}-"))
