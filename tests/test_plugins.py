"""The plug-in door, from docs/extending.md alone: a family and a strategy written outside the package
(the page's code blocks, written to a module beside the config) train, score, replay and report on a
simulated and on a recorded experiment, in-process and on Flower (real Flower processes), and a bad
plug-in or method key is one error line."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, SMOKE

DOC = REPO / "docs" / "extending.md"
OPENACC = REPO / "tests" / "data" / "openacc"


def doc_blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", DOC.read_text(), flags=re.S)


def plugin_module() -> str:
    """The page's Python blocks that make up ``my_methods.py``, in order."""
    blocks = [b for b in doc_blocks("python") if b.startswith("# my_methods.py")]
    assert len(blocks) == 2  # the family, then the strategy and the registrations
    return "\n".join(blocks)


def methods_tables() -> str:
    """The page's TOML block of [methods.<name>] tables."""
    blocks = [b for b in doc_blocks("toml") if b.lstrip().startswith("[methods.")]
    assert len(blocks) == 1
    return blocks[0]


def cli(args, env, timeout=900):
    return subprocess.run([sys.executable, *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **env})


PLUGIN_TABLES = """
[plugins]
modules = ["my_methods.py"]

[model]
preset = "dynamic"
methods = ["local", "ridge", "ridge_fedmedian", "ridge_personal", "ridge_strong", "ridge_heavy", "fedprox"]
cond_cap = 64

[federated]
rounds = 3
local_steps = 5
personalization_steps = 5

[methods.ridge_heavy]
family = "ridge"
sharing = "fedavg"
alpha = 100.0
"""


@pytest.fixture(scope="module")
def simulated(tmp_path_factory, smoke_data):
    """(root, env) of the smoke experiment with the page's plug-ins, trained and replayed in-process."""
    root = tmp_path_factory.mktemp("plugins_smoke")
    shutil.copytree(smoke_data / "smoke" / "data", root / "results" / "smoke" / "data")
    (root / "my_methods.py").write_text(plugin_module())
    (root / "smoke.toml").write_text(SMOKE.read_text() + PLUGIN_TABLES + "\n" + methods_tables())
    env = {"DRIVEFED_RESULTS": str(root / "results")}
    for command in ("train", "replay"):
        done = cli(["-m", "federated", command, root / "smoke.toml"], env)
        assert done.returncode == 0, done.stderr[-3000:]
    return root, env


def test_a_family_and_a_strategy_from_the_docs_train_score_replay_and_report(simulated):
    root, _ = simulated
    out = root / "results" / "smoke"
    metrics = json.loads((out / "metrics.json").read_text())
    for method in ("ridge", "ridge_fedmedian", "ridge_personal", "ridge_strong", "ridge_heavy", "fedprox"):
        scores = [s for per_v in metrics["rmse"][method].values() for s in per_v.values()]
        assert scores and all(np.isfinite(s) and s < 5.0 for s in scores), (method, scores)
        assert {p.name for p in (out / "models" / method).iterdir()} == {"a1.pt", "p1.pt"}
    assert set(metrics["global_params"]) >= {"ridge_fedmedian", "ridge_strong", "fedprox"}
    # FedMedian of two vehicles is their mean; the personalized model differs from the global one
    assert metrics["rmse"]["ridge_personal"] != metrics["rmse"]["ridge_fedmedian"]
    assert "ridge_fedmedian" in metrics["uncertainty"]
    replay = json.loads((out / "replay.json").read_text())
    assert {"ridge", "ridge_fedmedian", "ridge_personal"} <= set(replay["replay"])
    assert all("speed_rmse" in run for per_v in replay["replay"]["ridge_fedmedian"].values() for run in per_v.values())
    report = (out / "report.md").read_text()
    assert "ridge_fedmedian" in report and "ridge_personal" in report


def test_the_report_places_the_users_methods_by_the_specs_metrics_json_records(simulated, tmp_path):
    """metrics.json records each trained method's spec ([plugins] / [methods]); the report sets ridge_personal beside
    ridge, the local method of its family, and ``make docs``, which imports no plug-in, tables them all."""
    root, env = simulated
    out = root / "results" / "smoke"
    metrics = json.loads((out / "metrics.json").read_text())
    specs = metrics["settings"]["methods"]
    assert specs["ridge_personal"] == {"family": "ridge", "sharing": "fedmedian", "personalization": "eq8", "options": {}}
    assert specs["ridge_strong"]["options"] == {"alpha": 0.1} and specs["local"]["sharing"] == "local"
    assert set(specs) == set(metrics["rmse"])
    report = (out / "report.md").read_text()
    assert "- `ridge_personal` vs `ridge`, a1:" in report and "- `ridge_fedmedian` vs `ridge`, a1:" in report
    page = tmp_path / "results.md"
    done = cli(["-m", "federated", "docs", "--out", page], env)
    assert done.returncode == 0, done.stderr
    for method in ("ridge", "ridge_fedmedian", "ridge_personal", "ridge_strong", "ridge_heavy", "fedprox"):
        assert f"| `{method}` | " in page.read_text(), method


def test_options_of_a_methods_table_reach_the_family(simulated):
    """ridge_heavy (alpha = 100) and ridge_strong (alpha = 0.1, the page's [methods] table), both FedAvg: the
    heavier penalty shrinks the global weights toward zero."""
    root, _ = simulated
    metrics = json.loads((root / "results" / "smoke" / "metrics.json").read_text())
    heavy = np.asarray(metrics["global_params"]["ridge_heavy"]["weights"])
    strong = np.asarray(metrics["global_params"]["ridge_strong"]["weights"])
    assert np.linalg.norm(heavy) < 0.1 * np.linalg.norm(strong)


@pytest.mark.slow
def test_the_users_strategy_on_flower_equals_in_process(simulated, tmp_path):
    """ridge_fedmedian with RUNNER=flower: every node imports my_methods.py from the config's [plugins]; the
    parameters equal the in-process run's within rtol 1e-12."""
    root, _ = simulated
    flower = tmp_path / "flower"
    shutil.copytree(root / "results" / "smoke" / "data", flower / "results" / "smoke" / "data")
    shutil.copy(root / "my_methods.py", flower / "my_methods.py")
    text = (root / "smoke.toml").read_text().replace(
        'methods = ["local", "ridge", "ridge_fedmedian", "ridge_personal", "ridge_strong", "ridge_heavy", "fedprox"]',
        'methods = ["ridge_fedmedian", "ridge_personal"]')
    (flower / "smoke.toml").write_text(text)
    done = cli(["-m", "federated", "train", flower / "smoke.toml", "--runner", "flower"],
               {"DRIVEFED_RESULTS": str(flower / "results")}, timeout=1200)
    assert done.returncode == 0, done.stderr[-4000:]
    on_flower = json.loads((flower / "results" / "smoke" / "metrics.json").read_text())
    in_process = json.loads((root / "results" / "smoke" / "metrics.json").read_text())
    for method in ("ridge_fedmedian", "ridge_personal"):
        np.testing.assert_allclose(on_flower["rmse"][method]["a1"]["wave"], in_process["rmse"][method]["a1"]["wave"],
                                   rtol=1e-12)
    np.testing.assert_allclose(on_flower["global_params"]["ridge_fedmedian"]["weights"],
                               in_process["global_params"]["ridge_fedmedian"]["weights"], rtol=1e-12)


RECORDED = f"""\
seed = 3
step_length = 0.1

[recorded]
format = "openacc"
train = ["{OPENACC / 'mixed_dynamic_part7_excerpt.csv.gz'}"]
test = ["{OPENACC / 'short_setting_dynamic_part26_excerpt.csv.gz'}"]
vehicles = ["TESLA_MODELS", "TOYOTA_RAV4"]

[plugins]
modules = ["my_methods.py"]

[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["local", "ridge_fedmedian", "ridge_personal"]
cond_cap = 32
calibration_starts = 1
residual_scales = [0.0]

[federated]
rounds = 1
local_steps = 2
"""


def test_a_users_family_on_recorded_cars(tmp_path):
    (tmp_path / "my_methods.py").write_text(plugin_module())
    config = tmp_path / "rec.toml"
    config.write_text(RECORDED)
    env = {"DRIVEFED_RESULTS": str(tmp_path / "results")}
    for args in (["-m", "sim", "generate", config], ["-m", "federated", "train", config],
                 ["-m", "federated", "replay", config]):
        done = cli(args, env)
        assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / "results" / "rec"
    metrics = json.loads((out / "metrics.json").read_text())
    for method in ("ridge_fedmedian", "ridge_personal"):
        entry = metrics["recorded"][method]["TESLA_MODELS"]["short_setting_dynamic_part26_excerpt"]
        assert np.isfinite(entry["speed_rmse_windows"]) and entry["windows"] >= 1
    replay = json.loads((out / "replay.json").read_text())
    assert "ridge_fedmedian" in replay["replay"]
    assert "ridge_fedmedian" in (out / "report.md").read_text()


@pytest.mark.parametrize("change, key", [
    (('modules = ["my_methods.py"]', 'modules = ["no_such_module"]'), "plugins.modules"),
    (('modules = ["my_methods.py"]', 'modules = ["broken.py"]'), "plugins.modules"),
    (("alpha = 0.1", "alpha = -1.0"), "methods.ridge_strong.alpha"),
    (("alpha = 0.1", "beta = 0.1"), "methods.ridge_strong.beta"),
    (('sharing = "fedavg"\nalpha = 0.1', 'sharing = "fedmean"\nalpha = 0.1'), "methods.ridge_strong.sharing"),
    (("mu = 0.1", "mu = -0.1"), "methods.fedprox.mu"),
])
def test_a_bad_plugin_or_method_key_is_one_error_line(tmp_path, change, key):
    (tmp_path / "my_methods.py").write_text(plugin_module())
    (tmp_path / "broken.py").write_text("raise RuntimeError('not ready')\n")
    text = SMOKE.read_text() + PLUGIN_TABLES + "\n" + methods_tables()
    assert change[0] in text
    config = tmp_path / "smoke.toml"
    config.write_text(text.replace(change[0], change[1]))
    done = cli(["-m", "federated", "train", config], {"DRIVEFED_RESULTS": str(tmp_path / "results")}, timeout=300)
    assert done.returncode == 2, done.stderr[-2000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and key in lines[0] and str(config) in lines[0], done.stderr[-2000:]
    assert "Traceback" not in done.stderr
