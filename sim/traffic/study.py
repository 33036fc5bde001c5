"""``python -m sim traffic CONFIG``: every run of a network experiment, ``traffic.json`` and its figures.

Runs: a network with ``[network.sweep]`` (a ring: AV counts; a ``[network.mix]``: AV
percents) runs all humans once (penetration 0), then every (class, penetration > 0) of the
sweep; any other network runs its ``[network]`` as given.
Each run is one SUMO session (:func:`sim.traffic.run.run_network`); with ``jobs`` > 1 they
run in worker processes (libsumo holds one simulation per process).

``results/<exp>/traffic.json``: ``{"experiment", "config_hash", "sim_hash", "seed",
"step_length", "sumo_version", "network": {"kind", "duration", "warmup", "look_ahead",
"speed_mode", "emission_class", "avs", (+ ring: "length", "vehicles", "human", "jitter"; a
user network: "source" = its file's name; mix: "mix_vtype"; ring or mix: "penetration_unit" = "vehicles" | "percent"; "detector")},
"runs": [{"penetration", "class", "metrics": TrafficMetrics, "collisions": [{"time",
"collider", "victim", "collider_is_av"}], "av_segments"}], "speed_std": {class:
{penetration: m/s}}, "mean_speed": {...}}`` (the last two for a sweep; the all-human value
under every class at 0). SI units; fuel and CO2
in g; floats to 6 significant digits, null for none. Figures in ``results/<exp>/traffic/``:
``time_space.png`` (the ring: every vehicle's position over time, coloured by speed, AVs
marked) and, for a sweep, ``penetration.png`` (mean speed and speed standard deviation vs
penetration, one line per class). ``traffic.md``: the same runs as tables.
"""
from __future__ import annotations

import json
import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from sim.base.atomic import replace_folder, write_atomic
from sim.config.experiment import ExperimentConfig
from sim.datasets.pairs import sumo_version
from sim.traffic.run import NetworkRun, network_variant, run_network
from sim.traffic.spec import NetworkSpec


def plan(config: ExperimentConfig) -> list[tuple[int | None, str | None, NetworkSpec]]:
    """(AV count or None, AV class or None, network) of every run, in order."""
    net = config.network
    if net.sweep is None:
        classes = sorted(set(net.av_classes.values()))
        cls = classes[0] if len(classes) == 1 else None
        return [(net.penetration, cls, net)]
    out: list[tuple[int | None, str | None, NetworkSpec]] = []
    if 0 in net.sweep.penetration:
        out.append((0, None, network_variant(config, 0, None)))
    for cls in net.sweep.classes:
        for p in net.sweep.penetration:
            if p > 0:
                out.append((p, cls, network_variant(config, p, cls)))
    return out


def _one(args) -> NetworkRun:
    config, network = args
    return run_network(config, network=network)


def run_study(config: ExperimentConfig, jobs: int = 1, on_done=None) -> list[NetworkRun]:
    """Every run of :func:`plan`, in its order; ``on_done(run)`` after each."""
    tasks = [(config, net) for _, _, net in plan(config)]
    if jobs <= 1 or len(tasks) == 1:
        out = []
        for task in tasks:
            out.append(_one(task))
            if on_done is not None:
                on_done(out[-1])
        return out
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_one, t) for t in tasks]
        out = []
        for f in futures:
            out.append(f.result())
            if on_done is not None:
                on_done(out[-1])
        return out


def _num(x):
    """6 significant digits; None for None / inf / NaN; ints unchanged."""
    if x is None or isinstance(x, bool) or isinstance(x, int):
        return x
    x = float(x)
    if not math.isfinite(x):
        return None
    return float(f"{x:.6g}")


def traffic_record(config: ExperimentConfig, runs: list[NetworkRun]) -> dict:
    net = config.network
    kind = "ring" if net.ring else ("sumocfg" if net.sumocfg else "net")
    network = {"kind": kind, "duration": net.duration, "warmup": net.warmup, "look_ahead": net.look_ahead,
               "speed_mode": net.speed_mode, "emission_class": net.emission_class, "avs": dict(net.avs)}
    if net.ring:
        network.update(length=net.ring.length, vehicles=net.ring.vehicles, human=net.ring.human,
                       jitter=net.ring.jitter)
    if net.mix:
        network.update(mix_vtype=net.mix.vtype)
    if net.sumocfg or net.net:
        network.update(source=(net.sumocfg or net.net).name)
    if net.penetration_unit:
        network.update(penetration_unit=net.penetration_unit)
    if net.detector:
        network.update(detector=list(net.detector))
    records = []
    for run in runs:
        records.append({
            "penetration": run.penetration, "class": run.av_class,
            "metrics": {k: _num(v) for k, v in run.metrics.as_dict().items()},
            "collisions": [{"time": _num(c.time), "collider": c.vehicle, "victim": c.leader,
                            "collider_is_av": c.vehicle in run.avs} for c in run.collisions],
            "av_segments": len(run.segments)})
    out = {"experiment": config.name, "config_hash": config.config_hash, "sim_hash": config.sim_hash,
           "seed": config.seed, "step_length": config.step_length, "sumo_version": sumo_version(),
           "network": network, "runs": records}
    if net.sweep is not None:
        for metric in SWEPT:
            table = by_penetration(config, runs, metric)
            if table:
                out[metric] = table
    return out


SWEPT = ("speed_std", "mean_speed")  # the metrics traffic.json also holds as {class: {penetration: value}}


def by_penetration(config: ExperimentConfig, runs: list[NetworkRun], metric: str) -> dict[str, dict[str, object]]:
    """{class: {penetration: metric}} of a sweep, the all-human run's value under every class at 0."""
    human = next((getattr(r.metrics, metric) for r in runs if r.penetration == 0), None)
    table = {}
    for cls in config.network.sweep.classes:
        row = {} if human is None else {"0": _num(human)}
        row.update({str(r.penetration): _num(getattr(r.metrics, metric)) for r in runs
                    if r.av_class == cls and r.penetration})
        table[cls] = row
    return table


def figures(config: ExperimentConfig, runs: list[NetworkRun]) -> dict[str, bytes]:
    """{file name: PNG bytes}: the ring's time-space diagrams and speed std vs AV count."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out: dict[str, bytes] = {}

    def png(fig) -> bytes:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        return buf.getvalue()

    traced = [r for r in runs if r.trace is not None]
    if traced:
        # all humans, then each class at its largest AV count below all-AV (mixed traffic), else all-AV
        chosen = [r for r in traced if r.penetration == 0][:1]
        for cls in dict.fromkeys(r.av_class for r in traced if r.av_class):
            mine = sorted((r for r in traced if r.av_class == cls), key=lambda r: r.penetration)
            mixed = [r for r in mine if r.penetration < r.trace.position.shape[1]]
            chosen.append((mixed or mine)[-1])
        fig, axes = plt.subplots(len(chosen), 1, figsize=(9, 2.6 * len(chosen)), sharex=True, squeeze=False)
        vmax = max(float(r.trace.speed.max()) for r in chosen) or 1.0
        for ax, run in zip(axes[:, 0], chosen):
            tr = run.trace
            t = np.repeat(tr.time[:, None], tr.position.shape[1], axis=1)
            sc = ax.scatter(t[:, ~tr.is_av].ravel(), tr.position[:, ~tr.is_av].ravel(), c=tr.speed[:, ~tr.is_av].ravel(),
                            s=1.0, cmap="viridis", vmin=0, vmax=vmax, linewidths=0)
            if tr.is_av.any():
                ax.scatter(t[:, tr.is_av].ravel(), tr.position[:, tr.is_av].ravel(), c="red", s=1.0, linewidths=0)
            ax.axvline(run.warmup, color="k", lw=0.8, ls="--")
            label = "all human" if not run.penetration else f"{run.penetration} AVs ({run.av_class}, red)"
            ax.set_title(f"{label}: speed std {run.metrics.speed_std:.2f} m/s after warm-up", fontsize=9)
            ax.set_ylabel("ring position (m)")
        axes[-1, 0].set_xlabel("time (s)")
        fig.colorbar(sc, ax=axes[:, 0].tolist(), label="speed (m/s)")
        out["time_space.png"] = png(fig)
    net = config.network
    if net.sweep is not None:
        unit = f"AVs of {net.ring.vehicles} vehicles" if net.ring else f"AVs (% of vType {net.mix.vtype})"
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, metric, label in zip(axes, ("mean_speed", "speed_std"), ("mean speed", "speed std")):
            for cls, row in by_penetration(config, runs, metric).items():
                xs = sorted(int(p) for p in row)
                ax.plot(xs, [row[str(p)] for p in xs], marker="o", label=cls)
            ax.set_xlabel(unit)
            ax.set_ylabel(f"{label} after warm-up (m/s)")
            ax.grid(alpha=0.3)
        axes[0].legend()
        fig.suptitle(f"{config.name}: speed vs AV penetration", fontsize=10)
        fig.tight_layout()
        out["penetration.png"] = png(fig)
    return out


TABLE_COLUMNS = (("mean_speed", "mean speed m/s", ".2f"), ("speed_std", "speed std m/s", ".2f"),
                 ("throughput", "throughput veh/h", ".0f"), ("fuel_per_km", "fuel g/km", ".1f"),
                 ("co2_per_km", "CO2 g/km", ".0f"), ("collisions", "collisions", "d"),
                 ("av_collisions", "by AVs", "d"), ("min_ttc", "min TTC s", ".2f"),
                 ("leader_changes", "leader changes", "d"), ("teleports", "teleports", "d"))


def _cell(value, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def traffic_table(record: dict) -> list[str]:
    """A traffic.json's runs as markdown table lines: one row per run (all human first, then by class and penetration)."""
    unit = {"vehicles": "AVs", "percent": "AVs %"}.get(record["network"].get("penetration_unit"), "AVs")
    lines = ["| AV class | " + unit + " | " + " | ".join(h for _, h, _ in TABLE_COLUMNS) + " |",
             "| --- | ---: | " + " | ".join("---:" for _ in TABLE_COLUMNS) + " |"]
    for run in record["runs"]:
        m = run["metrics"]
        who = run["class"] or ("human" if not run["penetration"] else "mixed")
        count = str(m["avs"]) if run["penetration"] is None else str(run["penetration"])
        lines.append(f"| {who} | {count} | " + " | ".join(_cell(m[k], f) for k, _, f in TABLE_COLUMNS) + " |")
    return lines


def describe_network(record: dict) -> str:
    """One sentence: the network, its run length and warm-up (from a traffic.json)."""
    net = record["network"]
    if net["kind"] == "ring":
        where = f"a {net['length']:g} m single-lane ring, {net['vehicles']} vehicles (humans: `{net['human']}`)"
    else:
        where = f"`{net.get('source', net['kind'])}`"
        if net.get("mix_vtype"):
            where += f", a share of vType `{net['mix_vtype']}` switched to AVs as they depart"
    return (f"{where}; {net['duration']:g} s simulated at {record['step_length']:g} s steps, metrics after a "
            f"{net['warmup']:g} s warm-up.")


def traffic_markdown(record: dict, figure_names: list[str]) -> str:
    """``traffic.md``: the network, the table of every run, the figures."""
    lines = [f"# {record['experiment']}: traffic", "", describe_network(record)
             + " Metrics: sim.traffic.run.TrafficMetrics (docs/networks.md).", "", *traffic_table(record), ""]
    lines += [f"![{name}](traffic/{name})" for name in figure_names]
    return "\n".join(lines) + "\n"


def write_study(folder: Path, config: ExperimentConfig, runs: list[NetworkRun]) -> Path:
    """Write ``folder/traffic.json``, ``folder/traffic.md`` and replace ``folder/traffic/`` (the figures);
    returns the JSON's path."""
    record = traffic_record(config, runs)
    pngs = figures(config, runs)

    def fill(staging: Path) -> None:
        for name, data in pngs.items():
            (staging / name).write_bytes(data)

    replace_folder(folder / "traffic", fill)
    write_atomic(folder / "traffic.md", traffic_markdown(record, sorted(pngs)))
    path = folder / "traffic.json"
    write_atomic(path, json.dumps(record, indent=2, sort_keys=True) + "\n")
    return path
