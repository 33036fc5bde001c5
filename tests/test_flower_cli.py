"""``python -m federated flower``: bad input and a failing federation end with one clear message."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from federated.federation.flower.processes import pids_with_env

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"


CLI_CAP = 900.0  # s a `python -m federated flower` call may take before the test gives up (seconds to a minute idle)


def _cli(*args: str, results: Path, timeout: float = CLI_CAP) -> subprocess.CompletedProcess:
    env = {**os.environ, "DRIVEFED_RESULTS": str(results)}
    return subprocess.run([sys.executable, "-m", "federated", "flower", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_a_bad_config_exits_2_naming_the_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMOKE.read_text() + "\n[federated]\nrounds = 0\n")
    done = _cli("run", str(bad), results=tmp_path / "results")
    assert done.returncode == 2
    assert f"{bad}: federated.rounds: must be an integer >= 1" in done.stderr


def test_a_recorded_experiment_is_sent_to_make_train(tmp_path):
    """The coordinator of `flower run` reads no datasets, so it cannot know a [recorded] experiment's cars."""
    config = REPO / "tests" / "data" / "openacc" / "recorded_smoke.toml"
    done = _cli("run", str(config), results=tmp_path / "results")
    assert done.returncode == 2
    assert done.stderr.startswith("error: ") and len(done.stderr.strip().splitlines()) == 1
    assert f"run `make train CONFIG={config} RUNNER=flower`" in done.stderr
    assert not (tmp_path / "results").exists()


def test_vehicles_without_data_fail_the_run_with_the_missing_file(tmp_path):
    """Nothing generated: every node fails to load its data; the run stops, names the
    file, writes no result and leaves no Flower process behind."""
    results = tmp_path / "results"
    done = _cli("run", str(SMOKE), "--connect-timeout", "60", results=results)
    assert done.returncode == 1
    assert "federation failed" in done.stderr
    assert "vehicle a1: DataError" in done.stderr and "vehicle p1: DataError" in done.stderr
    assert f"{results / 'smoke' / 'data' / 'manifest.json'}: manifest missing" in done.stderr
    assert not (results / "smoke" / "flower").exists()
    kept = [line.split(" kept in ", 1)[1].strip() for line in done.stderr.splitlines() if "Flower logs kept in" in line]
    assert kept and Path(kept[0]).is_dir()  # the logs of the failed run are kept
    work = Path(kept[0]).parent
    assert not pids_with_env(f"FLWR_HOME={work / 'flwr-home'}")
    shutil.rmtree(work)
