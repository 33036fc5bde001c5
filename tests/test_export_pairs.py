"""``python -m sim export-pairs``: it writes only a new or empty folder or one it wrote itself (its
marker, every file as it wrote it), so it never removes a user's file; and the config it writes
trains as written (``python -m federated train``)."""
from __future__ import annotations

import gzip
import json
import shutil

import numpy as np
import pytest

from badinput import check_failure, run_cli, run_inprocess, run_pipeline, snapshot
from conftest import SMOKE
from sim.__main__ import main

MARKER = ".drivefed-export.json"


def recording(vehicle: str, n: int = 400, phase: float = 0.0) -> list[str]:
    t = np.arange(n) * 0.1
    vl, v = 14 + np.sin(t / 5 + phase), 14 + np.sin((t - 1) / 5 + phase)
    gap = 20 + np.concatenate([[0.0], np.cumsum(((vl - v)[:-1] + (vl - v)[1:]) * 0.05)])
    return [f"{t[k]:.1f},{vehicle},r1,{v[k]:.6f},{vl[k]:.6f},{gap[k]:.6f}" for k in range(n)]


@pytest.fixture
def mine(tmp_path, results_dir):
    """The user's folder: their recordings ``day1.csv.gz`` and their config ``pairs.toml``, generated."""
    folder = tmp_path / "mine"
    folder.mkdir()
    text = "\n".join(["t,id,run,v,vl,d", *recording("car1"), *recording("car2", phase=1.0)]) + "\n"
    (folder / "day1.csv.gz").write_bytes(gzip.compress(text.encode(), mtime=0))
    config = folder / "pairs.toml"
    config.write_text('seed = 1\nstep_length = 0.1\n[recorded]\nformat = "pairs"\ntrain = ["day1.csv.gz"]\n'
                      '[recorded.columns]\ntime = "t"\nvehicle = "id"\nrun = "run"\nspeed = "v"\nleader_speed = "vl"\n'
                      'gap = "d"\n')
    assert run_inprocess(main, ["generate", str(config)]).code == 0
    return folder, config


@pytest.mark.parametrize("config_name", ["pairs.toml", "mine.toml"])
def test_export_into_the_users_own_folder_is_refused_and_removes_nothing(mine, results_dir, config_name):
    """The folder of the user's recordings and config (even one named pairs.toml, as an export's) is not an export."""
    folder, config = mine
    if config_name != config.name:
        config = config.rename(folder / config_name)
        assert run_inprocess(main, ["generate", str(config)]).code == 0
    before = snapshot(folder)
    outcome = run_inprocess(main, ["export-pairs", str(config), "--out", str(folder)])
    check_failure(outcome, 2, [folder, "--out", "holds other files", MARKER, "export-pairs did not write it"],
                  before=before, results=folder)


def test_export_into_a_folder_of_raw_data_is_refused(mine, tmp_path):
    folder, config = mine
    raw = tmp_path / "raw"
    raw.mkdir()
    shutil.copy(folder / "day1.csv.gz", raw / "day1.csv.gz")
    before = snapshot(raw)
    outcome = run_inprocess(main, ["export-pairs", str(config), "--out", str(raw)])
    check_failure(outcome, 2, [raw, "holds other files (day1.csv.gz)"], before=before, results=raw)


def test_an_earlier_export_is_replaced_unless_a_file_in_it_is_not_as_export_pairs_wrote_it(mine, tmp_path):
    folder, config = mine
    out = tmp_path / "export"
    out.mkdir()  # an empty folder may be written
    assert run_inprocess(main, ["export-pairs", str(config), "--out", str(out)]).code == 0
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "day1.csv.gz", "pairs.toml"]
    written = json.loads((out / MARKER).read_text())["files"]
    assert sorted(written) == ["day1.csv.gz", "pairs.toml"]
    again = run_inprocess(main, ["export-pairs", str(config), "--out", str(out)])
    assert again.code == 0, again.stderr  # an earlier export, as written: replaced
    (out / "notes.txt").write_text("keep")
    before = snapshot(out)
    check_failure(run_inprocess(main, ["export-pairs", str(config), "--out", str(out)]), 2,
                  [out, "holds other files (notes.txt)"], before=before, results=out)
    (out / "notes.txt").unlink()
    with (out / "pairs.toml").open("a") as f:
        f.write('\n[federated]\nrounds = 3\n')  # the user trained the export with their own schedule
    before = snapshot(out)
    check_failure(run_inprocess(main, ["export-pairs", str(config), "--out", str(out)]), 2,
                  [out / "pairs.toml", "changed since export-pairs wrote it"], before=before, results=out)
    (out / MARKER).write_text("{not json")
    before = snapshot(out)
    check_failure(run_inprocess(main, ["export-pairs", str(config), "--out", str(out)]), 2,
                  [out / MARKER, "not an export's record"], before=before, results=out)


def test_the_exported_config_trains_as_exported(smoke_data, tmp_path):
    """The smoke experiment (simulated) exported, imported and trained by the command lines, the config untouched."""
    results = tmp_path / "results"
    shutil.copytree(smoke_data / "smoke" / "data", results / "smoke" / "data")
    env = {"DRIVEFED_RESULTS": str(results), "DRIVEFED_CACHE": str(tmp_path / "cache")}
    out = tmp_path / "smoke_pairs"
    done = run_cli(["-m", "sim", "export-pairs", SMOKE, "--out", out], env=env)
    assert done.code == 0, done.stderr[-3000:]
    run_pipeline(out / "pairs.toml", ["sim generate", "federated train"], env, timeout=600)
    metrics = json.loads((results / "pairs" / "metrics.json").read_text())
    assert set(metrics["calibrated"]) == {"a1", "p1"}  # the recorded pipeline: each car's law calibrated
