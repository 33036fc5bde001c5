"""The ring road of Sugiyama et al. (2008): one lane closed on itself, vehicles evenly spaced at rest.

netconvert builds it from four arc edges ``e0``..``e3`` of ``length/4`` m each, without
internal junction lanes (``--no-internal-links``), so a vehicle's ring position is its
start position plus its odometer (``vehicle.getDistance``) modulo the length. Every
vehicle's route runs round the ring more laps than the run can drive. The network is cached
(:func:`sim.sumo.network.cached_network`); the routes file (vTypes and vehicles) is written per run.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sim.sumo.native import SUMO_DEFAULT_MIN_GAP, NativeClass
from sim.sumo.network import cached_network
from sim.traffic.spec import HUMAN_VTYPE, RingSpec

EDGES = 4
ARC_POINTS = 16  # shape points per edge
VEHICLE_LENGTH = 5.0  # m, humans and AVs


def ring_network(length: float, lane_speed: float) -> Path:
    """The cached ring net of ``length`` m (four edges, speed limit ``lane_speed`` m/s)."""
    radius = length / (2 * math.pi)

    def point(turn: float) -> str:
        return f"{radius * math.cos(2 * math.pi * turn):.4f},{radius * math.sin(2 * math.pi * turn):.4f}"

    nodes = "".join(f'  <node id="n{i}" x="{point(i / EDGES).split(",")[0]}" y="{point(i / EDGES).split(",")[1]}"/>\n'
                    for i in range(EDGES))
    edges = ""
    for i in range(EDGES):
        shape = " ".join(point((i + j / ARC_POINTS) / EDGES) for j in range(ARC_POINTS + 1))
        edges += (f'  <edge id="e{i}" from="n{i}" to="n{(i + 1) % EDGES}" numLanes="1" speed="{lane_speed!r}" '
                  f'length="{length / EDGES!r}" shape="{shape}"/>\n')
    name = f"ring_{length!r}m_{lane_speed!r}mps.net.xml"
    return cached_network(name, nodes, edges, stem="ring", options=("--no-internal-links", "true"))


def av_indices(vehicles: int, penetration: int) -> tuple[int, ...]:
    """Which of the ring's vehicles (0..vehicles-1, in ring order) are AVs: ``penetration`` of them, evenly spread."""
    return tuple(sorted({k * vehicles // penetration for k in range(penetration)})) if penetration else ()


def start_positions(ring: RingSpec, seed: int) -> list[float]:
    """Ring position (m, front bumper, from the start of ``e0``) of vehicle k: k·length/vehicles + U(−jitter, jitter).

    The jitter (seeded) is the perturbation an unstable uniform flow amplifies into a wave:
    SUMO's IDM has no driver noise, and a perfectly uniform ring of identical
    deterministic drivers would stay uniform.
    """
    rng = np.random.default_rng(seed)
    noise = rng.uniform(-ring.jitter, ring.jitter, ring.vehicles) if ring.jitter > 0 else np.zeros(ring.vehicles)
    return [(k * ring.length / ring.vehicles + float(noise[k])) % ring.length for k in range(ring.vehicles)]


def ring_routes(ring: RingSpec, human: NativeClass, av_vtype: str, penetration: int, duration: float,
                emission_class: str, seed: int) -> str:
    """The routes file of one ring run: the humans' vType (``human``'s SUMO model), the AVs' (same size, their
    speed commanded), one route per starting edge, and the vehicles ``v00``.. at rest."""
    laps = math.ceil(duration * ring.lane_speed / ring.length) + 2
    edge_length = ring.length / EDGES
    min_gap = human.get("minGap", SUMO_DEFAULT_MIN_GAP)
    lines = ["<routes>",
             "  " + human.vtype_xml(HUMAN_VTYPE, VEHICLE_LENGTH, ring.lane_speed)[:-2]
             + f' emissionClass="{emission_class}"/>',
             f'  <vType id="{av_vtype}" length="{VEHICLE_LENGTH!r}" minGap="{min_gap!r}" maxSpeed="{ring.lane_speed!r}" '
             f'speedFactor="1" speedDev="0" emissionClass="{emission_class}"/>']
    for e in range(EDGES):
        route = " ".join(f"e{(e + i) % EDGES}" for i in range(laps * EDGES))
        lines.append(f'  <route id="r{e}" edges="{route}"/>')
    avs = set(av_indices(ring.vehicles, penetration))
    width = len(str(ring.vehicles - 1))
    for k, s in enumerate(start_positions(ring, seed)):
        edge = min(int(s // edge_length), EDGES - 1)
        vtype = av_vtype if k in avs else HUMAN_VTYPE
        lines.append(f'  <vehicle id="v{k:0{width}d}" type="{vtype}" route="r{edge}" depart="0" '
                     f'departPos="{s - edge * edge_length!r}" departSpeed="0"/>')
    lines.append("</routes>")
    return "\n".join(lines) + "\n"
