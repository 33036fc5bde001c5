"""``sim.base.cli.run_each``: the per-config loop of ``train`` / ``replay``, in order or on worker
processes (real forked processes; the per-config work here is a toy that sleeps, fails or dies)."""
from __future__ import annotations

import os
import time
from pathlib import Path

from sim.base.cli import run_each


def _toy(path: Path) -> tuple[int, str]:
    """ok.* succeed, bad.* are bad input (2), dies.* kill their process, slow.* take a moment."""
    if path.stem.startswith("slow"):
        time.sleep(0.3)
    if path.stem.startswith("bad"):
        return 2, f"{path}: bad input"
    if path.stem.startswith("dies"):
        os._exit(9)
    return 0, f"{path.stem}: done in {os.getpid()}"


def test_in_order_stops_at_the_first_failure(capsys):
    assert run_each([Path("ok1"), Path("bad"), Path("ok2")], _toy, jobs=1) == 2
    out, err = capsys.readouterr()
    assert out.splitlines() == [f"ok1: done in {os.getpid()}"]
    assert err.strip() == "error: bad: bad input"


def _errors(err: str) -> list[str]:
    """The ``error:`` lines of stderr (the progress bar redraws with carriage returns around them)."""
    return sorted(part for line in err.splitlines() for part in line.split("\r") if part.startswith("error: "))


def test_workers_run_every_config_and_return_the_first_failure_in_the_given_order(capsys):
    paths = [Path("slow_ok"), Path("dies"), Path("bad"), Path("ok")]
    assert run_each(paths, _toy, jobs=2, desc="toy") == 1  # dies comes before bad in the given order
    out, err = capsys.readouterr()
    done = {line.split(":")[0]: int(line.rsplit(" ", 1)[1]) for line in out.splitlines()}
    assert set(done) == {"slow_ok", "ok"}
    assert os.getpid() not in done.values()  # ran in the workers
    bad, dies = _errors(err)
    assert bad == "error: bad: bad input"
    assert dies.startswith("error: dies: worker pid ") and dies.endswith("exited with status 9")


def test_workers_all_succeeding_return_zero(capsys):
    assert run_each([Path("ok1"), Path("ok2"), Path("ok3")], _toy, jobs=2) == 0
    out, err = capsys.readouterr()
    assert sorted(line.split(":")[0] for line in out.splitlines()) == ["ok1", "ok2", "ok3"]
    assert _errors(err) == []


def test_largest_datasets_go_first(results_dir):
    from sim.datasets.recorder import largest_first

    for name, size in (("small", 10), ("big", 1000), ("mid", 100)):
        (results_dir / name / "data").mkdir(parents=True)
        (results_dir / name / "data" / "a.csv").write_text("x" * size)
    configs = [Path(f"scenarios/{n}.toml") for n in ("none", "small", "big", "mid", "also_none")]
    assert [c.stem for c in largest_first(configs)] == ["big", "mid", "small", "none", "also_none"]


def test_work_that_must_run_alone_runs_after_the_workers_in_this_process(capsys):
    paths = [Path("ok_alone"), Path("ok1"), Path("bad_alone"), Path("ok2")]
    assert run_each(paths, _toy, jobs=2, alone=lambda p: p.stem.endswith("_alone")) == 2
    out, err = capsys.readouterr()
    done = [(line.split(":")[0], int(line.rsplit(" ", 1)[1])) for line in out.splitlines()]
    assert [name for name, _ in done][-1] == "ok_alone"  # after the pool's two
    assert dict(done)["ok_alone"] == os.getpid() and os.getpid() not in (dict(done)["ok1"], dict(done)["ok2"])
    assert _errors(err) == ["error: bad_alone: bad input"]


def test_a_training_on_flower_is_run_alone(write_config):
    from federated.pipelines.train import on_flower

    smoke = (Path(__file__).resolve().parents[1] / "scenarios" / "smoke" / "smoke.toml").read_text()
    inprocess = write_config(smoke, "here")
    flower = write_config(smoke + "\n[federated]\nrunner = \"flower\"\n", "there")
    broken = write_config(smoke + "\n[federated]\nrunner = \"pigeon\"\n", "broken")
    assert not on_flower(inprocess) and on_flower(flower) and not on_flower(broken)
    assert on_flower(inprocess, "flower") and not on_flower(flower, "inprocess")
