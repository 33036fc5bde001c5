"""The SUMO network: one straight single-lane road, built by netconvert and cached.

The road is keyed by its length, rounded up to a multiple of ``LENGTH_QUANTUM`` so that
nearby lengths share one file: ``$DRIVEFED_CACHE`` (default ``.cache``)
``/sumo/road_<L>m.net.xml``. A build goes to a temp file and is renamed into place, so
concurrent builders and interrupted builds never leave a partial network.
"""
from __future__ import annotations

import math
import os
import subprocess
import tempfile
from pathlib import Path

import sumo

from sim.config.specs import LANE_SPEED  # the road's speed limit, which a config's profiles are checked against

EDGE_ID = "road"
LANE_ID = "road_0"
LENGTH_QUANTUM = 500.0  # m
ROAD_SPACING = 20.0  # m between the parallel roads of roads_network (they share no node, so never interact)


class NetworkError(RuntimeError):
    """netconvert is missing or failed."""


def sumo_binary(name: str) -> str:
    """Path of a SUMO executable (``sumo``, ``sumo-gui``, ``netconvert``) of the eclipse-sumo package."""
    path = Path(sumo.SUMO_HOME) / "bin" / name
    if not path.exists():
        raise NetworkError(f"SUMO executable {name!r} not found at {path} (is eclipse-sumo installed?)")
    return str(path)


def cache_dir() -> Path:
    return Path(os.environ.get("DRIVEFED_CACHE", ".cache")) / "sumo"


def road_length_for(distance: float) -> float:
    """Road length (m) for a run that needs ``distance`` m of road, rounded up to the quantum."""
    return max(LENGTH_QUANTUM, math.ceil(distance / LENGTH_QUANTUM) * LENGTH_QUANTUM)


def road_network(length: float) -> Path:
    """Path of a cached single-lane road of ``length`` m (rounded up), building it if needed."""
    length = road_length_for(length)
    nodes = f'  <node id="start" x="0" y="0"/>\n  <node id="end" x="{length:.1f}" y="0"/>\n'
    edges = f'  <edge id="{EDGE_ID}" from="start" to="end" numLanes="1" speed="{LANE_SPEED}"/>\n'
    return cached_network(f"road_{int(length)}m.net.xml", nodes, edges, stem="road")


def roads_network(count: int, length: float) -> Path:
    """A cached network of ``count`` parallel single-lane roads ``e0..e<count-1>`` of ``length`` m (rounded up)."""
    length = road_length_for(length)
    nodes = "".join(f'  <node id="a{i}" x="0" y="{i * ROAD_SPACING:.1f}"/>\n'
                    f'  <node id="b{i}" x="{length:.1f}" y="{i * ROAD_SPACING:.1f}"/>\n' for i in range(count))
    edges = "".join(f'  <edge id="e{i}" from="a{i}" to="b{i}" numLanes="1" speed="{LANE_SPEED}"/>\n'
                    for i in range(count))
    return cached_network(f"roads_{count}x{int(length)}m.net.xml", nodes, edges)


def cached_network(name: str, nodes: str, edges: str, stem: str = "n", options: tuple[str, ...] = ()) -> Path:
    """``cache_dir()/name``, built once by netconvert from the ``<node>``/``<edge>`` lines given
    (``options``: more netconvert arguments; ``name`` must tell such builds apart).

    The build goes to a temp folder beside the cache and is renamed into place, so a
    concurrent or killed build never leaves a half-written network.
    """
    folder = cache_dir()
    target = folder / name
    if target.exists():
        return target
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
        tmpdir = Path(tmp)
        (tmpdir / f"{stem}.nod.xml").write_text(f"<nodes>\n{nodes}</nodes>\n")
        (tmpdir / f"{stem}.edg.xml").write_text(f"<edges>\n{edges}</edges>\n")
        out = tmpdir / f"{stem}.net.xml"
        cmd = [sumo_binary("netconvert"), "--node-files", str(tmpdir / f"{stem}.nod.xml"),
               "--edge-files", str(tmpdir / f"{stem}.edg.xml"), "--output-file", str(out),
               "--no-turnarounds", "true", "--no-warnings", "true", *options]
        env = {**os.environ, "SUMO_HOME": sumo.SUMO_HOME}
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0 or not out.exists():
            raise NetworkError(f"netconvert failed (exit {proc.returncode}) building {target}: "
                               f"{(proc.stderr or proc.stdout).strip()[-500:]}")
        os.replace(out, target)
    return target
