"""The cached single-lane road built by netconvert."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from sim.sumo.network import LANE_ID, LANE_SPEED, LENGTH_QUANTUM, road_length_for, road_network


def test_road_is_built_once_rounded_up_and_long_enough(tmp_path, monkeypatch):
    monkeypatch.setenv("DRIVEFED_CACHE", str(tmp_path))
    net = road_network(1234.0)
    assert net.parent == tmp_path / "sumo" and net.name == f"road_{int(road_length_for(1234.0))}m.net.xml"
    assert road_length_for(1234.0) == pytest.approx(3 * LENGTH_QUANTUM)
    lane = ET.parse(net).getroot().find(f".//lane[@id='{LANE_ID}']")
    assert float(lane.get("length")) >= 1234.0 and float(lane.get("speed")) == LANE_SPEED
    stamp = net.stat().st_mtime_ns
    assert road_network(1400.0) == net and net.stat().st_mtime_ns == stamp  # cache hit, not rebuilt
    assert road_network(1600.0) != net
    assert not [p for p in (tmp_path / "sumo").iterdir() if p.name.startswith(".")]  # no build leftovers
