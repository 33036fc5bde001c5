"""report.md sections from metrics.json: settings, RMSE tables, the paper's numbers, checks of its claims, rounds, figures."""
from __future__ import annotations

from federated.report.results import ExperimentResults
from federated.report.roles import ReportMethods, Role, methods_of
from federated.report.ties import RULE, at_most

# The paper's Table 1 (Exp. 2, speed RMSE m/s), of its GP's pooled and personalized methods
PAPER_EXP2 = {Role.POOLED: {"aggressive": 0.53, "passive": 2.46},
              Role.PERSONALIZED: {"aggressive": 0.12, "passive": 0.22}}


NOTHING_SCORED = "No test scenarios (`test = []`): the models were trained, nothing was scored."


def _methods(metrics: dict) -> list[str]:
    return methods_of(metrics).order(metrics.get("rmse", {}))


def _scenarios(metrics: dict) -> list[str]:
    return sorted({s for per_v in metrics.get("rmse", {}).values() for per_s in per_v.values() for s in per_s})


def _vehicles(metrics: dict) -> list[str]:
    return list(metrics.get("settings", {}).get("vehicles", {}))


def _fmt(x) -> str:
    if x is None:
        return "—"
    return f"{x:.3f}" if abs(x) >= 0.01 or x == 0 else f"{x:.1e}"


def section_header(results: ExperimentResults) -> str:
    metrics = results.metrics
    s = metrics["settings"]
    f, m = s["federated"], s["model"]
    feats = s["features"]
    lines = [
        f"# {metrics['experiment']}: driver models with knowledge sharing and personalization",
        "",
        f"Preset `{feats['preset']}`: x = ({', '.join(feats['inputs'])}), y = {feats['target']}; "
        f"fixed physical standardisation (centers {feats['centers']}, scales {feats['scales']}).",
        f"Algorithm 1: S = {f['rounds']} rounds × U = {f['local_steps']} local steps, batch b = {f['batch_size']}, "
        f"{f['optimizer']} η = {f['lr']}; personalization (Eq. 8, + sign) ω = {f['omega']}, "
        f"{f['personalization_steps']} steps; seed {f['seed']}; runner `{f['runner']}`; "
        f"predictions condition on ≤ {m['cond_cap']} points.",
        f"Averaged parameters: {s['averaged']}.",
        f"Comparing methods throughout this report: {RULE}.",
        "",
        "| vehicle | class | trains on | tested on | N_v |",
        "| --- | --- | --- | --- | --- |",
    ]
    for v, spec in s["vehicles"].items():
        lines.append(f"| {v} | {spec['class']} | {', '.join(spec['train'])} | {', '.join(spec['test'])} | "
                     f"{metrics['num_examples'].get(v, '')} |")
    return "\n".join(lines)


def section_rmse(results: ExperimentResults) -> str:
    metrics = results.metrics
    dynamic = metrics["settings"]["features"]["target"] == "next_accel"
    how = ("open-loop rollout along the recorded leader (own speed and gap fed back)" if dynamic
           else "static prediction at every recorded leader speed")
    if not _scenarios(metrics):
        return "\n".join(["## Speed RMSE (m/s) on the test scenarios", "", NOTHING_SCORED])
    out = ["## Speed RMSE (m/s) on the test scenarios", "", f"Scored by {how}.", ""]
    vehicles = _vehicles(metrics)
    for scenario in _scenarios(metrics):
        out += [f"### {scenario}", "", "| method | " + " | ".join(vehicles) + " |", "| --- |" + " --- |" * len(vehicles)]
        for m in _methods(metrics):
            row = [_fmt(metrics["rmse"][m].get(v, {}).get(scenario)) for v in vehicles]
            out.append(f"| {m} | " + " | ".join(row) + " |")
        out.append("")
    return "\n".join(out).rstrip()


def section_paper(results: ExperimentResults) -> str | None:
    """Exp. 2 beside the paper's Table 1 (vehicles of class aggressive/passive).

    The paper scores on the oscillation it trained on: that scenario if present, else the first.
    """
    metrics = results.metrics
    classes = {v: spec["class"] for v, spec in metrics["settings"]["vehicles"].items()}
    scenarios = _scenarios(metrics)
    if not {"aggressive", "passive"} <= set(classes.values()) or not scenarios:
        return None
    scenario = "oscillation" if "oscillation" in scenarios else scenarios[0]
    out = ["## Beside the paper (Table 1, Exp. 2)", "",
           f"Speed RMSE (m/s) on `{scenario}` (the paper scores on its training oscillation).", "",
           "| method | aggressive | passive | paper aggressive | paper passive |",
           "| --- | --- | --- | --- | --- |"]
    methods = results.methods
    for m in methods.order(metrics.get("rmse", {})):
        paper = PAPER_EXP2.get(methods.role(m), {}) if methods.family(m) == methods.paper_family else {}
        vals = []
        for cls in ("aggressive", "passive"):
            scores = [metrics["rmse"][m][v][scenario] for v, c in classes.items() if c == cls and scenario in metrics["rmse"][m].get(v, {})]
            vals.append(sum(scores) / len(scores) if scores else None)
        out.append(f"| {m} | {_fmt(vals[0])} | {_fmt(vals[1])} | {_fmt(paper.get('aggressive'))} | {_fmt(paper.get('passive'))} |")
    return "\n".join(out)


def _sharing_methods(methods: ReportMethods, present) -> list[str]:
    """The paper family's federated and personalized methods of ``present``: per local method (table order),
    those it is the local of, the federated before the personalized."""
    ours = [m for m in methods.order(present) if methods.family(m) == methods.paper_family]
    locals_ = methods.having(methods.specs, Role.LOCAL, methods.paper_family) + [None]  # trained or not
    out = []
    for local in locals_:
        for role in (Role.FEDERATED, Role.PERSONALIZED):
            out += [m for m in methods.having(ours, role) if methods.of(m, Role.LOCAL) == local]
    return out


def _exp1_targets(metrics: dict) -> list[str]:
    """Exp. 1: with sharing, every vehicle ≤ the paper's local RMSE; the cruise vehicle ≥ 3× lower."""
    rmse = metrics["rmse"]
    methods = methods_of(metrics)
    local = methods.reference_local(rmse)
    if local is None:
        return []
    scenario = "oscillation"
    vehicles = [v for v in _vehicles(metrics) if scenario in rmse[local].get(v, {})]
    cruise = next((v for v in vehicles if "cruise" in v), None)
    out = [f"| method | every vehicle ≤ its `{local}` | v1_cruise: {local} / method | holds |",
           "| --- | --- | --- | --- |"]
    for m in _sharing_methods(methods, rmse):
        worse = [v for v in vehicles if not at_most(rmse[m][v][scenario], rmse[local][v][scenario])]
        ratio = rmse[local][cruise][scenario] / max(rmse[m][cruise][scenario], 1e-12) if cruise else None
        met = not worse and (ratio is None or ratio >= 3.0)
        out.append(f"| {m} | {'yes' if not worse else 'no: ' + ', '.join(worse)} | "
                   f"{'—' if ratio is None else f'{ratio:.3g}×'} | {'**yes**' if met else 'no'} |")
    return [f"Test scenario `{scenario}`. The paper's claim for Exp. 1, checked: with sharing every vehicle is at most "
            f"its `{local}` RMSE (or tied with it), and the cruise-only `v1_cruise` is ≥ 3× lower (it learns the "
            "oscillation from the others).", ""] + out


def _exp2_targets(metrics: dict) -> list[str]:
    """Exp. 2: the paper family's personalized ≤ 0.12 / 0.22 m/s; its best pooled ≥ 2× personalized for both
    classes."""
    rmse = metrics["rmse"]
    methods = methods_of(metrics)
    classes = {v: spec["class"] for v, spec in metrics["settings"]["vehicles"].items()}
    agg = [v for v, c in classes.items() if c == "aggressive"]
    pas = [v for v, c in classes.items() if c == "passive"]
    if not agg or not pas:
        return []
    limits = PAPER_EXP2[Role.PERSONALIZED]
    present = methods.order(rmse)
    pooled = methods.having(present, Role.POOLED, methods.paper_family)
    personalized = methods.having(present, Role.PERSONALIZED, methods.paper_family)
    if not personalized:
        return []
    out = [f"The paper's claim for Exp. 2 (Table 1), checked: `{personalized[0]}*` ≤ 0.12 (aggressive) and ≤ 0.22 m/s "
           f"(passive), and the better of {'/'.join(f'`{q}`' for q in pooled)} ≥ 2× the personalized RMSE for both "
           "classes.", "",
           "| scenario | method | aggressive | passive | ≤ paper | best pooled / method (agg, pas) | pooled ≥ 2× | holds |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for scenario in _scenarios(metrics):
        for m in personalized:
            if not pooled:
                continue
            a = max(rmse[m][v][scenario] for v in agg)
            p = max(rmse[m][v][scenario] for v in pas)
            pa = min(rmse[q][v][scenario] for q in pooled for v in agg)
            pp = min(rmse[q][v][scenario] for q in pooled for v in pas)
            below = a <= limits["aggressive"] and p <= limits["passive"]
            ra, rp = pa / max(a, 1e-12), pp / max(p, 1e-12)
            twice = ra >= 2.0 and rp >= 2.0
            out.append(f"| {scenario} | {m} | {_fmt(a)} | {_fmt(p)} | {'yes' if below else 'no'} | "
                       f"{ra:.3g}×, {rp:.3g}× | {'yes' if twice else 'no'} | {'**yes**' if below and twice else 'no'} |")
    return out


def paper_claims(metrics: dict) -> str | None:
    """The paper's experiment whose claims the config asks the report to check (``[report] paper_claims``)."""
    return (metrics.get("settings", {}).get("report") or {}).get("paper_claims")


def section_targets(results: ExperimentResults) -> str | None:
    """The paper's claims for Exp. 1 / Exp. 2, checked on this experiment's metrics (``[report] paper_claims``)."""
    metrics = results.metrics
    if not _scenarios(metrics):
        return None
    claims = paper_claims(metrics)
    lines = (_exp1_targets(metrics) if claims == "knowledge_sharing" else
             _exp2_targets(metrics) if claims == "heterogeneity" else [])
    if not lines:
        return None
    return "\n".join(["## Checks against the paper's claims", ""] + lines)


def section_findings(results: ExperimentResults) -> str:
    """What transfers and why, in words (the same for every experiment of a preset)."""
    metrics = results.metrics
    feats = metrics["settings"]["features"]
    dynamic = feats["target"] == "next_accel"
    lines = [
        "## Which sharing transfers knowledge, and why",
        "",
        "- `federated`/`personalized` are the paper's literal method: a zero-mean GP whose only shared "
        "parameters are (σ_o, l, σ_ε). Predictions still condition on the vehicle's own data, so away from "
        "it they revert to the prior mean. Sharing hyperparameters can change how far a vehicle's own "
        "data reach, but it cannot tell a cruise-only vehicle what happens in a deceleration.",
        "- `federated_mean`/`personalized_mean` also share the weights of a linear prior mean "
        "m(x) = w₀ + wᵀx (in the fixed physical standardisation all vehicles use). These weights encode "
        "the function itself, so a vehicle inherits the slope learned by vehicles that saw other "
        "manoeuvres, and its GP models the residual locally. "
        + ("For the dynamic preset the unsaturated ACC law is linear in (gap, Δv, v), so the shared mean "
           "can carry the whole law." if dynamic else "For the paper preset the mean learns speed ≈ leader speed."),
        "- `pooled` trains one model on everyone's raw data (the comparison the paper argues against); "
        "it conditions on a capped, evenly spaced subset of the pooled data.",
    ]
    if paper_claims(metrics) == "heterogeneity":
        if not dynamic:
            lines.append("- Paper preset in Exp. 2: a static map from leader speed to own speed cannot represent "
                         "the passive AV's lag (its speed at a given leader speed differs between the "
                         "deceleration and the acceleration), so every model, personalized or not, keeps an error "
                         "near 1.3 m/s for it. The paper's 0.22 m/s is not reachable with this input.")
        elif "gap" in feats["inputs"]:
            lines.append("- With the gap as an input the two classes occupy different regions of the input "
                         "space (time gaps 0.5 s vs 2.5 s), so a flexible pooled GP can fit both laws on the "
                         "training wave; pooling only fails where it must extrapolate (the holdout wave). "
                         "See the `nogap` variant for inputs that do not reveal the class.")
        else:
            lines.append("- Without the gap nothing in the input reveals the class, as with the paper's "
                         "leader-speed input: a pooled model must average two different laws, while each "
                         "personalized model learns its own.")
    if dynamic and "recorded" not in metrics:
        lines.append("- Simulated data are noise-free and the law is linear: RMSEs of 1e-5 m/s mean the model "
                     "reproduces the controller to numerical precision, not that the differences between such "
                     "small numbers matter.")
    return "\n".join(lines)


def section_rounds(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    rounds = metrics.get("rounds") or {}
    if not rounds:
        return None
    out = ["## Federation rounds", "", "Global loss Σ α_v L_v(θ̂) at the start of each round (scaled NLL, standardised units).", ""]
    for method, hist in rounds.items():
        losses = [h["global_loss"] for h in hist]
        shown = ", ".join(f"{x:.3f}" for x in losses[:: max(1, len(losses) // 10)])
        problems = [f"round {h['round']}: missing {h['missing']} rejected {h['rejected']}" for h in hist if h["missing"] or h["rejected"]]
        out.append(f"- `{method}`: {shown} (last {losses[-1]:.3f})" + ("; " + "; ".join(problems) if problems else ""))
        if losses[-1] > losses[0]:
            out.append(f"  The global loss of `{method}` ends above its start: under heterogeneous vehicles the "
                       "average of locally trained parameters is a compromise that fits neither (client drift; "
                       "with local Adam each vehicle's pull is normalised, so the average balances directions, not "
                       "loss magnitudes). Personalization is what recovers each vehicle.")
    params = metrics.get("global_params") or {}
    for method, p in params.items():
        out.append(f"- `{method}` θ̂: " + ", ".join(f"{k} = {v}" for k, v in sorted(p.items())))
    return "\n".join(out)


def section_figures(results: ExperimentResults) -> str | None:
    figs = results.figures()
    if not figs:
        return None
    return "\n".join(["## Figures", ""] + [f"![{p.stem}](figures/{p.name})" for p in figs])
