"""Slip detection in a recorded whole system: each true slip against the monitor's view.

Run: ``python benchmarks/slip_recording.py REC.mcap ROBOT [--min-slide M] [--trace]``
on a recording made with ``hexapod record`` beside ``hexapod experiment leg-slip`` (or
any walk with ``sim/truth``). Per foot, every true slip (experiments/scoring.py
``slip_onset``: in contact, in the gait's stance, faster than 0.05 m/s, in a contact run
that slides at least 10 mm) that slid ``--min-slide`` or more and was not flagged already
in the 0.2 s before its onset: the latency to the first ``state`` naming
``slip.<leg>``, the truth's mean speed over the first 100 ms, and how far the foot had
slid over the ground (truth) when it was flagged. ``--trace`` prints the truth's speed
and the monitor's ``slip[leg]`` around each onset.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.model import LEG_NAMES  # noqa: E402
from experiments.scoring import slip_onset  # noqa: E402

FAST = 0.15  # m/s over the first 100 ms: the table's split


def read(path: Path, robot: str) -> dict[str, list[tuple[float, dict]]]:
    """Arrival time (s) and decoded payload of every truth, state and gait status."""
    from mcap.reader import make_reader

    root = f"hexapod/{robot}/"
    out: dict[str, list[tuple[float, dict]]] = {"sim/truth": [], "state": [],
                                                "gait/status": []}
    with path.open("rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            key = channel.topic.removeprefix(root)
            if key in out:
                out[key].append((message.log_time * 1e-9, msgpack.unpackb(message.data)))
    return out


def slips(rec: dict[str, list[tuple[float, dict]]], min_slide: float
          ) -> list[tuple[int, float, float | None, float, float]]:
    """(leg, onset, latency or None, mean truth speed over 100 ms, truth slide when
    flagged) for every true slip of at least ``min_slide``."""
    truth, states, status = rec["sim/truth"], rec["state"], rec["gait/status"]
    tt = np.array([t for t, _ in truth])
    speed = np.array([d["foot_speed"] for _, d in truth])
    contact = np.array([d["contacts"] for _, d in truth])
    st_t = np.array([t for t, _ in status])
    st_s = np.array([d.get("stance") or [False] * 6 for _, d in status], dtype=bool)
    at = np.clip(np.searchsorted(st_t, tt) - 1, 0, len(st_t) - 1)
    stance = st_s[at]
    out = []
    for leg in range(6):
        start = 0
        while start < len(tt) - 5:
            on = slip_onset(tt[start:], contact[start:, leg], stance[start:, leg],
                            speed[start:, leg])
            if on is None:
                break
            start = max(int(np.searchsorted(tt, on.run_end)) + 1, start + 1)
            if on.slide_m < min_slide:
                continue
            name = f"slip.{LEG_NAMES[leg]}"
            det = next((t for t, d in states if t >= on.t - 0.2 and t - on.t < 1.0
                        and name in d["violations"]), None)
            if det is not None and det <= on.t:
                continue  # flagged before this onset: a slide the detector already saw
            m100 = (tt >= on.t) & (tt <= on.t + 0.1)
            slid = np.nan
            if det is not None:
                m = (tt >= on.t) & (tt <= det)
                slid = float(np.trapezoid(speed[m, leg], tt[m])) if m.sum() > 1 else np.nan
            out.append((leg, on.t, None if det is None else det - on.t,
                        float(speed[m100, leg].mean()), slid))
    return out


def trace(rec: dict[str, list[tuple[float, dict]]], leg: int, t0: float) -> None:
    for key, field in (("sim/truth", "foot_speed"), ("state", "slip")):
        for t, d in rec[key]:
            if t0 - 0.06 <= t <= t0 + 0.25:
                extra = ",".join(d.get("violations", []))
                print(f"    {key:9s} {1e3 * (t - t0):+6.0f} ms  {d[field][leg]:.3f} m/s {extra}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("robot")
    ap.add_argument("--min-slide", type=float, default=0.03, metavar="M")
    ap.add_argument("--trace", action="store_true")
    args = ap.parse_args(argv)
    if not args.recording.is_file():
        ap.error(f"no such recording: {args.recording}")
    try:
        rec = read(args.recording, args.robot)
    except Exception as exc:  # noqa: BLE001 - a truncated or foreign file: say so, no trace
        ap.error(f"{args.recording}: not a readable MCAP recording ({type(exc).__name__}: "
                 f"{exc})")
    if not rec["sim/truth"] or not rec["state"]:
        ap.error(f"{args.recording}: no sim/truth or no state of robot {args.robot!r}")
    iv = np.diff([t for t, _ in rec["state"]]) * 1e3
    print(f"states {len(rec['state'])}, interval p50 / p90 / p99 "
          f"{' / '.join(f'{v:.1f}' for v in np.percentile(iv, [50, 90, 99]))} ms")
    rows = slips(rec, args.min_slide)
    for leg, t0, lat, v100, slid in rows:
        lat_s = "not flagged" if lat is None else f"{lat * 1e3:5.0f} ms"
        print(f"{LEG_NAMES[leg]:12s} latency {lat_s}  truth speed over 100 ms {v100:.3f} m/s"
              f"  slid when flagged {slid * 1e3:5.1f} mm")
        if args.trace:
            trace(rec, leg, t0)
    for name, keep in (("fast", lambda v: v >= FAST), ("slow", lambda v: v < FAST)):
        g = [(lat, slid) for _, _, lat, v, slid in rows if lat is not None and keep(v)]
        if g:
            lats = [x[0] * 1e3 for x in g]
            sl = [x[1] * 1e3 for x in g]
            print(f"{name} (truth {'≥' if name == 'fast' else '<'} {FAST} m/s): {len(g)} slips, "
                  f"latency {min(lats):.0f}–{max(lats):.0f} ms p50 {statistics.median(lats):.0f}"
                  f", slid when flagged {min(sl):.1f}–{max(sl):.1f} mm "
                  f"p50 {statistics.median(sl):.1f}")
    missed = sum(1 for r in rows if r[2] is None)
    print(f"{len(rows)} slips, {missed} not flagged within 1 s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
