"""AVs in any SUMO simulation: drivefed controllers drive the vehicles of chosen vTypes, SUMO the rest.

One run (:func:`run_network`): SUMO loads the network and its traffic (a ``.sumocfg``, a
net with route files, or the built-in ring, :mod:`sim.traffic.ring`) and steps every
vehicle with its own car-following and lane-changing models, except the AVs: vehicles
whose vType is a key of ``[network] avs`` — and, with ``[network.mix]``, the share of the
mix vType's vehicles switched to the AV vType (``vehicle.setType``) in the step they
depart, before their first command. Each step, for every AV present:

1. **Its leader, from SUMO.** ``vehicle.getLeader(av, look_ahead)`` gives the leader and
   the distance from the AV's front bumper + minGap to the leader's back, so the gap
   (bumper to bumper, m) is that distance + the AV's vType minGap; the leader's speed and
   acceleration are SUMO's ``getSpeed``/``getAcceleration``. Cut-ins, merges and lane
   changes (SUMO's, for AVs too) change the leader: every change is a
   :class:`LeaderChange` and starts a new segment.
2. **Free road.** No leader within ``look_ahead`` m: the controller sees a virtual leader
   driving at the AV's allowed speed v_free (lane limit × speed factor, at most the vType's
   maxSpeed) with zero acceleration, at the controller's equilibrium gap d*(v_free)
   (``equilibrium_gap``, e.g. τ*·v + δ* of Eq. 1-2; ``look_ahead`` for a controller without
   one). An Eq. 1-2 law then settles at v_free: cruise control. These steps are not logged
   as car following (no segment), only counted.
3. **The command.** The AV's controller returns the speed for the end of the step, capped
   to [0, v_free]; ``setSpeed`` applies it under speed mode ``speed_mode`` (default 32:
   SUMO checks nothing, so an unsafe controller collides instead of being corrected by
   SUMO; collisions are counted). A vType's controller is either one shared instance that
   drives all its AVs in one batched ``command`` a step (arrays in the order the AVs
   departed; reset once, on the first step with AVs; its ``accel`` is passed back while the
   set of AVs stays the same, else SUMO's measured acceleration), or a factory
   ``vehicle id -> Controller``: an instance per AV, reset on its first step (for a
   controller that keeps per-vehicle state). AVs a factory gives the same instance are
   commanded together, as a shared controller's (one batched command a step).

Logged per AV and step with a real leader (the dataset columns of :mod:`sim.datasets.recorder`):
time (SUMO's, s), leader_speed, leader_accel, speed, accel (SUMO's measured acceleration
over the step ending at ``time``, for the AV and its leader alike), gap, pos (the AV's
odometer, m) and leader_pos = pos + gap + leader length. One segment per stretch behind
one leader (:class:`Segment`, its trajectory a one-follower :class:`sim.sumo.trajectory.Trajectory`).

Traffic metrics (:class:`TrafficMetrics`) over every vehicle and step after the warm-up.
"""
from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from sim.config.experiment import ConfigError, ConfigReader, ExperimentConfig
from sim.sumo.controllers import Controller, FollowerState, LinearACC
from sim.sumo.network import sumo_binary
from sim.sumo.session import Onsets, Session, SimulationError, SumoStartError, sumo_command
from sim.sumo.trajectory import Collision, Trajectory
from sim.datasets.pairs import pair_seed
from sim.traffic.ring import ring_network, ring_routes, start_positions
from sim.traffic.files import sumo_files
from sim.traffic.spec import DEFAULT_EMISSION_CLASS, NetworkSpec

ControllerFactory = Callable[[str], Controller]  # vehicle id -> the controller that drives it alone
TRACE_EVERY = 1.0  # s between the ring's time-space samples
MIN_CLOSING = 0.01  # m/s: a follower closing in slower than this has no finite TTC
MIN_DISTANCE_KM = 0.001  # vehicle-km driven below which per-km fuel and CO2 are None (a standstill)
#: The TrafficMetrics two runs are compared on (a learned model's traffic against its true class's)
COMPARED_METRICS = ("mean_speed", "speed_std", "throughput", "fuel_per_km", "co2_per_km", "min_ttc")


@dataclass(frozen=True)
class Segment:
    """One AV behind one leader: ``trajectory`` (one follower, the leader as its leader), from ``start`` s."""

    vehicle: str
    leader: str
    index: int  # k-th segment of this AV, in time order
    trajectory: Trajectory

    @property
    def start(self) -> float:
        return float(self.trajectory.time[0])


@dataclass(frozen=True)
class LeaderChange:
    """An AV's leader changed between two steps (a cut-in, a merge, a lane change, the leader leaving)."""

    vehicle: str
    time: float  # s, the first step behind the new leader ("" = free road)
    old_leader: str
    new_leader: str
    old_gap: float | None  # m; None: free road
    new_gap: float | None


@dataclass(frozen=True)
class TrafficMetrics:
    """Over every vehicle and step after the warm-up (SI units; fuel and CO2 from SUMO's emission model).

    ``speed_std``: standard deviation of all (vehicle, step) speeds, m/s. ``throughput``:
    vehicles per hour past the ring's start point (ring), the ``detector`` (E1), else
    vehicles arriving. ``fuel``/``co2``: g in all; ``*_per_km``: g per vehicle-km driven.
    ``min_ttc``: s, over every follower closing in on its leader faster than
    :data:`MIN_CLOSING` (gap / (v − v_leader)); None if none did. Per-km values are None
    below :data:`MIN_DISTANCE_KM` driven. ``leader_changes``: over the whole run.
    """

    mean_speed: float
    speed_std: float
    throughput: float
    fuel: float
    co2: float
    fuel_per_km: float | None
    co2_per_km: float | None
    collisions: int
    av_collisions: int
    min_ttc: float | None
    min_ttc_av: float | None
    leader_changes: int
    free_road_steps: int
    avs: int
    vehicles: int
    teleports: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class RingTrace:
    """The ring's vehicles every :data:`TRACE_EVERY` s: ring position (m) and speed (m/s), (T, vehicles)."""

    time: np.ndarray
    position: np.ndarray
    speed: np.ndarray
    vehicles: tuple[str, ...]
    is_av: np.ndarray
    length: float


@dataclass(frozen=True)
class NetworkRun:
    """One network run: the AVs' segments, their leader changes, collisions, the metrics (and the ring's trace)."""

    name: str
    step_length: float
    duration: float
    warmup: float
    avs: dict[str, str]  # AV vehicle id -> its vType
    segments: tuple[Segment, ...]
    leader_changes: tuple[LeaderChange, ...]
    collisions: tuple[Collision, ...]  # vehicle: the collider, leader: the vehicle it ran into (SUMO ids)
    metrics: TrafficMetrics
    trace: RingTrace | None = None
    penetration: int | None = None  # the ring's AV count, the mix's percent
    av_class: str | None = None

    def segments_of(self, vehicle: str) -> list[Segment]:
        return [s for s in self.segments if s.vehicle == vehicle]


def default_controllers(config: ExperimentConfig, network: NetworkSpec | None = None) -> dict[str, Controller]:
    """{vType: controller}: one :class:`LinearACC` of the vType's class drives all its AVs, batched; its
    noise seed from (seed, vType, experiment)."""
    network = network or config.network
    return {vtype: LinearACC(config.classes[cls], seed=pair_seed(config.seed, vtype, config.name))
            for vtype, cls in network.avs}


def network_variant(config: ExperimentConfig, penetration: int, av_class: str | None) -> NetworkSpec:
    """The config's ring with ``penetration`` AVs, or its mix with ``penetration`` percent AVs, of ``av_class``
    (driving its one ``avs`` vType; None: all human)."""
    net = config.network
    if net.ring is None and net.mix is None:
        raise ValueError(f"{config.name}: neither a ring nor a mix network")
    if net.ring is not None:
        avs = ((net.ring_av_vtype, av_class),) if av_class is not None else ()
        return replace(net, ring=replace(net.ring, penetration=penetration), avs=avs)
    if av_class is None:  # all human: the mix switches nobody
        return replace(net, mix=replace(net.mix, percent=0))
    return replace(net, mix=replace(net.mix, percent=penetration), avs=((net.ring_av_vtype, av_class),))


def run_network(config: ExperimentConfig, controllers: Mapping[str, Controller | ControllerFactory] | None = None, *,
                network: NetworkSpec | None = None, on_step: Callable[[object, float], None] | None = None,
                trace: bool = True) -> NetworkRun:
    """Run ``config``'s ``[network]`` (or ``network``, e.g. :func:`network_variant`) through libsumo, in memory.

    ``controllers``: {vType: a Controller (shared, batched) or a factory(vehicle id) ->
    Controller (one per AV)} for the AV vTypes (default :func:`default_controllers`: Eq. 1-2
    of each vType's class). A learned model is one more controller. ``on_step(api, time)``: called after the AVs were logged and commanded each step
    (tests read SUMO's state there). Raises :class:`ConfigError` for a vType, detector or emission
    class the network does not have and for a network SUMO refuses to start on (SUMO's message,
    naming the key of the file it names), :class:`SimulationError` when SUMO fails during the run.
    """
    network = network or config.network
    if network is None:
        raise ValueError(f"{config.name} has no [network] table")
    factories = dict(default_controllers(config, network) if controllers is None else controllers)
    missing = sorted(set(network.av_classes) - set(factories))
    if missing:
        raise ValueError(f"no controller for the AV vType(s) {missing}")
    import libsumo as api

    with tempfile.TemporaryDirectory(prefix="drivefed-net-") as tmp:
        try:
            session = Session(api, "libsumo", _command(config, network, Path(tmp)), name=config.name)
        except SumoStartError as exc:
            raise _refused(config, network, exc.reason) from None
        with session.run(f"{config.name}'s network run"):
            return _Loop(session, config, network, factories, on_step, trace).run()


def _refused(config: ExperimentConfig, net: NetworkSpec, message: str) -> ConfigError:
    """SUMO refused to start on the network (``message``: SUMO's own lines): bad input, naming the key of the file
    SUMO names (the network's source key if it names none; the ring's files are drivefed's but for its
    emission class)."""
    if net.ring is not None:
        key = "network.emission_class" if "emissionClass" in message else "network.ring"
    else:
        files = sumo_files(ConfigReader(config.path), net.sumocfg, net.net, net.routes, net.additional)
        source = "network.sumocfg" if net.sumocfg is not None else "network.net"
        key = next((f.key for f in files if str(f.path) in message), source)
    return ConfigError(f"{config.path}: {key}: SUMO refused the network: {message}")


def _command(config: ExperimentConfig, net: NetworkSpec, tmp: Path) -> list[str]:
    """SUMO's command line for the network: SUMO's own position update; the ring without teleports (its jams must
    dissolve, not vanish), a user network with SUMO's."""
    if net.ring is not None:
        human = config.classes[net.ring.human]
        routes = tmp / "ring.rou.xml"
        routes.write_text(ring_routes(net.ring, human, net.ring_av_vtype, net.ring.penetration, net.duration,
                                      net.emission_class, config.seed))
        inputs = ["--net-file", str(ring_network(net.ring.length, net.ring.lane_speed)), "--route-files", str(routes)]
    elif net.sumocfg is not None:
        inputs = ["--configuration-file", str(net.sumocfg)]
    else:
        inputs = ["--net-file", str(net.net), "--route-files", ",".join(map(str, net.routes))]
        if net.additional:
            inputs += ["--additional-files", ",".join(map(str, net.additional))]
    return sumo_command(sumo_binary("sumo"), inputs, step_length=config.step_length, seed=config.seed,
                        ballistic=False, teleports=net.ring is None)


def _is_controller(obj) -> bool:
    """A Controller instance (shared, batched) rather than a factory of one per AV."""
    return hasattr(obj, "command") and hasattr(obj, "reset")


@dataclass
class _Open:
    """An AV's segment being logged."""

    leader: str
    rows: list = field(default_factory=list)


class _Loop:
    """The step loop of one run (state kept on the instance; :meth:`run` once)."""

    def __init__(self, session: Session, config, network: NetworkSpec, factories, on_step, trace: bool):
        self.session, self.api = session, session.api
        self.cfg, self.net, self.factories, self.on_step = config, network, factories, on_step
        self.dt = config.step_length
        self.av_types = network.av_classes
        self.controllers: dict[str, Controller] = {}  # AV -> the controller a factory gave it
        # a factory's controllers by identity -> (controller, its AVs present, in departure order): AVs given the
        # same instance are commanded together, in one batched command, as a shared controller's
        self.groups: dict[int, tuple[Controller, list[str]]] = {}
        self.shared: dict[str, list[str]] = {}  # vType with a shared controller -> its AVs present, in departure order
        self.last_order: dict[tuple, tuple[str, ...]] = {}  # ("group", id) | ("vtype", vt) -> AVs of its last command
        self.active: set[str] = set()  # AVs present
        self.av_vtype: dict[str, str] = {}
        self.open: dict[str, _Open] = {}
        self.last_leader: dict[str, tuple[str, float | None]] = {}
        self.segment_count: dict[str, int] = {}
        self.segments: list[Segment] = []
        self.changes: list[LeaderChange] = []
        self.collisions: list[Collision] = []
        self.trace_on = trace and network.ring is not None
        self.free_steps = 0

    def run(self) -> NetworkRun:
        api, net, dt = self.api, self.net, self.dt
        steps = int(round(net.duration / dt))
        warm_steps = int(round(net.warmup / dt))
        v = api.vehicle
        min_gap: dict[str, float] = {}
        length: dict[str, float] = {}
        speeds_sum = speeds_sq = 0.0
        samples = 0
        fuel = co2 = distance = 0.0
        min_ttc = min_ttc_av = math.inf
        onsets = Onsets()  # collisions by (collider, victim)
        step, colliding, teleports_now = self.session.step, self.session.colliding, self.session.teleports
        teleports = 0
        counted = 0  # throughput crossings / detections / arrivals after the warm-up
        ring = net.ring
        ring_ids: list[str] = []
        start_pos: dict[str, float] = {}
        laps: dict[str, int] = {}
        on_loop: set[str] = set()
        trace_t, trace_p, trace_v = [], [], []
        trace_stride = max(1, int(round(TRACE_EVERY / dt)))
        seen_vehicles: set[str] = set()
        mix, mixed = net.mix, 0  # mixed: departed vehicles of the mix vType so far
        for k in range(1, steps + 1):
            step(0.0)
            t = api.simulation.getTime()
            after = k > warm_steps
            if k == 1:  # before anyone is switched to an AV vType: it must exist
                self._check_network(ring)
            for vid in api.simulation.getDepartedIDList():
                seen_vehicles.add(vid)
                vt = v.getTypeID(vid)
                if mix is not None and vt == mix.vtype:
                    mixed += 1
                    if self.av_types and mix.is_av(mixed - 1):
                        vt = net.ring_av_vtype
                        v.setType(vid, vt)
                if vt not in min_gap:
                    min_gap[vt] = api.vehicletype.getMinGap(vt)
                    length[vt] = api.vehicletype.getLength(vt)
                if vt in self.av_types:
                    self.av_vtype[vid] = vt
                    self.active.add(vid)
                    if _is_controller(self.factories[vt]):
                        self.shared.setdefault(vt, []).append(vid)
                    else:
                        ctrl = self.controllers[vid] = self.factories[vt](vid)
                        self.groups.setdefault(id(ctrl), (ctrl, []))[1].append(vid)
                    v.setSpeedMode(vid, net.speed_mode)
            if k == 1:
                if ring is not None:
                    ring_ids = sorted(v.getIDList())
                    start_pos = dict(zip(ring_ids, start_positions(ring, self.cfg.seed)))
                    laps = dict.fromkeys(ring_ids, 0)
                if net.emission_class is not None and ring is None:
                    self._set_emission_class(net.emission_class)
            arrived = api.simulation.getArrivedIDList()
            for vid in arrived:
                if vid in self.active:
                    self._close(vid)
                    self.active.discard(vid)
                    ctrl = self.controllers.pop(vid, None)
                    if ctrl is not None:
                        self.groups[id(ctrl)][1].remove(vid)
                    vt = self.av_vtype[vid]
                    if vt in self.shared:
                        self.shared[vt].remove(vid)
            if after and ring is None and not net.detector:
                counted += len(arrived)
            teleports += teleports_now()
            reports = self.session.collisions() if colliding() else ()
            for collider, victim in onsets.new((c.collider, c.victim) for c in reports):
                self.collisions.append(Collision(vehicle=collider, leader=victim, time=round(t, 9)))

            ids = v.getIDList()
            speed = {vid: v.getSpeed(vid) for vid in ids}
            leaders = {}
            for vid in ids:  # every follower's leader: the AVs' inputs and everyone's TTC
                found = v.getLeader(vid, net.look_ahead)
                if found and found[0] and found[1] + min_gap[v.getTypeID(vid)] <= net.look_ahead:
                    leaders[vid] = (found[0], found[1] + min_gap[v.getTypeID(vid)])
            if after:
                sp = np.fromiter(speed.values(), float, len(speed))
                speeds_sum += float(sp.sum())
                speeds_sq += float(sp @ sp)
                samples += sp.size
                for vid in ids:
                    fuel += v.getFuelConsumption(vid) * dt  # mg
                    co2 += v.getCO2Emission(vid) * dt  # mg
                distance += float(sp.sum()) * dt
                for vid, (lid, gap) in leaders.items():
                    closing = speed[vid] - speed[lid]
                    if closing > MIN_CLOSING and gap > 0:
                        ttc = gap / closing
                        min_ttc = min(min_ttc, ttc)
                        if vid in self.av_vtype:
                            min_ttc_av = min(min_ttc_av, ttc)
            if ring is not None:
                if after or self.trace_on:
                    dist = {vid: v.getDistance(vid) for vid in ring_ids}
                if after:
                    for vid in ring_ids:
                        lap = int((start_pos[vid] + dist[vid]) // ring.length)
                        counted += lap - laps[vid]
                        laps[vid] = lap
                elif k == warm_steps:  # crossings count from the warm-up's end
                    for vid in ring_ids:
                        laps[vid] = int((start_pos[vid] + v.getDistance(vid)) // ring.length)
                if self.trace_on and k % trace_stride == 0:
                    trace_t.append(t)
                    trace_p.append([(start_pos[vid] + dist[vid]) % ring.length for vid in ring_ids])
                    trace_v.append([speed[vid] for vid in ring_ids])
            elif net.detector:
                here = {vid for loop in net.detector for vid in api.inductionloop.getLastStepVehicleIDs(loop)}
                if after:
                    counted += len(here - on_loop)
                on_loop = here

            inputs = {vid: self._observe(vid, t, speed, leaders.get(vid), length)
                      for vid in self.active if vid in speed}
            batches = [(("group", key), ctrl, members) for key, (ctrl, members) in self.groups.items()]
            batches += [(("vtype", vt), self.factories[vt], members) for vt, members in self.shared.items()]
            for key, ctrl, members in batches:
                here = [vid for vid in members if vid in inputs]
                if here:
                    self._command(ctrl, here, inputs, t, reset=key not in self.last_order,
                                  same=self.last_order.get(key) == tuple(here))
                    self.last_order[key] = tuple(here)
            if self.on_step is not None:
                self.on_step(api, t)
        for vid in list(self.active):
            self._close(vid)
        span_h = (steps - warm_steps) * dt / 3600.0
        mean = speeds_sum / samples if samples else 0.0
        std = math.sqrt(max(speeds_sq / samples - mean * mean, 0.0)) if samples else 0.0
        km = distance / 1000.0
        metrics = TrafficMetrics(
            mean_speed=mean, speed_std=std, throughput=counted / span_h if span_h else 0.0,
            fuel=fuel / 1000.0, co2=co2 / 1000.0, fuel_per_km=fuel / 1000.0 / km if km > MIN_DISTANCE_KM else None,
            co2_per_km=co2 / 1000.0 / km if km > MIN_DISTANCE_KM else None, collisions=len(self.collisions),
            av_collisions=sum(c.vehicle in self.av_vtype for c in self.collisions),
            min_ttc=None if math.isinf(min_ttc) else min_ttc, min_ttc_av=None if math.isinf(min_ttc_av) else min_ttc_av,
            leader_changes=len(self.changes), free_road_steps=self.free_steps, avs=len(self.av_vtype),
            vehicles=len(seen_vehicles), teleports=teleports)
        ring_trace = None
        if self.trace_on and trace_t:
            is_av = np.array([vid in self.av_vtype for vid in ring_ids])
            ring_trace = RingTrace(np.array(trace_t), np.array(trace_p), np.array(trace_v), tuple(ring_ids), is_av,
                                   ring.length)
        classes = {self.av_types[vt] for vt in self.av_vtype.values()}
        return NetworkRun(name=self.cfg.name, step_length=dt, duration=net.duration, warmup=net.warmup,
                          avs=dict(self.av_vtype), segments=tuple(sorted(self.segments, key=lambda s: (s.vehicle, s.index))),
                          leader_changes=tuple(self.changes), collisions=tuple(self.collisions), metrics=metrics,
                          trace=ring_trace, penetration=net.penetration,
                          av_class=classes.pop() if len(classes) == 1 else None)

    def _check_network(self, ring) -> None:
        """After the first step: every AV vType and the detector exist (else bad input: ConfigError)."""
        path = self.cfg.path
        known = set(self.api.vehicletype.getIDList())
        for vt in self.av_types:
            if vt not in known:
                raise ConfigError(f"{path}: network.avs.{vt}: the network has no vType {vt!r} "
                                  f"(its vTypes: {', '.join(sorted(known - {'DEFAULT_VEHTYPE'} ) ) or 'none'})")
        loops = self.api.inductionloop.getIDList()
        for loop in self.net.detector:
            if loop not in loops:
                raise ConfigError(f"{path}: network.detector: no induction loop {loop!r} in the network "
                                  f"(loops: {', '.join(loops) or 'none'})")
        if self.net.mix is not None:
            self._check_mix(known)

    def _set_emission_class(self, name: str) -> None:
        """``[network] emission_class`` on every vType; one SUMO does not know is bad input (ConfigError)."""
        vt = self.api.vehicletype
        for vtype in vt.getIDList():
            try:
                vt.setEmissionClass(vtype, name)
            except (self.api.TraCIException, self.api.FatalTraCIError) as exc:
                raise ConfigError(f"{self.cfg.path}: network.emission_class: SUMO knows no emission class {name!r} "
                                  f"(e.g. {DEFAULT_EMISSION_CLASS}; SUMO says: {exc})") from None

    def _check_mix(self, known: set[str]) -> None:
        """The mix vType exists and has the AV vType's length and minGap (a switch must not move a bumper)."""
        vt = self.api.vehicletype
        mix, av, path = self.net.mix.vtype, self.net.ring_av_vtype, self.cfg.path
        if mix not in known:
            raise ConfigError(f"{path}: network.mix.vtype: the network has no vType {mix!r} "
                              f"(its vTypes: {', '.join(sorted(known - {'DEFAULT_VEHTYPE'})) or 'none'})")
        if av in known:
            for what, get in (("length", vt.getLength), ("minGap", vt.getMinGap)):
                if abs(get(mix) - get(av)) > 1e-9:
                    raise ConfigError(f"{path}: network.mix.vtype: vType {mix!r} has {what} {get(mix):g} m, the AV "
                                      f"vType {av!r} {get(av):g} m (a vehicle switched as it departs must keep its size)")

    def _observe(self, vid: str, t: float, speed: dict, leader, length: dict) -> tuple:
        """The AV's controller inputs (gap, v, a, v_leader, a_leader, v_free); logs the row, tracks leader changes."""
        v = self.api.vehicle
        own = speed[vid]
        accel = v.getAcceleration(vid)
        v_free = min(v.getAllowedSpeed(vid), v.getMaxSpeed(vid))
        if leader is not None:
            lid, gap = leader
            lead_v, lead_a = speed[lid], v.getAcceleration(lid)
        else:
            lid, lead_v, lead_a = "", v_free, 0.0
            ctrl = self.controllers.get(vid) or self.factories[self.av_vtype[vid]]
            gap = float(ctrl.equilibrium_gap(v_free)) if hasattr(ctrl, "equilibrium_gap") else self.net.look_ahead
            self.free_steps += 1
        previous = self.last_leader.get(vid)
        if previous is not None and previous[0] != lid:
            self.changes.append(LeaderChange(vid, round(t, 9), previous[0], lid, previous[1], gap if lid else None))
        if previous is None or previous[0] != lid:
            self._close(vid)
            if lid:
                self.open[vid] = _Open(lid)
        self.last_leader[vid] = (lid, gap if lid else None)
        if lid:
            pos = v.getDistance(vid)
            lead_len = length.get(v.getTypeID(lid)) or v.getLength(lid)
            self.open[vid].rows.append((t, lead_v, lead_a, own, accel, gap, pos + gap + lead_len, pos))
        return gap, own, accel, lead_v, lead_a, v_free

    def _command(self, ctrl: Controller, ids: list[str], inputs: dict, t: float, *, reset: bool,
                 same: bool = True) -> None:
        """One (batched) command of ``ctrl`` for the AVs ``ids``, sent by setSpeed."""
        rows = np.array([inputs[vid] for vid in ids], dtype=float)
        accel = rows[:, 2]
        ctrl_accel = getattr(ctrl, "accel", None)
        if same and not reset and ctrl_accel is not None and np.shape(ctrl_accel) == (len(ids),):
            accel = np.asarray(ctrl_accel, dtype=float)
        state = FollowerState(t, rows[:, 0].copy(), rows[:, 1].copy(), accel.copy(), rows[:, 3].copy(), rows[:, 4].copy())
        if reset:
            ctrl.reset(state)
        cmd = np.asarray(ctrl.command(state, self.dt), dtype=float).reshape(-1)
        if cmd.shape != (len(ids),) or not np.isfinite(cmd).all():
            raise SimulationError(f"controller of AV(s) {ids[:3]} returned {cmd!r} at t={t:.2f} s "
                                  f"(want {len(ids)} finite speed(s))")
        cmd = np.minimum(np.maximum(cmd, 0.0), rows[:, 5])
        set_speed = self.session.set_speed
        for vid, value in zip(ids, cmd.tolist()):
            set_speed(vid, value)

    def _close(self, vid: str) -> None:
        seg = self.open.pop(vid, None)
        if seg is None or not seg.rows:
            return
        rows = np.array(seg.rows, dtype=float)
        index = self.segment_count.get(vid, 0)
        self.segment_count[vid] = index + 1
        col = lambda j: rows[:, j:j + 1].copy()  # noqa: E731
        traj = Trajectory(step_length=self.dt, time=rows[:, 0].copy(), leader_speed=rows[:, 1].copy(),
                          leader_accel=rows[:, 2].copy(), leader_pos=rows[:, 6].copy(), follower_names=(vid,),
                          speed=col(3), accel=col(4), gap=col(5), pos=col(7))
        self.segments.append(Segment(vehicle=vid, leader=seg.leader, index=index, trajectory=traj))
