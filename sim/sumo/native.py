"""SUMO's own car-following models as data sources: ``model = "sumo"`` classes.

A native class names one of SUMO's car-following models and the vType attributes it is
given (SUMO 1.28 names, SI units: ``accel``/``decel``/``emergencyDecel`` m/s²,
``tau`` s, ``minGap`` m, ``maxSpeed`` m/s, gains in SUMO's own units)::

    [classes.idm]
    model = "sumo"
    car_follow_model = "IDM"      # ACC | CACC | IDM | Krauss
    accel = 1.5
    decel = 3.0
    tau = 1.2
    delta = 4.0

SUMO steps such a follower itself (no ``setSpeed``, its default speed mode 31); the
batched harness (:mod:`sim.sumo.batch`) reads its speed, acceleration and lane position every
step and logs them in the dataset schema of :mod:`sim.datasets.recorder`. It is inserted at
``minGap + tau·v0 + 2 m`` behind its predecessor (SUMO's defaults 2.5 m and 1 s where
not given; without the 2 m SUMO's insertion check refuses some models). The vehicle
ahead of a native follower gets SUMO's default decelerations (4.5, emergency 9 m/s²) in
its vType, since a native model reads them as its leader's braking ability (the
commanded vehicles ignore them: speed mode 32). Krauss with ``sigma > 0`` (SUMO's default 0.5) dawdles from SUMO's random
numbers, which are drawn per lane: such a run gets a SUMO instance of its own, seeded
with the pair seed, so its data do not depend on what else is simulated.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

NATIVE_MODELS = ("ACC", "CACC", "IDM", "Krauss")
_COMMON = ("accel", "decel", "emergencyDecel", "tau", "minGap", "maxSpeed")
_ACC_GAINS = ("speedControlGain", "gapClosingControlGainSpeed", "gapClosingControlGainSpace",
              "gapControlGainSpeed", "gapControlGainSpace", "collisionAvoidanceGainSpeed",
              "collisionAvoidanceGainSpace")
# vType attributes accepted per model (every value a number); anything else is a ConfigError
NATIVE_PARAMS: dict[str, tuple[str, ...]] = {
    "ACC": _COMMON + _ACC_GAINS,
    "CACC": _COMMON + _ACC_GAINS + (
        "speedControlGainCACC", "gapClosingControlGainGap", "gapClosingControlGainGapDot",
        "gapControlGainGap", "gapControlGainGapDot", "collisionAvoidanceGainGap",
        "collisionAvoidanceGainGapDot", "tauCACCToACC", "speedControlMinGap"),
    "IDM": _COMMON + ("delta", "stepping"),
    "Krauss": _COMMON + ("sigma",),
}
# parameters that must be > 0 (the others may be any finite number, gains are signed); ``length`` is no class
# parameter, but a vType attribute checked alike in a network's files (sim.traffic.files)
_POSITIVE = {"accel", "decel", "emergencyDecel", "tau", "maxSpeed", "delta", "stepping", "tauCACCToACC", "length"}
_NON_NEGATIVE = {"minGap", "sigma", "speedControlMinGap"}
SIGNED_ATTRIBUTES = frozenset(_POSITIVE | _NON_NEGATIVE)  # the vType attributes vtype_value_problem constrains
SUMO_DEFAULT_TAU = 1.0  # s
SUMO_DEFAULT_MIN_GAP = 2.5  # m
SUMO_DEFAULT_SIGMA = 0.5  # Krauss driver imperfection
# m beyond minGap + tau·v: SUMO's insertion check refuses ACC/CACC at low speed and Krauss/CACC at
# exactly minGap + tau·v (measured at 0-40 m/s with the defaults; 2 m passes all four)
INSERTION_MARGIN = 2.0


@dataclass(frozen=True)
class NativeClass:
    """A follower class stepped by SUMO's ``car_follow_model`` with vType attributes ``params``."""

    name: str
    car_follow_model: str
    params: tuple[tuple[str, float], ...]  # sorted (attribute, value)

    model = "sumo"

    def get(self, key: str, default: float | None = None) -> float | None:
        return dict(self.params).get(key, default)

    def initial_gap(self, speed: float) -> float:
        """Insertion gap (m) behind the predecessor at ``speed`` (m/s): minGap + tau·v + INSERTION_MARGIN."""
        return self.get("minGap", SUMO_DEFAULT_MIN_GAP) + self.get("tau", SUMO_DEFAULT_TAU) * speed + INSERTION_MARGIN

    @property
    def stochastic(self) -> bool:
        """Whether SUMO draws random numbers for it (Krauss dawdling)."""
        return self.car_follow_model == "Krauss" and self.get("sigma", SUMO_DEFAULT_SIGMA) > 0

    def vtype_xml(self, vtype_id: str, length: float, max_speed: float) -> str:
        """One ``<vType>`` element: the model, its attributes, no speed deviation."""
        attrs = {"id": vtype_id, "carFollowModel": self.car_follow_model, "length": repr(length),
                 "maxSpeed": repr(max_speed), "speedFactor": "1", "speedDev": "0"}
        attrs.update({k: repr(float(v)) for k, v in self.params})
        return "<vType " + " ".join(f'{k}="{v}"' for k, v in attrs.items()) + "/>"

    def as_dict(self) -> dict[str, Any]:
        return {"model": "sumo", "car_follow_model": self.car_follow_model, **dict(self.params)}


def vtype_value_problem(key: str, number: float) -> str | None:
    """Why ``number`` cannot be the value of vType attribute ``key`` (None if it can; attributes not in
    :data:`_POSITIVE` or :data:`_NON_NEGATIVE` may be any finite number). ``number`` is finite."""
    if key in _POSITIVE and number <= 0:
        return f"must be > 0, got {number}"
    if key in _NON_NEGATIVE and number < 0:
        return f"must be >= 0, got {number}"
    return None


def parse_native_class(r, name: str, raw: dict, prefix: str | None = None) -> NativeClass:
    """Validate a ``model = "sumo"`` table (``r`` a :class:`sim.config.experiment.ConfigReader`)."""
    prefix = prefix or f"classes.{name}"
    cfm = raw.get("car_follow_model")
    if cfm not in NATIVE_MODELS:
        raise r.fail(f"{prefix}.car_follow_model", f"must be one of {', '.join(NATIVE_MODELS)}, got {cfm!r}")
    allowed = NATIVE_PARAMS[cfm]
    params = {}
    for key, value in raw.items():
        if key in ("model", "car_follow_model"):
            continue
        if key not in allowed:
            raise r.fail(f"{prefix}.{key}", f"not a vType parameter of SUMO's {cfm} model "
                         f"(allowed: {', '.join(sorted(allowed))})")
        number = r.number(value, f"{prefix}.{key}")
        problem = vtype_value_problem(key, number)
        if problem:
            raise r.fail(f"{prefix}.{key}", problem)
        params[key] = number
    return NativeClass(name=name, car_follow_model=cfm, params=tuple(sorted(params.items())))
