"""Report writer of the §9 experiments: report.md, the figures, docs/RESULTS.md.

Input is the ``results.json`` structure written by :mod:`experiments.main`::

    {"leg_slip": {"on": arm, "off": arm}, "campaign": {...}, "incline": {"on": {"10": run}}}

Tables follow the thesis: Table 9.1 (broken servos — here AX overload alarms — and
losses of static stability), Table 9.2 (σ_roll, σ_pitch about zero, §9.3), Fig. 9.5
(roll and pitch through one slip with and without the stabiliser).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from common.model import LEG_NAMES, load_model  # noqa: E402
from experiments import scoring  # noqa: E402
from experiments.workspace import slope_room  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ARM_NAME = {"on": "With stabilisation", "off": "Without stabilisation"}
ARM_COLOUR = {"on": "tab:green", "off": "tab:red"}  # Fig. 9.5's green and red lines
THESIS_9_1 = {"on": (0, 0), "off": (3, 6)}  # broken servos, losses of static stability
THESIS_9_2 = {"on": (1.10, 5.78), "off": (8.91, 21.60)}  # σ_roll, σ_pitch (deg)


def _f(v: float | None, nd: int = 2) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def _deg(v: float | None) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.2f}°"


def _ci(lo: float, hi: float, nd: int = 2, scale: float = 1.0) -> str:
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "n/a"
    return f"[{lo * scale:.{nd}f}, {hi * scale:.{nd}f}]"


def _scored(arm: dict[str, Any]) -> list[dict[str, Any]]:
    return [e for e in arm.get("events", []) if e.get("score")]


# --- summaries (also used by tests) -----------------------------------------------------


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
            "(floor before) | min margin m | lost | alarms | stabiliser | reset |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in arm.get("events", []):
        sc = e.get("score")
        g = e["gait"]
        if sc is None:
            rows.append(f"| {e['index']} | {e['leg_name']} | {g['gait']} | | | {e['friction']} "
                        f"| | | | | | | not scored: {e.get('error', 'no data')} "
                        f"| {', '.join(e.get('reset_after') or []) or '–'} |")
            continue
        rows.append(
            f"| {e['index']} | {e['leg_name']} | {g['gait']} | {g['stride']:.3f} "
            f"| {g['cycle_time']:.2f} | {e['friction']:.2f} "
            f"| ({e['offset'][0]:+.3f}, {e['offset'][1]:+.3f}) | {'yes' if e['on_plate'] else 'no'}"
            f" | {sc['slip_m']:.3f} ({_f(e.get('slip_floor_m'), 3)}) | {sc['min_margin']:+.3f} "
            f"| {'yes' if sc['lost_static_stability'] else 'no'} | {len(sc['overloads'])} "
            f"| {' → '.join(s['event'] for s in e['stabiliser']) or '–'} "
            f"| {', '.join(e.get('reset_after') or []) or '–'} |")
    return "\n".join(rows)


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


def table_slope_room(robot: str, angles: list[float]) -> str:
    """The tip boxes' room for a body at the nominal height kept level (and pitched 3° up
    the slope, the edge of the orientation's critical band) with the default stride."""
    from services.gait.planners import SAFETY, GaitGenerator  # the gait's own bounds

    model = load_model(robot)
    g = GaitGenerator(model)
    rows = [f"| slope | stance margin, level body | swing clearance, level body (the gait "
            f"lifts {g.step_height * 1e3:.0f} mm) | swing clearance, body pitched 3° |",
            "|---|---|---|---|"]
    for a in angles:
        lv = slope_room(model, g.box_lo, g.box_hi, g.stride_lo, g.stride_hi, a, 0.0, SAFETY)
        p3 = slope_room(model, g.box_lo, g.box_hi, g.stride_lo, g.stride_hi, a, 3.0, SAFETY)
        reach = "" if lv.reachable else " (a stance tip out of reach)"
        rows.append(f"| {a:g}° | {lv.stance_margin * 1e3:.0f} mm{reach} "
                    f"| {lv.swing_clearance * 1e3:.0f} mm | {p3.swing_clearance * 1e3:.0f} mm |")
    return "\n".join(rows)


# --- figures --------------------------------------------------------------------------


def _pick_slip(arms: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """One event per arm, the same leg in both where possible (front-left first, as the
    thesis's Fig. 9.4), preferring events whose foot landed on the plate."""
    pick: dict[str, dict[str, Any]] = {}
    for leg in range(len(LEG_NAMES)):
        cand = {}
        for key, arm in arms.items():
            ev = [e for e in _scored(arm) if e["leg"] == leg]
            ev.sort(key=lambda e: not e.get("on_plate"))
            if ev:
                cand[key] = ev[0]
        if len(cand) == len(arms):
            return cand
        for k, v in cand.items():
            pick.setdefault(k, v)
    return pick


def fig_9_5(arms: dict[str, dict[str, Any]], path: Path) -> str | None:
    pick = _pick_slip(arms)
    if not pick:
        return None
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for key in ("off", "on"):
        e = pick.get(key)
        if e is None:
            continue
        s = e["series"]
        label = f"{ARM_NAME[key].lower()} ({e['leg_name']}, event {e['index']})"
        ax[0].plot(s["t_imu"], s["roll_imu"], color=ARM_COLOUR[key], label=label)
        ax[1].plot(s["t_imu"], s["pitch_imu"], color=ARM_COLOUR[key], label=label)
        ax[0].plot(s["t"], s["roll"], color=ARM_COLOUR[key], lw=0.8, ls=":")
        ax[1].plot(s["t"], s["pitch"], color=ARM_COLOUR[key], lw=0.8, ls=":")
    for a, name in zip(ax, ("roll", "pitch"), strict=True):
        a.axhspan(-5, 5, color="0.9", zorder=0)
        a.axvline(0.0, color="0.5", lw=0.8)
        a.set_ylabel(f"body {name} (deg)")
        a.grid(alpha=0.3)
    ax[0].set_title("(a) roll")
    ax[1].set_title("(b) pitch")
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


# --- report.md -----------------------------------------------------------------------


def report_body(out: Path, results: dict[str, Any], heading: str = "##",
                events: bool = True) -> str:
    """The markdown of every table and figure present in ``results`` (figures into out)."""
    parts: list[str] = []
    slip = results.get("leg_slip", {})
    if slip:
        arm0 = next(iter(slip.values()))
        parts += [f"{heading} Leg-slip experiment (§9.2, {arm0['robot']})", "",
                  "Protocol: tripod gait straight on flat ground; each leg in turn steps "
                  f"{_repeats(arm0)} time(s) onto the low-friction plate placed at its next "
                  "foothold; walking continues after each event. Command(s): "
                  + _commands(slip),
                  "", "Table 9.1 — broken servos and losses of static stability:", "",
                  table_9_1(slip), "", "Table 9.2 — σ of body roll and pitch about zero (§9.3):",
                  "", table_9_2(slip), "", table_stabiliser(slip), "", "Per leg:", "",
                  table_per_leg(slip), ""]
        name = fig_9_5(slip, out / "fig_9_5.png")
        if name:
            parts += [f"![Fig. 9.5]({name})", ""]
        for key in ("on", "off") if events else ():
            if key in slip:
                parts += [f"Events, {ARM_NAME[key].lower()} (recording `{slip[key]['recording']}`,"
                          f" {slip[key]['wall_s']:.0f} s):", "", table_events(slip[key]), ""]
    for camp in _campaigns(results):
        arm0 = next(iter(camp.values()))
        parts += [f"{heading} Randomised leg-slip campaign ({arm0['robot']}, seed "
                  f"{arm0.get('seed')})", "",
                  "Per event: leg, plate offset (±0.04 m), plate μ (0.03–0.3), gait "
                  "(tripod / ripple / wave), stride (0.5–1 × default) and cycle time "
                  "(0.8–1.25 × default) drawn at random. 95 % CIs: Wilson for proportions, "
                  "bootstrap over events for σ. Command(s): " + _commands(camp),
                  "", table_9_1(camp), "", table_9_2(camp), "", table_stabiliser(camp), ""]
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
        robots = sorted({r.get("robot", "phantomx") for arm in inc.values() for r in arm.values()})
        angles = sorted({float(a) for arm in inc.values() for a in arm})
        for robot in robots:
            parts += [f"Room the tip boxes (eq. 6.4 minus the critical band, eq. 6.8) leave "
                      f"{robot} for a level body over the slope, at the default tripod stride "
                      "(experiments/workspace.py): the feet span tan(slope) × their spread "
                      "along it in height, and the swing has to lift above that.", "",
                      table_slope_room(robot, angles), ""]
    return "\n".join(parts)


def _campaigns(results: dict[str, Any]) -> list[dict[str, dict[str, Any]]]:
    """The campaigns' arms per platform ({robot: {arm: run}}; an older file: {arm: run})."""
    camp = results.get("campaign", {})
    if not camp:
        return []
    if any(k in ("on", "off") for k in camp):
        return [camp]
    return [camp[r] for r in sorted(camp, key=lambda r: (r != "phantomx_long", r)) if camp[r]]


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
        end = cycles * float(e.get("gait", {}).get("cycle_time", 0.0))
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
        rows.append(f"| reaction latency p50 / p99 | {np.median(lat) * 1e3:.1f} / "
                    f"{np.percentile(lat, 99) * 1e3:.1f} ms |")
    if drag:
        rows.append(f"| support drag of the thesis's p_s, median / max | "
                    f"{np.median(drag) * 1e3:.0f} / {max(drag) * 1e3:.0f} mm |")
    return "\n".join(rows)


def _commands(arms: dict[str, dict[str, Any]]) -> str:
    cmds = list(dict.fromkeys(a["command"].replace(f"{REPO}/", "") for a in arms.values()
                              if a.get("command")))
    return "; ".join(f"`{c}`" for c in cmds)


def _repeats(arm: dict[str, Any]) -> int:
    legs = [e["leg"] for e in arm.get("events", [])]
    return max((legs.count(i) for i in set(legs)), default=0)


def write_report(out: Path, results: dict[str, Any]) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    text = ["# Thesis §9 experiments — report", "",
            "Generated by `hexapod experiment` (experiments) from results.json in this "
            "directory. Broken servos = AX-18A overload alarms of the simulated servos "
            "(DESIGN §7); loss of static stability = ground-truth CoM outside the support "
            f"polygon of the feet in contact for ≥ {scoring.LOSS_MIN_S} s, or the body on the "
            "ground; σ about zero as §9.3 defines it.", "", report_body(out, results)]
    p = out / "report.md"
    p.write_text("\n".join(text))
    return p


# --- docs/RESULTS.md -----------------------------------------------------------------------


def sim_parameters() -> list[tuple[str, str, str]]:
    """(parameter, value, source) of the simulator, read from the robot files and mjcf.py."""
    from common.model import load_model
    from services.sim import mjcf, physics

    rows: list[tuple[str, str, str]] = []
    for name in ("phantomx", "phantomx_long"):
        src = f"common/robots/{name}.toml"
        raw = tomllib.loads((REPO / src).read_text())
        for section in ("links", "mass", "servos", "constraints", "critical"):
            for k, v in raw.get(section, {}).items():
                if k in ("ids", "direction", "offset_deg"):
                    continue
                rows.append((f"{name}: {section}.{k}", str(v), src))
        sp = mjcf.ServoParams.of(load_model(name))
        for k, v in sp.__dict__.items():
            rows.append((f"{name}: servo {k}", f"{v:.4g}",
                         "services/sim/mjcf.py ServoParams.of (from the toml's servo data)"))
    for const in ("TIMESTEP", "NOSLIP", "FOOT_RADIUS", "FLOOR_FRICTION", "PLATE_FRICTION",
                  "PLATE_HALF", "SLOPE_LENGTH"):
        rows.append((const, str(getattr(mjcf, const)), "services/sim/mjcf.py"))
    for const in ("OVERLOAD_TIME", "SATURATION"):
        rows.append((const, str(getattr(physics, const)), "services/sim/physics.py"))
    return rows


def write_results_md(path: Path, out: Path, results: dict[str, Any], plan: dict[str, Any],
                     quick: bool, command: str) -> Path:
    rel = out.relative_to(REPO) if out.is_relative_to(REPO) else out
    label = ("**Short run** (`--quick`): fewer events and one slope angle than the published "
             "campaign — the numbers below are real but have wide confidence intervals. The "
             "full campaign is `hexapod experiment all` (≈ 2 h of simulated walking)."
             if quick else "The published campaign: ≥ 100 randomised events per platform and "
             "arm, the thesis's 18-event protocol per arm, four slope angles per arm.")
    lines = ["# Results of the thesis §9 experiments", "", label, ""]
    notes = out / "NOTES.md"  # hand-written findings about these runs, kept with the data
    if notes.exists():
        lines += [notes.read_text().strip(), ""]
    lines += [f"Regenerate: `{command}` (writes {rel}/ and this file). It runs:", ""]
    lines += [f"- `hexapod experiment {' '.join(c)} --out {rel}`" for c in plan["commands"]]
    if quick:
        from experiments.main import all_plan

        lines += ["", "Full campaign: `hexapod experiment all`, i.e. "]
        lines += [f"- `hexapod experiment {' '.join(c)}`" for c in all_plan(False)["commands"]]
    seeds = sorted({str(a.get("seed")) for c in _campaigns(results) for a in c.values()})
    lines += ["", f"Seeds: campaign draws `--seed {', '.join(seeds) or '1'}`; the simulator "
              "runs with `--seed 0` (its default: IMU noise and bus timing). The protocol "
              "arms are deterministic in their plan; the physics runs in real time against "
              "independent processes, so repeated runs differ slightly.", "",
              "How it is scored (experiments/scoring.py): *broken servos* = AX-18A "
              "overload alarms of the simulated servos (torque at the limit for "
              "OVERLOAD_TIME, DESIGN §7), counted per servo whose latched flag rises during "
              "an event; *loss of static stability* = the ground-truth CoM (body origin, §5.2) "
              "outside the convex hull of the supporting feet (in contact, or within "
              f"{scoring.SUPPORT_Z_TOL * 1000:.0f} mm of the floor) for ≥ "
              f"{scoring.LOSS_MIN_S} s, or the body box touching the floor; *σ* = "
              "√(mean(a²)) about μ = 0 (§9.3) over each event window (plate placed → "
              "touchdown + 3 gait cycles), pooled over events; IMU columns use the monitor's "
              "IMU-derived roll/pitch, truth columns the simulator's. The plate is placed at "
              "the plate leg's lift-off at the predicted foothold (v·T ahead, v the gait "
              "odometry's speed over the last cycle); `on plate` says whether the touchdown "
              "landed on it. Robots that toppled or latched an overload are reset before "
              "the next event (the thesis's experimenters righted it / replaced servos).", "",
              f"Per-run report with every event: [{rel}/report.md]({rel.name}/report.md); "
              f"raw data: {rel}/results.json; rerun recordings: {rel}/*.rrd.", "",
              report_body(out, results, heading="##", events=False).replace(
                  "](fig", f"]({rel.name}/fig"), "",
              "## Simulator parameters and their sources", "",
              "| parameter | value | source |", "|---|---|---|"]
    lines += [f"| {k} | {v} | {s} |" for k, v, s in sim_parameters()]
    path.write_text("\n".join(lines) + "\n")
    return path
