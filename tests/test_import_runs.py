"""Folds and headway settings follow recordings (a pairs file's ``run``), not files: the same recordings
in one file with a run column or split into one file each give the same folds, settings and models
(federated.model.folds, sim.recorded.settings, the importer); OpenACC files (no runs) keep theirs."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from badinput import run_inprocess
from federated.data import load_experiment
from federated.model.folds import training_folds
from numerics import assert_close
from sim.__main__ import main
from test_pairs_import import follower, pairs_config, write_pairs

OPENACC = Path(__file__).resolve().parent / "data" / "openacc"
COLUMNS = 'time = "t"\nvehicle = "id"\nrun = "run"\nspeed = "v"\nleader_speed = "vl"\ngap = "d"\nsetting = "acc"'
MODEL = """
[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["local"]
cond_cap = 16
prior = "calibrated"
residual_scale = "per_car"
residual_scales = [0.0, 0.5]
calibration_starts = 1

[federated]
rounds = 1
local_steps = 2
batch_size = 16
personalization_steps = 1
"""
RUNS = {"a": {"car1": follower(500), "car2": follower(500, phase=2.0)},
        "b": {"car1": follower(450, phase=1.0), "car2": follower(450, phase=3.0)}}
SETTING = {"a": "L", "b": "S"}  # each car drove run a at the long headway setting, run b at the short one


def with_setting_column(path: Path) -> Path:
    """Each row's ``acc`` cell: its run's headway setting."""
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0] + ",acc"] + [ln + "," + SETTING[ln.split(",")[2]] for ln in lines[1:]]) + "\n")
    return path


def layouts(tmp_path: Path, write_config, extra: str = "") -> dict[str, Path]:
    """Two configs over the same recordings: ``one`` file ``day`` holding runs a and b, ``split`` into files a and b."""
    one = with_setting_column(write_pairs(tmp_path / "day.csv", [(r, car, c) for r in RUNS for car, c in RUNS[r].items()]))
    split = [with_setting_column(write_pairs(tmp_path / f"{r}.csv", [(r, car, c) for car, c in RUNS[r].items()]))
             for r in RUNS]
    test = with_setting_column(write_pairs(tmp_path / "t.csv", [("a", "car1", follower(400, 4.0)),
                                                                ("a", "car2", follower(400, 5.0))]))
    return {"one": pairs_config(write_config, [one], [test], columns=COLUMNS, extra=extra).rename(tmp_path / "one.toml"),
            "split": pairs_config(write_config, split, [test], columns=COLUMNS, extra=extra).rename(tmp_path / "split.toml")}


def folds_of(vehicle, parts=None) -> list[tuple[list, list]]:
    """Each fold's (training, held-out) trajectories, without the fold's name (a file's or a run's)."""
    return [(train, held) for _, train, held in training_folds(vehicle, parts)]


def imported(tmp_path, write_config, results_dir):
    """The datasets of both layouts, as train reads them."""
    configs = layouts(tmp_path, write_config)
    for cfg in configs.values():
        assert run_inprocess(main, ["generate", str(cfg)]).code == 0
    return [load_experiment(results_dir / name / "data") for name in configs]


def test_a_run_keeps_its_headway_setting_in_a_file_of_several(tmp_path, write_config, results_dir):
    """A car driving run a at L and run b at S: each segment its run's setting, not "mixed" (unknown)."""
    one, split = imported(tmp_path, write_config, results_dir)
    for car in ("car1", "car2"):
        assert [t.setting for t in one.vehicles[car].train_trajectories()] == ["long", "short"]
        assert [t.setting for t in split.vehicles[car].train_trajectories()] == ["long", "short"]
    manifest = json.loads((results_dir / "one" / "data" / "manifest.json").read_text())
    assert {(e["run"], e["setting"]) for e in manifest["files"].values() if e["role"] == "train"} == {
        ("a", "long"), ("b", "short")}
    assert manifest["scenarios"]["day"]["settings"] == {"car1": None, "car2": None}  # the file as a whole: mixed


def test_runs_of_one_file_give_the_folds_of_one_file_each(tmp_path, write_config, results_dir):
    one, split = imported(tmp_path, write_config, results_dir)
    for car in ("car1", "car2"):
        for parts in (None, 2):
            got, want = folds_of(one.vehicles[car], parts), folds_of(split.vehicles[car], parts)
            assert len(got) == len(want) == 2
            for (train, held), (train_w, held_w) in zip(got, want):
                for trajs, trajs_w in ((train, train_w), (held, held_w)):
                    assert [t.rows for t in trajs] == [t.rows for t in trajs_w]
                    for t, w in zip(trajs, trajs_w):
                        for column in ("leader_speed", "speed", "gap", "accel", "leader_accel"):
                            assert_close(getattr(t, column), getattr(w, column), rtol=1e-12)
        assert list(one.vehicles[car].recordings("train")) == ["day/a", "day/b"]


def model_numbers(payload, prefix: str = "") -> dict[str, np.ndarray]:
    """Every number of a model file's payload by its path (``about``, which names the experiment, left out)."""
    if isinstance(payload, dict):
        return {k: v for key in sorted(payload) if key != "about" for k, v in model_numbers(payload[key], f"{prefix}.{key}").items()}
    if isinstance(payload, (list, tuple)):
        return {k: v for i, x in enumerate(payload) for k, v in model_numbers(x, f"{prefix}[{i}]").items()}
    if isinstance(payload, torch.Tensor):
        return {prefix: payload.detach().numpy().astype(np.float64)}
    if isinstance(payload, (int, float)) and not isinstance(payload, bool):
        return {prefix: np.asarray(payload, dtype=np.float64)}
    return {}


@pytest.mark.slow
def test_runs_of_one_file_train_the_models_of_one_file_each(tmp_path, write_config, results_dir):
    """The calibrated law, the residual scale chosen on the folds and the GP: the same, file layout aside."""
    from federated.__main__ import main as federated_main
    configs = layouts(tmp_path, write_config)
    for cfg in configs.values():
        cfg.write_text(cfg.read_text() + MODEL)
        for cli, command in ((main, "generate"), (federated_main, "train")):
            done = run_inprocess(cli, [command, str(cfg)])
            assert done.code == 0, done.stderr[-3000:]
    one, split = results_dir / "one", results_dir / "split"
    files = sorted(p.relative_to(one) for p in (one / "models").rglob("*.pt"))
    assert [str(p) for p in files] == ["models/calibrated/car1.pt", "models/calibrated/car2.pt",
                                       "models/local/car1.pt", "models/local/car2.pt"]
    for name in files:
        got, want = (model_numbers(torch.load(d / name, weights_only=True)) for d in (one, split))
        assert sorted(got) == sorted(want) and got, name
        for key in got:
            assert_close(got[key], want[key], rtol=1e-12, err_msg=f"{name} {key}")
    m1, m2 = (json.loads((d / "metrics.json").read_text()) for d in (one, split))
    assert m1["residual_scale"] == m2["residual_scale"] and m1["calibrated"] == m2["calibrated"]
    assert m1["rmse"] == m2["rmse"]  # the one test file, scored by the same models
    assert {c: sorted(f) for c, f in m1["residual_scale_folds"]["local"].items()} == \
        {c: sorted(f) for c, f in m2["residual_scale_folds"]["local"].items()}


def test_openacc_recordings_are_its_files(tmp_path, write_config, results_dir):
    """No run column: a file is one recording, the folds hold files out as they always did."""
    cfg = write_config(f'seed = 3\nstep_length = 0.1\n[recorded]\nformat = "openacc"\n'
                       f'train = ["{OPENACC / "mixed_dynamic_part7_excerpt.csv.gz"}", '
                       f'"{OPENACC / "short_setting_dynamic_part26_excerpt.csv.gz"}"]\n', name="acc")
    assert run_inprocess(main, ["generate", str(cfg)]).code == 0
    manifest = json.loads((results_dir / "acc" / "data" / "manifest.json").read_text())
    assert not any("run" in e for e in manifest["files"].values())
    data = load_experiment(results_dir / "acc" / "data")
    for car, vd in data.vehicles.items():
        assert vd.recordings("train") == vd.segments("train")
        names = [name for name, _, _ in training_folds(vd)]
        assert names == (sorted(vd.segments("train")) if len(vd.segments("train")) > 1 else ["first half", "second half"])
