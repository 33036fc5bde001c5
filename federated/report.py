"""results/<exp>/report.md, assembled from sections.

``write_report(exp_dir)`` renders every section in :data:`SECTIONS` order from the files
in ``exp_dir`` and writes report.md atomically. A section is a function
``(exp_dir: Path, metrics: dict) -> str | None`` (markdown, or None to skip). The built-in
sections read metrics.json; another module adds its own with :func:`register_section`
(e.g. the replay's sections from replay.json). When ``replay.json`` exists,
``write_report`` imports ``federated.replay`` first so that its sections are registered
even when the report is rebuilt by ``make train``.
"""
from __future__ import annotations

import importlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

Section = Callable[[Path, dict], "str | None"]
SECTIONS: list[tuple[str, Section]] = []

# The paper's Table 1 (Exp. 2, speed RMSE m/s)
PAPER_EXP2 = {"pooled": {"aggressive": 0.53, "passive": 2.46}, "personalized": {"aggressive": 0.12, "passive": 0.22}}
METHOD_ORDER = ("local", "local_mean", "pooled", "pooled_mean", "federated", "federated_mean", "personalized", "personalized_mean")


def register_section(name: str, fn: Section, after: str | None = None) -> None:
    """Add (or replace) a section; ``after`` places it after a named one (default: at the end)."""
    global SECTIONS
    SECTIONS = [(n, f) for n, f in SECTIONS if n != name]
    if after is None:
        SECTIONS.append((name, fn))
        return
    idx = next((i for i, (n, _) in enumerate(SECTIONS) if n == after), len(SECTIONS) - 1)
    SECTIONS.insert(idx + 1, (name, fn))


def _methods(metrics: dict) -> list[str]:
    present = list(metrics.get("rmse", {}))
    return [m for m in METHOD_ORDER if m in present] + sorted(m for m in present if m not in METHOD_ORDER)


def _scenarios(metrics: dict) -> list[str]:
    return sorted({s for per_v in metrics.get("rmse", {}).values() for per_s in per_v.values() for s in per_s})


def _vehicles(metrics: dict) -> list[str]:
    return list(metrics.get("settings", {}).get("vehicles", {}))


def _fmt(x) -> str:
    if x is None:
        return "—"
    return f"{x:.3f}" if abs(x) >= 0.01 or x == 0 else f"{x:.1e}"


def section_header(exp_dir: Path, metrics: dict) -> str:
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
        "",
        "| vehicle | class | trains on | tested on | N_v |",
        "| --- | --- | --- | --- | --- |",
    ]
    for v, spec in s["vehicles"].items():
        lines.append(f"| {v} | {spec['class']} | {', '.join(spec['train'])} | {', '.join(spec['test'])} | "
                     f"{metrics['num_examples'].get(v, '')} |")
    return "\n".join(lines)


def section_rmse(exp_dir: Path, metrics: dict) -> str:
    dynamic = metrics["settings"]["features"]["target"] == "next_accel"
    how = ("open-loop rollout along the recorded leader (own speed and gap fed back)" if dynamic
           else "static prediction at every recorded leader speed")
    out = ["## Speed RMSE (m/s) on the test scenarios", "", f"Scored by {how}.", ""]
    vehicles = _vehicles(metrics)
    for scenario in _scenarios(metrics):
        out += [f"### {scenario}", "", "| method | " + " | ".join(vehicles) + " |", "| --- |" + " --- |" * len(vehicles)]
        for m in _methods(metrics):
            row = [_fmt(metrics["rmse"][m].get(v, {}).get(scenario)) for v in vehicles]
            out.append(f"| {m} | " + " | ".join(row) + " |")
        out.append("")
    return "\n".join(out).rstrip()


def section_paper(exp_dir: Path, metrics: dict) -> str | None:
    """Exp. 2 beside the paper's Table 1 (vehicles of class aggressive/passive)."""
    classes = {v: spec["class"] for v, spec in metrics["settings"]["vehicles"].items()}
    if not {"aggressive", "passive"} <= set(classes.values()):
        return None
    out = ["## Beside the paper (Table 1, Exp. 2)", "", "| method | aggressive | passive | paper aggressive | paper passive |",
           "| --- | --- | --- | --- | --- |"]
    for m in _methods(metrics):
        kind = "pooled" if m.startswith("pooled") else "personalized" if m.startswith("personalized") else None
        vals = []
        for cls in ("aggressive", "passive"):
            scores = [s for v, c in classes.items() if c == cls for s in metrics["rmse"][m].get(v, {}).values()]
            vals.append(sum(scores) / len(scores) if scores else None)
        paper = PAPER_EXP2.get(kind, {}) if kind else {}
        out.append(f"| {m} | {_fmt(vals[0])} | {_fmt(vals[1])} | {_fmt(paper.get('aggressive'))} | {_fmt(paper.get('passive'))} |")
    return "\n".join(out)


def section_rounds(exp_dir: Path, metrics: dict) -> str | None:
    rounds = metrics.get("rounds") or {}
    if not rounds:
        return None
    out = ["## Federation rounds", "", "Global loss Σ α_v L_v(θ̂) at the start of each round (scaled NLL, standardised units).", ""]
    for method, hist in rounds.items():
        losses = [h["global_loss"] for h in hist]
        shown = ", ".join(f"{x:.3f}" for x in losses[:: max(1, len(losses) // 10)])
        problems = [f"round {h['round']}: missing {h['missing']} rejected {h['rejected']}" for h in hist if h["missing"] or h["rejected"]]
        out.append(f"- `{method}`: {shown} (last {losses[-1]:.3f})" + ("; " + "; ".join(problems) if problems else ""))
    params = metrics.get("global_params") or {}
    for method, p in params.items():
        out.append(f"- `{method}` θ̂: " + ", ".join(f"{k} = {v}" for k, v in sorted(p.items())))
    return "\n".join(out)


def section_figures(exp_dir: Path, metrics: dict) -> str | None:
    figs = sorted((exp_dir / "figures").glob("*.png")) if (exp_dir / "figures").is_dir() else []
    if not figs:
        return None
    return "\n".join(["## Figures", ""] + [f"![{p.stem}](figures/{p.name})" for p in figs])


for _name, _fn in (("header", section_header), ("rmse", section_rmse), ("paper", section_paper),
                   ("rounds", section_rounds), ("figures", section_figures)):
    register_section(_name, _fn)


def render_report(exp_dir: Path) -> str:
    exp_dir = Path(exp_dir)
    metrics = json.loads((exp_dir / "metrics.json").read_text())
    if (exp_dir / "replay.json").exists():
        try:
            importlib.import_module("federated.replay")
        except ImportError:
            pass
    parts = [text for _, fn in SECTIONS if (text := fn(exp_dir, metrics))]
    return "\n\n".join(parts) + "\n"


def write_report(exp_dir: Path) -> Path:
    """Render report.md from the files in ``exp_dir`` and write it atomically."""
    exp_dir = Path(exp_dir)
    text = render_report(exp_dir)
    path = exp_dir / "report.md"
    fd, tmp = tempfile.mkstemp(dir=exp_dir, prefix=".report.md.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
