"""Dataset loading: schema, manifest, and errors that name the file, line and column."""
from __future__ import annotations

import json

import numpy as np
import pytest

from federated.data import DataError, load_experiment, read_trajectory
from federated.model.features import make_feature_spec, training_pairs

HEADER = "time,leader_speed,leader_accel,speed,accel,gap"


def _rows(n=20, dt=0.1):
    t = np.arange(n) * dt
    vl = 15 - 0.5 * t
    v = 15 - 0.4 * t
    return [f"{t[i]:.1f},{float(vl[i])!r},-0.5,{float(v[i])!r},-0.4,{20 - 0.05 * i!r}" for i in range(n)]


def _write_exp(tmp_path, files=None, header=HEADER):
    d = tmp_path / "data"
    d.mkdir()
    files = files or {"v1__cruise.csv": _rows(), "v1__osc.csv": _rows(30)}
    entries = {}
    for name, rows in files.items():
        (d / name).write_text("\n".join([header, *rows]) + "\n")
        vehicle, scenario = name[:-4].split("__")
        entries[name] = {"vehicle": vehicle, "scenario": scenario, "role": "test" if scenario == "osc" else "train", "rows": len(rows)}
    manifest = {"experiment": "e", "step_length": 0.1, "seed": 1, "config_hash": "x", "sumo_version": "1.28.0",
                "vehicles": {"v1": {"class": "acc", "train": ["cruise"], "test": ["osc"]}}, "files": entries}
    (d / "manifest.json").write_text(json.dumps(manifest))
    return d


def test_loads_vehicles_with_roles_and_builds_presets(tmp_path):
    exp = load_experiment(_write_exp(tmp_path), "e")
    v1 = exp.vehicles["v1"]
    assert list(v1.train) == ["cruise"] and list(v1.test) == ["osc"]
    traj = v1.train["cruise"]
    assert traj.speed.shape == (20,) and traj.gap[0] == pytest.approx(20.0)
    x, y = training_pairs(make_feature_spec("paper"), traj, 0.1)
    np.testing.assert_allclose(x[:, 0], traj.leader_speed)
    np.testing.assert_allclose(y, traj.speed)
    x, y = training_pairs(make_feature_spec("dynamic"), traj, 0.1)
    assert x.shape == (19, 4)
    np.testing.assert_allclose(x[:, 1], traj.leader_speed[:-1] - traj.speed[:-1])  # Δv
    np.testing.assert_allclose(y, -0.4, atol=1e-9)  # (v[k+1] − v[k]) / dt


def test_missing_file_is_named(tmp_path):
    d = _write_exp(tmp_path)
    (d / "v1__cruise.csv").unlink()
    with pytest.raises(DataError, match=r"v1__cruise\.csv: dataset file missing"):
        load_experiment(d)


def test_missing_manifest_is_named(tmp_path):
    d = _write_exp(tmp_path)
    (d / "manifest.json").unlink()
    with pytest.raises(DataError, match=r"manifest\.json: manifest missing"):
        load_experiment(d)


def test_nan_names_file_line_and_column(tmp_path):
    rows = _rows()
    cells = rows[6].split(",")
    cells[5] = "nan"
    rows[6] = ",".join(cells)
    d = _write_exp(tmp_path, {"v1__cruise.csv": rows, "v1__osc.csv": _rows(30)})
    with pytest.raises(DataError, match=r"v1__cruise\.csv: line 8, column 'gap': nan"):
        load_experiment(d)


def test_wrong_column_is_named(tmp_path):
    d = _write_exp(tmp_path, header="time,leader_speed,leader_accel,velocity,accel,gap")
    with pytest.raises(DataError, match=r"v1__cruise\.csv: line 1: .*missing columns \['speed'\]"):
        load_experiment(d)


def test_non_number_and_short_row_are_named(tmp_path):
    rows = _rows()
    rows[2] = rows[2].replace("-0.5", "fast", 1)
    d = _write_exp(tmp_path, {"v1__cruise.csv": rows, "v1__osc.csv": _rows(30)})
    with pytest.raises(DataError, match=r"line 4, column 'leader_accel': not a number: 'fast'"):
        load_experiment(d)
    rows = _rows()
    rows[3] = "0.3,15.0"
    path = tmp_path / "short.csv"
    path.write_text("\n".join([HEADER, *rows]))
    with pytest.raises(DataError, match=r"short\.csv: line 5: 2 values, header has 6"):
        read_trajectory(path, "v", "s", 0.1)


def test_row_count_and_time_step_are_checked(tmp_path):
    d = _write_exp(tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    m["files"]["v1__cruise.csv"]["rows"] = 99
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match=r"v1__cruise\.csv: 20 data rows, manifest\.json says 99"):
        load_experiment(d)
    rows = _rows()
    rows[10] = rows[10].replace("1.0,", "1.05,", 1)
    path = tmp_path / "dt.csv"
    path.write_text("\n".join([HEADER, *rows]))
    with pytest.raises(DataError, match=r"dt\.csv: line 12, column 'time'"):
        read_trajectory(path, "v", "s", 0.1)


def test_a_node_reads_only_its_own_vehicle(tmp_path):
    d = _write_exp(tmp_path, {"v1__cruise.csv": _rows(), "v1__osc.csv": _rows(30)})
    (d / "v2__cruise.csv").write_text("garbage")  # another vehicle's file is never opened
    m = json.loads((d / "manifest.json").read_text())
    m["vehicles"]["v2"] = {"class": "acc", "train": ["cruise"], "test": []}
    m["files"]["v2__cruise.csv"] = {"vehicle": "v2", "scenario": "cruise", "role": "train", "rows": 20}
    (d / "manifest.json").write_text(json.dumps(m))
    assert list(load_experiment(d, vehicles={"v1"}).vehicles) == ["v1"]
    with pytest.raises(DataError, match="v2__cruise.csv"):
        load_experiment(d)


def test_a_rewritten_manifest_is_read_afresh_even_of_the_same_size(tmp_path):
    """The manifest's index is kept per process (a Flower worker hosts many nodes), keyed by its
    text: a manifest rewritten at once, to the same size, is checked again."""
    d = _write_exp(tmp_path)
    assert load_experiment(d, vehicles={"v1"}).vehicles["v1"].train["cruise"].rows == 20
    text = (d / "manifest.json").read_text()
    bad = text.replace('"rows": 20', '"rows": 21')
    assert len(bad) == len(text) and bad != text
    (d / "manifest.json").write_text(bad)
    with pytest.raises(DataError, match=r"v1__cruise\.csv: 20 data rows, manifest\.json says 21"):
        load_experiment(d, vehicles={"v1"})
