"""A user network's SUMO files, read before SUMO starts: what SUMO would refuse is refused as bad input.

SUMO reads a ``.sumocfg``'s ``net-file``, ``route-files`` and ``additional-files`` (file
lists separated by commas, relative paths relative to the sumocfg's folder), or the
``net``, ``routes`` and ``additional`` of ``[network]``. :func:`check_network_files`
reads them as SUMO will, when the config is loaded:

- every file the sumocfg names exists, and the sumocfg, route and additional files are
  well-formed XML (``.gz`` read as gzip; the net file is left to SUMO);
- every ``<vType>`` attribute in :data:`sim.sumo.native.SIGNED_ATTRIBUTES` (``tau``,
  ``accel``, ``decel``, ``emergencyDecel``, ``minGap``, ``length``, ``maxSpeed``,
  ``sigma``, ...) is a finite number of the sign a ``model = "sumo"`` class's must have
  (:func:`sim.sumo.native.vtype_value_problem`, one check for both);
- every AV vType of ``avs`` is defined and, without ``[network.mix]``, some
  ``<vehicle>``, ``<flow>`` or ``<trip>`` uses it (by its ``type``, directly or through a
  ``<vTypeDistribution>``; no ``type`` is ``DEFAULT_VEHTYPE``): else its class would never
  drive. With a mix, the mix vType is defined and used.

Each problem is a :class:`~sim.config.specs.ConfigError` naming the config, the key that
names the file (``network.sumocfg``, ``network.routes``, ``network.additional``), the file
and what is wrong. :func:`sumo_files` lists the files with those keys, for naming the
file SUMO itself refuses (:mod:`sim.traffic.run`).
"""
from __future__ import annotations

import gzip
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from sim.config.specs import ConfigError, ConfigReader
from sim.sumo.native import SIGNED_ATTRIBUTES, vtype_value_problem

FILE_OPTIONS = {"net-file": "net", "route-files": "routes", "additional-files": "additional"}  # sumocfg option -> role
VTYPE_USERS = ("vehicle", "flow", "trip")  # elements whose ``type`` is the vType they drive
DEFAULT_VTYPE = "DEFAULT_VEHTYPE"  # what a vehicle without ``type`` drives
BUILT_IN_VTYPES = frozenset({DEFAULT_VTYPE, "DEFAULT_PEDTYPE", "DEFAULT_BIKETYPE", "DEFAULT_CONTAINERTYPE",
                             "DEFAULT_TAXITYPE", "DEFAULT_RAILTYPE"})  # SUMO defines these itself


@dataclass(frozen=True)
class SumoFile:
    """A file SUMO reads for the network: its ``role`` (net, routes, additional) and the config key naming it."""

    path: Path
    role: str
    key: str


@dataclass
class _VTypes:
    """What the route and additional files define and use."""

    defined: list[str] = field(default_factory=list)  # vType ids, in file order
    distributions: dict[str, set[str]] = field(default_factory=dict)  # vTypeDistribution id -> its vTypes
    used: set[str] = field(default_factory=set)  # the ``type`` of every vehicle, flow and trip

    def users_of(self) -> set[str]:
        """The vTypes some vehicle drives, distributions resolved."""
        out: set[str] = set()
        for name in self.used:
            out |= self.distributions.get(name, {name})
        return out


def _open(path: Path):
    return gzip.open(path, "rb") if path.name.endswith(".gz") else open(path, "rb")


def _unreadable(r: ConfigReader, f: SumoFile, exc: Exception) -> ConfigError:
    what = "not well-formed XML" if isinstance(exc, ET.ParseError) else "cannot be read"
    return r.fail(f.key, f"{f.path}: {what} ({exc})")


def sumo_files(r: ConfigReader, sumocfg: Path | None, net: Path | None = None, routes: tuple[Path, ...] = (),
               additional: tuple[Path, ...] = ()) -> tuple[SumoFile, ...]:
    """The files SUMO reads: the sumocfg's (every one checked to exist) or the ones given."""
    if sumocfg is None:
        return ((SumoFile(net, "net", "network.net"),) if net else ()) + tuple(
            SumoFile(p, role, f"network.{role}") for role, paths in (("routes", routes), ("additional", additional))
            for p in paths)
    key = "network.sumocfg"
    try:
        with _open(sumocfg) as fh:
            root = ET.parse(fh).getroot()
    except (ET.ParseError, OSError, EOFError) as exc:
        raise _unreadable(r, SumoFile(sumocfg, "sumocfg", key), exc) from None
    out = []
    for element in root.iter():
        role = FILE_OPTIONS.get(element.tag)
        if role is None:
            continue
        for name in (n.strip() for n in (element.get("value") or "").split(",")):
            if not name:
                continue
            path = Path(name) if Path(name).is_absolute() else sumocfg.parent / name
            if not path.is_file():
                raise r.fail(key, f"{sumocfg}: {element.tag} {name!r}: file not found: {path}")
            out.append(SumoFile(path, role, key))
    if not any(f.role == "net" for f in out):
        raise r.fail(key, f"{sumocfg}: names no net-file (SUMO needs a network)")
    return tuple(out)


def _attribute_problem(attr: str, text: str) -> str | None:
    """Why ``text`` cannot be the value of vType attribute ``attr`` (None if it can)."""
    try:
        number = float(text)
    except ValueError:
        return f"must be a number, got {text!r}"
    if not math.isfinite(number):
        return f"must be finite, got {text}"
    return vtype_value_problem(attr, number)


def _read_vtypes(r: ConfigReader, f: SumoFile, into: _VTypes) -> None:
    """Scan one route or additional file: check every vType's constrained attributes, collect ids and users."""
    inside: list[str] = []  # the open vTypeDistributions
    try:
        with _open(f.path) as fh:
            for event, element in ET.iterparse(fh, events=("start", "end")):
                tag = element.tag
                if event == "end":
                    if tag == "vTypeDistribution" and inside:
                        inside.pop()
                    element.clear()
                    continue
                if tag == "vType":
                    vid = element.get("id", "")
                    for attr in sorted(SIGNED_ATTRIBUTES & set(element.attrib)):
                        problem = _attribute_problem(attr, element.get(attr))
                        if problem:
                            raise r.fail(f.key, f"{f.path}: vType {vid!r} {attr}: {problem}")
                    into.defined.append(vid)
                    if inside:
                        into.distributions[inside[-1]].add(vid)
                elif tag == "vTypeDistribution":
                    did = element.get("id", "")
                    into.distributions.setdefault(did, set()).update(element.get("vTypes", "").replace(",", " ").split())
                    inside.append(did)
                elif tag in VTYPE_USERS:
                    into.used.add(element.get("type", DEFAULT_VTYPE))
    except (ET.ParseError, OSError, EOFError) as exc:
        raise _unreadable(r, f, exc) from None


def check_network_files(r: ConfigReader, files: tuple[SumoFile, ...], avs: tuple[tuple[str, str], ...],
                        mix_vtype: str | None) -> None:
    """Refuse what SUMO would refuse or silently run without AVs (see the module docstring)."""
    vtypes = _VTypes()
    for f in files:
        if f.role != "net":
            _read_vtypes(r, f, vtypes)
    known = set(vtypes.defined) | BUILT_IN_VTYPES
    listed = ", ".join(sorted(set(vtypes.defined))) or "none"
    driven = vtypes.users_of()
    for vtype, cls in avs:
        if vtype not in known:
            raise r.fail(f"network.avs.{vtype}", f"the network has no vType {vtype!r} (its vTypes: {listed})")
        if mix_vtype is None and vtype not in driven:
            raise r.fail(f"network.avs.{vtype}", f"no vehicle, flow or trip of the network's route and additional "
                                                 f"files uses vType {vtype!r}: class {cls!r} would never drive")
    if mix_vtype is not None:
        if mix_vtype not in known:
            raise r.fail("network.mix.vtype", f"the network has no vType {mix_vtype!r} (its vTypes: {listed})")
        if mix_vtype not in driven:
            raise r.fail("network.mix.vtype", f"no vehicle, flow or trip of the network's route and additional "
                                              f"files uses vType {mix_vtype!r}: no vehicle would become an AV")
