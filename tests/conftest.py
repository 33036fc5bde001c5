"""Shared fixtures: results/cache folders in tmp, config writing, the paper's classes, the smoke
experiment's datasets generated once for the whole session."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from sim.base.threads import one_thread_each

one_thread_each()  # each test worker a thread per library, as the commands (before numpy and torch are imported)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from sim.config.experiment import VehicleClass  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "scenarios"
SMOKE = SCENARIOS / "smoke" / "smoke.toml"

# The files that take longest, longest first (seconds of one test worker on 2 cores, from
# ``--durations``): `make test` hands them out first (``--dist loadfile --no-loadscope-reorder``),
# so that their waiting on Flower processes overlaps the rest of the suite instead of ending it.
# xdist's default order, by number of tests per file, put these few-test files last. A
# scheduling hint only: a file not named here runs after them, in collection order.
LONGEST_FIRST = ("test_pfl_flower.py", "test_flower_tls.py", "test_flower_runs.py", "test_plugins.py",
                 "test_flower_node_kill.py", "test_bad_input_federated.py", "test_flower_cli.py", "test_flower_recorded.py",
                 "test_sim_sweep.py", "test_families.py", "test_signals.py", "test_setting_effect.py", "test_setting_law.py",
                 "test_setting_gp.py", "test_fed_pipeline.py", "test_sim_traffic.py", "test_bad_input_sim.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: collection order otherwise


AGGRESSIVE = VehicleClass(name="aggressive", K=(0.01, 10.0, -0.01), tau=0.5, delta=5.0, a_min=-5.0, a_max=3.0)
PASSIVE = VehicleClass(name="passive", K=(10.0, 0.01, -0.01), tau=2.5, delta=7.0, a_min=-5.0, a_max=3.0)
ACC = VehicleClass(name="acc", K=(0.3, 0.6, -0.01), tau=1.5, delta=5.0, a_min=-5.0, a_max=3.0)


def wave(dt: float = 0.1, high: float = 15.0, low: float = 5.0, rate: float = 1.0,
         cruise: float = 5.0, hold: float = 5.0, tail: float = 5.0) -> np.ndarray:
    """Leader speeds of a cruise → decel → low → accel → cruise wave on the step grid."""
    ramp = (high - low) / rate
    knots_t = np.cumsum([0.0, cruise, ramp, hold, ramp, tail])
    knots_v = [high, high, low, low, high, high]
    n = int(round(knots_t[-1] / dt))
    return np.interp(np.arange(n) * dt, knots_t, knots_v)


@pytest.fixture
def results_dir(tmp_path, monkeypatch) -> Path:
    out = tmp_path / "results"
    monkeypatch.setenv("DRIVEFED_RESULTS", str(out))
    return out


@pytest.fixture
def write_config(tmp_path):
    """write_config(text, name="exp") -> path of a TOML file holding the dedented text."""
    def write(text: str, name: str = "exp") -> Path:
        path = tmp_path / f"{name}.toml"
        path.write_text(textwrap.dedent(text))
        return path
    return write


@pytest.fixture(scope="session")
def smoke_data(tmp_path_factory) -> Path:
    """A results root holding ``smoke/data/``: the smoke config's datasets, generated once a session
    by ``python -m sim generate`` (real SUMO). Read-only for its users: a test that changes data
    copies ``smoke/data`` into its own folder first."""
    root = tmp_path_factory.mktemp("smoke_results")
    proc = subprocess.run([sys.executable, "-m", "sim", "generate", str(SMOKE)], cwd=REPO, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "DRIVEFED_RESULTS": str(root)})
    assert proc.returncode == 0, proc.stderr
    assert (root / "smoke" / "data" / "manifest.json").is_file()
    return root
