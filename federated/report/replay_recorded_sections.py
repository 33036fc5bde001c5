"""report.md sections of a ``[recorded]`` experiment's replay.json: closed loop behind the recorded
leaders, and string stability per car beside the published finding.

Both return None unless replay.json exists and is a recorded experiment's (``"kind":
"recorded"``); the simulated experiments' sections (:mod:`federated.report.replay_sections`)
return None for those.
"""
from __future__ import annotations

import math
import statistics

from sim.traffic.run import COMPARED_METRICS
from sim.traffic.study import TABLE_COLUMNS

from federated.records import verdict
from federated.report.law_parameters import gains_text, law_value, legend
from federated.report.results import ExperimentResults


def _recorded(results: ExperimentResults) -> dict | None:
    replay = results.replay
    return replay if replay is not None and replay.get("kind") == "recorded" else None


def _num(x, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def _yes(flag) -> str:
    return "—" if flag is None else "yes" if flag else "**no**"


def _ttc(x) -> str:
    return "never closes in" if x is None else "> 1000" if x > 1000 else _num(x, 2)


def _collisions(m: dict) -> str:
    """"whole / windows" collision counts, bold when not 0, with the first whole-run collision."""
    whole, win = m["collisions"], m["windows"]["collisions"]
    text = str(whole) if not whole else \
        f"**{whole}** (first at {m['first_collision']:.1f} s of segment {m['first_collision_segment']})"
    return f"{text} / {win if not win else f'**{win}**'}"


def per_car_rmse(replay: dict, method: str, kind: str) -> dict[str, tuple[float, float]]:
    """{car: (speed RMSE m/s, gap RMSE m)} over all its test files, pooled by samples; kind "windows" or "whole"."""
    out = {}
    for car, per_file in replay["replay"].get(method, {}).items():
        ok = [m for m in per_file.values() if "error" not in m]
        if not ok or len(ok) != len(per_file):
            continue
        n = sum(m["samples"] for m in ok)
        out[car] = tuple(math.sqrt(sum(m[kind][key] ** 2 * m["samples"] for m in ok) / n)
                         for key in ("speed_rmse", "gap_rmse"))
    return out


def section_recorded_replay(results: ExperimentResults) -> str | None:
    replay = _recorded(results)
    if replay is None:
        return None
    out = [
        "## Closed-loop replay in SUMO behind the recorded leaders",
        "",
        "Every model drove each car in SUMO behind the recorded leader speed of each of the car's test files, from "
        "the recorded speed and gap (acceleration 0): learned models through their predicted acceleration, "
        f"`{results.methods.baseline}` as Eq. 1-2 (LinearACC). Scores compare the replayed car with the recorded one, "
        "the segments of a file pooled. **Headline: 60 s windows**, each a fresh SUMO run from the recorded state at its start "
        "(the recorded spacing drifts against the integrated recorded speeds over a long file, so a whole-segment "
        "gap RMSE partly measures that drift); the whole segments (the closed loop left alone for the whole "
        "recording) beside them. Minimum gap, TTC and |jerk| are of the whole-segment runs; collisions are "
        "SUMO's own detections (whole-segment runs / window runs). `recorded car` rows are the real car's own "
        "safety numbers on the same segments.",
        "",
    ]
    methods = replay["methods"]
    runs = [m for per_c in replay["replay"].values() for per_f in per_c.values() for m in per_f.values()]
    collided = sum(1 for m in runs if "error" not in m and (m["collisions"] or m["windows"]["collisions"]))
    failed = sum(1 for m in runs if "error" in m)
    out += [f"{len(runs)} (method, car, file) replays: **{collided} with a SUMO collision**"
            + (f", {failed} not run (they did not complete: no scores, in no count; the reason in their row)"
               if failed else "") + ".", ""]
    out += ["| method | median car: speed RMSE (m/s), windows | gap RMSE (m), windows | speed RMSE, whole | "
            "gap RMSE, whole | cars | replays with a collision |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for method in methods:
        win, whole = per_car_rmse(replay, method, "windows"), per_car_rmse(replay, method, "whole")
        done = [m for per_f in replay["replay"][method].values() for m in per_f.values() if "error" not in m]
        missing = sum(len(per_f) for per_f in replay["replay"][method].values()) - len(done)
        hits = str(sum(1 for m in done if m["collisions"] or m["windows"]["collisions"])) + (
            f" ({missing} not run)" if missing else "")
        if not win:
            out.append(f"| {method} | — | — | — | — | 0 | {hits} |")
            continue
        med = [statistics.median(v[i] for v in d.values()) for d in (win, whole) for i in (0, 1)]
        out.append(f"| {method} | {_num(med[0])} | {_num(med[1], 2)} | {_num(med[2])} | {_num(med[3], 2)} | "
                   f"{len(win)} | {hits} |")
    out += ["", "Per car: speed and gap RMSE pooled over the car's test files (samples-weighted); median over cars.", ""]
    for stem in replay["scenarios"]:
        cars = [c for c in replay["vehicles"] if stem in replay["true"].get(c, {})]
        out += [f"### {stem}", "",
                "| method | car | speed RMSE (m/s), windows | gap RMSE (m), windows | speed RMSE, whole | gap RMSE, whole "
                "| min gap (m) | min TTC (s) | collisions (whole / windows) | max abs jerk (m/s³) |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for car in cars:
            t = replay["true"][car][stem]
            out.append(f"| recorded car | {car} | — | — | — | — | {_num(t['min_gap'], 2)} | {_ttc(t['min_ttc'])} | "
                       f"{t['collisions']} | {_num(t['max_abs_jerk'], 2)} |")
        for method in methods:
            for car in cars:
                m = replay["replay"][method][car][stem]
                if "error" in m:
                    out.append(f"| {method} | {car} | not run: {m['error']} | | | | | | | |")
                    continue
                out.append(f"| {method} | {car} | {_num(m['speed_rmse'])} | {_num(m['gap_rmse'], 2)} | "
                           f"{_num(m['whole']['speed_rmse'])} | {_num(m['whole']['gap_rmse'], 2)} | "
                           f"{_num(m['min_gap'], 2)} | {_ttc(m['min_ttc'])} | {_collisions(m)} | "
                           f"{_num(m['max_abs_jerk'], 2)} |")
        out.append("")
        figs = [f"![{car} on {stem}](figures/replay/{car}__{stem}.png)" for car in cars
                if results.figure(f"replay/{car}__{stem}.png")]
        if figs:
            out += ["Recorded vs replayed speed and gap, per car:", "", *figs, ""]
    return "\n".join(out).rstrip()


def section_recorded_stability(results: ExperimentResults) -> str | None:
    replay = _recorded(results)
    if replay is None:
        return None
    st = replay["string_stability"]
    m = st["manoeuvre"]
    base = results.methods.baseline
    out = [
        "## String stability per car",
        "",
        f"Each car's `{base}` Eq. 1-2 class (fitted to its own training files): the analytic peak gain "
        "max_ω |G(jω)| of G(s) = (k_v·s + k_s) / (τ_a·s³ + (1 − k_a)·s² + (k_v + k_s·τ*)·s + k_s) (string-stable "
        f"when ≤ 1), and an empirical platoon of {st['platoon_size']} copies in SUMO behind one leader wave inside "
        f"the recorded envelope, the same for every car: {m['speed_high']:g} m/s, braking at {m['decel_rate']:g} "
        f"m/s² to {m['speed_low']:g} m/s, {m['hold_low']:g} s there, {m['accel_rate']:g} m/s² back "
        f"({st['settle']:g} s of cruise before, {st['tail']:g} s after). The ratio is the last follower's "
        "speed-deviation amplitude max|v − v(t₀)| over the leader's; not amplifying when ≤ "
        f"{1 + st['tolerance']:g} and nobody collides (a follower that stops dead shows a ratio of "
        f"{m['speed_high'] / (m['speed_high'] - m['speed_low']):.3g} from the dip alone; an overshoot counts too). "
        "A synthetic wave rather than a recorded leader trace: "
        "a recorded trace drifts in speed over minutes, which max|v − v(t₀)| would count as amplitude, and differs "
        "per car.",
        "",
        f"Published: {st['published']}",
        "",
    ]
    cars = st["cars"]
    bounds = ((results.metrics.get("calibration_bounds") or {}).get("at_bounds") or {}).get(base, {})
    if not cars:
        out += [f"No `{base}` models were replayed: no per-car class to check.", ""]
    else:
        ran = [c for c in cars.values() if verdict(c["empirical"]) is not None]
        unstable_a = sum(1 for c in cars.values() if not c["analytic"]["string_stable"])
        unstable_e = sum(1 for c in ran if not verdict(c["empirical"]))
        missing = len(cars) - len(ran)
        out += [f"Calibrated classes string-unstable: **{unstable_a} of {len(cars)}** analytically, "
                f"**{unstable_e} of {len(ran)}** in the platoon"
                + (f" ({missing} platoon{'s' if missing != 1 else ''} not run: no verdict, in no count; the reason "
                   "in its row)" if missing else "") + ".", "",
                "| car | K = [k_s, k_v, k_a] | τ* (s) | δ* (m) | τ_a (s) | peak gain | at ω (rad/s) | analytic: string-stable "
                "| empirical ratio | empirical: string-stable | followers that collided |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for car, c in cars.items():
            p, a, e = c["parameters"], c["analytic"], c["empirical"]
            sides = bounds.get(car)
            peak = "∞ (closed loop unstable)" if a["peak_gain"] is None else _num(a["peak_gain"], 4)
            empirical = (f"not run: {e['not_run']} | — | —" if "not_run" in e else
                         f"{_num(e.get('amplitude_ratio'))} | {_yes(e['string_stable'])} | {e.get('collided', '')}")
            out.append(f"| {car} | {gains_text(p['K'], sides)} | {law_value('tau', p['tau'], sides)} | "
                       f"{law_value('delta', p['delta'], sides)} | {law_value('actuator_lag', p['actuator_lag'], sides)} | "
                       f"{peak} | {_num(a['peak_frequency'])} | {_yes(a['string_stable'])} | {empirical} |")
        if bounds:
            out += ["", legend((results.metrics.get("calibration_bounds") or {})["bounds"])]
        out.append("")
    if st["learned"]:
        out += ["Learned `dynamic` models, each car's model driving every follower of the same platoon (starting at "
                "the calibrated class's equilibrium gap, else the model's own); a verdict is compared only where both "
                "platoons ran:", "",
                "| method | car | empirical ratio | string-stable | calibrated class string-stable | same verdict | "
                "followers that collided |",
                "| --- | --- | --- | --- | --- | --- | --- |"]
        for method, per_car in st["learned"].items():
            for car, e in per_car.items():
                if "not_run" in e:
                    out.append(f"| {method} | {car} | not run: {e['not_run']} | — | "
                               f"{_yes(e['calibrated_string_stable'])} | {_yes(e['matches_calibrated'])} | — |")
                    continue
                out.append(f"| {method} | {car} | {_num(e['amplitude_ratio'])} | {_yes(e['string_stable'])} | "
                           f"{_yes(e['calibrated_string_stable'])} | {_yes(e['matches_calibrated'])} | "
                           f"{e['collided']} of {st['platoon_size']} |")
    return "\n".join(out).rstrip()


# the compared metrics as the traffic tables label them
NETWORK_COLUMNS = tuple((k, label) for k, label, _ in TABLE_COLUMNS if k in COMPARED_METRICS)


def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:+.1f} %"


def section_network_replay(results: ExperimentResults) -> str | None:
    """The learned models back in their SUMO network (replay.json ``network``, :mod:`federated.replay.network`)."""
    replay = _recorded(results)
    net = None if replay is None else replay.get("network")
    if net is None:
        return None
    tol = net["tolerance"]
    head = ["method", *(label for _, label in NETWORK_COLUMNS), "collisions", f"within {100 * tol:g} %"]
    true = net["true"]
    rows = ["| true classes | " + " | ".join(_num(true[k], 2) for k, _ in NETWORK_COLUMNS) + f" | {true['collisions']} | |"]
    for method, m in net["methods"].items():
        if "error" in m:
            rows.append(f"| `{method}` | " + " | ".join("—" for _ in NETWORK_COLUMNS) + f" | — | not run: {m['error']} |")
            continue
        cells = [f"{_num(m[k], 2)} ({_pct(m['relative'][k])})" for k, _ in NETWORK_COLUMNS]
        own = f", {m['own_class_avs']} AV(s) on their class" if m["own_class_avs"] else ""
        rows.append(f"| `{method}` | " + " | ".join(cells) + f" | {m['collisions']} | {_yes(m['within'])}{own} |")
    lines = [
        "## Learned models back in the network",
        "",
        "Each method's models drive the network's AVs, every AV its own model, the humans as before and the seed "
        "the same. The first row is the run with every AV on its true class, the run the data came from. In "
        f"brackets: the difference from that run. A method is within when every metric is within {100 * tol:g} % "
        "(speeds also within " + ", ".join(f"{v:g} m/s" for v in sorted(set((net.get("absolute") or {}).values())))
        + ") and it adds no collision.",
        "",
        "| " + " | ".join(head) + " |",
        "| " + " | ".join("---" for _ in head) + " |",
        *rows,
    ]
    if net.get("penetrations"):
        lines += ["", *_penetration_lines(net)]
    return "\n".join(lines)


def _worst(m: dict, true: dict, absolute: dict) -> str:
    """The metric furthest from the true run's, e.g. ``speed std +25.3 %`` (a speed within its absolute
    tolerance is passed over unless every metric is), and any collision the true run had not."""
    label = {k: name.rsplit(" ", 1)[0] for k, name in NETWORK_COLUMNS}
    missing = [k for k, r in m["relative"].items() if r is None]
    known = [(abs(r), k, r) for k, r in m["relative"].items() if r is not None]
    far = [x for x in known if not (x[1] in absolute and abs(m[x[1]] - true[x[1]]) <= absolute[x[1]])]
    text = "—"
    if known:
        _, k, r = max(far or known)
        text = f"{label[k]} {_pct(r)}" + ("" if far else f", within {absolute[k]:g} m/s")
    if missing:  # e.g. fuel per km of a run that stood still
        text += f"; {', '.join(label[k] for k in missing)}: in one run only"
    extra = m["collisions"] - true["collisions"]
    return text + (f", {extra} more collision(s)" if extra > 0 else "")


def _penetration_lines(net: dict) -> list[str]:
    pens = sorted(net["penetrations"], key=int)
    methods = list(dict.fromkeys(m for p in pens for m in net["penetrations"][p]["methods"]))
    head = ["", *pens]
    rows = ["| true speed std m/s | " + " | ".join(_num(net["penetrations"][p]["true"]["speed_std"], 2) for p in pens) + " |"]
    for method in methods:
        cells = []
        for p in pens:
            m = net["penetrations"][p]["methods"].get(method)
            if m is None:
                cells.append("—")
            elif "error" in m:
                cells.append("not run")
            else:
                cells.append(("within" if m["within"] else "not within")
                             + f" (worst: {_worst(m, net['penetrations'][p]['true'], net.get('absolute') or {})})")
        rows.append(f"| `{method}` | " + " | ".join(cells) + " |")
    return ["At every penetration of the sweep (AVs of the one class; the models dealt out in turn, the k-th AV "
            "to depart getting the k-th car's model, each AV its own at the trained penetration): within or not, "
            "and the metric furthest from the true class's run.", "",
            "| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |", *rows]
