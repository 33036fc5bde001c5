"""The recorded import's consistency checks and impossible samples (sim.recorded.consistency,
sim.recorded.cleaning) through ``python -m sim generate``: a unit mistake or a unit switching within
a run refused with the likely mistake named, impossible samples masked, counted and said, a file
mostly impossible refused, why a car has no training data, what a cleaning rule did to much of a
file said on the terminal, and the shipped OpenACC files passing every check unchanged."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from badinput import check_failure, run_cli, run_inprocess, snapshot
from sim.__main__ import main
from sim.config.experiment import ConfigError, load_config
from sim.recorded.cleaning import Cleaning
from sim.recorded.openacc import import_openacc
from test_pairs_import import follower, pairs_config, write_pairs

REPO = Path(__file__).resolve().parents[1]
SHIPPED_OPENACC = sorted((REPO / "scenarios" / "data" / "openacc").glob("*.csv.gz")) + \
    sorted((REPO / "tests" / "data" / "openacc").glob("*.csv.gz"))


def warnings_of(stderr: str) -> list[str]:
    return [ln.strip() for ln in stderr.replace("\r", "\n").splitlines() if ln.strip().startswith("warning:")]


@pytest.fixture
def earlier(tmp_path, monkeypatch):
    """DRIVEFED_RESULTS holding an earlier experiment's data, and its snapshot."""
    results = tmp_path / "results"
    (results / "exp" / "data").mkdir(parents=True)
    (results / "exp" / "data" / "manifest.json").write_text('{"experiment": "exp"}\n')
    monkeypatch.setenv("DRIVEFED_RESULTS", str(results))
    return results, snapshot(results)


def two_cars(n: int = 1200) -> list[tuple[str, str, dict]]:
    return [("r", "car1", follower(n)), ("r", "car2", follower(n, phase=1.0))]


def manifest(results: Path, name: str = "exp") -> dict:
    return json.loads((results / name / "data" / "manifest.json").read_text())


# ---------------------------------------------------------------- units


@pytest.mark.parametrize("units, scale, likely", [
    ('speed = "km/h"', {}, 'likely the speeds are in m/s, not km/h (set recorded.units.speed = "m/s")'),
    ('gap = "ft"', {}, 'likely the gap is in m, not ft (set recorded.units.gap = "m")'),
    ("", {"speed": 1 / 3.6}, 'likely the speeds are in km/h, not m/s (set recorded.units.speed = "km/h")'),
], ids=["m/s read as km/h", "m read as ft", "km/h read as m/s"])
def test_a_unit_mistake_is_refused_naming_the_likely_unit(tmp_path, write_config, earlier, units, scale, likely):
    from sim.recorded.consistency import UNITS_BAND
    results, before = earlier
    path = write_pairs(tmp_path / "day1.csv", two_cars(), **scale)
    cfg = pairs_config(write_config, [path], units=units)
    outcome = run_inprocess(main, ["generate", str(cfg)])
    check_failure(outcome, 2, [str(path), "the gap changes", "times as fast as ∫(v_L − v) dt", likely,
                               f"accepted {UNITS_BAND[0]:g} to {UNITS_BAND[1]:g}", "units_check = false"],
                  before=before, results=results)


def test_the_units_check_passes_right_units_and_can_be_turned_off(tmp_path, write_config, earlier):
    results, _ = earlier
    path = write_pairs(tmp_path / "day1.csv", two_cars(), speed=1 / 3.6, gap=0.3048)  # written in km/h and ft
    done = run_cli(["-m", "sim", "generate", pairs_config(write_config, [path], units='speed = "km/h"\ngap = "ft"')],
                   env={"DRIVEFED_RESULTS": str(results)})
    assert done.code == 0 and not warnings_of(done.stderr), done.stderr
    cfg = pairs_config(write_config, [path], units='speed = "m/s"\ngap = "ft"')
    refused = run_cli(["-m", "sim", "generate", cfg], env={"DRIVEFED_RESULTS": str(results)})
    check_failure(refused, 2, [str(path), "likely the speeds are in km/h, not m/s"])
    cfg.write_text(cfg.read_text() + "[recorded.cleaning]\nunits_check = false\n")
    assert run_inprocess(main, ["generate", str(cfg)]).code == 0


def test_speeds_switching_unit_within_a_run_are_refused(tmp_path, write_config, earlier):
    results, before = earlier
    c = follower(1200)
    c["v"], c["vl"] = c["v"].copy(), c["vl"].copy()
    c["v"][600:] *= 3.6  # the logger switched to km/h at 60 s
    c["vl"][600:] *= 3.6
    path = write_pairs(tmp_path / "day1.csv", [("r", "car1", c)])
    outcome = run_inprocess(main, ["generate", str(pairs_config(write_config, [path]))])
    check_failure(outcome, 2, [str(path), "run 'r', vehicle 'car1', column 'vl' (leader_speed)", "at 60 s",
                               "as from m/s to km/h", "its unit changes within the recording"],
                  before=before, results=results)


def test_the_cleaning_switches_are_checked_in_the_config(tmp_path, write_config):
    path = write_pairs(tmp_path / "day1.csv", two_cars(400))
    for line, phrase in [("units_check = 1", r"recorded\.cleaning\.units_check: must be true or false, got int 1"),
                         ('impossible = "drop"', r"recorded\.cleaning\.impossible: must be one of 'mask' \| 'refuse'")]:
        cfg = pairs_config(write_config, [path], extra="")
        cfg.write_text(cfg.read_text() + f"[recorded.cleaning]\n{line}\n")
        with pytest.raises(ConfigError, match=phrase):
            load_config(cfg)
    with pytest.raises(ValueError, match="impossible must be one of 'mask' | 'refuse', got 'drop'"):
        Cleaning(impossible="drop")


# ---------------------------------------------------------------- impossible samples


def test_negative_gap_glitches_are_masked_counted_and_said(tmp_path, write_config, earlier):
    """GPS gaps (distance − vehicle length) with a handful of negative samples: masked, not a refused import."""
    results, _ = earlier
    cars = two_cars()
    gap = cars[0][2]["gap"].copy()
    gap[[100, 400, 401, 700, 701, 702, 900, 1100]] = -1.948
    cars[0][2]["gap"] = gap
    path = write_pairs(tmp_path / "day1.csv", cars)
    outcome = run_inprocess(main, ["generate", str(pairs_config(write_config, [path]))])
    assert outcome.code == 0, outcome.stderr
    assert f"warning: {path}: masked 8 impossible gap sample(s) of 2400 (negative gap;" in warnings_of(outcome.stderr)[0]
    entry = manifest(results)["import"]["files"]["day1"]
    assert entry["totals"]["impossible"] == {"gap": 8}
    assert entry["pairs"][0]["impossible"] == {"gap": 8} and "impossible" not in entry["pairs"][1]
    assert entry["pairs"][0]["segments"] == 1  # holes of 0.3 s at most: filled, one segment
    data = np.loadtxt(results / "exp" / "data" / "car1__day1.csv", delimiter=",", skiprows=1)
    assert data.shape[0] == 1200 and data[:, 5].min() > 0
    np.testing.assert_allclose(data[401, 5], gap[399] + (gap[402] - gap[399]) * 2 / 3, rtol=0, atol=2e-6)  # filled


@pytest.mark.parametrize("key, column, start, value, shown", [("v", "v", 0, 1e6, "1e+06 m/s"),
                                                                ("gap", "d", 300, -1.948, "-1.948 m")],
                         ids=["speed 1e6 m/s on every row", "negative gap on 3 rows in 4"])
def test_a_file_mostly_impossible_is_refused(tmp_path, write_config, earlier, key, column, start, value, shown):
    results, before = earlier
    c = follower(1200)
    c[key] = c[key].copy()
    c[key][start:] = value
    path = write_pairs(tmp_path / "day1.csv", [("r", "car1", c)])
    outcome = run_inprocess(main, ["generate", str(pairs_config(write_config, [path]))])
    check_failure(outcome, 2, [str(path), f"column {column!r}: {1200 - start} of its 1200 values are impossible",
                               f"the first {shown} at line {start + 2}", "check recorded.units"],
                  before=before, results=results)


def test_one_impossible_speed_is_masked_and_train_runs(tmp_path, write_config, results_dir):
    """One 1e6 m/s leader speed sample: masked and filled at import; train trains (it crashed on the value)."""
    cars = two_cars()
    vl = cars[0][2]["vl"].copy()
    vl[500] = 1e6
    cars[0][2]["vl"] = vl
    path = write_pairs(tmp_path / "day1.csv", cars)
    test = write_pairs(tmp_path / "day2.csv", [("r", "car1", follower(600, phase=2.0)), ("r", "car2", follower(600, 3.0))])
    cfg = pairs_config(write_config, [path], [test])
    cfg.write_text(cfg.read_text() + '[model]\npreset = "dynamic"\ninputs = ["gap", "dv", "speed", "leader_accel", "accel"]\n'
                   'methods = ["local"]\ncond_cap = 16\nprior = "calibrated"\nresidual_scale = "per_car"\n'
                   'residual_scales = [0.0]\ncalibration_starts = 1\n[federated]\nrounds = 1\nlocal_steps = 1\n'
                   'batch_size = 16\npersonalization_steps = 1\n')
    from federated.__main__ import main as federated_main
    done = run_inprocess(main, ["generate", str(cfg)])
    assert done.code == 0, done.stderr
    trained = run_inprocess(federated_main, ["train", str(cfg)])
    assert trained.code == 0 and "Traceback" not in trained.stderr, trained.stderr[-3000:]
    assert any("masked 1 impossible leader_speed sample(s)" in w for w in warnings_of(done.stderr))
    data = np.loadtxt(results_dir / "exp" / "data" / "car1__day1.csv", delimiter=",", skiprows=1)
    assert data[:, 1].max() < 20 and data[:, 2].max() < 1.0  # leader speed and its accel: no trace of the 1e6
    metrics = json.loads((results_dir / "exp" / "metrics.json").read_text())
    assert all(isinstance(v, float) for c in metrics["calibrated"].values() for v in (c["tau"], c["delta"]))


def test_a_dataset_speed_no_car_drives_is_refused_at_load(tmp_path, write_config, results_dir):
    """Datasets not made by the import (written by hand) meet the same bound when train reads them."""
    from federated.data import DataError, load_experiment
    from sim.recorded.cleaning import MAX_SPEED
    path = write_pairs(tmp_path / "day1.csv", two_cars(400))
    assert run_inprocess(main, ["generate", str(pairs_config(write_config, [path]))]).code == 0
    data = results_dir / "exp" / "data"
    lines = (data / "car1__day1.csv").read_text().splitlines()
    cells = lines[10].split(",")
    cells[3] = "1000000"
    lines[10] = ",".join(cells)
    (data / "car1__day1.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"car1__day1\.csv: line 11, column 'speed': speed 1e\+06 m/s is above "
                                        rf"{MAX_SPEED:g} m/s"):
        load_experiment(data)


# ---------------------------------------------------------------- what the import says


def test_an_empty_mapped_column_is_named(tmp_path, write_config, earlier):
    results, before = earlier
    lines = write_pairs(tmp_path / "day1.csv", two_cars(400)).read_text().splitlines()
    path = tmp_path / "day1.csv"
    path.write_text("\n".join([lines[0] + ",a"] + [ln + "," for ln in lines[1:]]) + "\n")
    columns = 'time = "t"\nvehicle = "id"\nrun = "run"\nspeed = "v"\nleader_speed = "vl"\ngap = "d"\naccel = "a"'
    outcome = run_inprocess(main, ["generate", str(pairs_config(write_config, [path], columns=columns))])
    check_failure(outcome, 2, [str(path), "column 'a' (recorded.columns.accel) has no value in any row"],
                  before=before, results=results)


def test_no_training_data_says_why_per_file_and_rule(tmp_path, write_config, earlier):
    """Jittered 25 Hz timestamps resampled: steps above 1.5 periods cut every recording below 30 s."""
    results, before = earlier
    c = follower(3000, dt=0.04)
    c["t"] = c["t"] + np.random.default_rng(1).uniform(-0.012, 0.012, c["t"].size)
    path = write_pairs(tmp_path / "day1.csv", [("r", "car1", c)], fmt="{!r}")
    outcome = run_inprocess(main, ["generate", str(pairs_config(write_config, [path], extra="resample = true"))])
    check_failure(outcome, 2, [str(path), "vehicle 'car1' has no training data", "day1.csv, run 'r', vehicle 'car1': ",
                               "time step(s) above 0.06 s split it into", "its longest clean stretch"],
                  before=before, results=results)


def test_resampling_splits_at_a_hole_longer_than_max_fill(tmp_path, write_config, results_dir):
    """GPS at 1.25 Hz resampled onto 0.1 s: a 1.2 s step (within 1.5 periods) is a hole above max_fill 1 s."""
    a, b = follower(50, dt=0.8), follower(50, phase=1.0, t0=40.4, dt=0.8)
    path = write_pairs(tmp_path / "gps.csv", [("r", "car1", {k: np.concatenate([a[k], b[k]]) for k in a})], fmt="{!r}")
    cfg = pairs_config(write_config, [path], extra="resample = true")
    assert run_inprocess(main, ["generate", str(cfg)]).code == 0
    assert sorted(manifest(results_dir)["files"]) == ["car1__gps~s0.csv", "car1__gps~s1.csv"]
    entry = manifest(results_dir)["import"]["files"]["gps"]
    assert entry["pairs"][0]["time_gaps"] == 1 and entry["time_gap_above"] == pytest.approx(1.0)
    slow = write_pairs(tmp_path / "slow.csv", [("r", "car1", follower(50, dt=2.0))], fmt="{!r}")
    outcome = run_inprocess(main, ["generate", str(pairs_config(write_config, [slow], extra="resample = true"))])
    check_failure(outcome, 2, [str(slow), "sampling period 2 s is longer than recorded.cleaning.max_fill 1 s",
                               "raise max_fill to at least 2"])


def test_a_rule_masking_much_of_a_file_is_said_on_the_terminal(tmp_path, write_config, results_dir):
    cars = two_cars()
    gap = cars[0][2]["gap"].copy()
    gap[200:560] += 0.8 * (np.arange(360) % 5)  # a sawtooth over 36 s of one car's 120 s
    cars[0][2]["gap"] = gap
    path = write_pairs(tmp_path / "day1.csv", cars)
    outcome = run_cli(["-m", "sim", "generate", pairs_config(write_config, [path])],
                      env={"DRIVEFED_RESULTS": str(results_dir)})
    assert outcome.code == 0, outcome.stderr
    masked = manifest(results_dir)["import"]["files"]["day1"]["totals"]["masked"]["rate"]
    assert masked > 0.05 * 2400
    assert warnings_of(outcome.stderr) == [
        f"warning: {path}: the rate rule masked {masked} of 2400 gap samples ({100 * masked / 2400:.0f} %): "
        "the gap and the speeds disagree there (docs/own-data.md, the cleaning)"]


# ---------------------------------------------------------------- the shipped recordings


def test_the_shipped_openacc_files_pass_every_check_silently():
    """Every OpenACC file the experiments and tests import: slope within 10 % of 1, no refusal, no warning."""
    from sim.recorded.consistency import check_file, file_warnings, units_slope
    assert len(SHIPPED_OPENACC) == 13
    cleaning = Cleaning()
    for path in SHIPPED_OPENACC:
        f = import_openacc(path, None, 0.1, cleaning)
        slope, change, _ = units_slope(f.reports)
        assert 0.9 < slope < 1.1 and change > 15, (path.name, slope, change)
        check_file(f, cleaning, {"speed": "m/s", "gap": "m"}, {}, keys=False)
        assert file_warnings(f, cleaning) == [], path.name
        assert not any(any(r.impossible.values()) or r.jumps for r in f.reports), path.name
