"""SIGTERM at any instant of a command: exit 143 with one ``error:`` line, and the results either
untouched or complete (the line says which), never a silent exit.

Real ``python -m federated replay`` runs of the smoke experiment (its datasets from the session's
``smoke_data``, trained once for the module with a small schedule) signalled at a spread of
instants, after the results were swapped in, and inside a garbage-collector callback, where
Python drops the exception a signal handler raises (a ``sitecustomize`` on the run's
``PYTHONPATH`` sends the signal from there once SUMO is loaded). The worker pool's signals
run on a toy command (real forked workers, real signals, each item swapping a results folder
in through :func:`federated.outputs.staged_outputs`), and ``sim generate --runner ray``
(a local Ray instance, whose start installs its own SIGTERM handler) is signalled once Ray runs.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from badinput import REPO, error_lines, snapshot
from federated.federation.flower.processes import pids_with_env

SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"
# Trains in a few seconds; a replay of the two vehicles' test runs and short platoons.
SMALL = ('\n[model]\nmethods = ["local"]\n[federated]\nrounds = 1\nlocal_steps = 2\n'
         '[replay]\nplatoon_size = 2\nsettle = 2.0\ntail = 5.0\n')
COMPLETE = "after the results were written: {exp} is complete"
UNTOUCHED = "terminated (SIGTERM); no results half-written"


def run(args, env, *, signal_at: float | None = None, after_stdout: str | None = None, group: bool = False,
        ready=None, timeout: float = 300.0) -> dict:
    """``python <args>`` in its own process group, sent SIGTERM ``signal_at`` s after it starts, or as soon
    as ``after_stdout`` is on its stdout, or once ``ready()`` holds (to the whole group if ``group``).
    {"code", "stdout", "stderr", "signalled": whether it was still running when signalled}."""
    proc = subprocess.Popen([sys.executable, *map(str, args)], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO), **env},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    started = time.monotonic()
    stdout = ""
    if after_stdout is not None:
        while after_stdout not in stdout and proc.poll() is None and time.monotonic() - started < timeout:
            stdout += proc.stdout.readline()
    elif ready is not None:
        while not ready() and proc.poll() is None and time.monotonic() - started < timeout:
            time.sleep(0.02)
    elif signal_at is not None:
        while proc.poll() is None and time.monotonic() - started < signal_at:
            time.sleep(0.01)
    signalled = (signal_at, after_stdout, ready) != (None, None, None) and proc.poll() is None
    if signalled:
        os.killpg(proc.pid, signal.SIGTERM) if group else proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=timeout)
    return {"code": proc.returncode, "stdout": stdout + out, "stderr": err, "signalled": signalled}


def one_line(outcome: dict, code: int, text: str) -> None:
    """Exit ``code``, no traceback, exactly one ``error:`` line, holding ``text``."""
    detail = f"exit {outcome['code']}, stderr:\n{outcome['stderr'][-3000:]}"
    assert outcome["code"] == code, detail
    assert "Traceback" not in outcome["stderr"] and "Exception ignored" not in outcome["stderr"], detail
    errors = error_lines(outcome["stderr"])
    assert len(errors) == 1 and text in errors[0], detail


def replay_is_complete(exp: Path) -> None:
    """Every output a user reads is there, and replay.json is this experiment's whole record."""
    record = json.loads((exp / "replay.json").read_text())
    assert record["experiment"] == exp.name and record["replay"]["local"]
    for name in ("metrics.json", "report.md", "models", "figures/replay"):
        assert (exp / name).exists(), name
    assert not [p for p in (exp / ".outputs").iterdir() if p.name.startswith(".staging-")]


@pytest.fixture(scope="module")
def smoke(smoke_data, tmp_path_factory):
    """(config, env, results folder, seconds a replay takes, the outcome of a replay signalled on its
    last line): the smoke experiment trained, and replayed once into its results."""
    root = tmp_path_factory.mktemp("signals")
    results = root / "results"
    (results / "smoke").mkdir(parents=True)
    os.symlink(smoke_data / "smoke" / "data", results / "smoke" / "data")
    config = root / "smoke.toml"
    config.write_text(SMOKE.read_text() + SMALL)
    env = {"DRIVEFED_RESULTS": str(results), "DRIVEFED_CACHE": str(root / "cache")}
    done = run(["-m", "federated", "train", config], env)
    assert done["code"] == 0, done["stderr"][-3000:]
    started = time.monotonic()
    plain = run(["-m", "federated", "replay", config], env)
    assert plain["code"] == 0, plain["stderr"][-3000:]
    seconds = time.monotonic() - started
    # signalled after its last line: an exit function that waits keeps the process there until the signal
    # lands (without it a fast exit may beat the signal, and there would be nothing to test)
    hook = root / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(textwrap.dedent("""
        import atexit, time

        @atexit.register
        def _wait_for_the_signal():
            end = time.monotonic() + 120
            while time.monotonic() < end:
                time.sleep(0.01)
    """))
    last = run(["-m", "federated", "replay", config], {**env, "PYTHONPATH": f"{hook}{os.pathsep}{REPO}"},
               after_stdout="smoke: wrote")
    return config, env, results, seconds, last


def test_a_sigterm_after_the_results_were_swapped_in_says_they_are_complete(smoke):
    """Signalled as its last line appears: the results are in, and the line says so (not a silent 143)."""
    _, _, results, _, last = smoke
    assert last["signalled"] and "smoke: wrote" in last["stdout"]
    one_line(last, 143, "terminated (SIGTERM) " + COMPLETE.format(exp=results / "smoke"))
    replay_is_complete(results / "smoke")


def test_a_sigterm_lost_in_a_garbage_collector_callback_still_ends_the_replay(smoke, tmp_path):
    """Python drops the exception a handler raises inside a gc callback; the recorded signal still stops
    the replay before its results are swapped in."""
    config, env, results, _, _ = smoke
    hook = tmp_path / "hook"
    hook.mkdir()
    fired = tmp_path / "fired"
    (hook / "sitecustomize.py").write_text(textwrap.dedent(f"""
        import gc, os, signal, sys

        def _signal_inside_a_collection(phase, info):
            if phase == "start" and "libsumo" in sys.modules:  # SUMO is loaded: the runs are under way
                gc.callbacks.remove(_signal_inside_a_collection)
                open({str(fired)!r}, "w").close()
                os.kill(os.getpid(), signal.SIGTERM)  # the handler runs here, inside the callback

        gc.callbacks.append(_signal_inside_a_collection)
    """))
    before = snapshot(results)
    outcome = run(["-m", "federated", "replay", config], {**env, "PYTHONPATH": f"{hook}{os.pathsep}{REPO}"})
    assert fired.exists(), outcome["stderr"][-3000:]
    one_line(outcome, 143, UNTOUCHED)
    assert snapshot(results) == before, "the results changed"


def test_a_replay_signalled_at_a_spread_of_instants_ends_143_untouched_or_complete(smoke):
    config, env, results, seconds, _ = smoke
    exp = results / "smoke"
    for fraction in (0.15, 0.4, 0.65, 0.9):
        before = snapshot(results)
        outcome = run(["-m", "federated", "replay", config], env, signal_at=fraction * seconds)
        if not outcome["signalled"]:  # done before the signal was sent
            assert outcome["code"] == 0, outcome["stderr"][-3000:]
            replay_is_complete(exp)
            continue
        errors = error_lines(outcome["stderr"])
        if errors and "is complete" in errors[0]:
            one_line(outcome, 143, COMPLETE.format(exp=exp))
            replay_is_complete(exp)
        else:
            one_line(outcome, 143, UNTOUCHED)
            assert snapshot(results) == before, f"the results changed (signal at {fraction * seconds:.1f} s)"


def test_a_sigterm_while_torch_loads_waits_for_its_import_then_ends_143(tmp_path):
    """torch's import runs Python from C++ where an exception aborts the process (``terminate called
    after throwing an instance of 'pybind11::error_already_set'``, status -6, no line). Where the
    signal lands inside that C++ is a matter of microseconds, so the abort cannot be aimed at; what
    is checked is the mechanism that prevents it: a SIGTERM as torch's first module is looked up
    raises nothing inside the import (torch is whole afterwards), and then ends the command, 143."""
    hook = tmp_path / "hook"
    hook.mkdir()
    fired, loaded = tmp_path / "fired", tmp_path / "loaded"
    (hook / "sitecustomize.py").write_text(textwrap.dedent(f"""
        import atexit, os, signal, sys

        class _SignalAtTorch:
            def find_spec(self, name, path=None, target=None):
                if name == "torch":
                    sys.meta_path.remove(self)
                    open({str(fired)!r}, "w").close()
                    os.kill(os.getpid(), signal.SIGTERM)
                return None

        sys.meta_path.insert(0, _SignalAtTorch())
        atexit.register(lambda: open({str(loaded)!r}, "w").write(
            " ".join(m for m in ("torch.nn", "torch.functional", "torch.sparse") if m in sys.modules)))
    """))
    config = tmp_path / "unread.toml"  # the pipeline's modules load before the config is read
    outcome = run(["-m", "federated", "replay", config], {"PYTHONPATH": f"{hook}{os.pathsep}{REPO}",
                                                          "DRIVEFED_RESULTS": str(tmp_path / "results")})
    assert fired.exists(), outcome["stderr"][-3000:]
    one_line(outcome, 143, UNTOUCHED)
    assert loaded.read_text().split() == ["torch.nn", "torch.functional", "torch.sparse"], outcome["stderr"][-3000:]


# -- the worker pool (a toy command: each item sleeps, then swaps its results folder in) ---------

TOY = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from sim.base.cli import exit_command, run_each, run_main
    from federated.outputs import staged_outputs

    root = Path(sys.argv[1])

    def one(path):
        (root / f"busy-{path.name}").touch()
        with staged_outputs(root / path.name) as stage:
            time.sleep(3.0)
            (stage / "report.md").write_text("done\\n")
        return 0, f"{path.name}: wrote"

    exit_command(lambda: run_main(lambda: run_each([Path("a"), Path("b")], one, jobs=2)))
""")


@pytest.mark.parametrize("group", [False, True], ids=["parent", "group"])
def test_a_sigterm_stops_the_busy_workers_before_they_swap_results_in(tmp_path, group):
    """To the command alone, or to its whole process group (a supervisor): 143 at once, one line, no
    worker's traceback, and no worker swaps its results in after the command said nothing was written."""
    script = tmp_path / "toy.py"
    script.write_text(TOY)
    busy = lambda: all((tmp_path / f"busy-{n}").exists() for n in "ab")  # noqa: E731
    outcome = run([script, tmp_path], {}, ready=busy, group=group)
    assert outcome["signalled"]
    one_line(outcome, 143, UNTOUCHED)
    time.sleep(3.5)  # a worker left running would have swapped its folder in by now
    assert not (tmp_path / "a" / "report.md").exists() and not (tmp_path / "b" / "report.md").exists()


# -- Ray (its start replaces the command's SIGTERM handler with its own, sys.exit) ----------------

def test_a_sigterm_once_ray_runs_the_sweep_ends_143_and_stops_ray(tmp_path):
    ray_dir = Path(tempfile.mkdtemp(prefix="dfray-", dir="/tmp"))  # short: Ray's socket paths stay < 108 characters
    tag = f"DRIVEFED_TEST_TAG={uuid.uuid4().hex}"  # every process of this run carries it
    key, value = tag.split("=")
    try:
        outcome = run(["-m", "sim", "generate", "--runner", "ray", SMOKE],
                      {"DRIVEFED_RESULTS": str(tmp_path / "results"), "DRIVEFED_CACHE": str(tmp_path / "cache"),
                       "RAY_TMPDIR": str(ray_dir), key: value},
                      ready=lambda: any(ray_dir.glob("**/session_*")))  # Ray is starting: its handler is in
        assert outcome["signalled"]
        one_line(outcome, 143, UNTOUCHED)
        assert not (tmp_path / "results" / "smoke" / "data").exists()
        give_up = time.monotonic() + 120  # a cap: Ray's processes are gone within seconds of the command
        while pids_with_env(tag) and time.monotonic() < give_up:
            time.sleep(0.2)
        assert not pids_with_env(tag), "Ray processes left running"
    finally:
        shutil.rmtree(ray_dir, ignore_errors=True)
