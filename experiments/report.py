"""Report writer of the §9 experiments: report.md, the figures, docs/RESULTS.md.

Input: the ``results.json`` map of an output directory (experiments.results) and the
sensitivity grid's files beside it (experiments.grid). Nothing here runs the system.

Tables follow the thesis: Table 9.1 (broken servos — here AX overload alarms — and
losses of static stability), Table 9.2 (σ_roll, σ_pitch about zero, §9.3), Fig. 9.5
(roll and pitch through one slip with and without the stabiliser); the sensitivity
grid adds topples, CoM-outside time, external torque, slip detection and the
stabiliser's reaction, per cell of unsourced physics, with the stabilised arm's targets.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from common.model import LEG_NAMES, load_model  # noqa: E402
from experiments import grid, scoring  # noqa: E402
from experiments.workspace import slope_room  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ARM_NAME = {"on": "With stabilisation", "off": "Without stabilisation"}
ARM_COLOUR = {"on": "tab:green", "off": "tab:red"}  # Fig. 9.5's green and red lines
THESIS_9_1 = {"on": (0, 0), "off": (3, 6)}  # broken servos, losses of static stability
THESIS_9_2 = {"on": scoring.THESIS_SIGMA_ON, "off": scoring.THESIS_SIGMA_OFF}
TARGET_NAMES = {"topples": "topples", "alarms": "alarms", "com_outside": "CoM outside",
                "sigma_roll": "σ_roll", "sigma_pitch": "σ_pitch"}
FIG_RULE = ("of the protocol slips run in both arms (the same event — leg and repeat — of "
            "the same cell of the grid, the foot on the plate in both), the one whose RMS "
            "tilt about zero, √(σ_roll² + σ_pitch²) of the ground truth over the event "
            "window, differs most between the arms; without a grid, the same over the "
            "leg-slip protocol")


def _f(v: float | None, nd: int = 2) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def _deg(v: float | None) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.2f}°"


def _n(v: int | None) -> str:
    return "–" if v is None else str(v)


def _ms(q: dict[str, Any]) -> str:
    """Latency quantiles (s) as 'p50 / max ms (n)'."""
    if not q or not q.get("n"):
        return "–"
    return f"{q['p50'] * 1e3:.0f} / {q['max'] * 1e3:.0f} ms ({q['n']})"


def _ci(lo: float, hi: float, nd: int = 2, scale: float = 1.0) -> str:
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "n/a"
    return f"[{lo * scale:.{nd}f}, {hi * scale:.{nd}f}]"


def _scored(arm: dict[str, Any]) -> list[dict[str, Any]]:
    return [e for e in arm.get("events", []) if e.get("score")]


# --- Tables 9.1 / 9.2 (also used by tests) -------------------------------------------------


def summarise_arm(arm: dict[str, Any]) -> dict[str, Any]:
    """Counts, proportions with Wilson CIs and pooled σ with bootstrap CIs for one arm."""
    ev = _scored(arm)
    n = len(ev)
    alarms = sum(len(e["score"]["overloads"]) for e in ev)
    k_over = sum(1 for e in ev if e["score"]["overloads"])
    k_loss = sum(1 for e in ev if e["score"]["lost_static_stability"])
    k_plate = sum(1 for e in ev if e.get("on_plate"))
    k_crit = sum(1 for e in ev if any(s.get("event") == "critical" for s in e["stabiliser"]))
    k_rec = sum(1 for e in ev if any(s.get("event") == "recovered" for s in e["stabiliser"]))
    out: dict[str, Any] = {"n": n, "servo_alarms": alarms, "events_with_alarm": k_over,
                           "losses": k_loss, "on_plate": k_plate, "critical": k_crit,
                           "recovered": k_rec,
                           "alarm_ci": scoring.wilson_interval(k_over, n),
                           "loss_ci": scoring.wilson_interval(k_loss, n),
                           "slip_m": [e["score"]["slip_m"] for e in ev]}
    for src in ("imu", "truth"):
        for ax in ("roll", "pitch"):
            s = [e["score"][f"sigma_{ax}_{src}"] for e in ev]
            c = [e["score"][f"n_{src}"] for e in ev]
            out[f"sigma_{ax}_{src}"] = math.degrees(scoring.pool_sigmas(s, c))
            ss = [ci * si * si for si, ci in zip(s, c, strict=True)]
            lo, hi = scoring.bootstrap_pooled_ci(ss, c)
            out[f"sigma_{ax}_{src}_ci"] = (math.degrees(lo), math.degrees(hi))
    return out


def table_9_1(arms: dict[str, dict[str, Any]]) -> str:
    rows = ["| | events | broken servos (AX overload alarms) | events with an alarm [95 % CI] "
            "| loss of static stability [95 % CI] | thesis (servos / losses) |",
            "|---|---|---|---|---|---|"]
    for key in ("on", "off"):
        if key not in arms:
            continue
        s = summarise_arm(arms[key])
        n = s["n"]
        t = THESIS_9_1[key]
        planned = len(arms[key].get("events", []))
        count = f"{n}" if n == planned else f"{n} scored of {planned}"
        rows.append(f"| {ARM_NAME[key]} | {count} | {s['servo_alarms']} "
                    f"| {s['events_with_alarm']}/{n} {_ci(*s['alarm_ci'])} "
                    f"| {s['losses']}/{n} {_ci(*s['loss_ci'])} "
                    f"| {t[0]} / {t[1]} (of 18) |")
    return "\n".join(rows)


def table_9_2(arms: dict[str, dict[str, Any]]) -> str:
    rows = ["| | σ_roll (IMU) [95 % CI] | σ_pitch (IMU) [95 % CI] | σ_roll (truth) "
            "| σ_pitch (truth) | thesis σ_roll / σ_pitch |",
            "|---|---|---|---|---|---|"]
    for key in ("on", "off"):
        if key not in arms:
            continue
        s = summarise_arm(arms[key])
        t = THESIS_9_2[key]
        rows.append(
            f"| {ARM_NAME[key]} | {_f(s['sigma_roll_imu'])}° {_ci(*s['sigma_roll_imu_ci'])} "
            f"| {_f(s['sigma_pitch_imu'])}° {_ci(*s['sigma_pitch_imu_ci'])} "
            f"| {_f(s['sigma_roll_truth'])}° {_ci(*s['sigma_roll_truth_ci'])} "
            f"| {_f(s['sigma_pitch_truth'])}° {_ci(*s['sigma_pitch_truth_ci'])} "
            f"| {t[0]:.2f}° / {t[1]:.2f}° |")
    return "\n".join(rows)


MEASURE_HEAD = ("| events scored (on plate; began failed) | topples | losses (≥ 0.1 s) "
                "| CoM outside: episodes / s "
                "| alarms: servos / events | peak external torque | σ_roll / σ_pitch (IMU) "
                "| peak abs roll / pitch | slips: true onsets / detected "
                "| detection latency p50 / max | first command from onset p50 / max |")
MEASURE_COLS = 11


def measure_cells(s: dict[str, Any]) -> str:
    """One row's measures (:func:`scoring.summarise_events`) as table cells."""
    torque = s["peak_external_torque"]
    n = f"{s['events']}" if s["events"] == s["planned"] else f"{s['events']} of {s['planned']}"
    return (f"{n} ({s['on_plate']}; {s['failed_before_plate']}) "
            f"| {_n(s['topples'])} | {s['losses']} "
            f"| {_n(s['outside_episodes'])} / {_f(s['outside_s'])} "
            f"| {s['alarm_servos']} / {s['alarm_events']} "
            f"| {'–' if torque is None else f'{torque:.2f} N·m'} "
            f"| {_deg(s['sigma_roll_deg'])} / {_deg(s['sigma_pitch_deg'])} "
            f"| {_f(s['peak_roll_deg'], 1)}° / {_f(s['peak_pitch_deg'], 1)}° "
            f"| {_n(s['onsets'])} / {_n(s['detected'])} | {_ms(s['detection_latency'])} "
            f"| {_ms(s['command_latency'])} |")


def table_measures(arms: dict[str, dict[str, Any]]) -> str:
    """The sensitivity grid's measures for the arms of one series."""
    rows = [f"| arm {MEASURE_HEAD}", "|---" * (MEASURE_COLS + 1) + "|"]
    for key in ("on", "off"):
        if key in arms:
            s = scoring.summarise_events(arms[key].get("events", []))
            rows.append(f"| {ARM_NAME[key]} | {measure_cells(s)}")
    return "\n".join(rows)


def table_per_leg(arms: dict[str, dict[str, Any]]) -> str:
    rows = ["| leg | arm | events | on plate | slip (mean, m) | losses | alarms "
            "| max abs roll / pitch (truth, deg) | stabiliser |",
            "|---|---|---|---|---|---|---|---|---|"]
    for key in ("on", "off"):
        if key not in arms:
            continue
        for leg, name in enumerate(LEG_NAMES):
            ev = [e for e in _scored(arms[key]) if e["leg"] == leg]
            if not ev:
                continue
            sc = [e["score"] for e in ev]
            stab: dict[str, int] = {}
            for e in ev:
                for s in e["stabiliser"]:
                    stab[s["event"]] = stab.get(s["event"], 0) + 1
            rows.append(
                f"| {name} | {key} | {len(ev)} | {sum(bool(e.get('on_plate')) for e in ev)} "
                f"| {sum(s['slip_m'] for s in sc) / len(sc):.3f} "
                f"| {sum(s['lost_static_stability'] for s in sc)} "
                f"| {sum(len(s['overloads']) for s in sc)} "
                f"| {max(s['max_abs_roll_truth'] for s in sc) * 180 / math.pi:.1f} / "
                f"{max(s['max_abs_pitch_truth'] for s in sc) * 180 / math.pi:.1f} "
                f"| {', '.join(f'{k} {v}' for k, v in sorted(stab.items())) or '–'} |")
    return "\n".join(rows)


def table_events(arm: dict[str, Any]) -> str:
    rows = ["| # | leg | gait | stride m | cycle s | μ | offset m | on plate | slip m "
            "(floor before) | min margin m | lost | topple | alarms | slip onset / detected s "
            "| stabiliser | reset |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in arm.get("events", []):
        sc = e.get("score")
        g = e["gait"]
        tm = e.get("timing") or {}
        stride = g.get("stride") or tm.get("stride")
        cycle = g.get("cycle_time") or tm.get("cycle_time")
        if sc is None:
            rows.append(f"| {e['index']} | {e['leg_name']} | {g['gait']} | | | {e['friction']} "
                        f"| | | | | | | | | not scored: {e.get('error', 'no data')} "
                        f"| {', '.join(e.get('reset_after') or []) or '–'} |")
            continue
        sl = e.get("slip") or {}
        rows.append(
            f"| {e['index']} | {e['leg_name']} | {g['gait']} | {_f(stride, 3)} "
            f"| {_f(cycle)} | {e['friction']:.2f} "
            f"| ({e['offset'][0]:+.3f}, {e['offset'][1]:+.3f}) | {'yes' if e['on_plate'] else 'no'}"
            f" | {sc['slip_m']:.3f} ({_f(e.get('slip_floor_m'), 3)}) | {sc['min_margin']:+.3f} "
            f"| {'yes' if sc['lost_static_stability'] else 'no'} "
            f"| {'–' if 'topple' not in sc else ('yes' if sc['topple'] else 'no')} "
            f"| {len(sc['overloads'])} | {_f(sl.get('onset'))} / {_f(sl.get('detected'))} "
            f"| {' → '.join(s['event'] for s in e['stabiliser']) or '–'} "
            f"| {', '.join(e.get('reset_after') or []) or '–'} |")
    return "\n".join(rows)


def table_stabiliser(arms: dict[str, dict[str, Any]]) -> str:
    """What the stabiliser did: recoveries by execution, recovery time, reaction latency."""
    on = arms.get("on")
    if not on:
        return ""
    ev = [s for e in on.get("events", []) for s in e.get("stabiliser", [])]
    crit = [s for s in ev if s["event"] == "critical"]
    # A critical state within 2 s of its event window's end, with no outcome in the window,
    # is censored (what followed was not recorded), not a failure.
    censored = 0
    cycles = float(on.get("observe_cycles", 3.0))
    for e in on.get("events", []):
        cycle = (e.get("timing") or {}).get("cycle_time") or e.get("gait", {}).get(
            "cycle_time") or 0.0
        end = cycles * float(cycle)
        st = e.get("stabiliser", [])
        for k, s in enumerate(st):
            if s["event"] == "critical" and s["at_s"] > end - 2.0 and not any(
                    x["event"] in ("recovered", "failed") for x in st[k + 1:]):
                censored += 1
    rec = [s for s in ev if s["event"] == "recovered"]
    lat = [s["latency_s"] for s in ev if s["event"] == "executing" and "latency_s" in s]
    how: dict[str, int] = {}
    for s in ev:
        if s["event"] == "planned":
            how[s.get("execution", "?")] = how.get(s.get("execution", "?"), 0) + 1
    drag = [s["drag_m"] for s in ev if s["event"] == "planned" and "drag_m" in s]
    if not crit:
        return "The stabiliser saw no critical state."
    r = np.array([s["recovery_s"] for s in rec]) if rec else np.zeros(0)
    rows = ["| stabiliser (arm on) | value |", "|---|---|",
            f"| critical events | {len(crit)} |",
            f"| recovered (stable again) | {len(rec)} |",
            f"| attempts that failed (not stable 2 s after the last command) | "
            f"{sum(1 for s in ev if s['event'] == 'failed')} |",
            f"| executions | {', '.join(f'{k} {v}' for k, v in sorted(how.items()))} |"]
    if len(r):
        rows += [f"| recovery time median / p90 / max | {np.median(r):.2f} / "
                 f"{np.percentile(r, 90):.2f} / {r.max():.2f} s |",
                 f"| recovered within 2 s | {int(np.sum(r <= 2.0))} of {len(crit) - censored} "
                 f"critical with an outcome in the window ({censored} more censored at its "
                 "end) |"]
    if lat:
        rows.append(f"| reaction latency (critical state → first command) p50 / p99 | "
                    f"{np.median(lat) * 1e3:.1f} / {np.percentile(lat, 99) * 1e3:.1f} ms |")
    if drag:
        rows.append(f"| support drag of the thesis's p_s, median / max | "
                    f"{np.median(drag) * 1e3:.0f} / {max(drag) * 1e3:.0f} mm |")
    return "\n".join(rows)


# --- inclination --------------------------------------------------------------------------


def table_incline(runs: dict[str, dict[str, dict[str, Any]]]) -> str:
    rows = ["| slope | arm | σ_pitch IMU (whole run) | σ_pitch truth (whole run) "
            "| σ_pitch truth (all feet on the slope) | mean pitch on the slope "
            "| max abs pitch | reached x m | classes | stabiliser |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    angles = sorted({float(a) for arm in runs.values() for a in arm})
    for a in angles:
        for key in ("on", "off"):
            r = runs.get(key, {}).get(f"{a:g}")
            if r is None:
                continue
            stab: dict[str, int] = {}
            for s in r["stabiliser_events"]:
                stab[s["event"]] = stab.get(s["event"], 0) + 1
            stab.pop("ready", None)
            rows.append(
                f"| {a:g}° | {key} | {_deg(r['sigma_pitch_imu_deg'])} "
                f"| {_deg(r['sigma_pitch_truth_deg'])} "
                f"| {_deg(r['sigma_pitch_truth_on_slope_deg'])} "
                f"| {_deg(r['mean_pitch_on_slope_deg'])} | {_deg(r['max_abs_pitch_deg'])} "
                f"| {_f(r['reached_x'])}{' (stalled)' if r.get('stalled') else ''} "
                f"| {', '.join(f'{k} {v}' for k, v in sorted(r['classes'].items()))} "
                f"| {', '.join(f'{k} {v}' for k, v in sorted(stab.items())) or '–'} |")
    return "\n".join(rows)


def slope_room_inputs(robot: str, stride: float) -> tuple[np.ndarray, ...]:
    """The tip boxes minus the critical band (eq. 6.4, 6.8) around the nominal tips, and
    stride rectangles of ``stride`` along x centred on them, clipped to the boxes."""
    model = load_model(robot)
    o = np.asarray(model.nominal_tips, dtype=float)
    band = np.asarray(model.constraints.tip_box) - model.critical.tip_margin
    lo, hi = o - band, o + band
    s_lo = np.maximum(o[:, :2] - [0.5 * stride, 0.0], lo[:, :2])
    s_hi = np.minimum(o[:, :2] + [0.5 * stride, 0.0], hi[:, :2])
    return lo, hi, s_lo, s_hi


def table_slope_room(robot: str, angles: list[float], stride: float,
                     apex: float | None) -> str:
    """The tip boxes' room for a body at the nominal height kept level (and pitched 3° up
    the slope, the edge of the orientation's critical band) with the measured stride."""
    model = load_model(robot)
    lo, hi, s_lo, s_hi = slope_room_inputs(robot, stride)
    lift = "" if apex is None else f"; the gait's swing apex, measured on flat ground: " \
        f"{apex * 1e3:.0f} mm"
    rows = [f"| slope | stance margin, level body | swing clearance, level body{lift} "
            f"| swing clearance, body pitched 3° |", "|---|---|---|---|"]
    for a in angles:
        lv = slope_room(model, lo, hi, s_lo, s_hi, a, 0.0)
        p3 = slope_room(model, lo, hi, s_lo, s_hi, a, 3.0)
        reach = "" if lv.reachable else " (a stance tip out of reach)"
        rows.append(f"| {a:g}° | {lv.stance_margin * 1e3:.0f} mm{reach} "
                    f"| {lv.swing_clearance * 1e3:.0f} mm | {p3.swing_clearance * 1e3:.0f} mm |")
    return "\n".join(rows)


# --- figures --------------------------------------------------------------------------------


def rms_tilt(event: dict[str, Any]) -> float:
    """√(σ_roll² + σ_pitch²) of the ground truth over one event's window (deg)."""
    s = event["score"]
    return math.degrees(math.hypot(s["sigma_roll_truth"], s["sigma_pitch_truth"]))


def pick_fig_9_5(series: Iterable[tuple[str, dict[str, Any]]]
                 ) -> tuple[str, dict[str, Any], dict[str, Any]] | None:
    """By :data:`FIG_RULE`: over (label, {arm: run}) pairs, the protocol events with the
    same index in both arms, both scored and on the plate, whose RMS tilt differs most
    (the first such pair on a tie). Returns (label, off event, on event)."""
    best: tuple[float, str, dict[str, Any], dict[str, Any]] | None = None
    for label, arms in series:
        if "on" not in arms or "off" not in arms:
            continue
        on = {e["index"]: e for e in _scored(arms["on"])
              if e.get("on_plate") and e.get("kind", "protocol") == "protocol"}
        for e in _scored(arms["off"]):
            if e.get("kind", "protocol") != "protocol" or not e.get("on_plate"):
                continue
            other = on.get(e["index"])
            if other is None:
                continue
            d = abs(rms_tilt(e) - rms_tilt(other))
            if best is None or d > best[0]:
                best = (d, label, e, other)
    return None if best is None else (best[1], best[2], best[3])


def fig_9_5(pick: tuple[str, dict[str, Any], dict[str, Any]], path: Path) -> str:
    label, off, on = pick
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for key, e in (("off", off), ("on", on)):
        s = e["series"]
        name = f"{ARM_NAME[key].lower()} (RMS tilt {rms_tilt(e):.2f}°)"
        ax[0].plot(s["t_imu"], s["roll_imu"], color=ARM_COLOUR[key], label=name)
        ax[1].plot(s["t_imu"], s["pitch_imu"], color=ARM_COLOUR[key], label=name)
        ax[0].plot(s["t"], s["roll"], color=ARM_COLOUR[key], lw=0.8, ls=":")
        ax[1].plot(s["t"], s["pitch"], color=ARM_COLOUR[key], lw=0.8, ls=":")
    for a, name in zip(ax, ("roll", "pitch"), strict=True):
        a.axhspan(-5, 5, color="0.9", zorder=0)
        a.axvline(0.0, color="0.5", lw=0.8)
        a.set_ylabel(f"body {name} (deg)")
        a.grid(alpha=0.3)
    ax[0].set_title(f"(a) roll — {off['leg_name']} slip, event {off['index']}, {label}",
                    fontsize=9)
    ax[1].set_title("(b) pitch", fontsize=9)
    ax[1].set_xlabel("time from the touchdown on the plate (s); solid: IMU (monitor), "
                     "dotted: ground truth")
    ax[0].legend(fontsize=8, loc="best")
    fig.suptitle("Fig. 9.5: body roll and pitch through one leg slip (grey: ±5° limit, eq. 9.4)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def fig_incline(runs: dict[str, dict[str, dict[str, Any]]], path: Path) -> str | None:
    if not runs:
        return None
    fig, ax = plt.subplots(1, 1, figsize=(8, 4.5))
    styles = ["-", "--", "-.", ":"]
    angles = sorted({float(a) for arm in runs.values() for a in arm})
    for i, a in enumerate(angles):
        for key in ("on", "off"):
            r = runs.get(key, {}).get(f"{a:g}")
            if r is None:
                continue
            s = r["series"]
            ax.plot(s["t"], s["pitch"], color=ARM_COLOUR[key], ls=styles[i % len(styles)],
                    label=f"{a:g}° slope, {ARM_NAME[key].lower()}")
    ax.axhspan(-5, 5, color="0.9", zorder=0)
    ax.set_xlabel("time since the walking goal (s)")
    ax.set_ylabel("body pitch, ground truth (deg)")
    ax.set_title("Inclination experiment (§9.2): body pitch walking from flat ground onto the "
                 "slope", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


# --- the sensitivity grid -------------------------------------------------------------------


def _cell_cols(cell: grid.Cell) -> str:
    return (f"{cell.plate} | {cell.overload_time:g} s | {cell.compliance_slope} "
            f"| {cell.payload_kg:g} kg")


def _targets_text(t: dict[str, Any], on: dict[str, Any], off: dict[str, Any]) -> str:
    if on["events"] == 0:
        return (f"none measurable: no event of {on['planned']} could be run with the "
                "stabiliser (see the cell's file)")
    met = t["met"]
    missed = []
    for k, ok in met.items():
        if ok:
            continue
        if k == "topples":
            missed.append(f"topples ({on['topples']})")
        elif k == "alarms":
            missed.append(f"alarms ({on['alarm_servos']})")
        elif k == "com_outside":
            missed.append(f"CoM outside ({on['outside_s']:.2f} s > "
                          f"{scoring.COM_OUTSIDE_RATIO * off['outside_s']:.2f} s)")
        elif k == "sigma_roll":
            missed.append(f"σ_roll ({_deg(on['sigma_roll_deg'])})")
        else:
            missed.append(f"σ_pitch ({_deg(on['sigma_pitch_deg'])})")
    n = sum(met.values())
    text = f"{n}/{len(met)}" + (f": missed {', '.join(missed)}" if missed else ": all met")
    if not t["complete"]:
        text += (f" — over {on['events']} of {on['planned']} planned events only (the rest "
                 "could not be run: see the cell's file)")
    return text


def _stab_text(s: dict[str, Any]) -> str:
    st = s.get("stabiliser") or {}
    keys = ("critical", "recovered", "failed")
    return ", ".join(f"{k} {st[k]}" for k in keys if st.get(k)) or "–"


def _summaries(cells: dict[grid.Cell, dict[str, dict[str, Any]]]
               ) -> list[tuple[grid.Cell, dict[str, dict[str, Any]]]]:
    out = []
    for cell, arms in cells.items():
        out.append((cell, {a: scoring.summarise_events(r.get("events", []))
                           for a, r in arms.items() if r.get("complete")}))
    return out


def _fails_somewhere(cells: dict[grid.Cell, dict[str, dict[str, Any]]]) -> bool:
    """The unstabilised robot toppled or raised an alarm in at least one cell."""
    for _cell, arms in _summaries(cells):
        off = arms.get("off")
        if off is not None and ((off["topples"] or 0) >= 1 or off["alarm_servos"] >= 1):
            return True
    return False


def table_failing_cells(cells: dict[grid.Cell, dict[str, dict[str, Any]]]) -> str:
    """The cells where the unstabilised arm has ≥ 1 topple or alarm, what the stabilised
    arm does there, and its targets (scoring.cell_targets)."""
    rows = ["| plate | overload time | slope | payload | without: topples / alarms (servos, "
            "events) / CoM outside s / σ_roll, σ_pitch | with: topples / alarms / CoM outside s "
            "/ σ_roll, σ_pitch | stabiliser (with) | first command from onset p50 / max "
            "| targets met |", "|---|---|---|---|---|---|---|---|---|"]
    n = 0
    for cell, s in _summaries(cells):
        off = s.get("off")
        if off is None or not ((off["topples"] or 0) >= 1 or off["alarm_servos"] >= 1):
            continue
        n += 1
        on = s.get("on")
        off_txt = (f"{_n(off['topples'])} / {off['alarm_servos']}, {off['alarm_events']} "
                   f"/ {_f(off['outside_s'])} / {_deg(off['sigma_roll_deg'])}, "
                   f"{_deg(off['sigma_pitch_deg'])}")
        if off["failed_before_plate"] or off["events"] < off["planned"]:
            off_txt += (f" ({off['events']} of {off['planned']} events scored, "
                        f"{off['failed_before_plate']} began failed)")
        if on is None:
            rows.append(f"| {_cell_cols(cell)} | {off_txt} | not run | | | |")
            continue
        t = scoring.cell_targets(on, off)
        rows.append(f"| {_cell_cols(cell)} | {off_txt} "
                    f"| {_n(on['topples'])} / {on['alarm_servos']}, {on['alarm_events']} "
                    f"/ {_f(on['outside_s'])} / {_deg(on['sigma_roll_deg'])}, "
                    f"{_deg(on['sigma_pitch_deg'])} | {_stab_text(on)} "
                    f"| {_ms(on['command_latency'])} | {_targets_text(t, on, off)} |")
    if not n:
        return "In no cell run so far did the unstabilised robot topple or raise an alarm."
    return "\n".join(rows)


def table_grid(cells: dict[grid.Cell, dict[str, dict[str, Any]]]) -> str:
    """Every cell of the grid and arm: its measures, or that it has not been run."""
    rows = [f"| plate | overload time | slope | payload | arm {MEASURE_HEAD} wall s |",
            "|---" * (MEASURE_COLS + 6) + "|"]
    for cell in grid.full_grid():
        arms = cells.get(cell, {})
        for key in grid.ARMS:
            run = arms.get(key)
            if run is None:
                rows.append(f"| {_cell_cols(cell)} | {key} | not run "
                            + "| " * (MEASURE_COLS - 1) + "| |")
                continue
            if not run.get("complete"):
                why = str(run.get("error") or "?").splitlines()[0][:120].replace("|", "/")
                rows.append(f"| {_cell_cols(cell)} | {key} | failed: {why} "
                            + "| " * (MEASURE_COLS - 1) + f"| {_f(run.get('wall_s'), 0)} |")
                continue
            s = scoring.summarise_events(run.get("events", []))
            rows.append(f"| {_cell_cols(cell)} | {key} | {measure_cells(s)} "
                        f"{_f(run.get('wall_s'), 0)} |")
    return "\n".join(rows)


def _grid_settings(cells: dict[grid.Cell, dict[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for arms in cells.values():
        for run in arms.values():
            st = run.get("settings")
            if st is not None and st not in out:
                out.append(st)
    return out


def sensitivity_body(out: Path, heading: str = "##") -> tuple[str, list]:
    """The sensitivity sections (lead table, the whole grid) and the (label, arms) series
    Fig. 9.5 picks from."""
    parts: list[str] = []
    series: list[tuple[str, dict[str, Any]]] = []
    found = grid.load_grid(out)
    if not found:
        return ("", series)
    # The robots whose unstabilised arm fails somewhere lead (RESULTS leads with them).
    for robot, cells in sorted(found.items(), key=lambda kv: (not _fails_somewhere(kv[1]),
                                                              kv[0])):
        total = len(grid.full_grid())
        wall = sum(float(r.get("wall_s") or 0.0) for a in cells.values() for r in a.values())
        settings = _grid_settings(cells)
        how = "; ".join(
            f"{s['repeats']} protocol slip(s) per leg on legs {s['legs']} + {s['campaign']} "
            f"randomised event(s) (seed {s['seed']}), μ {s['friction']}, "
            f"{s['observe_cycles']:g} cycles observed" for s in settings)
        cmds = sorted({r.get("command", "") for a in cells.values() for r in a.values()} - {""})
        parts += [
            f"{heading} Sensitivity to the unsourced physics ({robot})", "",
            f"{len(cells)} of the grid's {total} cells run (plate fixed / free × overload time "
            f"{{{', '.join(f'{v:g}' for v in grid.OVERLOAD_TIMES)}}} s × compliance slope "
            f"{{{', '.join(str(v) for v in grid.COMPLIANCE_SLOPES)}}} × payload "
            f"{{{', '.join(f'{v:g}' for v in grid.PAYLOADS)}}} kg), each with and without the "
            f"stabiliser: {how}. Wall time {wall / 60:.0f} min. Command(s): "
            + "; ".join(f"`{c}`" for c in cmds), "",
            f"{heading}# Where the unstabilised robot fails, and what the stabiliser does there",
            "",
            "Cells where the robot without stabilisation toppled or raised an overload alarm at "
            "least once. Targets for the stabilised arm there: 0 topples, 0 alarms, "
            f"CoM-outside seconds ≤ {scoring.COM_OUTSIDE_RATIO:g} × the unstabilised arm's, "
            f"σ_roll ≤ {scoring.THESIS_SIGMA_ON[0]:.2f}° and σ_pitch ≤ "
            f"{scoring.THESIS_SIGMA_ON[1]:.2f}° (the thesis's stabilised values).", "",
            table_failing_cells(cells), "",
            f"{heading}# The whole grid", "",
            "Per cell and arm, pooled over its protocol and campaign events (every event is in "
            "the cell's file under docs/results/sensitivity/). *Began failed*: events whose "
            "robot already had a servo in alarm or lay toppled when the plate was laid (the "
            "walk before it failed: not the slip's doing). *Topple*: body on the floor or "
            f"|roll| or |pitch| > {scoring.TOPPLE_TILT_DEG:g}° (truth). *Losses*: the CoM outside "
            f"the support polygon for ≥ {scoring.LOSS_MIN_S} s or the body down (Table 9.1). "
            "*CoM outside*: every episode, however short, and their total time. *Alarms*: AX "
            "overload alarms latched (servos, and events with one). *External torque*: the "
            "largest joint torque imposed from outside beyond stall (sim/truth). σ about zero "
            "from the monitor's IMU roll and pitch (§9.3); peaks from the truth. *Slips*: the "
            "true onsets (below) and how many of them the monitor flagged (`slip.<leg>`); "
            "latencies from the true onset to the first such state and to the stabiliser's "
            "first recovery command (`executing`).", "",
            table_grid(cells), ""]
        series += [(f"{robot}, {cell.label}", arms) for cell, arms in cells.items()]
    return ("\n".join(parts), series)


# --- physics in force ------------------------------------------------------------------------

PLATE_STATE = {"leg", "free", "friction", "floor_friction", "mass_kg", "centre"}


def flatten_physics(phys: dict[str, Any], prefix: str = "") -> dict[str, str]:
    """``status.physics`` as key → text: nested maps dotted, a per-joint list whose values
    agree as one value (× n), others as their distinct values with counts; the plate's
    momentary state (where it lies now) left out."""
    out: dict[str, str] = {}
    for k, v in phys.items():
        name = f"{prefix}{k}"
        if k == "plate" and isinstance(v, dict):
            v = {kk: vv for kk, vv in v.items() if kk not in PLATE_STATE}
        if isinstance(v, dict):
            out.update(flatten_physics(v, f"{name}."))
        elif isinstance(v, list) and v and all(not isinstance(x, (list, dict)) for x in v):
            vals = [round(x, 6) if isinstance(x, float) else x for x in v]
            distinct = list(dict.fromkeys(vals))
            out[name] = (f"{distinct[0]} (× {len(vals)})" if len(distinct) == 1 and len(vals) > 3
                         else ", ".join(f"{d} × {vals.count(d)}" for d in distinct)
                         if len(vals) > 3 else str(vals))
        else:
            out[name] = str(round(v, 6) if isinstance(v, float) else v).replace(f"{REPO}/", "")
    return out


def physics_table(runs: dict[str, dict[str, Any] | None]) -> str:
    """The physics in force in each run: the values every run shares, then per run those
    that differ; runs without a record said so."""
    have = {n: flatten_physics(p) for n, p in runs.items() if p}
    missing = [n for n, p in runs.items() if not p]
    lines: list[str] = []
    if have:
        keys = list(dict.fromkeys(k for f in have.values() for k in f))
        common = [k for k in keys if len({f.get(k) for f in have.values()}) == 1]
        varying = [k for k in keys if k not in common]
        lines += ["| parameter (sim/control status.physics) | value |", "|---|---|"]
        lines += [f"| {k} | {next(iter(have.values()))[k]} |" for k in common]
        if varying:
            lines += ["", f"| run | {' | '.join(varying)} |", "|---" * (len(varying) + 1) + "|"]
            lines += [f"| {n} | {' | '.join(f.get(k, '–') for k in varying)} |"
                      for n, f in have.items()]
    if missing:
        lines += ["", f"Not recorded (run before the simulator published its physics): "
                  f"{', '.join(missing)}."]
    return "\n".join(lines)


def _physics_runs(results: dict[str, Any], out: Path) -> dict[str, dict[str, Any] | None]:
    runs: dict[str, dict[str, Any] | None] = {}
    for arm, run in results.get("leg_slip", {}).items():
        runs[f"leg-slip protocol, {arm}"] = run.get("physics")
    for camp in _campaigns(results):
        for arm, run in camp.items():
            runs[f"campaign {run.get('robot')}, {arm}"] = run.get("physics")
    for arm, angles in results.get("incline", {}).items():
        for a, run in angles.items():
            runs[f"incline {a}°, {arm}"] = run.get("physics")
    for robot, cells in grid.load_grid(out).items():
        for cell, arms in cells.items():
            for arm, run in arms.items():
                if run.get("complete"):
                    runs[f"sensitivity {robot} {cell.key}, {arm}"] = run.get("physics")
    return runs


# --- report.md -------------------------------------------------------------------------------


def report_body(out: Path, results: dict[str, Any], heading: str = "##",
                events: bool = True) -> str:
    """The markdown of every table and figure present (figures into out)."""
    lead, rest = report_parts(out, results, heading, events)
    return "\n".join(p for p in (lead, rest) if p)


def report_parts(out: Path, results: dict[str, Any], heading: str = "##",
                 events: bool = True) -> tuple[str, str]:
    """(the sensitivity grid and Fig. 9.5, the §9 series): the markdown of every table
    and figure present, figures written into ``out``."""
    lead: list[str] = []
    sens, series = sensitivity_body(out, heading)
    if sens:
        lead += [sens]
    slip = results.get("leg_slip", {})
    pick = pick_fig_9_5(series) or pick_fig_9_5([("the leg-slip protocol", slip)])
    if pick is not None:
        name = fig_9_5(pick, out / "fig_9_5.png")
        lead += [f"![Fig. 9.5]({name})", "",
                 f"Fig. 9.5 shows {pick[1]['leg_name']}'s slip (event {pick[1]['index']}) in "
                 f"{pick[0]}: by rule, {FIG_RULE}.", ""]
    parts: list[str] = []
    if slip:
        arm0 = next(iter(slip.values()))
        parts += [f"{heading} Leg-slip experiment (§9.2, {arm0['robot']})", "",
                  f"Protocol: tripod gait straight on flat ground; each leg in turn steps "
                  f"{_repeats(arm0)} time(s) onto the low-friction plate "
                  f"({arm0.get('plate', 'fixed')}) placed at its next foothold; walking "
                  "continues after each event. Command(s): " + _commands(slip),
                  "", "Table 9.1 — broken servos and losses of static stability:", "",
                  table_9_1(slip), "", "Table 9.2 — σ of body roll and pitch about zero (§9.3):",
                  "", table_9_2(slip), "", "The sensitivity grid's measures:", "",
                  table_measures(slip), "", table_stabiliser(slip), "", "Per leg:", "",
                  table_per_leg(slip), ""]
        for key in ("on", "off") if events else ():
            if key in slip:
                rec = slip[key].get("recording")
                parts += [f"Events, {ARM_NAME[key].lower()} (recording `{rec}`, "
                          f"{slip[key]['wall_s']:.0f} s):", "", table_events(slip[key]), ""]
    for camp in _campaigns(results):
        arm0 = next(iter(camp.values()))
        parts += [f"{heading} Randomised leg-slip campaign ({arm0['robot']}, seed "
                  f"{arm0.get('seed')})", "",
                  "Per event: leg, plate offset (±0.04 m), plate μ (0.03–0.3), gait "
                  "(tripod / ripple / wave), stride (0.5–1 × default) and cycle time "
                  "(0.8–1.25 × default) drawn at random. 95 % CIs: Wilson for proportions, "
                  "bootstrap over events for σ. Command(s): " + _commands(camp),
                  "", table_9_1(camp), "", table_9_2(camp), "", table_measures(camp), "",
                  table_stabiliser(camp), ""]
        for key in ("on", "off") if events else ():
            if key in camp:
                parts += [f"Events, {ARM_NAME[key].lower()}:", "", table_events(camp[key]), ""]
    inc = results.get("incline", {})
    if inc:
        parts += [f"{heading} Inclination experiment (§9.2)", "",
                  "The robot walks from flat ground onto the slope; task constraint: keep the "
                  "body level (roll and pitch within ±5°, eq. 9.4).", "", table_incline(inc), ""]
        name = fig_incline(inc, out / "fig_incline.png")
        if name:
            parts += [f"![incline]({name})", ""]
        parts += _slope_room_section(inc)
    return "\n".join(lead), "\n".join(parts)


def _slope_room_section(inc: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    runs = [r for arm in inc.values() for r in arm.values()]
    angles = sorted({float(a) for arm in inc.values() for a in arm})
    parts: list[str] = []
    for robot in sorted({r.get("robot", "phantomx") for r in runs}):
        mine = [r for r in runs if r.get("robot", "phantomx") == robot]
        strides = [r["timing"]["stride"] for r in mine if r.get("timing")]
        apexes = [r["swing_apex_m"] for r in mine if r.get("swing_apex_m") is not None]
        if not strides:
            parts += [f"(The tip boxes' room over the slope needs the gait's stride measured "
                      f"in the runs; these {robot} runs predate that.)", ""]
            continue
        stride = float(np.median(strides))
        parts += [f"Room the tip boxes (eq. 6.4 minus the critical band, eq. 6.8) leave "
                  f"{robot} for a level body over the slope, at the tripod stride measured in "
                  f"these runs ({stride * 1e3:.0f} mm; experiments/workspace.py): the feet span "
                  "tan(slope) × their spread along it in height, and the swing has to lift "
                  "above that.", "",
                  table_slope_room(robot, angles, stride,
                                   float(np.median(apexes)) if apexes else None), ""]
    return parts


def _campaigns(results: dict[str, Any]) -> list[dict[str, dict[str, Any]]]:
    """The campaigns' arms per platform ({robot: {arm: run}}; an older file: {arm: run})."""
    camp = results.get("campaign", {})
    if not camp:
        return []
    if any(k in ("on", "off") for k in camp):
        return [camp]
    return [camp[r] for r in sorted(camp, key=lambda r: (r != "phantomx_long", r)) if camp[r]]


def _commands(arms: dict[str, dict[str, Any]]) -> str:
    cmds = list(dict.fromkeys(a["command"].replace(f"{REPO}/", "") for a in arms.values()
                              if a.get("command")))
    return "; ".join(f"`{c}`" for c in cmds)


def _repeats(arm: dict[str, Any]) -> int:
    legs = [e["leg"] for e in arm.get("events", [])]
    return max((legs.count(i) for i in set(legs)), default=0)


def scoring_text() -> str:
    return (
        "How it is scored (experiments/scoring.py): *broken servos* = AX-18A overload alarms "
        "of the simulated servos (output at the Torque Limit for the overload time, "
        "docs/SIMULATION.md), counted per servo whose latched flag rises during an event; "
        "*loss of static stability* = the ground-truth CoM (body origin, §5.2) outside the "
        "convex hull of the supporting feet (in contact, or within "
        f"{scoring.SUPPORT_Z_TOL * 1000:.0f} mm of the floor) for ≥ {scoring.LOSS_MIN_S} s, or "
        "the body box touching the floor; *topple* = the body box on the floor or |roll| or "
        f"|pitch| > {scoring.TOPPLE_TILT_DEG:g}°, reported apart; *CoM outside* = every run of "
        "truth samples with the CoM outside that hull (count and total seconds); *external "
        "torque* = sim/truth `external_torque`, the joint torque beyond stall imposed from "
        "outside; *σ* = √(mean(a²)) about μ = 0 (§9.3) over each event window (plate placed → "
        "touchdown + 3 gait cycles), pooled over events; IMU columns use the monitor's "
        "IMU-derived roll/pitch, truth columns the simulator's. *True slip onset*: the first "
        "sim/truth sample (50 Hz) where the plate foot is in contact, in the gait's stance "
        f"(gait/status), faster than {scoring.ONSET_SPEED:g} m/s over the ground, in a contact "
        f"run that slides ≥ {scoring.ONSET_SLIDE * 1000:.0f} mm, its time interpolated to the "
        "speed's crossing of the threshold; *detection latency* = the first monitor state "
        "with `slip.<leg>` for the plate leg (from the touchdown on) minus the onset; *first "
        "command* = the stabiliser's first `executing` event minus the onset (receive times "
        "on the experiment host's monotonic clock). The plate is placed at the plate leg's "
        "lift-off at the predicted foothold (v·T ahead, v the gait odometry's speed over the "
        "last cycle, T measured from gait/status); `on plate` says whether the touchdown "
        "landed on it. Robots that toppled or latched an overload are reset before the next "
        "event (the thesis's experimenters righted it / replaced servos).")


def write_report(out: Path, results: dict[str, Any]) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    text = ["# Thesis §9 experiments — report", "",
            "Generated by `hexapod experiment` (experiments) from results.json and "
            "sensitivity/ in this directory.", "", scoring_text(), "",
            report_body(out, results), "", "## Physics in force", "",
            physics_table(_physics_runs(results, out)), ""]
    p = out / "report.md"
    tmp = p.with_name(f".report.md.{os.getpid()}")
    tmp.write_text("\n".join(text))
    os.replace(tmp, p)
    return p


# --- docs/RESULTS.md --------------------------------------------------------------------------


def model_parameters() -> list[tuple[str, str, str]]:
    """(parameter, value, source) of the robot models (common/robots/*.toml)."""
    rows: list[tuple[str, str, str]] = []
    for name in ("phantomx", "phantomx_long"):
        src = f"common/robots/{name}.toml"
        raw = tomllib.loads((REPO / src).read_text())
        for section in ("links", "mass", "servos", "constraints", "critical", "sim"):
            for k, v in raw.get(section, {}).items():
                if k in ("ids", "direction", "offset_deg"):
                    continue
                rows.append((f"{name}: {section}.{k}", str(v), src))
    return rows


def write_results_md(path: Path, out: Path, results: dict[str, Any], plan: dict[str, Any],
                     full_plan: dict[str, Any], command: str) -> Path:
    """docs/RESULTS.md: the sensitivity grid first, then the findings (NOTES.md beside the
    data), how to regenerate and score, the §9 series and the physics in force."""
    quick = bool(plan.get("quick"))
    rel = out.relative_to(REPO) if out.is_relative_to(REPO) else out
    label = ("**Short run** (`--quick`): fewer cells and events than the published plan — "
             "the numbers below are real but have wide confidence intervals. The full plan "
             "is `hexapod experiment all`." if quick else
             "The published plan: the sensitivity grid, the thesis's 18-event protocol per "
             "arm, 100 randomised events per platform and arm, four slope angles per arm.")
    lead, rest = (p.replace("](fig", f"]({rel.name}/fig")
                  for p in report_parts(out, results, heading="##", events=False))
    lines = ["# Results of the thesis §9 experiments", "", label, ""]
    if not grid.load_grid(out):
        lines += ["The sensitivity grid (`hexapod experiment sensitivity`) has not been run "
                  "into this directory yet.", ""]
    lines += [lead.strip(), ""]
    notes = out / "NOTES.md"  # hand-written findings about these runs, kept with the data
    if notes.exists():
        lines += [notes.read_text().strip(), ""]
    lines += [f"Regenerate: `{command}` (writes {rel}/ and this file). It runs:", ""]
    lines += [f"- `hexapod experiment {' '.join(c)} --out {rel}`" for c in plan["commands"]]
    if quick:
        lines += ["", "Full plan: `hexapod experiment all`, i.e. "]
        lines += [f"- `hexapod experiment {' '.join(c)}`" for c in full_plan["commands"]]
    seeds = sorted({str(a.get("seed")) for c in _campaigns(results) for a in c.values()})
    lines += ["", f"Seeds: campaign draws `--seed {', '.join(seeds) or '1'}`; the simulator "
              "runs with `--seed 0` (its default: IMU noise and bus timing). The protocol "
              "arms are deterministic in their plan; the physics runs in real time against "
              "independent processes, so repeated runs differ slightly.", "",
              scoring_text(), "",
              f"Per-run report with every event: [{rel}/report.md]({rel.name}/report.md); "
              f"raw data: {rel}/results.json and {rel}/sensitivity/; rerun recordings: "
              f"{rel}/*.rrd.", "", rest.strip(), "",
              "## Physics in force", "",
              "Every results file carries the simulator's `sim/control {op: status}` → "
              "`physics` of its run (docs/SIMULATION.md gives each parameter's source or "
              "sweep):", "", physics_table(_physics_runs(results, out)), "",
              "## Robot model parameters and their sources", "",
              "| parameter | value | source |", "|---|---|---|"]
    lines += [f"| {k} | {v} | {s} |" for k, v, s in model_parameters()]
    path.write_text("\n".join(lines) + "\n")
    return path
