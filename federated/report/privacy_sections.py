"""The report's privacy section: the guarantee, ε of ``[federated] dp``, and RMSE against ε.

Reads metrics.json's ``"privacy"`` record (written by ``federated.pipelines.privacy_sweep``);
no section when the experiment configures no differential privacy. The gain of a method for
a vehicle is its ``local`` RMSE over the method's RMSE (mean over test scenarios and, for
the sweep, over noise seeds); the 3× target is the issue's knowledge-sharing target.
"""
from __future__ import annotations

import math

import numpy as np

from federated.report.results import ExperimentResults

TARGET_GAIN = 3.0  # × over local (issue 12, exp1's v1_cruise)
TARGET_EPSILON = 8.0  # at δ = 1e-5


def _mean_rmse(per_scenario: dict) -> float:
    return float(np.mean(list(per_scenario.values())))


def _gain(local: dict | None, vehicle: str, rmse: float) -> float | None:
    if local is None or vehicle not in local or rmse <= 0:
        return None
    return _mean_rmse(local[vehicle]) / rmse


def _cell(rmse: float, gain: float | None, std: float | None = None) -> str:
    text = f"{rmse:.3g}" + (f" ± {std:.2g}" if std is not None else "")
    return text + ("" if gain is None else f" ({gain:.2f}×)")


def _sweep_lines(sweep: dict, local: dict | None) -> list[str]:
    levels = sweep["levels"]
    vehicles = sorted(next(iter(sweep["non_private"].values())))
    lines = [
        f"RMSE against ε (δ = {sweep['delta']:g}, S = {sweep['rounds']} rounds, n = {sweep['fleet_size']} vehicles, "
        f"{sweep['repeats']} noise seed(s) per level: mean ± std over seeds, m/s; in brackets the gain over `local`). "
        "Clip norm C: " + "; ".join(f"`{m}` {c:.3g} ({sweep['clip_source'][m]}; update norms p10/median/p90/max "
                                     + "/".join(f"{sweep['update_norms'][m][q]:.3g}" for q in ("p10", "median", "p90", "max")) + ")"
                                     for m, c in sweep["clip"].items()) + ".",
        "",
    ]
    for method in sweep["methods"]:
        lines += [f"`{method}`:", "",
                  "| z | ε (RDP) | ε (exact) | noise std on θ̂ | " + " | ".join(vehicles) + " |",
                  "| --- | --- | --- | --- | " + " | ".join("---" for _ in vehicles) + " |"]
        plain = sweep["non_private"][method]
        lines.append("| none | ∞ | ∞ | 0 | " + " | ".join(
            _cell(_mean_rmse(plain[v]), _gain(local, v, _mean_rmse(plain[v]))) for v in vehicles) + " |")
        for level in levels:
            rmse, std = level["rmse"][method], level["rmse_std"][method]
            noise = next(iter(level["noise_std"].values()))
            lines.append(f"| {level['noise_multiplier']:g} | {level['epsilon']:.3g} | {level['epsilon_exact']:.3g} | {noise:.3g} | "
                         + " | ".join(_cell(_mean_rmse(rmse[v]), _gain(local, v, _mean_rmse(rmse[v])), _mean_rmse(std[v]))
                                      for v in vehicles) + " |")
        lines += [""] + _verdict(method, sweep, local, vehicles) + [""]
    return lines


def _verdict(method: str, sweep: dict, local: dict | None, vehicles: list[str]) -> list[str]:
    """For every vehicle whose non-private gain reaches the target: where the target holds under DP."""
    out = []
    plain = sweep["non_private"][method]
    for v in vehicles:
        g0 = _gain(local, v, _mean_rmse(plain[v]))
        if g0 is None or g0 < TARGET_GAIN:
            continue
        by_eps = sorted(sweep["levels"], key=lambda lv: lv["epsilon"])
        gains = [(lv["epsilon"], _gain(local, v, _mean_rmse(lv["rmse"][method][v])),
                  sum(_gain(local, v, float(np.mean([runs[i] for runs in lv["rmse_runs"][method][v].values()]))) >= TARGET_GAIN
                      for i in range(sweep["repeats"]))) for lv in by_eps]
        holds = [e for e, g, _ in gains if g >= TARGET_GAIN]
        within = [(e, g, k) for e, g, k in gains if e <= TARGET_EPSILON]
        text = f"- `{v}` (non-private gain {g0:.2f}×): "
        if within:
            e, g, k = max(within, key=lambda t: t[0])
            text += (f"at ε = {e:.3g} ≤ {TARGET_EPSILON:g} the mean gain is {g:.2f}× "
                     f"({'meets' if g >= TARGET_GAIN else 'misses'} the {TARGET_GAIN:g}× target"
                     f"{'' if g >= TARGET_GAIN else f' by a factor {TARGET_GAIN / g:.3g} in RMSE'}; "
                     f"{k} of {sweep['repeats']} noise seeds reach it); ")
        else:
            text += f"no level has ε ≤ {TARGET_EPSILON:g}; "
        text += (f"the target holds on average from ε = {min(holds):.3g} up" if holds
                 else f"the target holds at no swept ε (largest swept ε = {by_eps[-1]['epsilon']:.3g})") + "."
        private = [lv for lv in sweep["levels"] if lv["epsilon"] <= TARGET_EPSILON]
        good = [lv for lv in sweep["levels"] if _gain(local, v, _mean_rmse(lv["rmse"][method][v])) >= TARGET_GAIN]
        if private and good and not any(lv in good for lv in private):
            # noise on θ̂ is z·C/n: n vehicles with updates of this size bring the ε ≤ 8 level's
            # noise down to the largest noise at which the target held
            z = min(lv["noise_multiplier"] for lv in private)  # the largest ε ≤ 8
            sigma = max(next(iter(lv["noise_std"].values())) for lv in good)
            clip = next(iter(sweep["clip"].values()))
            text += (f" Noise on θ̂ is z·C/n: at z = {z:g} it falls to {sigma:.3g} (the largest noise at which the "
                     f"target held here) with n ≈ {math.ceil(z * clip / sigma)} vehicles of similar updates, "
                     f"not {sweep['fleet_size']}.")
        out.append(text)
    return out


def section_privacy(results: ExperimentResults) -> str | None:
    """Differential privacy: guarantee, accountant, ε of the run, RMSE against ε."""
    privacy = results.metrics.get("privacy")
    if not privacy:
        return None
    lines = ["## Differential privacy", "",
             f"- Guarantee: {privacy['guarantee'].rstrip('.')}.",
             f"- Mechanism: {privacy['mechanism']}.",
             f"- Accountant: {privacy['accountant']}; 'exact' is the tight value for S composed Gaussian releases "
             "(analytic Gaussian mechanism, mu = sqrt(S)/z), a lower bound the RDP number stays above.", ""]
    if "dp" in privacy:
        dp = privacy["dp"]
        lines += [f"This run's federated methods are private: C = {dp['clip']:g}, z = {dp['noise_multiplier']:g}, "
                  f"S = {dp['rounds']}, n = {dp['fleet_size']}: (ε, δ) = ({dp['epsilon']:.3g}, {dp['delta']:g}) "
                  f"(exact {dp['epsilon_exact']:.3g}); noise std on θ̂ per round z·C/n = {dp['noise_std']:.3g}.", ""]
    if "sweep" in privacy:
        lines += _sweep_lines(privacy["sweep"], results.metrics.get("rmse", {}).get("local"))
        lines.append("The clip norm is a training-side quantity of this fleet's own non-private run: in a deployment it "
                     "must be fixed in advance (a pilot fleet, or private quantile estimation), or it leaks. With few "
                     "vehicles and every one in every round there is no amplification by sampling and the noise on the "
                     "average is z·C/n: a fleet of n vehicles pays n times less noise than three.")
    return "\n".join(lines).rstrip()
