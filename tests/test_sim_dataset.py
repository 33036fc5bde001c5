"""`python -m sim generate`: dataset schema, manifest, determinism, atomic failure, CLI errors."""
from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, SCENARIOS

from sim.__main__ import main
from sim.datasets.recorder import COLUMNS

SMOKE = SCENARIOS / "smoke" / "smoke.toml"


def read_folder(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_smoke_dataset_schema_and_manifest(results_dir):
    assert main(["generate", str(SMOKE)]) == 0
    data = results_dir / "smoke" / "data"
    manifest = json.loads((data / "manifest.json").read_text())
    expected_files = {"a1__cruise.csv", "a1__brake.csv", "a1__wave.csv", "p1__brake.csv", "p1__wave.csv"}
    assert set(manifest["files"]) == expected_files
    assert {p.name for p in data.iterdir()} == expected_files | {"manifest.json"}
    assert manifest["experiment"] == "smoke" and manifest["seed"] == 3 and manifest["step_length"] == 0.1
    assert manifest["sumo_version"] == "SUMO 1.28.0" and len(manifest["config_hash"]) == 64
    assert manifest["classes"]["acc"] == {"K": [0.3, 0.6, -0.01], "tau": 1.5, "delta": 5.0, "a_min": -4.0,
                                          "a_max": 2.5, "actuator_lag": 0.2, "noise_gap": 0.1, "noise_speed": 0.05}
    assert manifest["vehicles"]["a1"] == {"class": "acc", "train": ["cruise", "brake"], "test": ["wave"]}
    assert manifest["scenarios"]["brake"]["kind"] == "decel" and manifest["scenarios"]["brake"]["samples"] == 40
    assert manifest["files"]["a1__wave.csv"]["role"] == "test" and manifest["files"]["p1__brake.csv"]["role"] == "train"
    for name, entry in manifest["files"].items():
        with (data / name).open() as fh:
            rows = list(csv.reader(fh))
        assert tuple(rows[0]) == COLUMNS
        values = np.array(rows[1:], dtype=float)
        assert len(values) == entry["rows"] == manifest["scenarios"][entry["scenario"]]["samples"]
        assert np.isfinite(values).all()
        col = {c: values[:, j] for j, c in enumerate(COLUMNS)}
        np.testing.assert_allclose(np.diff(col["time"]), 0.1, atol=1e-9)
        assert col["gap"].min() > 0 and col["speed"].min() >= 0
        np.testing.assert_allclose(col["gap"], col["leader_pos"] - 5.0 - col["pos"], atol=2e-6)
        # positions advance by the ballistic trapezoid of the logged speeds
        np.testing.assert_allclose(np.diff(col["pos"]), 0.05 * (col["speed"][1:] + col["speed"][:-1]), atol=2e-6)


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, monkeypatch, write_config):
    outputs = []
    other = write_config(SMOKE.read_text().replace("seed = 3", "seed = 4"), "smoke")
    for i, cfg in enumerate([SMOKE, SMOKE, other]):
        monkeypatch.setenv("DRIVEFED_RESULTS", str(tmp_path / f"run{i}"))
        assert main(["generate", str(cfg)]) == 0
        outputs.append(read_folder(tmp_path / f"run{i}" / "smoke" / "data"))
    first, again, reseeded = outputs
    csvs = [n for n in first if n.endswith(".csv")]
    assert all(first[n] == again[n] for n in csvs)
    # a1 has sensor noise: a new seed changes its data; p1 has none, so it does not
    assert first["a1__wave.csv"] != reseeded["a1__wave.csv"]
    assert first["p1__wave.csv"] == reseeded["p1__wave.csv"]


def test_failing_generate_leaves_previous_results_intact(results_dir, write_config, capsys):
    text = SMOKE.read_text()
    good = write_config(text, "exp")
    assert main(["generate", str(good)]) == 0
    data = results_dir / "exp" / "data"
    before = read_folder(data)
    # same experiment, but the leader now brakes to a stop and p1 brakes at most 0.3 m/s²
    brake = "speed_end = 4.0\nrate = 2.0\nstart = 0.5\nduration = 4.0"
    assert brake in text and text.count("a_min = -5.0") == 1
    bad = write_config(text.replace(brake, "speed_end = 0.0\nrate = 5.0\nstart = 0.5\nduration = 8.0")
                       .replace("a_min = -5.0", "a_min = -0.3"), "exp")
    assert main(["generate", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "collision: follower 'p1' ran into 'leader' at t=" in err and "gap" in err and str(bad) in err
    assert read_folder(data) == before
    assert sorted(p.name for p in (results_dir / "exp").iterdir()) == ["data"]  # no temp folders left


def test_config_error_exits_2_with_file_and_key_and_writes_nothing(results_dir, write_config, capsys):
    bad = write_config(SMOKE.read_text().replace("tau = 2.5", "tau = -2.5"), "broken")
    assert main(["generate", str(SMOKE), str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: classes.passive.tau: must be > 0" in err
    assert not results_dir.exists()  # validated everything before running anything


def test_cli_entry_point_runs_as_a_module(results_dir, write_config):
    cfg = write_config(SMOKE.read_text().replace('test = ["wave"]', "test = []")
                       .replace('train = ["cruise", "brake"]', 'train = ["cruise"]'), "tiny")
    proc = subprocess.run([sys.executable, "-m", "sim", "generate", str(cfg)], cwd=REPO, capture_output=True,
                          text=True, env={**__import__("os").environ, "DRIVEFED_RESULTS": str(results_dir)})
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (results_dir / "tiny" / "data").iterdir()) == [
        "a1__cruise.csv", "manifest.json", "p1__brake.csv"]
    bad = subprocess.run([sys.executable, "-m", "sim", "generate", str(cfg.parent / "nope.toml")], cwd=REPO,
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "nope.toml: cannot read config" in bad.stderr


@pytest.mark.parametrize("name", ["exp1_knowledge_sharing", "exp2_heterogeneity"])
def test_shipped_experiments_generate(results_dir, name):
    assert main(["generate", str(SCENARIOS / f"{name}.toml")]) == 0
    manifest = json.loads((results_dir / name / "data" / "manifest.json").read_text())
    rows = {f: e["rows"] for f, e in manifest["files"].items()}
    if name == "exp1_knowledge_sharing":
        assert rows == {"v1_cruise__cruise.csv": 197, "v2_decel__decel.csv": 197, "v3_accel__accel.csv": 197,
                        "v1_cruise__oscillation.csv": 500, "v2_decel__oscillation.csv": 500,
                        "v3_accel__oscillation.csv": 500}
    else:
        assert set(rows) == {"aggressive__oscillation.csv", "passive__oscillation.csv",
                             "aggressive__oscillation_holdout.csv", "passive__oscillation_holdout.csv"}
        assert manifest["files"]["passive__oscillation.csv"]["roles"] == ["train", "test"]


def test_write_dataset_failing_midway_keeps_the_old_folder(tmp_path):
    from sim.datasets.recorder import write_dataset

    folder = tmp_path / "exp" / "data"
    write_dataset(folder, {"a.csv": "x\n1\n"}, {"files": {"a.csv": {}}})
    before = read_folder(folder)
    with pytest.raises(ValueError, match="plain name"):
        write_dataset(folder, {"b.csv": "new\n", "../escape.csv": "bad\n"}, {})
    assert read_folder(folder) == before
    assert sorted(p.name for p in folder.parent.iterdir()) == ["data"]
