"""``[recorded] format = "pairs"`` (sim.recorded.pairs_format): columns and units, runs and time gaps,
the sampling period and resampling, recorded accelerations, and the round trip with
``python -m sim export-pairs`` on the OpenACC excerpts."""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from numerics import assert_close
from sim.__main__ import main
from sim.config.experiment import ConfigError, load_config
from sim.recorded.importer import load_recorded, recorded_dataset

OPENACC = Path(__file__).resolve().parent / "data" / "openacc"
MIXED = OPENACC / "mixed_dynamic_part7_excerpt.csv.gz"
PARTIAL = OPENACC / "short_setting_dynamic_part26_excerpt.csv.gz"
DT = 0.1


def follower(n: int, phase: float = 0.0, t0: float = 0.0, dt: float = DT) -> dict[str, np.ndarray]:
    """A follower whose gap agrees with its speeds (trapezoid), SI units."""
    t = t0 + np.arange(n) * dt
    vl = 14 + 2 * np.sin(t / 6 + phase)
    v = 14 + 2 * np.sin((t - 1.5) / 6 + phase)
    dv = vl - v
    gap = 20 + np.concatenate([[0.0], np.cumsum((dv[:-1] + dv[1:]) / 2 * dt)])
    return {"t": t, "vl": vl, "v": v, "gap": gap}


def write_pairs(path: Path, recordings: list[tuple[str, str, dict]], speed=1.0, gap=1.0, fmt="{:.6f}") -> Path:
    """A pairs file with columns t, id, run, v, vl, d; speeds divided by ``speed``, gaps by ``gap`` (units)."""
    rows = ["t,id,run,v,vl,d"]
    for run, vehicle, c in recordings:
        for k in range(c["t"].size):
            rows.append(",".join([f"{c['t'][k]:.3f}", vehicle, run, fmt.format(float(c["v"][k] / speed)),
                                  fmt.format(float(c["vl"][k] / speed)), fmt.format(float(c["gap"][k] / gap))]))
    text = "\n".join(rows) + "\n"
    path.write_bytes(gzip.compress(text.encode(), mtime=0) if path.name.endswith(".gz") else text.encode())
    return path


def pairs_config(write_config, train, test=(), units="", extra="", step=DT, columns=None) -> Path:
    quote = lambda ps: ", ".join(f'"{p}"' for p in ps)  # noqa: E731
    columns = columns or 'time = "t"\nvehicle = "id"\nrun = "run"\nspeed = "v"\nleader_speed = "vl"\ngap = "d"'
    return write_config(f"seed = 1\nstep_length = {step}\n[recorded]\nformat = \"pairs\"\ntrain = [{quote(train)}]\n"
                        f"test = [{quote(test)}]\n{extra}\n[recorded.columns]\n{columns}\n"
                        + (f"[recorded.units]\n{units}\n" if units else ""))


def test_units_are_converted_to_si(tmp_path, write_config):
    c = follower(400)
    si = write_pairs(tmp_path / "si.csv", [("r", "car1", c)], fmt="{!r}")
    us = write_pairs(tmp_path / "us.csv.gz", [("r", "car1", c)], speed=0.44704, gap=0.3048, fmt="{!r}")
    cfg_si = load_config(pairs_config(write_config, [si]))
    cfg_us = load_config(pairs_config(write_config, [us], units='speed = "mph"\ngap = "ft"'))
    (seg_si,), (seg_us,) = load_recorded(cfg_si).files["si"].segments, load_recorded(cfg_us).files["us"].segments
    for name in ("speed", "leader_speed", "gap"):
        assert_close(getattr(seg_us, name), getattr(seg_si, name))
    assert_close(seg_si.speed, c["v"])
    kmh = write_pairs(tmp_path / "kmh.csv", [("r", "car1", c)], speed=1 / 3.6, fmt="{!r}")
    seg = load_recorded(load_config(pairs_config(write_config, [kmh], units='speed = "km/h"'))).files["kmh"].segments[0]
    assert_close(seg.leader_speed, c["vl"])


def test_runs_and_time_gaps_make_segments_counted_in_the_manifest(tmp_path, write_config):
    a, b = follower(500), follower(450, phase=1.0, t0=60.0)  # b: a second piece 10 s after the first
    c = follower(400, phase=2.0)
    path = write_pairs(tmp_path / "day1.csv", [("r1", "car1", {k: np.concatenate([a[k], b[k]]) for k in a}),
                                               ("r2", "car1", c), ("r1", "car2", c)])
    cfg = load_config(pairs_config(write_config, [path]))
    imp = load_recorded(cfg)
    texts, manifest = recorded_dataset(cfg, imp)
    assert sorted(texts) == ["car1__day1~s0.csv", "car1__day1~s1.csv", "car1__day1~s2.csv", "car2__day1.csv"]
    pairs = manifest["import"]["files"]["day1"]["pairs"]
    assert [(p["follower"], p["run"], p["time_gaps"], p["segments"]) for p in pairs] == [
        ("car1", "r1", 1, 2), ("car1", "r2", 0, 1), ("car2", "r1", 0, 1)]
    entries = manifest["files"]
    assert [entries[f"car1__day1~s{k}.csv"]["rows"] for k in range(3)] == [500, 450, 400]
    assert entries["car1__day1~s1.csv"]["start"] == 60.0 and entries["car1__day1~s0.csv"]["position"] is None
    scen = manifest["scenarios"]["day1"]
    assert scen["kind"] == "pairs" and scen["runs"] == ["r1", "r2"] and scen["vehicles"] == ["car1", "car2"]
    assert scen["sampling_period"] == pytest.approx(DT) and manifest["import"]["files"]["day1"]["resampled"] is None
    assert manifest["vehicles"] == {"car1": {"class": "recorded", "train": ["day1"], "test": []},
                                    "car2": {"class": "recorded", "train": ["day1"], "test": []}}


def test_glitches_holes_and_short_fragments_are_cleaned_as_openacc(tmp_path, write_config):
    c = follower(900)
    lines = write_pairs(tmp_path / "x.csv", [("r", "car1", c)]).read_text().splitlines()
    for k in range(400, 405):  # a 0.5 s hole: interpolated
        cells = lines[1 + k].split(",")
        cells[5] = ""
        lines[1 + k] = ",".join(cells)
    for k in range(600, 620):  # a sawtooth: masked, then split (2 s > max_fill)
        cells = lines[1 + k].split(",")
        cells[5] = repr(float(cells[5]) + 0.8 * (k % 5))
        lines[1 + k] = ",".join(cells)
    path = tmp_path / "x.csv"
    path.write_text("\n".join(lines) + "\n")
    cfg = load_config(pairs_config(write_config, [path]))
    (rep,) = load_recorded(cfg).files["x"].reports
    assert rep.cells_interpolated["gap"] == 5 and rep.masked["rate"] > 10
    assert rep.segments == 1 and rep.dropped_fragments == 1  # the ~28 s after the sawtooth is under 30 s


def test_recorded_accelerations_are_used_when_mapped(tmp_path, write_config):
    c = follower(400)
    path = tmp_path / "acc.csv"
    rows = ["t,id,v,vl,d,a,al"] + [f"{c['t'][k]:.3f},car1,{float(c['v'][k])!r},{float(c['vl'][k])!r},{float(c['gap'][k])!r},{0.01 * k!r},"
                                   f"{-0.02 * k!r}" for k in range(400)]
    path.write_text("\n".join(rows) + "\n")
    cols = 'time = "t"\nvehicle = "id"\nspeed = "v"\nleader_speed = "vl"\ngap = "d"\naccel = "a"\nleader_accel = "al"'
    cfg = load_config(pairs_config(write_config, [path], columns=cols, units='accel = "ft/s^2"'))
    imp = load_recorded(cfg)
    texts, manifest = recorded_dataset(cfg, imp)
    data = np.loadtxt(texts["car1__acc.csv"].splitlines(), delimiter=",", skiprows=1)
    assert_close(data[:, 4], np.round(0.01 * np.arange(400) * 0.3048, 6), atol=1e-6)
    assert_close(data[:, 2], np.round(-0.02 * np.arange(400) * 0.3048, 6), atol=1e-6)
    assert "run" not in manifest["import"]["files"]["acc"]["pairs"][0] and manifest["scenarios"]["acc"]["runs"] is None


def test_sampling_period_must_match_unless_resampled(tmp_path, write_config, results_dir, capsys):
    c = follower(1000, dt=0.04)  # 25 Hz
    path = write_pairs(tmp_path / "fast.csv", [("r", "car1", c)], fmt="{!r}")
    cfg_path = pairs_config(write_config, [path])
    assert main(["generate", str(cfg_path)]) == 2
    err = capsys.readouterr().err
    assert f"error: {path}: column 't': sampling period 0.04 s (the median time step) differs from step_length 0.1 s" in err
    assert "recorded.resample = true" in err and not results_dir.exists()
    cfg = load_config(pairs_config(write_config, [path], extra="resample = true"))
    imp = load_recorded(cfg)
    (seg,) = imp.files["fast"].segments
    grid = np.arange(seg.rows) * DT
    assert seg.rows == int(np.floor(39.96 / DT + 1e-9)) + 1
    assert_close(seg.speed, np.interp(grid, c["t"], c["v"]))
    _, manifest = recorded_dataset(cfg, imp)
    assert manifest["import"]["files"]["fast"]["resampled"]["from_period"] == pytest.approx(0.04)


def test_pairs_keys_belong_to_the_pairs_format(write_config, tmp_path):
    path = write_config(f'seed = 1\nstep_length = 0.1\n[recorded]\nformat = "openacc"\ntrain = ["{MIXED}"]\n'
                        '[recorded.units]\nspeed = "km/h"\n')
    with pytest.raises(ConfigError, match=r'recorded\.units: only with format = "pairs"'):
        load_config(path)
    f = write_pairs(tmp_path / "a.csv", [("r", "car1", follower(400))])
    for columns, phrase in [('time = "t"\nvehicle = "id"\nspeed = "v"\nleader_speed = "vl"', r"recorded\.columns\.gap: missing"),
                            ('time = "t"\nvehicle = "t"\nspeed = "v"\nleader_speed = "vl"\ngap = "d"',
                             r"recorded\.columns\.vehicle: column 't' is also time's"),
                            ('time = "t"\nvehicle = "id"\nspeed = "v"\nleader_speed = "vl"\ngap = "d"\nlane = "x"',
                             r"recorded\.columns\.lane: unknown key")]:
        with pytest.raises(ConfigError, match=phrase):
            load_config(pairs_config(write_config, [f], columns=columns))


# ---------------------------------------------------------------- export-pairs and back

def dataset_columns(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    manifest = json.loads((folder / "manifest.json").read_text())
    out = {}
    for name in manifest["files"]:
        lines = (folder / name).read_text().splitlines()
        header = lines[0].split(",")
        values = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
        out[name] = {h: values[:, j] for j, h in enumerate(header)} | {"_text": (folder / name).read_text()}
    return out


def test_openacc_import_exported_as_pairs_reimports_the_same_datasets(write_config, results_dir, capsys):
    cfg = write_config(f'seed = 1\nstep_length = 0.1\n[recorded]\nformat = "openacc"\ntrain = ["{MIXED}"]\n'
                       f'test = ["{PARTIAL}"]\n', name="acc")
    assert main(["generate", str(cfg)]) == 0
    assert main(["export-pairs", str(cfg)]) == 0
    out = results_dir / "acc" / "pairs"
    assert "acc: wrote 2 pairs file(s) and pairs.toml" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == sorted([MIXED.name, PARTIAL.name, "pairs.toml", ".drivefed-export.json"])
    header = gzip.decompress((out / MIXED.name).read_bytes()).decode().splitlines()[0]
    assert header == "time,vehicle,run,speed,leader_speed,gap,accel,leader_accel,setting"  # OpenACC states settings
    assert main(["generate", str(out / "pairs.toml")]) == 0
    before, after = dataset_columns(results_dir / "acc" / "data"), dataset_columns(results_dir / "pairs" / "data")
    assert sorted(before) == sorted(after)
    for name in before:
        a, b = before[name], after[name]
        for col in ("time", "leader_speed", "leader_accel", "speed", "accel", "gap"):
            np.testing.assert_array_equal(b[col], a[col], err_msg=f"{name} {col}")  # the same cells
        # positions integrate the speeds: the first import from the unrounded ones, the second from the
        # datasets' 1e-6 rounding, so they differ by up to rows x 0.5e-6 x dt
        for col in ("pos", "leader_pos"):
            np.testing.assert_allclose(b[col], a[col], rtol=0, atol=a[col].size * 1e-7 + 1e-6, err_msg=f"{name} {col}")
    m1 = json.loads((results_dir / "acc" / "data" / "manifest.json").read_text())
    m2 = json.loads((results_dir / "pairs" / "data" / "manifest.json").read_text())
    assert m1["vehicles"] == m2["vehicles"]
    for name, e in m1["files"].items():
        f = m2["files"][name]
        assert (f["scenario"], f["segment"], f["segments"], f["role"], f["rows"], f["setting"]) == (
            e["scenario"], e["segment"], e["segments"], e["role"], e["rows"], e["setting"])
    assert {e["setting"] for e in m1["files"].values()} == {None, "short"}  # the mixed file's cars: unknown
    assert m2["import"]["totals"]["masked"] == {"rate": 0, "drift": 0}


def test_export_refuses_a_folder_it_did_not_write(write_config, results_dir, tmp_path, capsys):
    cfg = write_config(f'seed = 1\nstep_length = 0.1\n[recorded]\nformat = "openacc"\ntrain = ["{MIXED}"]\n', name="acc")
    assert main(["export-pairs", str(cfg)]) == 2
    assert "manifest missing: no datasets" in capsys.readouterr().err
    assert main(["generate", str(cfg)]) == 0
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(["export-pairs", str(cfg), "--out", str(mine)]) == 2
    assert "holds other files (notes.txt)" in capsys.readouterr().err
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert main(["export-pairs", str(cfg), "--out", str(tmp_path / "new")]) == 0
    assert main(["export-pairs", str(cfg), "--out", str(tmp_path / "new")]) == 0  # an earlier export is replaced


def with_settings(path: Path, settings: dict[str, list[str]]) -> Path:
    """Add a column ``acc`` to a pairs file written by :func:`write_pairs`: per vehicle its rows' cells in turn."""
    lines = path.read_text().splitlines()
    seen: dict[str, int] = {}
    out = [lines[0] + ",acc"]
    for line in lines[1:]:
        vehicle = line.split(",")[1]
        cells = settings[vehicle]
        out.append(line + "," + cells[seen.get(vehicle, 0) % len(cells)])
        seen[vehicle] = seen.get(vehicle, 0) + 1
    path.write_text("\n".join(out) + "\n")
    return path


SETTING_COLUMNS = 'time = "t"\nvehicle = "id"\nrun = "run"\nspeed = "v"\nleader_speed = "vl"\ngap = "d"\nsetting = "acc"'


def test_a_setting_column_gives_each_car_its_headway_setting(tmp_path, write_config, results_dir):
    from sim.datasets.generate import generate
    f = with_settings(write_pairs(tmp_path / "s.csv", [("r", "car1", follower(400)), ("r", "car2", follower(400, 1.0)),
                                                      ("r", "car3", follower(400, 2.0)), ("r", "car4", follower(400, 3.0))]),
                      {"car1": ["L"], "car2": ["short", ""], "car3": ["S", "L"], "car4": [""]})
    cfg = load_config(pairs_config(write_config, [f], columns=SETTING_COLUMNS))
    imp = load_recorded(cfg)
    assert imp.files["s"].file.settings == {"car1": "long", "car2": "short", "car3": None, "car4": None}
    assert imp.files["s"].file.details["mixed_settings"] == ["car3"]  # its rows state two: unknown in this file
    manifest = json.loads((generate(cfg) / "manifest.json").read_text())
    got = {e["vehicle"]: e["setting"] for e in manifest["files"].values()}
    assert got == {"car1": "long", "car2": "short", "car3": None, "car4": None}


def test_a_bad_setting_cell_names_line_and_column(tmp_path, write_config):
    from sim.recorded.pairs_format import PairsError
    f = with_settings(write_pairs(tmp_path / "b.csv", [("r", "car1", follower(50))]), {"car1": ["L", "L", "huge"]})
    cfg = load_config(pairs_config(write_config, [f], columns=SETTING_COLUMNS))
    with pytest.raises(PairsError, match=r"b\.csv: line 4, column 'acc': setting 'huge' is not one of short, medium, long"):
        load_recorded(cfg)
