"""Sampled fleets (``[fleet]``) and platoons (``[platoons]``): the tables ``load_config`` hands to this module
(:mod:`sim.config.tables`), expanded while the config loads.

A fleet is drawn into ordinary classes, vehicles and profiles, so nothing downstream
needs a special case::

    [fleet]
    size = 200
    seed = 5                               # the fleet's own seed (default: the experiment's)
    [fleet.families.cautious]
    share = 0.5                            # shares sum to 1; counts by largest remainder
    model = "linear_acc"                   # or "sumo" with car_follow_model = "ACC"|"CACC"|"IDM"|"Krauss"
    k_s = { uniform = [0.05, 0.3] }        # every class parameter: a number or a distribution
    k_v = 0.6
    k_a = 0.0
    tau = { normal = [1.8, 0.2], min = 1.0 }
    delta = { lognormal = [1.6, 0.2] }     # exp(N(mu, sigma)); min/max optional
    a_min = { choice = [-4.0, -5.0] }
    a_max = 2.5
    [fleet.scenarios]
    train = { draw = 2, from = ["osc_small", "osc_large", "stopgo"] }   # or a list: all of them
    minutes = { uniform = [0.5, 10] }     # how much training data the vehicle has
    # allow_large = true                  # under [fleet]: run a fleet above the work limits below

Vehicle ``<family>-<i>`` (i from 0, zero-padded) gets a class of its own, named like it,
drawn from a generator seeded by (fleet seed, crc32 of its name): a vehicle's draws do
not depend on the other families or on ``size``. Parameters are drawn in the family's
key order and rounded to 6 significant digits; ``normal``/``lognormal`` with ``min``/
``max`` are truncated by rejection. A ``linear_acc`` family names ``k_s``, ``k_v``,
``k_a`` (assembled into ``K``) and the other keys of a class; a ``sumo`` family the
vType parameters of its model (:mod:`sim.sumo.native`). Every drawn class is validated as a
config class would be (the error names the family and the vehicle).

How much data: ``minutes`` M is split evenly over the vehicle's drawn training
scenarios; each becomes a derived profile ``<scenario>-<S>s`` of S = round(60·M/draw)
whole seconds (≥ 1 s): the base profile cropped to S, or, if S is longer, repeated
back and forth (forward, reversed, forward, …, the turning sample not repeated) so
the leader's speed stays continuous. Without ``minutes`` the scenarios are used as
they are. Test scenarios (top-level ``test``) are the experiment's, for every vehicle.

Work limits, checked before anything is drawn (drawing 10⁷ vehicles alone takes long and
much memory): at most :data:`MAX_FLEET_VEHICLES` (10⁵) vehicles and an estimated
:data:`MAX_FLEET_SAMPLES` (10⁹) simulated samples, the sum over (vehicle, scenario) pairs of
the profile's samples: per fleet vehicle its training data (60·M/step_length for ``minutes``
M, M at the distribution's centre: the mean of ``uniform``/``choice``, ``mu`` of ``normal``
and exp(``mu``) of ``lognormal`` within min/max; without ``minutes`` ``draw`` times the mean
of the pool's samples) plus every test scenario's samples, and the ``[vehicles]`` pairs as
they are. Above either, ``fleet.size`` is a ConfigError stating the estimate;
``fleet.allow_large = true`` runs it anyway (it is left out of ``sim_hash``: it changes no
dataset). exp4's 240 vehicles are ~9·10⁵ samples.

Platoons: ``[platoons.<name>] order = ["a", "b", "c"]`` puts vehicles a, b, c (any
classes, Eq. 1-2 or native) behind one leader in that order for each scenario they
drive (their ``train`` lists must be equal; plus the test scenarios); each vehicle's
dataset is against its own predecessor.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from sim.config.specs import ProfileSpec, VehicleSpec, parse_class
from sim.sumo.native import NATIVE_MODELS, parse_native_class
from sim.sumo.profiles import leader_speeds

FAMILY_MODELS = ("linear_acc", "sumo")
LINEAR_KEYS = ("k_s", "k_v", "k_a", "tau", "delta", "a_min", "a_max", "actuator_lag", "noise_gap", "noise_speed")
DISTRIBUTIONS = ("uniform", "normal", "lognormal", "choice")
REJECTION_TRIES = 10_000
MAX_FLEET_VEHICLES = 100_000  # drawn vehicles without fleet.allow_large (exp4: 240)
MAX_FLEET_SAMPLES = 10**9  # estimated simulated samples without fleet.allow_large (exp4: ~9e5)


@dataclass(frozen=True)
class FleetInfo:
    """What the fleet drew: size, seed, per family (share, model, count), every vehicle's family."""

    size: int
    seed: int
    families: tuple[tuple[str, float, str, int], ...]
    vehicle_family: tuple[tuple[str, str], ...]

    def as_dict(self) -> dict[str, Any]:
        return {"size": self.size, "seed": self.seed,
                "families": {n: {"share": s, "model": m, "vehicles": c} for n, s, m, c in self.families},
                "vehicle_family": dict(self.vehicle_family)}


@dataclass(frozen=True)
class RepeatProfile(ProfileSpec):
    """``base`` cropped, or repeated back and forth, to ``duration`` (s)."""

    base_spec: ProfileSpec | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"kind": "repeat", "base": self.get("base"), "duration": self.get("duration")}


def _round6(x: float) -> float:
    return float(f"{x:.6g}")


def _distribution(r, value: Any, key: str) -> Callable[[np.random.Generator], float]:
    """A number or {uniform|normal|lognormal|choice = ...} (see the module doc) as a draw(rng)."""
    if not isinstance(value, dict):
        x = r.number(value, key)
        return lambda rng: x
    kinds = [k for k in value if k in DISTRIBUTIONS]
    if len(kinds) != 1:
        raise r.fail(key, f"a distribution names exactly one of {', '.join(DISTRIBUTIONS)}, got keys {sorted(value)}")
    kind = kinds[0]
    r.check_keys(value, {kind, "min", "max"} if kind in ("normal", "lognormal") else {kind}, key)
    args = value[kind]
    where = f"{key}.{kind}"
    if kind == "choice":
        if not isinstance(args, list) or not args:
            raise r.fail(where, f"must be a non-empty list of numbers, got {args!r}")
        options = [r.number(a, f"{where}[{i}]") for i, a in enumerate(args)]
        return lambda rng: options[int(rng.integers(len(options)))]
    if not isinstance(args, list) or len(args) != 2:
        raise r.fail(where, f"must be a list of 2 numbers, got {args!r}")
    a, b = (r.number(x, f"{where}[{i}]") for i, x in enumerate(args))
    if kind == "uniform":
        if not a < b:
            raise r.fail(where, f"needs low < high, got [{a}, {b}]")
        return lambda rng: float(rng.uniform(a, b))
    if b <= 0:
        raise r.fail(f"{where}[1]", f"sigma must be > 0, got {b}")
    lo = r.number(value["min"], f"{key}.min") if "min" in value else -math.inf
    hi = r.number(value["max"], f"{key}.max") if "max" in value else math.inf
    if not lo < hi:
        raise r.fail(f"{key}.max", f"needs min < max, got {lo} and {hi}")

    def draw(rng: np.random.Generator) -> float:
        for _ in range(REJECTION_TRIES):
            x = float(rng.normal(a, b))
            x = math.exp(x) if kind == "lognormal" else x
            if lo <= x <= hi:
                return x
        raise r.fail(key, f"min/max keep almost none of {kind}({a}, {b}): no draw in [{lo}, {hi}] "
                     f"after {REJECTION_TRIES} tries")
    return draw


def _counts(shares: list[float], size: int) -> list[int]:
    """Largest-remainder apportionment of ``size`` by ``shares`` (ties: config order)."""
    raw = [s * size for s in shares]
    counts = [math.floor(x) for x in raw]
    order = sorted(range(len(raw)), key=lambda i: (-(raw[i] - counts[i]), i))
    for i in order[: size - sum(counts)]:
        counts[i] += 1
    return counts


def _centre(value: Any) -> float:
    """A validated number or distribution (see :func:`_distribution`) at its centre, for the work estimate."""
    if not isinstance(value, dict):
        return float(value)
    kind = next(k for k in value if k in DISTRIBUTIONS)
    args = [float(a) for a in value[kind]]
    if kind in ("uniform", "choice"):
        return sum(args) / len(args)
    centre = args[0] if kind == "normal" else math.exp(args[0])
    return min(max(centre, float(value.get("min", -math.inf))), float(value.get("max", math.inf)))


def _sci(x: float) -> str:
    """2 significant digits, exponent without '+' or leading zeros: 3.8e10, 1e9, 5e2."""
    mantissa, exponent = f"{x:.1e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def _profile_samples(spec: ProfileSpec, step_length: float) -> int:
    if spec.duration is not None:
        return max(2, round(spec.duration / step_length))
    return len(leader_speeds(spec, step_length))  # a csv profile's whole span


def estimated_samples(size: int, pool: list[str], draw_n: int, minutes: Any, profiles: dict, vehicles: dict,
                      test: tuple[str, ...], step_length: float) -> float:
    """Simulated samples of the config before its fleet is drawn: Σ over (vehicle, scenario) pairs of
    the profile's samples, each fleet vehicle's training data taken at its expected size (module doc)."""
    samples = {}

    def of(name: str) -> int:
        if name not in samples:
            samples[name] = _profile_samples(profiles[name], step_length)
        return samples[name]
    test_samples = sum(of(s) for s in test)
    if minutes is not None:
        train = draw_n * max(1, round(60.0 * max(_centre(minutes), 0.0) / draw_n)) / step_length
    else:
        train = draw_n * sum(of(p) for p in pool) / len(pool)
    listed = sum(of(s) for spec in vehicles.values() for s in dict.fromkeys((*spec.train, *test)))
    return size * (train + test_samples) + listed


def _vehicle_rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(name.encode())]))


def _valid_name(name: str) -> bool:
    return "__" not in name and name.replace("_", "").replace("-", "").isalnum()


def expand_fleet(r, raw: dict, profiles: dict, classes: dict, vehicles: dict, step_length: float,
                 test: tuple[str, ...] = ()) -> FleetInfo:
    """Draw the fleet into ``classes``, ``vehicles`` and ``profiles`` (updated in place), once its
    estimated work is within the limits (``test``: the experiment's test scenarios)."""
    r.check_keys(raw, {"size", "seed", "families", "scenarios", "allow_large"}, "fleet")
    size = raw.get("size")
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise r.fail("fleet.size", f"must be an integer >= 1, got {size!r}")
    allow_large = raw.get("allow_large", False)
    if not isinstance(allow_large, bool):
        raise r.fail("fleet.allow_large", f"must be true or false, got {allow_large!r}")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise r.fail("fleet.seed", f"must be an integer >= 0, got {seed!r}")
    families = r.table(raw, "fleet.families")
    if not families:
        raise r.fail("fleet.families", "must define at least one family")
    specs = []
    for fam, spec in families.items():
        prefix = f"fleet.families.{fam}"
        if not isinstance(spec, dict):
            raise r.fail(prefix, f"must be a table, got {type(spec).__name__}")
        if not _valid_name(fam):
            raise r.fail(prefix, "family names use letters, digits, '-' and single '_' only (they name files)")
        share = r.number(spec.get("share"), f"{prefix}.share") if "share" in spec else None
        if share is None or not 0 < share <= 1:
            raise r.fail(f"{prefix}.share", f"must be a number in (0, 1], got {spec.get('share')!r}")
        model = spec.get("model", "linear_acc")
        if model not in FAMILY_MODELS:
            raise r.fail(f"{prefix}.model", f"must be one of {', '.join(FAMILY_MODELS)}, got {model!r}")
        params = {k: v for k, v in spec.items() if k not in ("share", "model", "car_follow_model")}
        if model == "linear_acc":
            if "car_follow_model" in spec:
                raise r.fail(f"{prefix}.car_follow_model", "only for model = 'sumo'")
            r.check_keys(params, set(LINEAR_KEYS), prefix)
            for key in LINEAR_KEYS[:7]:
                if key not in params:
                    raise r.fail(f"{prefix}.{key}", "missing")
        else:
            cfm = spec.get("car_follow_model")
            if cfm not in NATIVE_MODELS:
                raise r.fail(f"{prefix}.car_follow_model", f"must be one of {', '.join(NATIVE_MODELS)}, got {cfm!r}")
            parse_native_class(r, fam, {"car_follow_model": cfm, **{k: 1.0 for k in params}}, prefix)  # names only
        draws = {k: _distribution(r, v, f"{prefix}.{k}") for k, v in params.items()}
        specs.append((fam, share, model, spec.get("car_follow_model"), draws))
    total = sum(s[1] for s in specs)
    if abs(total - 1.0) > 1e-6:
        raise r.fail("fleet.families", f"shares must sum to 1, got {total:g}")
    scen = raw.get("scenarios", {})
    if not isinstance(scen, dict):
        raise r.fail("fleet.scenarios", f"must be a table, got {type(scen).__name__}")
    r.check_keys(scen, {"train", "minutes"}, "fleet.scenarios")
    train_raw = scen.get("train")
    if isinstance(train_raw, dict):
        r.check_keys(train_raw, {"draw", "from"}, "fleet.scenarios.train")
        pool = train_raw.get("from")
        draw_n = train_raw.get("draw")
    else:
        pool, draw_n = train_raw, None
    if not isinstance(pool, list) or not pool or not all(isinstance(p, str) for p in pool) or len(set(pool)) != len(pool):
        raise r.fail("fleet.scenarios.train", f"must name distinct profiles (a list, or {{draw, from}}), got {pool!r}")
    for p in pool:
        if p not in profiles:
            raise r.fail("fleet.scenarios.train", f"scenario {p!r} is not defined under [profiles]")
    if draw_n is None:
        draw_n = len(pool)
    if isinstance(draw_n, bool) or not isinstance(draw_n, int) or not 1 <= draw_n <= len(pool):
        raise r.fail("fleet.scenarios.train.draw", f"must be an integer in [1, {len(pool)}], got {draw_n!r}")
    minutes = _distribution(r, scen["minutes"], "fleet.scenarios.minutes") if "minutes" in scen else None
    if not allow_large:
        work = estimated_samples(size, pool, draw_n, scen.get("minutes"), profiles, vehicles, test, step_length)
        anyway = "set fleet.allow_large = true to run it anyway"
        if work > MAX_FLEET_SAMPLES:
            raise r.fail("fleet.size", f"{size} vehicles would simulate ~{_sci(work)} samples, above the limit of "
                         f"{_sci(MAX_FLEET_SAMPLES)} ({anyway})")
        if size > MAX_FLEET_VEHICLES:
            raise r.fail("fleet.size", f"{size} vehicles, above the limit of {MAX_FLEET_VEHICLES} vehicles "
                         f"(~{_sci(work)} samples; {anyway})")

    counts = _counts([s[1] for s in specs], size)
    width = max(3, len(str(max(counts) - 1 if max(counts) else 0)))
    vehicle_family = []
    for (fam, share, model, cfm, draws), count in zip(specs, counts):
        prefix = f"fleet.families.{fam}"
        for i in range(count):
            name = f"{fam}-{i:0{width}d}"
            if name in vehicles or name in classes:
                raise r.fail(prefix, f"drawn vehicle {name!r} clashes with a [vehicles]/[classes] entry")
            rng = _vehicle_rng(seed, name)
            values = {k: _round6(d(rng)) for k, d in draws.items()}
            try:
                if model == "linear_acc":
                    table = {"K": [values.pop("k_s"), values.pop("k_v"), values.pop("k_a")], **values}
                    classes[name] = parse_class(r, name, table)
                else:
                    classes[name] = parse_native_class(r, name, {"car_follow_model": cfm, **values})
            except Exception as exc:
                raise r.fail(prefix, f"vehicle {name} drew an invalid class {values}: "
                             f"{str(exc).split(': ', 1)[-1]}") from None
            picked = [pool[j] for j in rng.choice(len(pool), size=draw_n, replace=False)] if draw_n < len(pool) else list(pool)
            if minutes is not None:
                m = minutes(rng)
                if m <= 0:
                    raise r.fail("fleet.scenarios.minutes", f"vehicle {name} drew {m} minutes; must be > 0")
                seconds = max(1, round(60.0 * m / draw_n))
                derived = []
                for base in picked:
                    dname = f"{base}-{seconds}s"
                    if dname not in profiles:
                        profiles[dname] = RepeatProfile(name=dname, kind="repeat",
                                                        params=(("base", base), ("duration", float(seconds))),
                                                        source=r.path, base_spec=profiles[base])
                    derived.append(dname)
                picked = derived
            vehicles[name] = VehicleSpec(name=name, class_name=name, train=tuple(picked))
            vehicle_family.append((name, fam))
    return FleetInfo(size=size, seed=seed, families=tuple((s[0], s[1], s[2], c) for s, c in zip(specs, counts)),
                     vehicle_family=tuple(vehicle_family))


def parse_platoons(r, raw: Any, vehicles: dict, classes: dict) -> dict[str, tuple[str, ...]]:
    """``[platoons.<name>] order = [...]``: validated follower lists, front first."""
    if not isinstance(raw, dict):
        raise r.fail("platoons", f"must be a table, got {type(raw).__name__}")
    out: dict[str, tuple[str, ...]] = {}
    seen: dict[str, str] = {}
    for name, spec in raw.items():
        prefix = f"platoons.{name}"
        if not isinstance(spec, dict):
            raise r.fail(prefix, f"must be a table, got {type(spec).__name__}")
        r.check_keys(spec, {"order"}, prefix)
        order = spec.get("order")
        if not isinstance(order, list) or not order or not all(isinstance(v, str) for v in order):
            raise r.fail(f"{prefix}.order", f"must be a non-empty list of vehicle names, got {order!r}")
        for v in order:
            if v not in vehicles:
                raise r.fail(f"{prefix}.order", f"vehicle {v!r} is not defined under [vehicles]")
            if v in seen:
                raise r.fail(f"{prefix}.order", f"vehicle {v!r} is already in platoon {seen[v]!r}")
            seen[v] = name
        trains = {vehicles[v].train for v in order}
        if len(trains) != 1:
            raise r.fail(f"{prefix}.order", "every vehicle of a platoon must have the same train list, got "
                         + "; ".join(f"{v}: {list(vehicles[v].train)}" for v in order))
        out[name] = tuple(order)
    return out
