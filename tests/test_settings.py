"""sim.recorded.settings: the ACC headway setting of every car, read from the OpenACC metadata of the real excerpts."""
from __future__ import annotations

import gzip
from pathlib import Path

from sim.recorded.openacc import import_openacc
from sim.recorded.settings import SETTINGS, openacc_settings, rank, setting_of

DATA = Path(__file__).resolve().parent / "data" / "openacc"
MIXED = DATA / "mixed_dynamic_part7_excerpt.csv.gz"
SHORT = DATA / "short_setting_dynamic_part26_excerpt.csv.gz"


def test_codes_and_order():
    assert setting_of("S") == "short" and setting_of(" l ") == "long" and setting_of("M") == "medium"
    assert setting_of("mixed") is None and setting_of("") is None and setting_of(None) is None
    assert [rank(s) for s in SETTINGS] == [0, 1, 2]


def test_short_file_gives_every_car_short():
    f = import_openacc(SHORT, None, 0.1)
    assert set(f.settings) == set(f.cars)
    assert set(f.settings.values()) == {"short"}
    assert {s.follower for s in f.segments} <= set(f.settings)


def test_mixed_file_is_unknown_although_its_row_says_S():
    row = gzip.open(MIXED, "rt").read().splitlines()[4]
    assert row.startswith("Distance_setting,S")  # the published mixed files carry one S
    f = import_openacc(MIXED, None, 0.1)
    assert set(f.settings.values()) == {None}


def test_one_code_per_vehicle_is_per_car():
    got = openacc_settings("mixed_dynamic_part1", ["S", "L", "M"], ["LEAD", "A", "B"])
    assert got == {"LEAD": "short", "A": "long", "B": "medium"}
    assert openacc_settings("long_setting_x", ["L"], ["LEAD", "A"]) == {"LEAD": "long", "A": "long"}
    assert openacc_settings("x", ["S", "L"], ["LEAD", "A", "B"]) == {"LEAD": None, "A": None, "B": None}


def test_setting_reaches_the_manifest_and_the_trajectories(tmp_path, monkeypatch):
    from sim.config.experiment import load_config
    from sim.recorded.importer import write_recorded
    from federated.data import load_experiment
    cfg = load_config(DATA / "recorded_smoke.toml")
    folder = write_recorded(cfg, out_root=tmp_path)
    data = load_experiment(folder)
    for vd in data.vehicles.values():
        assert all(t.setting is None for t in vd.train.values())  # the mixed excerpt
        assert all(t.setting == "short" for t in vd.test.values())
    import json
    entries = json.loads((folder / "manifest.json").read_text())["files"].values()
    assert {e["setting"] for e in entries} == {None, "short"}
