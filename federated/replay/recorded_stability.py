"""String stability per recorded car: its calibrated Eq. 1-2 class and its learned models in a platoon.

Per car with a ``calibrated`` model (``models/calibrated/<car>.pt``, a class fitted to the
car's own training files):

- analytic: :func:`sim.stability.class_stability`, the exact peak gain max_ω |G(jω)| of
  G(s) = (k_v·s + k_s) / (τ_a·s³ + (1 − k_a)·s² + (k_v + k_s·τ*)·s + k_s);
- empirical: :func:`sim.stability.empirical_string_stability`, ``platoon_size`` copies of
  the class (LinearACC, noise-free) in SUMO behind :data:`MANOEUVRE`, each starting at the
  class's equilibrium gap v₀·τ* + δ*; amplitude ratio last follower / leader of
  max_t |v(t) − v(t₀)|.

Per learned ``dynamic`` method and car: the same platoon of copies of the car's model,
starting at the calibrated class's equilibrium gap (the same start for every method of
a car), or, without a calibrated model, at the model's own equilibrium gap
(:func:`federated.replay.drivers.model_equilibrium_gap`). A platoon that does not complete (e.g.
SUMO refuses to insert followers whose equilibrium gap is below its insertion minimum, speed ×
step) has no verdict: ``{"not_run": reason}``, and the learned entries compared with it carry
``matches_calibrated`` null.

The manoeuvre. A recorded leader trace drifts in speed over minutes (and differs per
car and file, and some cars have no test file), so max|v − v(t₀)| would measure the
drift rather than an amplified disturbance. The platoons therefore drive one synthetic
braking-and-recovery wave inside the recorded envelope, the same for every car: cruise
at 12 m/s, brake at 1.5 m/s² to 8 m/s, hold 5 s, accelerate at 1 m/s² back to 12 m/s
(the exp3 test leaders drive 2-14 m/s with 1st/99th-percentile accelerations of −3.1
and +1.7 m/s²), with ``[replay] settle`` s of cruise before and ``tail`` s after. A
4 m/s dip leaves room to measure amplification downwards (a follower can drop 12 m/s,
3× the dip, before it stands still); an overshoot above 12 m/s counts too.
"""
from __future__ import annotations

import functools
import sys

import numpy as np

from sim.base.progress import progress_bar
from sim.sumo.controllers import LinearACC
from sim.stability import class_stability, padded_leader

from federated.records import agreement, not_run, verdict
from federated import registry
from federated.replay.drivers import is_dynamic, is_physics, model_equilibrium_gap
from federated.replay.runs import Drive, platoon_verdicts
from federated.config import ReplaySettings

#: The leader manoeuvre of every recorded car's platoons (m/s, m/s², s).
MANOEUVRE = {"kind": "oscillation", "speed_high": 12.0, "speed_low": 8.0, "decel_rate": 1.5, "accel_rate": 1.0,
             "hold_low": 5.0}

#: The published finding the verdicts are set beside.
PUBLISHED = ("Commercial ACC systems were found string-unstable: Makridis et al. (2021), OpenACC, Transportation "
             "Research Part C 125, 103047; Gunter et al. (2020), 'Are commercially implemented adaptive cruise "
             "control systems string stable?', IEEE Transactions on Intelligent Transportation Systems.")


def manoeuvre_speeds(dt: float) -> np.ndarray:
    """Leader speeds (m/s) of :data:`MANOEUVRE` on the step grid, t_k = k·dt, from the start of the braking."""
    m = MANOEUVRE
    hi, lo = m["speed_high"], m["speed_low"]
    t1 = (hi - lo) / m["decel_rate"]
    t2 = t1 + m["hold_low"]
    t3 = t2 + (hi - lo) / m["accel_rate"]
    n = int(round(t3 / dt)) + 1
    return np.interp(np.arange(n) * dt, [0.0, t1, t2, t3], [hi, lo, lo, hi])


def recorded_string_stability(models: dict, settings: ReplaySettings, dt: float, seed: int,
                              progress: bool = True, baseline: str = registry.RECORDED_BASELINE) -> dict:
    """The ``string_stability`` entry of a recorded experiment's replay.json (see the module docstring);
    ``baseline``: the method whose laws every learned model's verdict is compared with (the experiment's
    ``prior_method``)."""
    leader, start = padded_leader(manoeuvre_speeds(dt), dt, settings.settle, settings.tail)
    v0 = float(leader[0])
    calibrated = {car: m for car, m in models.get(baseline, {}).items() if is_physics(m)}
    dynamic = {method: per_car for method, per_car in models.items()
               if all(is_dynamic(m) for m in per_car.values())}
    bar = progress_bar(total=len(calibrated) + sum(len(p) for p in dynamic.values()), desc="string stability", unit="platoon",
                       disable=not progress, file=sys.stderr)

    # every platoon of copies, of a car's calibrated law or of its learned model, side by side
    gaps = {car: float(m.vehicle_class.equilibrium_gap(v0)) for car, m in calibrated.items()}
    starts: dict = {}
    for method, per_car in dynamic.items():
        for car, model in per_car.items():
            starts[(method, car)] = ((gaps[car], "calibrated equilibrium") if car in gaps
                                     else (model_equilibrium_gap(model, v0), "model equilibrium"))
    pairs = [pair for pair, (gap0, _) in starts.items() if gap0 is not None]
    drives = ([Drive(leader, "p", None, law=functools.partial(LinearACC, m.vehicle_class, seed=seed),
                     followers=settings.platoon_size) for m in calibrated.values()]
              + [Drive(leader, "p", starts[(method, car)][0], model=dynamic[method][car],
                       followers=settings.platoon_size) for method, car in pairs])
    verdicts = platoon_verdicts(drives, dt, seed, start, settings.tolerance, done=bar.update)
    cars: dict = {}
    for (car, model), empirical in zip(calibrated.items(), verdicts):
        vc = model.vehicle_class
        cars[car] = {"parameters": vc.as_dict(), "analytic": class_stability(vc).as_dict(),
                     "empirical": empirical, "initial_gap": gaps[car]}
    driven = dict(zip(pairs, verdicts[len(calibrated):]))
    learned: dict = {}
    for method, per_car in dynamic.items():
        for car in per_car:
            gap0, source = starts[(method, car)]
            entry = driven.get((method, car))
            if entry is None:
                entry = not_run(f"no calibrated class and the model has no equilibrium gap at {v0:g} m/s")
                bar.update()
            ref = cars.get(car, {}).get("empirical")
            entry.update({"initial_gap": gap0, "initial_gap_from": source, "calibrated_string_stable": verdict(ref),
                          "matches_calibrated": agreement(entry, ref)})
            learned.setdefault(method, {})[car] = entry
    bar.close()
    return {"manoeuvre": MANOEUVRE, "platoon_size": settings.platoon_size, "settle": settings.settle,
            "tail": settings.tail, "tolerance": settings.tolerance, "cars": cars, "learned": learned,
            "published": PUBLISHED}
