"""Sweeps (sim.datasets.sweep): byte-identical datasets for any jobs or runner, killed workers, killed folder swaps."""
from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import REPO

import sim.datasets.sweep
from sim.base.atomic import recover_folder, replace_folder
from sim.config.experiment import load_config
from sim.datasets.generate import leader_profiles
from sim.datasets.sweep import sweep

SWEEP = """
seed = 4
test = ["wave"]
[profiles.wave]
kind = "oscillation"
speed_high = 12.0
speed_low = 5.0
decel_rate = 1.5
accel_rate = 1.5
cruise_before = 1.0
hold_low = 1.0
duration = 15.0
[profiles.brake]
kind = "decel"
speed_start = 12.0
speed_end = 0.0
rate = 3.0
start = 1.0
duration = 9.0
[classes.noisy]
K = [0.3, 0.6, -0.01]
tau = 1.5
delta = 5.0
a_min = -4.0
a_max = 2.5
actuator_lag = 0.2
noise_gap = 0.1
noise_speed = 0.05
[classes.krauss]
model = "sumo"
car_follow_model = "Krauss"
[vehicles.n1]
class = "noisy"
train = ["brake"]
[vehicles.k1]
class = "krauss"
train = ["brake"]
[fleet]
size = 8
seed = 3
[fleet.families.lin]
share = 0.5
k_s = { uniform = [0.1, 0.4] }
k_v = { uniform = [0.4, 0.8] }
k_a = 0.0
tau = { uniform = [1.0, 2.0] }
delta = 4.0
a_min = -5.0
a_max = 3.0
[fleet.families.acc]
share = 0.5
model = "sumo"
car_follow_model = "ACC"
tau = { uniform = [1.0, 1.5] }
[fleet.scenarios]
train = { draw = 1, from = ["wave", "brake"] }
minutes = { uniform = [0.2, 0.5] }
"""


def digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_datasets_identical_for_jobs_and_ray(tmp_path, write_config, monkeypatch):
    import ray

    monkeypatch.setattr(sim.datasets.sweep, "BATCH_FOLLOWERS", 3)  # several batches per experiment
    cfgs = [load_config(write_config(SWEEP, "sw")), load_config(REPO / "scenarios" / "smoke" / "smoke.toml")]
    assert len(sim.datasets.sweep.plan(cfgs[0], leader_profiles(cfgs[0]))) >= 4
    out = {}
    for label, jobs, runner in (("j1", 1, "local"), ("j2", 2, "local"), ("ray", 1, "ray")):
        if runner == "ray":
            ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
        try:
            result = sweep(cfgs, jobs=jobs, runner=runner, out_root=tmp_path / label)
        finally:
            if runner == "ray":
                ray.shutdown()
        assert all(isinstance(v, Path) for v in result.values()), result
        out[label] = digests(tmp_path / label)
    assert len(out["j1"]) == 2 + 2 + 8 * 2 + 1 + 6  # sw: n1, k1 (brake, wave), 8 fleet (train + wave), manifest; smoke
    assert out["j1"] == out["j2"] == out["ray"]


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except FileNotFoundError:
        return []


def test_killed_worker_fails_its_batch_others_written_rerun_recovers(tmp_path, write_config):
    good = write_config(SWEEP, "good")
    victim = write_config("""
        [profiles.long]
        kind = "cruise"
        speed = 5.0
        duration = 12000.0  # long enough to outlast the good experiment's batches on a loaded machine
        [classes.acc]
        K = [0.3, 0.6, -0.01]
        tau = 1.5
        delta = 5.0
        a_min = -4.0
        a_max = 2.5
        [vehicles.slow]
        class = "acc"
        train = ["long"]
    """, "victim")
    results = tmp_path / "results"
    previous = results / "victim" / "data"
    previous.mkdir(parents=True)
    (previous / "manifest.json").write_text("previous\n")
    env = {**os.environ, "DRIVEFED_RESULTS": str(results), "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "sim", "generate", "--jobs", "2", str(good), str(victim)]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (results / "good" / "data" / "manifest.json").exists():  # good's batches are done: the rest is victim's
            for child in _children(proc.pid):
                os.kill(child, signal.SIGKILL)
                killed.append(child)
            break
        time.sleep(0.02)
    out, err = proc.communicate(timeout=120)
    assert killed, f"no worker left to kill: {err[-2000:]}"
    assert proc.returncode == 1, err[-2000:]
    assert "batch victim#0 failed (worker pid" in err and "killed by signal 9" in err and "victim:slow/long" in err
    assert (previous / "manifest.json").read_text() == "previous\n"  # the failed experiment kept its data
    assert len(list((results / "good" / "data").iterdir())) == 2 + 2 + 8 * 2 + 1  # every file of the good experiment
    before = digests(results / "good")
    rerun = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert digests(results / "good") == before
    assert (results / "victim" / "data" / "slow__long.csv").exists()
    assert sorted(p.name for p in results.rglob(".*")) == []  # no staging or moved-aside folders left


KILL_BETWEEN_RENAMES = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    import sim.base.atomic as atomic
    real = os.replace
    def replace(src, dst):
        real(src, dst)
        if Path(dst).name.startswith(".data.old-"):
            os.kill(os.getpid(), signal.SIGKILL)  # between the two renames of the swap
    atomic.os.replace = replace
    atomic.replace_folder(Path(sys.argv[1]), lambda staging: (staging / "f.txt").write_text("new"))
""")


def test_kill_between_the_two_renames_then_rerun_recovers(tmp_path, results_dir, write_config):
    folder = tmp_path / "exp" / "data"
    folder.mkdir(parents=True)
    (folder / "f.txt").write_text("old")
    proc = subprocess.run([sys.executable, "-c", KILL_BETWEEN_RENAMES, str(folder)], cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    left = sorted(p.name.split("-")[0] for p in folder.parent.iterdir())
    assert not folder.exists() and left == [".data.old", ".data.tmp"]
    recover_folder(folder)  # what every later replace_folder does first
    assert (folder / "f.txt").read_text() == "old" and [p.name for p in folder.parent.iterdir()] == ["data"]
    # the same through a real rerun of generate after a kill at the same point
    cfg = write_config((REPO / "scenarios" / "smoke" / "smoke.toml").read_text(), "smoke")
    from sim.__main__ import main
    assert main(["generate", "--jobs", "1", str(cfg)]) == 0
    data = results_dir / "smoke" / "data"
    first = digests(data)
    proc = subprocess.run([sys.executable, "-c", KILL_BETWEEN_RENAMES, str(data)], cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL and not data.exists()
    assert main(["generate", "--jobs", "1", str(cfg)]) == 0
    assert digests(data) == first and [p.name for p in data.parent.iterdir()] == ["data"]


def test_live_process_staging_is_left_alone(tmp_path):
    folder = tmp_path / "data"
    mine = tmp_path / f".data.tmp-{os.getpid()}-abc"
    mine.mkdir()
    replace_folder(folder, lambda s: (s / "x").write_text("1"))
    assert mine.exists() and (folder / "x").read_text() == "1"


@pytest.mark.parametrize("runner", ["nope"])
def test_unknown_runner(runner):
    with pytest.raises(ValueError, match="runner must be one of"):
        sweep([], runner=runner)


def test_one_batch_equals_the_engine_run_by_run():
    """Runs sharing one SUMO instance give sim.sumo.engine.simulate's datasets byte for byte
    (noise, actuator lag, the stiff passive class, saturation and stops, mixed lengths)."""
    import numpy as np
    from conftest import ACC, AGGRESSIVE, PASSIVE, wave

    from sim.sumo.batch import Member, Run, run_batch
    from sim.config.experiment import VehicleClass
    from sim.sumo.controllers import LinearACC
    from sim.sumo.engine import Follower, simulate
    from sim.datasets.recorder import trajectory_csv

    noisy = VehicleClass(name="noisy", K=(0.3, 0.6, -0.01), tau=1.5, delta=5.0, a_min=-2.0, a_max=1.0,
                         actuator_lag=0.2, noise_gap=0.1, noise_speed=0.05)
    stop = np.concatenate([np.full(20, 12.0), np.linspace(12.0, 0.0, 41), np.zeros(30), np.linspace(0, 8, 41)])
    profiles = {"wave": wave(rate=2.5), "stop": stop, "short": wave()[:57]}
    runs, refs = [], []
    for i, (vc, scen) in enumerate([(noisy, "stop"), (PASSIVE, "stop"), (AGGRESSIVE, "wave"), (ACC, "short"),
                                    (noisy, "wave"), (PASSIVE, "short")]):
        runs.append(Run(f"r{i}", profiles[scen], (Member(f"v{i}", vc, seed=100 + i),)))
        refs.append(simulate(profiles[scen], [Follower(f"v{i}", LinearACC(vc, seed=100 + i))], step_length=0.1,
                             seed=100 + i, verify_every=1))
    platoon = (Member("a", noisy, 7), Member("b", PASSIVE, 8), Member("c", AGGRESSIVE, 9))
    runs.append(Run("platoon", stop, platoon))
    refs.append(simulate(stop, [Follower(m.name, LinearACC(m.vehicle_class, seed=m.seed)) for m in platoon],
                         step_length=0.1, verify_every=1))
    got = run_batch(runs, step_length=0.1)
    assert any(ref.accel.min() <= -2.0 + 1e-9 for ref in refs[:1])  # the noisy class saturates at a_min
    for run, mine, ref in zip(runs, got, refs):
        for i in range(len(run.members)):
            assert trajectory_csv(mine, i) == trajectory_csv(ref, i), (run.key, i)


def test_stale_leftovers_of_dead_processes_are_removed(tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / "x").write_text("current")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)  # a pid that has exited
    for name in (f".data.tmp-{pid}-aaa", f".data.old-{pid}-bbb", ".data.tmp-legacy1", ".data.old-legacy2"):
        (tmp_path / name).mkdir()
    recover_folder(folder)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"] and (folder / "x").read_text() == "current"
