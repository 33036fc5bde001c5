"""End-to-end ``make train`` on the smoke config: real SUMO data, every method, files, determinism."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from federated.data import load_experiment
from federated.model.evaluation.scoring import speed_rmse
from federated.model.driver_model import load_model
from federated.pipelines.train import train_main

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"


def _fresh_results(smoke_data: Path, tmp_path: Path) -> Path:
    root = tmp_path / "results"
    shutil.copytree(smoke_data / "smoke" / "data", root / "smoke" / "data")
    return root


@pytest.fixture(scope="session")
def worker_training(smoke_data, tmp_path_factory):
    """The smoke config trained by ``train --jobs 2`` beside a broken config (bad input): the results
    root, the finished command and the broken config."""
    root = tmp_path_factory.mktemp("train_worker")
    shutil.copytree(smoke_data / "smoke" / "data", root / "smoke" / "data")
    broken = root / "broken.toml"
    broken.write_text(SMOKE.read_text() + "\n[federated]\nrounds = 0\n")
    proc = subprocess.run([sys.executable, "-m", "federated", "train", "--jobs", "2", str(broken), str(SMOKE)],
                          env={**os.environ, "DRIVEFED_RESULTS": str(root)}, cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    return SimpleNamespace(root=root, proc=proc, broken=broken)


@pytest.fixture(scope="session")
def trained_twice(smoke_data, tmp_path_factory, worker_training):
    """Two independent trainings of the smoke config (same seed): in this process, and in a worker
    process of ``train --jobs 2`` (:func:`worker_training`)."""
    root = tmp_path_factory.mktemp("train0")
    shutil.copytree(smoke_data / "smoke" / "data", root / "smoke" / "data")
    old = os.environ.get("DRIVEFED_RESULTS")
    os.environ["DRIVEFED_RESULTS"] = str(root)
    try:
        assert train_main([SMOKE]) == 0
    finally:
        if old is None:
            os.environ.pop("DRIVEFED_RESULTS")
        else:
            os.environ["DRIVEFED_RESULTS"] = old
    return [root / "smoke", worker_training.root / "smoke"]


METHODS = {"local", "pooled", "federated", "personalized", "local_mean", "pooled_mean", "federated_mean", "personalized_mean"}


def test_train_writes_metrics_models_report_figures(trained_twice, smoke_data):
    out = trained_twice[0]
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["rmse"]) == METHODS
    data = load_experiment(smoke_data / "smoke" / "data")
    for method in METHODS:
        assert set(metrics["rmse"][method]) == {"a1", "p1"}
        for vehicle in ("a1", "p1"):
            score = metrics["rmse"][method][vehicle]["wave"]
            assert np.isfinite(score) and 0 <= score < 10
            path = out / "models" / method / f"{vehicle}.pt"
            torch.load(path, weights_only=True)  # plain tensors and primitives only
            model = load_model(path)
            # the saved model reproduces the reported score from the recorded test data
            assert speed_rmse(model, data.vehicles[vehicle].test["wave"]) == pytest.approx(score, rel=1e-5, abs=1e-6)
    assert "methods" not in metrics["settings"]  # no [methods] / [plugins]: the built-in table, nothing recorded
    rounds = metrics["rounds"]["federated"]
    assert len(rounds) == metrics["settings"]["federated"]["rounds"]
    assert all(r["replied"] == ["a1", "p1"] and not r["missing"] for r in rounds)
    report = (out / "report.md").read_text()
    assert "## Speed RMSE (m/s) on the test scenarios" in report and "| personalized_mean |" in report
    for fig in ("training_data.png", "knowledge_sharing_wave.png", "personalization_wave.png"):
        assert (out / "figures" / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"figures/{fig}" in report
    # personalization starts from the global θ̂ but ends elsewhere; pooled is one model
    fed, pers = load_model(out / "models/federated_mean/a1.pt"), load_model(out / "models/personalized_mean/a1.pt")
    assert any(not np.array_equal(fed.get_shared()[k], pers.get_shared()[k]) for k in fed.get_shared())
    pa, pp = load_model(out / "models/pooled/a1.pt"), load_model(out / "models/pooled/p1.pt")
    assert all(np.array_equal(pa.get_shared()[k], pp.get_shared()[k]) for k in pa.get_shared())


def test_outputs_record_their_hashes(trained_twice, smoke_data):
    """metrics.json and every model file carry sim_hash (= the manifest's) and model_hash (= the config's)."""
    from federated.config import load_setup

    out = trained_twice[0]
    setup = load_setup(SMOKE)
    metrics = json.loads((out / "metrics.json").read_text())
    manifest = json.loads((smoke_data / "smoke" / "data" / "manifest.json").read_text())
    assert metrics["data"]["sim_hash"] == manifest["sim_hash"] == setup.experiment.sim_hash
    assert metrics["data"]["config_hash"] == manifest["config_hash"]
    assert metrics["model_hash"] == setup.model_hash
    for method in METHODS:
        for vehicle in ("a1", "p1"):
            about = load_model(out / "models" / method / f"{vehicle}.pt").about
            assert about == {"experiment": "smoke", "vehicle": vehicle, "method": method, "preset": "paper",
                             "sim_hash": setup.experiment.sim_hash, "model_hash": setup.model_hash}
    assert (out / "metrics.json").is_symlink() and (out / ".outputs" / "current").is_symlink()


def test_seeded_metrics_are_byte_identical(trained_twice):
    first, second = ((root / "metrics.json").read_bytes() for root in trained_twice)
    assert first == second


def test_training_on_worker_processes_matches_in_process(worker_training, trained_twice):
    """``train --jobs 2``: each config in a worker process, the same bytes as in-process
    (:func:`test_seeded_metrics_are_byte_identical`); a config that fails (bad input) does not stop
    the other, and its status is the command's."""
    proc = worker_training.proc
    assert proc.returncode == 2, proc.stderr
    assert f"error: {worker_training.broken}: federated.rounds: must be an integer >= 1" in proc.stderr
    assert proc.stdout.startswith("smoke: wrote ")
    assert (trained_twice[1] / "metrics.json").read_bytes() == (trained_twice[0] / "metrics.json").read_bytes()


def test_missing_dataset_fails_cleanly_and_writes_nothing(smoke_data, tmp_path, monkeypatch, capsys):
    root = _fresh_results(smoke_data, tmp_path)
    (root / "smoke" / "data" / "p1__brake.csv").unlink()
    monkeypatch.setenv("DRIVEFED_RESULTS", str(root))
    assert train_main([SMOKE]) == 2
    err = capsys.readouterr().err
    assert "p1__brake.csv: dataset file missing" in err
    assert sorted(p.name for p in (root / "smoke").iterdir()) == ["data"]


def test_nan_in_dataset_names_file_and_line(smoke_data, tmp_path, monkeypatch, capsys):
    root = _fresh_results(smoke_data, tmp_path)
    path = root / "smoke" / "data" / "a1__brake.csv"
    lines = path.read_text().splitlines()
    cells = lines[5].split(",")
    cells[3] = "nan"
    lines[5] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    monkeypatch.setenv("DRIVEFED_RESULTS", str(root))
    assert train_main([SMOKE]) == 2
    assert "a1__brake.csv: line 6, column 'speed'" in capsys.readouterr().err
    assert not (root / "smoke" / "metrics.json").exists()


def test_bad_federated_key_names_key_and_file(tmp_path, capsys):
    cfg = tmp_path / "smoke.toml"
    cfg.write_text(SMOKE.read_text() + "\n[federated]\nrounds = 0\n")
    assert train_main([cfg]) == 2
    assert f"{cfg}: federated.rounds: must be an integer >= 1" in capsys.readouterr().err
    cfg.write_text(SMOKE.read_text() + "\n[federated]\nrouds = 3\n")
    assert train_main([cfg]) == 2
    assert "federated.rouds: unknown key" in capsys.readouterr().err


def test_cli_exit_code(smoke_data, tmp_path):
    env = {**os.environ, "DRIVEFED_RESULTS": str(tmp_path / "empty")}
    proc = subprocess.run([sys.executable, "-m", "federated", "train", str(SMOKE)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "manifest.json: manifest missing" in proc.stderr


def test_report_is_a_function_of_the_results_folder_and_its_section_list(trained_twice):
    from federated.report import document, train_sections

    out = trained_twice[0]
    metrics = json.loads((out / "metrics.json").read_text())
    before = (out / "report.md").read_bytes()
    assert document.render_report(out).encode() == before  # nothing but the folder's files goes in

    def extra(results):
        return f"## Extra\n\n{len(results.metrics['rmse'])} methods"

    sections = list(document.SECTIONS)
    sections.insert(sections.index(train_sections.section_rmse) + 1, extra)
    text = document.render_report(out, sections)
    assert f"## Extra\n\n{len(metrics['rmse'])} methods" in text
    assert text.index("## Speed RMSE") < text.index("## Extra") < text.index("## Federation rounds")
    assert "## Extra" not in document.render_report(out)  # the default list is not changed by a caller
    assert isinstance(document.SECTIONS, tuple)


def test_uncertainty_scores_sit_beside_the_rmse_and_are_reproducible_from_the_models(trained_twice, smoke_data):
    from federated.model.evaluation.uncertainty import LEVELS, gaussian_scores, one_step

    out = trained_twice[0]
    metrics = json.loads((out / "metrics.json").read_text())
    unc = metrics["uncertainty"]
    assert set(unc) == METHODS
    data = load_experiment(smoke_data / "smoke" / "data")
    for method in METHODS:
        for vehicle in ("a1", "p1"):
            score = unc[method][vehicle]["wave"]["one_step"]
            assert set(score) == {"points", "nlpd", "coverage_90", "coverage_95", "width_90", "width_95", "reliability"}
            assert len(score["reliability"]) == len(LEVELS) and 0 <= score["coverage_90"] <= score["coverage_95"] <= 1
            assert "rollout" not in unc[method][vehicle]["wave"]  # the smoke config is the paper preset
            again = gaussian_scores(*one_step(load_model(out / "models" / method / f"{vehicle}.pt"),
                                              data.vehicles[vehicle].test["wave"]))
            assert again["nlpd"] == pytest.approx(score["nlpd"], rel=1e-5)
            assert again["coverage_95"] == pytest.approx(score["coverage_95"], abs=1e-6)
    report = (out / "report.md").read_text()
    assert "## Predictive uncertainty" in report and "## Expected behaviour of the predictive uncertainty" in report
    for fig in ("uncertainty/reliability.png", "uncertainty/bands_wave.png"):
        assert (out / "figures" / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"figures/{fig}" in report


def test_results_page_generator_on_the_smoke_results(trained_twice, tmp_path, monkeypatch):
    """``python -m federated docs`` on a real trained experiment: the page holds its metrics' numbers."""
    import statistics
    from federated.__main__ import main as federated_main
    from federated.report.results_page import BEGIN, END, fmt
    monkeypatch.setenv("DRIVEFED_RESULTS", str(trained_twice[0].parent))
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{BEGIN}\nold\n{END}\noutro\n")
    assert federated_main(["docs", "--out", str(tmp_path / "results.md"), "--readme", str(readme)]) == 0
    page = (tmp_path / "results.md").read_text()
    metrics = json.loads((trained_twice[0] / "metrics.json").read_text())
    assert "## smoke" in page
    for method, per_v in metrics["rmse"].items():
        median = statistics.median(x for per_s in per_v.values() for x in per_s.values())
        assert f"| `{method}` | {fmt(median)} |" in page, method
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("outro\n") and "old" not in text and "smoke" in text
