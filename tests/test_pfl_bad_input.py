"""Bad input to the personalized-FL baselines, through the CLI: an unknown algorithm, a hyperparameter out of
its domain (the options' own checks: tests/test_pfl_*.py), an algorithm that does not apply to the family, IFCA with more clusters than vehicles, a value to choose on folds with no grid
or on Flower — one
``error:`` line naming the file and the key, exit 2, nothing written."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import REPO, SMOKE

BASE = """
[model]
preset = "dynamic"
methods = {methods}
{tables}
"""


GRIDLESS = """
from dataclasses import dataclass
from federated.federation.strategies.fedavg import FedAvg
from federated.registry import register_strategy

@dataclass(frozen=True)
class Options:
    c: float | str = 1.0

class Gridless(FedAvg):
    name = "gridless"
    Options = Options

register_strategy("gridless", Gridless)
"""


@pytest.mark.parametrize("methods, tables, key, words", [
    ('["local", "fedmagic"]', "", "model.methods", "fedmagic"),
    ('["ditto"]', "[methods.ditto]\nlam = -1.0", "methods.ditto.lam", ">= 0"),
    ('["ifca"]', "[methods.ifca]\nk = 0", "methods.ifca.k", ">= 1"),
    ('["ifca"]', "[methods.ifca]\nk = 3", "methods.ifca.k", "3 cluster models for 2 vehicles"),
    ('["idm_meta"]', '[methods.idm_meta]\nfamily = "idm"\nsharing = "perfedavg"\npersonalization = "adapt"',
     "methods.idm_meta", "family 'idm' trains otherwise"),
    ('["ditto"]', '[methods.ditto]\nlam = "folds"\n[federated]\nrunner = "flower"', "methods.ditto.lam",
     "chosen in-process"),
    ('["mine"]', '[plugins]\nmodules = ["gridless.py"]\n[methods.mine]\nfamily = "gp"\nsharing = "gridless"\nc = "folds"',
     "methods.mine.c", "grid to choose it from on training folds is empty"),
])
def test_a_bad_baseline_is_one_error_line_and_nothing_written(tmp_path, methods, tables, key, words):
    (tmp_path / "gridless.py").write_text(GRIDLESS)
    config = tmp_path / "smoke.toml"
    config.write_text(SMOKE.read_text() + BASE.format(methods=methods, tables=tables))
    results = tmp_path / "results"
    done = subprocess.run([sys.executable, "-m", "federated", "train", str(config)], cwd=REPO, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "DRIVEFED_RESULTS": str(results)})
    assert done.returncode == 2, done.stderr[-2000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and f"{config}: {key}" in lines[0] and words in lines[0], done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    assert not results.exists() or not any(results.rglob("*"))
