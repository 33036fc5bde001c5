"""report.md sections from replay.json: closed-loop replay metrics and string stability.

Each section returns None when replay.json is absent, so the report of a trained but not
yet replayed experiment is unchanged.
"""
from __future__ import annotations

from federated.report.law_parameters import gains_text, law_value
from federated.report.results import ExperimentResults
from federated.report.roles import ReportMethods, Role
from federated.report.ties import best

#: Closed-loop accuracy expected of the best personalized dynamic models (stated for Exp 2's oscillation).
TARGET_SPEED_RMSE = 0.2  # m/s


def _num(x, digits: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, float) and x == float("inf"):
        return "∞"
    return f"{x:.{digits}f}"


def _yes(flag) -> str:
    return "—" if flag is None else "yes" if flag else "**no**"


def _metric_row(label: str, vehicle: str, m: dict, with_rmse: bool) -> str:
    if "error" in m:
        return f"| {label} | {vehicle} | not run: {m['error']} | | | | | |"
    ttc = "never closes in" if m["min_ttc"] is None else "> 1000" if m["min_ttc"] > 1000 else _num(m["min_ttc"], 2)
    collisions = str(m["collisions"]) if not m["collisions"] else f"**{m['collisions']}** (first at {m['first_collision']:.1f} s)"
    rmse = (_num(m["speed_rmse"]), _num(m["gap_rmse"])) if with_rmse else ("—", "—")
    return (f"| {label} | {vehicle} | {rmse[0]} | {rmse[1]} | {_num(m['min_gap'], 2)} | {ttc} | {collisions} | "
            f"{_num(m['max_abs_jerk'], 2)} |")


def _best_personalized(replay: dict, scenario: str, methods: ReportMethods) -> list[str]:
    """The personalized methods tied for the lowest worst-vehicle speed RMSE on ``scenario``
    (:func:`federated.report.ties.best`: one when it wins)."""
    scores = {}
    for method in methods.having(methods.order(replay["replay"]), Role.PERSONALIZED):
        per_v = replay["replay"].get(method)
        if not per_v:
            continue
        vals = [per_v[v].get(scenario, {}).get("speed_rmse") for v in per_v]
        if vals and all(x is not None for x in vals):
            scores[method] = max(vals)
    return best(scores)


def section_replay(results: ExperimentResults) -> str | None:
    replay = results.replay
    if replay is None or replay.get("kind") == "recorded":  # recorded: federated.report.replay_recorded_sections
        return None
    dynamic = replay["preset"] == "dynamic"
    out = [
        "## Closed-loop replay in SUMO",
        "",
        "Every learned model drove its vehicle in SUMO behind the test leader, and the vehicle's true "
        "Linear-ACC class drove the same setup (same leader, road, step, initial speed, and initial gap = the true "
        "class's equilibrium gap v₀·τ* + δ*). RMSEs compare the two runs step by step. Minimum TTC is over the "
        "steps where the follower closes in on its leader; collisions are SUMO's own detections; |jerk| is the "
        "second difference of the speed trace over dt².",
        "",
    ]
    if dynamic:
        inputs = ", ".join(replay.get("inputs", []))
        out += [f"Preset `dynamic`: the model predicts the acceleration over each step from ({inputs}) at its start "
                "and drives with it; the state it sees is SUMO's.", ""]
    else:
        worst_gap = max((m.get("gap_rmse", 0.0) for per_v in replay["replay"].values() for per_s in per_v.values()
                         for m in per_s.values() if "gap_rmse" in m), default=0.0)
        out += ["Preset `paper`: the model is a static map leader speed → own speed (the paper's model). Driving "
                "with it, the follower never sees its gap, so every speed error integrates into a gap error that "
                "nothing corrects: the gap drifts. A small speed RMSE does not make it a safe controller; the gap "
                f"columns show the drift (worst gap RMSE here {worst_gap:.2f} m).", ""]
    runs = [m for per_v in replay["replay"].values() for per_s in per_v.values() for m in per_s.values()]
    collided = sum(1 for m in runs if m.get("collisions"))
    failed = sum(1 for m in runs if "error" in m)
    out += [f"{len(runs)} learned runs ({len(replay['methods'])} methods × {len(replay['vehicles'])} vehicles × "
            f"{len(replay['scenarios'])} scenario{'s' if len(replay['scenarios']) != 1 else ''}): **{collided} collided**"
            + (f", {failed} not run (they did not complete: no scores, in no count; the reason in their row)"
               if failed else "") + "; the true controllers never collide"
            + ("." if not any(m["collisions"] for per_s in replay["true"].values() for m in per_s.values())
               else " — except as listed."), ""]
    vehicles = list(replay["vehicles"])
    for scenario in replay["scenarios"]:
        out += [f"### {scenario}", "",
                "| method | vehicle | speed RMSE (m/s) | gap RMSE (m) | min gap (m) | min TTC (s) | collisions | max abs jerk (m/s³) |",
                "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for v in vehicles:
            out.append(_metric_row("true controller", v, replay["true"][v][scenario], with_rmse=False))
        for method in replay["methods"]:
            for v in vehicles:
                out.append(_metric_row(method, v, replay["replay"][method][v][scenario], with_rmse=True))
        out.append("")
        figs = [f"![{v} on {scenario}](figures/replay/{v}__{scenario}.png)" for v in vehicles
                if results.figure(f"replay/{v}__{scenario}.png")]
        if figs:
            out += ["Speed and gap, learned vs true, per vehicle:", "", *figs, ""]
    if dynamic:
        out += _targets(replay, results.methods)
    return "\n".join(out).rstrip()


def _targets(replay: dict, methods: ReportMethods) -> list[str]:
    """The closed-loop checks of the best personalized method, on every test scenario."""
    scenario = replay["string_stability"]["scenario"]
    if scenario not in replay["scenarios"]:
        return []
    tied = _best_personalized(replay, scenario, methods)
    if not tied:
        return []
    title = f"method `{tied[0]}`" if len(tied) == 1 else "methods, a tie: " + ", ".join(f"`{m}`" for m in tied)
    out = [f"### Closed-loop checks: best personalized {title}", "",
           f"Best = the personalized method with the lowest worst-vehicle replay speed RMSE on `{scenario}`, or every "
           "one tied with it (the resolution at the top of this report). "
           "In sample: the vehicle trained on that scenario. The string-stability verdict is the platoon check "
           "below (one per model).", "",
           f"| method | scenario | vehicle | class | sample | speed RMSE ≤ {TARGET_SPEED_RMSE} m/s | zero collisions | "
           "string-stability verdict = true class's |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for method in tied:
        learned = replay["string_stability"]["learned"].get(method, {})
        for scen in replay["scenarios"]:
            for v, spec in replay["vehicles"].items():
                m = replay["replay"][method][v][scen]
                sample = "in" if scen in spec.get("train", []) else "out"
                entry = learned.get(v, {})
                match = ("—" if not entry else f"not run: {entry['not_run']}" if "not_run" in entry
                         else f"{_yes(entry['matches_true'])} (ratio {_num(entry.get('amplitude_ratio'))})")
                head = f"| {method} | {scen} | {v} | {spec['class']} | {sample} |"
                if "error" in m:
                    out.append(f"{head} not run: {m['error']} | — | {match} |")
                    continue
                out.append(f"{head} {_yes(m['speed_rmse'] <= TARGET_SPEED_RMSE)} ({_num(m['speed_rmse'])}) | "
                           f"{_yes(m['collisions'] == 0)} | {match} |")
    return out + [""]


def section_stability(results: ExperimentResults) -> str | None:
    replay = results.replay
    if replay is None or replay.get("kind") == "recorded":
        return None
    st = replay["string_stability"]
    tol = st["tolerance"]
    out = [
        "## String stability",
        "",
        "Analytic: the transfer function G(s) = V(s)/V_L(s) from leader speed to follower speed of the linearised "
        "Eq. 1-2, G(s) = (k_v·s + k_s) / (τ_a·s³ + (1 − k_a)·s² + (k_v + k_s·τ*)·s + k_s) (τ_a the actuator lag), "
        "and its peak gain max_ω |G(jω)|; a class is string-stable when the peak is ≤ 1 (G(0) = 1, so a stable "
        "class peaks at ω = 0). Without lag that is k_s·τ*² + 2·k_v·τ* ≥ 2·(1 − k_a) (≥ 2 when k_a = 0).",
        "",
        f"Empirical: a platoon of {st['platoon_size']} followers of one controller behind the `{st['scenario']}` "
        f"leader in SUMO ({st['settle']:g} s of cruise before, {st['tail']:g} s after); the ratio of the last "
        "follower's speed-deviation amplitude max|v − v(t₀)| to the leader's, t₀ the start of the manoeuvre. "
        f"Not amplifying when the ratio ≤ {1 + tol:g} and nobody collides. The true classes run noise-free; the "
        "empirical test includes the acceleration limits, which the analytic one ignores, and a finite "
        "manoeuvre excites a band of frequencies, so a class whose peak is barely above 1 at a low frequency can "
        "still pass it.",
        "",
        "| class | K = [k_s, k_v, k_a] | τ* (s) | τ_a (s) | peak gain | at ω (rad/s) | analytic: string-stable | "
        "empirical ratio | empirical: string-stable | followers that collided |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, c in st["classes"].items():
        p, a, e = c["parameters"], c["analytic"], c["empirical"]
        ratio = e.get("amplitude_ratio")
        empirical = (f"not run: {e['not_run']} | — | —" if "not_run" in e
                     else f"{_num(ratio)} | {_yes(e['string_stable'])} | {e.get('collided', '')}")
        if a is None:  # a SUMO-native class: no transfer function, the empirical platoon only
            out.append(f"| {name} | SUMO {p['car_follow_model']} | {_num(p.get('tau'))} | – | – | – | – | {empirical} |")
            continue
        peak = "∞ (closed loop unstable)" if a["peak_gain"] is None else _num(a["peak_gain"], 4)
        out.append(f"| {name} | {gains_text(p['K'])} | {law_value('tau', p['tau'])} | "
                   f"{law_value('actuator_lag', p['actuator_lag'])} | {peak} | {_num(a['peak_frequency'], 3)} | "
                   f"{_yes(a['string_stable'])} | {empirical} |")
    out.append("")
    if replay["preset"] != "dynamic":
        out.append("The learned models here are static maps (preset `paper`): they have no dynamics of their own "
                   "to test in a platoon, so only the true classes are checked.")
        return "\n".join(out)
    out += ["Learned `dynamic` models, each vehicle's model driving all followers of the platoon (starting at the "
            "true class's equilibrium gap); a verdict is compared only where both platoons ran:", "",
            "| method | vehicle | class | empirical ratio | string-stable | true class string-stable | verdict matches | followers that collided |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for method, per_v in st["learned"].items():
        for v, e in per_v.items():
            if "not_run" in e:
                out.append(f"| {method} | {v} | {e['class']} | not run: {e['not_run']} | — | "
                           f"{_yes(e['true_string_stable'])} | {_yes(e['matches_true'])} | — |")
                continue
            out.append(f"| {method} | {v} | {e['class']} | {_num(e['amplitude_ratio'])} | {_yes(e['string_stable'])} | "
                       f"{_yes(e['true_string_stable'])} | {_yes(e['matches_true'])} | {e['collided']} of {st['platoon_size']} |")
    return "\n".join(out)
