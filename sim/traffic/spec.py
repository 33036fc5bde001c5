"""The ``[network]`` table: which SUMO simulation to run and which of its vTypes are AVs.

Exactly one source of the network and its traffic::

    [network]
    sumocfg = "networks/merge/merge.sumocfg"   # a SUMO config (paths relative to the TOML)
    # or: net = "x.net.xml" and routes = ["x.rou.xml", ...] (additional = [...] optional)
    # or: [network.ring] (a single-lane ring built by netconvert, sim.traffic.ring)
    avs = { av = "acc" }    # vType id -> a [classes] entry of Eq. 1-2 (drivefed drives these)
    duration = 600.0        # s simulated
    warmup = 300.0          # s before the metrics start

Optional: ``look_ahead`` (m, default 100: a leader farther away is free road),
``speed_mode`` (SUMO's speed-mode bits for the AVs, default 32: all checks off),
``test_fraction`` (default 1/3: the last third of each AV's driving time is its test data
when ``python -m sim generate`` writes the AVs' datasets, :mod:`sim.traffic.datasets`),
``emission_class`` (every vType's SUMO emission class; the ring's default
``HBEFA3/PC_G_EU4``), ``detector`` (an E1 induction loop of the user's additional files:
throughput = vehicles it counts per hour; a list of loops counts each vehicle once, e.g. one
loop per lane). A user network takes ``[network.mix]`` (``vtype`` = the vType of its
traffic whose vehicles may become AVs, ``percent`` of them do: the vehicles of that vType,
in departure order, are switched to the one ``avs`` vType as they depart, spread evenly —
the n-th (from 0) is an AV when ⌊(n+1)·p/100⌋ > ⌊n·p/100⌋), which its sweep varies. A ring takes ``[network.ring]`` (``length`` m,
``vehicles``, ``lane_speed`` m/s, ``human`` = a ``model = "sumo"`` class, ``penetration`` =
how many of the vehicles are AVs, ``jitter`` m of seeded start-position noise). Either takes
``[network.sweep]`` (``penetration`` = [AV counts of the ring, or percents of a mix],
``classes`` = [AV classes]) for ``python -m sim traffic``. ``duration`` is at least one step
and at most :data:`~sim.config.specs.MAX_SAMPLES_PER_RUN` steps; a user network's files are read
as SUMO will read them (:mod:`sim.traffic.files`). Every error names the dotted key.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.config.specs import MAX_SAMPLES_PER_RUN, VehicleClass, ConfigReader, type_name, name_problem
from sim.traffic.files import check_network_files, sumo_files

DEFAULT_LOOK_AHEAD = 100.0  # m
DEFAULT_SPEED_MODE = 32  # SUMO: all checks off (the engine's mode; collisions are detected, not prevented)
DEFAULT_EMISSION_CLASS = "HBEFA3/PC_G_EU4"  # a Euro 4 petrol passenger car
NETWORK_KEYS = {"sumocfg", "net", "routes", "additional", "ring", "avs", "duration", "warmup", "look_ahead",
                "speed_mode", "emission_class", "detector", "sweep", "test_fraction", "mix"}
MIX_KEYS = {"vtype", "percent"}
DEFAULT_TEST_FRACTION = 1.0 / 3.0  # the last third of each AV's driving time: its test data (sim.traffic.datasets)
RING_KEYS = {"length", "vehicles", "lane_speed", "human", "penetration", "jitter"}
SWEEP_KEYS = {"penetration", "classes"}
HUMAN_VTYPE = "human"  # the ring's human drivers' vType id
MAX_RING_VEHICLES = 1000


@dataclass(frozen=True)
class RingSpec:
    """A single-lane ring of ``length`` m with ``vehicles`` evenly spaced at rest, ``penetration`` of them AVs."""

    length: float = 230.0
    vehicles: int = 22
    lane_speed: float = 30.0  # m/s
    human: str = ""  # a native class (sim.sumo.native.NativeClass) name: the humans' vType
    penetration: int = 0
    jitter: float = 1.0  # m: start positions k·length/vehicles + U(-jitter, jitter), seeded (the seed perturbation)


@dataclass(frozen=True)
class MixSpec:
    """``percent`` of the user network's vehicles of vType ``vtype`` become AVs as they depart (spread evenly)."""

    vtype: str
    percent: int = 0

    def is_av(self, n: int) -> bool:
        """Whether the ``n``-th (from 0) departing vehicle of ``vtype`` becomes an AV."""
        return (n + 1) * self.percent // 100 > n * self.percent // 100


@dataclass(frozen=True)
class SweepSpec:
    """``python -m sim traffic`` runs the network at every ``penetration`` (ring: AV count; mix: percent) for every
    class of ``classes``."""

    penetration: tuple[int, ...]
    classes: tuple[str, ...]


@dataclass(frozen=True)
class NetworkSpec:
    """A parsed ``[network]`` table (paths resolved; SI units)."""

    avs: tuple[tuple[str, str], ...]  # (vType id, class name), sorted
    duration: float
    warmup: float
    sumocfg: Path | None = None
    net: Path | None = None
    routes: tuple[Path, ...] = ()
    additional: tuple[Path, ...] = ()
    ring: RingSpec | None = None
    look_ahead: float = DEFAULT_LOOK_AHEAD
    speed_mode: int = DEFAULT_SPEED_MODE
    emission_class: str | None = None
    detector: tuple[str, ...] = ()  # E1 loop ids; () = throughput from arrivals
    sweep: SweepSpec | None = None
    mix: MixSpec | None = None
    test_fraction: float = DEFAULT_TEST_FRACTION  # of each AV's driving time, at its end: test data

    @property
    def av_classes(self) -> dict[str, str]:
        return dict(self.avs)

    @property
    def ring_av_vtype(self) -> str:
        """The ring's (or the mix's) AV vType id: the one key of ``avs``, else ``av``."""
        return self.avs[0][0] if self.avs else "av"

    @property
    def penetration(self) -> int | None:
        """The ring's AV count, the mix's percent, else None."""
        return self.ring.penetration if self.ring else (self.mix.percent if self.mix else None)

    @property
    def penetration_unit(self) -> str | None:
        return "vehicles" if self.ring else ("percent" if self.mix else None)

    def files(self) -> tuple[Path, ...]:
        """The user's files this network reads (their bytes go into the config hash)."""
        return tuple(p for p in (self.sumocfg, self.net, *self.routes, *self.additional) if p is not None)


def _path(r: ConfigReader, value: Any, key: str) -> Path:
    if not isinstance(value, str) or not value:
        raise r.fail(key, f"must be a file path, got {type_name(value)} {value!r}")
    p = Path(value)
    p = p if p.is_absolute() else r.base_dir / p
    if not p.is_file():
        raise r.fail(key, f"file not found: {p}")
    return p


def _paths(r: ConfigReader, value: Any, key: str) -> tuple[Path, ...]:
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items:
        raise r.fail(key, f"must be a file path or a non-empty list of them, got {type_name(value)} {value!r}")
    return tuple(_path(r, v, f"{key}[{i}]" if isinstance(value, list) else key) for i, v in enumerate(items))


def _count(r: ConfigReader, value: Any, key: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise r.fail(key, f"must be an integer in [{low}, {high}], got {type_name(value)} {value!r}")
    return value


def _av_class(r: ConfigReader, name: Any, key: str, classes: dict) -> str:
    if not isinstance(name, str) or name not in classes:
        raise r.fail(key, f"class {name!r} is not defined under [classes] (defined: {', '.join(classes) or 'none'})")
    if not isinstance(classes[name], VehicleClass):
        raise r.fail(key, f"class {name!r} is SUMO-native (model = \"sumo\"); an AV needs an Eq. 1-2 class")
    return name


def parse_network(r: ConfigReader, raw: dict, classes: dict, step_length: float) -> NetworkSpec:
    """Validate ``raw`` (the ``[network]`` table) against the config's ``classes`` and ``step_length`` (s); a user
    network's files are read as SUMO will read them (:func:`sim.traffic.files.check_network_files`)."""
    r.check_keys(raw, NETWORK_KEYS, "network")
    sources = [k for k in ("sumocfg", "net", "ring") if k in raw]
    if len(sources) != 1:
        raise r.fail("network", "give exactly one of sumocfg, net (with routes) or [network.ring]"
                                + (f", got {', '.join(sources)}" if sources else ""))
    source = sources[0]
    kw: dict[str, Any] = {}
    if source == "sumocfg":
        for key in ("routes", "additional"):
            if key in raw:
                raise r.fail(f"network.{key}", "only with net (a sumocfg names its own route and additional files)")
        kw["sumocfg"] = _path(r, raw["sumocfg"], "network.sumocfg")
    elif source == "net":
        kw["net"] = _path(r, raw["net"], "network.net")
        if "routes" not in raw:
            raise r.fail("network.routes", "missing (net needs its route files)")
        kw["routes"] = _paths(r, raw["routes"], "network.routes")
        if "additional" in raw:
            kw["additional"] = _paths(r, raw["additional"], "network.additional")
    else:
        for key in ("routes", "additional", "detector"):
            if key in raw:
                raise r.fail(f"network.{key}", "not with [network.ring] (the ring builds its own routes and counts "
                                               "its own crossings)")
    duration = r.number(raw.get("duration"), "network.duration") if "duration" in raw else None
    if duration is None:
        raise r.fail("network.duration", "missing (s simulated)")
    _check_steps(r, duration, step_length)
    warmup = r.number(raw.get("warmup", 0.0), "network.warmup")
    if not 0 <= warmup < duration:
        raise r.fail("network.warmup", f"must be in [0, duration = {duration:g}) s, got {warmup}")
    if round(duration / step_length) - round(warmup / step_length) < 1:
        raise r.fail("network.warmup", f"leaves no step of {step_length:g} s after it for the metrics "
                                       f"(duration {duration:g} s, warmup {warmup:g} s)")
    avs_raw = raw.get("avs", {})
    if not isinstance(avs_raw, dict):
        raise r.fail("network.avs", f"must be a table vType = \"class\", got {type_name(avs_raw)}")
    avs = []
    for vtype, cls in avs_raw.items():
        if not vtype or not isinstance(cls, str):
            raise r.fail(f"network.avs.{vtype}", f"must name a class, got {type_name(cls)} {cls!r}")
        avs.append((vtype, _av_class(r, cls, f"network.avs.{vtype}", classes)))
    look_ahead = r.number(raw.get("look_ahead", DEFAULT_LOOK_AHEAD), "network.look_ahead")
    if look_ahead <= 0:
        raise r.fail("network.look_ahead", f"must be > 0 m, got {look_ahead}")
    speed_mode = _count(r, raw.get("speed_mode", DEFAULT_SPEED_MODE), "network.speed_mode", 0, 63)
    if "emission_class" in raw and (not isinstance(raw["emission_class"], str) or not raw["emission_class"]):
        raise r.fail("network.emission_class", f"must be a non-empty string, got {type_name(raw['emission_class'])} "
                                               f"{raw['emission_class']!r}")
    detector = _detector(r, raw["detector"]) if "detector" in raw else ()
    ring = _parse_ring(r, raw["ring"], classes, avs) if source == "ring" else None
    mix = None
    if "mix" in raw:
        if ring is not None:
            raise r.fail("network.mix", "not with [network.ring] (the ring's AVs are its penetration)")
        mix = _parse_mix(r, raw["mix"], avs)
    sweep = None
    if "sweep" in raw:
        if ring is None and mix is None:
            raise r.fail("network.sweep", "needs [network.ring] or [network.mix] (without them a user network's AVs "
                                          "are its vTypes, nothing to vary)")
        sweep = _parse_sweep(r, r.table(raw, "network.sweep"), classes,
                             ring.vehicles if ring else 100, "AV counts" if ring else "percents")
    emission = raw.get("emission_class", DEFAULT_EMISSION_CLASS if ring is not None else None)
    test_fraction = r.number(raw.get("test_fraction", DEFAULT_TEST_FRACTION), "network.test_fraction")
    if not 0 < test_fraction < 1:
        raise r.fail("network.test_fraction", f"must be in (0, 1), got {test_fraction}")
    if ring is None:
        files = sumo_files(r, kw.get("sumocfg"), kw.get("net"), kw.get("routes", ()), kw.get("additional", ()))
        check_network_files(r, files, tuple(avs), mix.vtype if mix else None)
    return NetworkSpec(avs=tuple(sorted(avs)), duration=duration, warmup=warmup, ring=ring, look_ahead=look_ahead,
                       speed_mode=speed_mode, emission_class=emission, detector=detector, sweep=sweep,
                       test_fraction=test_fraction, mix=mix, **kw)


def _check_steps(r: ConfigReader, duration: float, step_length: float) -> None:
    """At least one step of ``step_length`` s, at most :data:`MAX_SAMPLES_PER_RUN` (one run's rows, as a profile's)."""
    if duration <= 0:
        raise r.fail("network.duration", f"must be > 0, got {duration}")
    steps = duration / step_length
    if steps < 1 - 1e-9:
        raise r.fail("network.duration", f"{duration:g} s is less than one step of {step_length:g} s")
    if steps > MAX_SAMPLES_PER_RUN:
        raise r.fail("network.duration", f"{duration:g} s is ~{steps:.3g} steps of {step_length:g} s, above the limit "
                                         f"of {MAX_SAMPLES_PER_RUN} steps per run "
                                         f"({MAX_SAMPLES_PER_RUN * step_length / 3600:.3g} h at {step_length:g} s)")


def _detector(r: ConfigReader, value: Any) -> tuple[str, ...]:
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items or not all(isinstance(v, str) and v for v in items):
        raise r.fail("network.detector", f"must be an induction loop id or a non-empty list of them, got "
                                         f"{type_name(value)} {value!r}")
    if len(set(items)) != len(items):
        raise r.fail("network.detector", f"names a loop twice: {items}")
    return tuple(items)


def _parse_mix(r: ConfigReader, raw: Any, avs: list) -> MixSpec:
    if not isinstance(raw, dict):
        raise r.fail("network.mix", f"must be a table, got {type_name(raw)}")
    r.check_keys(raw, MIX_KEYS, "network.mix")
    vtype = raw.get("vtype")
    if not isinstance(vtype, str) or not vtype:
        raise r.fail("network.mix.vtype", f"must name the vType whose vehicles may become AVs, got {vtype!r}")
    if len(avs) != 1:
        raise r.fail("network.avs", f"a mix switches vehicles to one AV vType, got {len(avs)}"
                                    + (f": {', '.join(v for v, _ in avs)}" if avs else ""))
    if vtype == avs[0][0]:
        raise r.fail("network.mix.vtype", f"{vtype!r} is the AV vType itself")
    percent = _count(r, raw.get("percent", 0), "network.mix.percent", 0, 100)
    return MixSpec(vtype=vtype, percent=percent)


def _parse_ring(r: ConfigReader, raw: Any, classes: dict, avs: list) -> RingSpec:
    if not isinstance(raw, dict):
        raise r.fail("network.ring", f"must be a table, got {type_name(raw)}")
    r.check_keys(raw, RING_KEYS, "network.ring")
    length = r.number(raw.get("length", RingSpec.length), "network.ring.length")
    vehicles = _count(r, raw.get("vehicles", RingSpec.vehicles), "network.ring.vehicles", 1, MAX_RING_VEHICLES)
    if length < 8.0 * vehicles:
        raise r.fail("network.ring.length", f"{length:g} m holds fewer than {vehicles} vehicles at 8 m each")
    lane_speed = r.number(raw.get("lane_speed", RingSpec.lane_speed), "network.ring.lane_speed")
    if not 0 < lane_speed <= 70:
        raise r.fail("network.ring.lane_speed", f"must be in (0, 70] m/s, got {lane_speed}")
    human = raw.get("human")
    if human not in classes or isinstance(classes[human], VehicleClass):
        native = [n for n, c in classes.items() if not isinstance(c, VehicleClass)]
        raise r.fail("network.ring.human", f"must name a model = \"sumo\" class (the human drivers), got {human!r} "
                                           f"(native classes: {', '.join(native) or 'none'})")
    penetration = _count(r, raw.get("penetration", 0), "network.ring.penetration", 0, vehicles)
    jitter = r.number(raw.get("jitter", RingSpec.jitter), "network.ring.jitter")
    room = 0.25 * (length / vehicles - 5.0)
    if not 0 <= jitter <= room:
        raise r.fail("network.ring.jitter", f"must be in [0, {room:.3g}] m (a quarter of the free space per vehicle), "
                                            f"got {jitter}")
    if len(avs) > 1:
        raise r.fail("network.avs", f"a ring has one AV vType, got {len(avs)}: {', '.join(v for v, _ in avs)}")
    for vtype, _ in avs:
        problem = name_problem(vtype)
        if problem or vtype == HUMAN_VTYPE:
            raise r.fail(f"network.avs.{vtype}", f"bad vType name for the ring: {problem or 'taken by the humans'}")
    if penetration and not avs:
        raise r.fail("network.ring.penetration", f"{penetration} AVs need network.avs = {{av = \"class\"}}")
    return RingSpec(length=length, vehicles=vehicles, lane_speed=lane_speed, human=human, penetration=penetration,
                    jitter=jitter)


def _parse_sweep(r: ConfigReader, raw: dict, classes: dict, most: int, what: str) -> SweepSpec:
    r.check_keys(raw, SWEEP_KEYS, "network.sweep")
    counts = raw.get("penetration")
    if not isinstance(counts, list) or not counts:
        raise r.fail("network.sweep.penetration", f"must be a non-empty list of {what}, got {counts!r}")
    counts = tuple(_count(r, c, f"network.sweep.penetration[{i}]", 0, most) for i, c in enumerate(counts))
    if len(set(counts)) != len(counts):
        raise r.fail("network.sweep.penetration", f"names a value twice: {list(counts)}")
    names = raw.get("classes")
    if not isinstance(names, list) or not names:
        raise r.fail("network.sweep.classes", f"must be a non-empty list of class names, got {names!r}")
    if len(set(map(str, names))) != len(names):
        raise r.fail("network.sweep.classes", f"names a class twice: {names}")
    names = tuple(_av_class(r, c, f"network.sweep.classes[{i}]", classes) for i, c in enumerate(names))
    return SweepSpec(penetration=counts, classes=names)
