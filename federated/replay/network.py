"""Learned models back in the network they learned from: does a model reproduce its class's traffic?

For a ``[network]`` experiment (its datasets are its AVs' stretches, :mod:`sim.traffic.datasets`)
``make replay`` also reruns the network once per method:

- **The runs.** Every AV is driven by its own model of that method. The AV is found by the
  SUMO id the manifest records; the run has the same seed, and SUMO's humans are driven as
  before. An AV without a model (it had no training or test stretch) keeps its class; the
  record counts them.
- **The comparison.** Each run's traffic metrics (:class:`sim.traffic.run.TrafficMetrics`)
  are set against the run with every AV driven by its true class. That true run is the one
  the data came from.
- **Within.** A method is within (:func:`within`) when every metric of :data:`METRICS` lies
  within :data:`TOLERANCE` (relative) of the true run's, or within :data:`ABSOLUTE` of it
  (speeds: a ring whose wave has died out has a speed std of a few mm/s, where 10 % means
  nothing), and it has no collision the true run did not have. A metric both runs lack
  (min TTC when no follower ever closes in) is equal.

- **Other penetrations.** With a ``[network.sweep]``, the comparison is repeated at each
  of its penetrations (the ring's AV counts, a mix's percents) for the config's one AV
  class: the true class at that penetration against each method's models. The AVs there
  are other vehicles than the ones the models learned from, so the models are dealt out
  in turn: the k-th AV to depart gets the k-th car's model (cars by name, cycling; the AVs
  given one car's model are driven by one controller, batched); at the trained penetration
  each AV keeps its own.

replay.json ``network``: ``{"true": {metric: value}, "tolerance", "absolute", "methods":
{method: {metric: value, "relative": {metric: (m − true)/|true|}, "within": bool,
"own_class_avs": n} | {"error": "..."}}, "penetrations": {penetration: {"true": ...,
"methods": ...}}}`` (the last with a sweep).
"""
from __future__ import annotations

import json
from pathlib import Path

from sim.config.experiment import ExperimentConfig
from sim.datasets.pairs import pair_seed
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import SimulationError
from sim.traffic.run import COMPARED_METRICS, network_variant, run_network
from sim.traffic.spec import NetworkSpec

from federated.replay.drivers import controller_for

METRICS = COMPARED_METRICS
TOLERANCE = 0.10  # relative: the question each network experiment asks ("within 10 % on each metric")
ABSOLUTE = {"mean_speed": 0.05, "speed_std": 0.05}  # m/s: a difference this small is within whatever the relative


def _picked(metrics: dict) -> dict:
    return {k: metrics[k] for k in (*METRICS, "collisions", "av_collisions", "leader_changes", "avs")}


def _relative(value, true):
    if value is None and true is None:
        return 0.0  # both lack it (no follower closed in): equal
    if value is None or true is None:
        return None
    return (value - true) / abs(true) if true else (0.0 if value == true else None)


def within(true: dict, got: dict) -> bool:
    """Whether ``got``'s traffic metrics reproduce ``true``'s (see the module docstring)."""
    for k in METRICS:
        r = _relative(got[k], true[k])
        close = r is not None and abs(r) <= TOLERANCE
        if not close and not (k in ABSOLUTE and got[k] is not None and true[k] is not None
                              and abs(got[k] - true[k]) <= ABSOLUTE[k]):
            return False
    return got["collisions"] <= true["collisions"]


def _compare(exp: ExperimentConfig, network: NetworkSpec, models: dict[str, dict], car_of: dict[str, str] | None) -> dict:
    """True class vs each method on ``network``; ``car_of`` = {SUMO id: car} (None: deal the cars' models out in turn)."""
    true = run_network(exp, network=network).metrics.as_dict()
    out = {"true": _picked(true), "methods": {}}
    for method, per_car in models.items():
        own_class: list[str] = []
        cars = sorted(per_car)
        dealt: dict[str, str] = {}
        made: dict[str, object] = {}  # car -> its controller: the AVs dealt one car's model share it, batched

        def factory(vid: str, cls: str, per_car=per_car, own_class=own_class, cars=cars, dealt=dealt, made=made):
            car = car_of.get(vid) if car_of is not None else (cars[len(dealt) % len(cars)] if cars else None)
            dealt[vid] = car
            if car in per_car:
                if car not in made:
                    made[car] = controller_for(per_car[car], seed=pair_seed(exp.seed, car, "network"))
                return made[car]
            own_class.append(vid)
            return LinearACC(exp.classes[cls], seed=pair_seed(exp.seed, vid, "network"))

        factories = {vtype: (lambda vid, cls=cls: factory(vid, cls)) for vtype, cls in network.avs}
        try:
            got = run_network(exp, factories, network=network).metrics.as_dict()
        except (SimulationError, FloatingPointError) as exc:  # a runaway model: a result too
            out["methods"][method] = {"error": str(exc)}
            continue
        relative = {k: _relative(got[k], true[k]) for k in METRICS}
        out["methods"][method] = {**_picked(got), "relative": relative, "within": within(true, got),
                                  "own_class_avs": len(set(own_class))}
    return out


def network_replay(exp: ExperimentConfig, models: dict[str, dict], data_dir: Path) -> dict:
    """The record of the module docstring; ``models`` = {method: {car: model}} (:func:`load_models`)."""
    vehicles = json.loads((Path(data_dir) / "manifest.json").read_text(encoding="utf-8"))["vehicles"]
    car_of = {spec["sumo_id"]: car for car, spec in vehicles.items() if "sumo_id" in spec}
    net = exp.network
    base = _compare(exp, net, models, car_of)
    out = {"true": base["true"], "tolerance": TOLERANCE, "absolute": ABSOLUTE, "methods": base["methods"]}
    if net.sweep is not None and net.avs:  # a ring or a mix: one AV vType, one class (sim.traffic.spec)
        cls = net.avs[0][1]
        out["penetrations"] = {str(p): base if p == net.penetration else
                               _compare(exp, network_variant(exp, p, cls), models, None)
                               for p in net.sweep.penetration if p}
    return out
