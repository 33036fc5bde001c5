"""``python -m sim traffic CONFIG``: every run of a network experiment, ``traffic.json`` and its figures.

Runs: a ring with ``[network.sweep]`` runs all humans once (penetration 0), then every
(class, AV count > 0) of the sweep; any other network runs its ``[network]`` as given.
Each run is one SUMO session (:func:`sim.traffic.run.run_network`); with ``jobs`` > 1 they
run in worker processes (libsumo holds one simulation per process).

``results/<exp>/traffic.json``: ``{"experiment", "config_hash", "sim_hash", "seed",
"step_length", "sumo_version", "network": {"kind", "duration", "warmup", "look_ahead",
"speed_mode", "emission_class", "avs", (+ ring: "length", "vehicles", "human")},
"runs": [{"penetration", "class", "metrics": TrafficMetrics, "collisions": [{"time",
"collider", "victim", "collider_is_av"}], "av_segments"}], "speed_std": {class: {AV count:
m/s}}}`` (ring sweeps; the all-human value under every class at 0). SI units; fuel and CO2
in g; floats to 6 significant digits, null for none. Figures in ``results/<exp>/traffic/``:
``time_space.png`` (the ring: every vehicle's position over time, coloured by speed, AVs
marked) and ``speed_std.png`` (speed standard deviation vs AV count, one line per class).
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
from sim.traffic.run import NetworkRun, ring_variant, run_network
from sim.traffic.spec import NetworkSpec


def plan(config: ExperimentConfig) -> list[tuple[int | None, str | None, NetworkSpec]]:
    """(AV count or None, AV class or None, network) of every run, in order."""
    net = config.network
    if net.ring is None or net.sweep is None:
        classes = sorted(set(net.av_classes.values()))
        cls = classes[0] if len(classes) == 1 else None
        return [(net.ring.penetration if net.ring else None, cls, net)]
    out: list[tuple[int | None, str | None, NetworkSpec]] = []
    if 0 in net.sweep.penetration:
        out.append((0, None, ring_variant(config, 0, None)))
    for cls in net.sweep.classes:
        for p in net.sweep.penetration:
            if p > 0:
                out.append((p, cls, ring_variant(config, p, cls)))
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
    records = []
    for run in runs:
        records.append({
            "penetration": run.penetration, "class": run.av_class,
            "metrics": {k: _num(v) for k, v in run.metrics.as_dict().items()},
            "collisions": [{"time": _num(c.time), "collider": c.collider, "victim": c.victim,
                            "collider_is_av": c.collider_is_av} for c in run.collisions],
            "av_segments": len(run.segments)})
    out = {"experiment": config.name, "config_hash": config.config_hash, "sim_hash": config.sim_hash,
           "seed": config.seed, "step_length": config.step_length, "sumo_version": sumo_version(),
           "network": network, "runs": records}
    if net.ring is not None and net.sweep is not None:
        human = next((r.metrics.speed_std for r in runs if r.penetration == 0), None)
        table = {}
        for cls in net.sweep.classes:
            row = {} if human is None else {"0": _num(human)}
            row.update({str(r.penetration): _num(r.metrics.speed_std) for r in runs
                        if r.av_class == cls and r.penetration})
            table[cls] = row
        out["speed_std"] = table
    return out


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
    record = traffic_record(config, runs).get("speed_std")
    if record:
        fig, ax = plt.subplots(figsize=(6, 4))
        for cls, row in record.items():
            xs = sorted(int(p) for p in row)
            ax.plot(xs, [row[str(p)] for p in xs], marker="o", label=cls)
        ax.set_xlabel(f"AVs of {config.network.ring.vehicles} vehicles")
        ax.set_ylabel("speed std after warm-up (m/s)")
        ax.set_title(f"{config.name}: speed standard deviation vs AV count", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        out["speed_std.png"] = png(fig)
    return out


def write_study(folder: Path, config: ExperimentConfig, runs: list[NetworkRun]) -> Path:
    """Write ``folder/traffic.json`` and replace ``folder/traffic/`` (the figures); returns the JSON's path."""
    record = traffic_record(config, runs)
    pngs = figures(config, runs)

    def fill(staging: Path) -> None:
        for name, data in pngs.items():
            (staging / name).write_bytes(data)

    replace_folder(folder / "traffic", fill)
    path = folder / "traffic.json"
    write_atomic(path, json.dumps(record, indent=2, sort_keys=True) + "\n")
    return path
