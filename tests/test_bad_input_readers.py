"""The readers of a user's files and configs on bad input: recorded files (``[recorded]`` pairs and
OpenACC) that are not what they claim, a config saved with a BOM, and the stale-data refusal of
``python -m federated train``, which lists exactly the keys (and files, and cars) that changed."""
from __future__ import annotations

import gzip
import json
import re
import zlib
from pathlib import Path

import numpy as np
import pytest

from badinput import check_failure, error_lines, run_inprocess, snapshot
from federated.__main__ import main as federated_main
from sim.__main__ import main as sim_main

REPO = Path(__file__).resolve().parents[1]
OPENACC = REPO / "tests" / "data" / "openacc" / "short_setting_dynamic_part26_excerpt.csv.gz"
RING = REPO / "scenarios" / "networks" / "exp5_ring.toml"
HEADER = "t_s,follower_id,run_id,v_mps,v_lead_mps,spacing_m"
COLUMNS = """
[recorded.columns]
time = "t_s"
vehicle = "follower_id"
run = "run_id"
speed = "v_mps"
leader_speed = "v_lead_mps"
gap = "spacing_m"
"""


def rows(vehicle: str = "car1", n: int = 400, phase: float = 0.0, dt: float = 0.1, time_scale: float = 1.0) -> list[str]:
    """``n`` data rows of a follower whose gap agrees with its speeds, times in s × ``time_scale``."""
    t = np.arange(n) * dt
    vl, v = 14 + np.sin(t / 5 + phase), 14 + np.sin((t - 1) / 5 + phase)
    gap = 20 + np.concatenate([[0.0], np.cumsum(((vl - v)[:-1] + (vl - v)[1:]) * dt / 2)])
    return [f"{t[k] * time_scale:.6g},{vehicle},r1,{v[k]:.6f},{vl[k]:.6f},{gap[k]:.6f}" for k in range(n)]


def write_csv(path: Path, lines: list[str], header: str = HEADER) -> Path:
    text = "\n".join([header, *lines]) + "\n"
    path.write_bytes(gzip.compress(text.encode(), mtime=0) if path.name.endswith(".gz") else text.encode())
    return path


def pairs_config(path: Path, train: list[Path], test: list[Path] = (), extra: str = "", step: float = 0.1) -> Path:
    quote = lambda ps: ", ".join(f'"{p}"' for p in ps)  # noqa: E731
    path.write_text(f'seed = 1\nstep_length = {step}\n[recorded]\nformat = "pairs"\ntrain = [{quote(train)}]\n'
                    f"test = [{quote(test)}]\n{COLUMNS}\n{extra}")
    return path


@pytest.fixture
def earlier(tmp_path, monkeypatch):
    """A results folder holding an earlier experiment's data, and its snapshot."""
    results = tmp_path / "results"
    (results / "exp" / "data").mkdir(parents=True)
    (results / "exp" / "data" / "manifest.json").write_text('{"experiment": "exp"}\n')
    monkeypatch.setenv("DRIVEFED_RESULTS", str(results))
    return results, snapshot(results)


def generate_refuses(tmp_path, earlier, bad: Path, names: list[str], extra: str = "", step: float = 0.1) -> str:
    """``python -m sim generate`` of a pairs config reading ``bad``: exit 2, one error line naming the file
    and ``names``, nothing written; returns the line."""
    results, before = earlier
    outcome = run_inprocess(sim_main, ["generate", str(pairs_config(tmp_path / "exp.toml", [bad], extra=extra, step=step))])
    check_failure(outcome, 2, [bad, *names], before=before, results=results)
    return error_lines(outcome.stderr)[0]


# ------------------------------------------------------------------ recorded files that used to end in a traceback

def test_a_nan_time_on_a_runs_last_row_is_refused_at_its_cell(tmp_path, earlier):
    lines = rows()
    lines[-1] = "nan" + lines[-1][lines[-1].index(","):]
    generate_refuses(tmp_path, earlier, write_csv(tmp_path / "day1.csv", lines),
                     ["line 401", "column 't_s'", "not a number: 'nan'"])


def corrupt_deflate(text: str) -> bytes:
    """A gzip member whose header is sound and whose deflate stream is not (zlib.error, not a CRC mismatch)."""
    data = bytearray(gzip.compress(text.encode(), mtime=0))
    data[10:40] = bytes(30)  # the first deflate block's header and code lengths, zeroed
    with pytest.raises(zlib.error):
        gzip.decompress(bytes(data))
    return bytes(data)


def test_a_gzip_whose_deflate_stream_is_corrupt_is_refused(tmp_path, earlier):
    bad = tmp_path / "day1.csv.gz"
    bad.write_bytes(corrupt_deflate("\n".join([HEADER, *rows()]) + "\n"))
    generate_refuses(tmp_path, earlier, bad, ["corrupt gzip"])


def test_an_openacc_gzip_whose_deflate_stream_is_corrupt_is_refused(tmp_path, earlier):
    results, before = earlier
    bad = tmp_path / "part26.csv.gz"
    bad.write_bytes(corrupt_deflate(gzip.decompress(OPENACC.read_bytes()).decode()))
    config = tmp_path / "acc.toml"
    config.write_text(f'seed = 1\nstep_length = 0.1\n[recorded]\nformat = "openacc"\ntrain = ["{bad}"]\n')
    check_failure(run_inprocess(sim_main, ["generate", str(config)]), 2, [bad, "corrupt gzip"],
                  before=before, results=results)


def test_a_cell_above_the_csv_field_limit_is_refused_at_its_line(tmp_path, earlier):
    lines = rows()
    lines[5] += "x" * 140_000
    generate_refuses(tmp_path, earlier, write_csv(tmp_path / "day1.csv", lines),
                     ["line 7", "a cell longer than 131072 characters"])


def test_a_run_over_the_row_limit_is_refused_while_the_file_is_read(tmp_path, earlier, monkeypatch):
    """The limit of one run (MAX_SAMPLES_PER_RUN, 10⁶ rows; here lowered to 300 so that the file is small) is
    checked row by row: the refusal comes at the first row over it, before the rest of the file is read
    (a bad cell further down is never reached)."""
    import sim.recorded.pairs_format as pairs_format

    monkeypatch.setattr(pairs_format, "MAX_SAMPLES_PER_RUN", 300, raising=False)
    lines = rows(n=400)
    lines[350] = lines[350].replace(",car1,", ",car 1,")  # would be refused as a vehicle name, were it read
    generate_refuses(tmp_path, earlier, write_csv(tmp_path / "day1.csv.gz", lines),
                     ["line 302", "column 'follower_id'", "run 'r1', vehicle 'car1' has more than 300 rows",
                      "above the limit of 300 samples per run"])


def test_a_resampled_run_over_the_sample_limit_is_refused_before_it_is_built(tmp_path, earlier):
    """A 1 s file resampled onto 1 ms: 2001 rows become 2 000 001 samples, above the limit of 10⁶ per run."""
    results, before = earlier
    data = write_csv(tmp_path / "day1.csv", rows(n=2001, dt=1.0))
    config = pairs_config(tmp_path / "exp.toml", [data], step=0.001)
    config.write_text(config.read_text().replace('format = "pairs"', 'format = "pairs"\nresample = true'))
    check_failure(run_inprocess(sim_main, ["generate", str(config)]), 2,
                  [data, "line 2", "column 't_s'", "run 'r1', vehicle 'car1' resampled onto the 0.001 s grid is 2000001 "
                   "samples, above the limit of 1000000 samples per run"], before=before, results=results)


def test_an_openacc_time_jump_past_the_sample_limit_is_refused(tmp_path, earlier):
    """OpenACC places rows on the 0.1 s grid by their time: a time 10⁸ s after the start would be 10⁹ rows."""
    results, before = earlier
    lines = gzip.decompress(OPENACC.read_bytes()).decode().splitlines()
    last = lines[-1].split(",")
    last[0] = f"{float(lines[6].split(',')[0]) + 1e8:.1f}"
    lines[-1] = ",".join(last)
    bad = tmp_path / "part26.csv"
    bad.write_text("\n".join(lines) + "\n")
    config = tmp_path / "acc.toml"
    config.write_text(f'seed = 1\nstep_length = 0.1\n[recorded]\nformat = "openacc"\ntrain = ["{bad}"]\n')
    check_failure(run_inprocess(sim_main, ["generate", str(config)]), 2,
                  [bad, f"line {len(lines)}", "column 'Time'", "above the limit of 1000000 samples per run"],
                  before=before, results=results)


# ------------------------------------------------------------------ messages that advise what works

def test_times_in_milliseconds_are_told_to_set_the_time_unit_which_then_imports(tmp_path, earlier):
    results, _ = earlier
    data = write_csv(tmp_path / "day1.csv", rows(time_scale=1000.0))
    line = generate_refuses(tmp_path, earlier, data, ["column 't_s'", "sampling period 100 s",
                                                      'set recorded.units.time = "ms"'])
    assert "step_length = 100" not in line  # a step_length the config would refuse is not advised
    config = pairs_config(tmp_path / "exp.toml", [data], extra='[recorded.units]\ntime = "ms"\n')
    assert run_inprocess(sim_main, ["generate", str(config)]).code == 0
    manifest = json.loads((results / "exp" / "data" / "manifest.json").read_text())
    assert manifest["scenarios"]["day1"]["units"]["time"] == "ms"
    assert manifest["scenarios"]["day1"]["sampling_period"] == pytest.approx(0.1, rel=1e-12)
    assert manifest["import"]["totals"]["kept_seconds"] == pytest.approx(40.0, rel=1e-12)


def test_a_time_unit_not_in_the_list_is_refused(tmp_path, earlier):
    results, before = earlier
    config = pairs_config(tmp_path / "exp.toml", [write_csv(tmp_path / "day1.csv", rows())],
                          extra='[recorded.units]\ntime = "min"\n')
    check_failure(run_inprocess(sim_main, ["generate", str(config)]), 2,
                  [config, "recorded.units.time", "must be one of s | ms", "'min'"], before=before, results=results)


def test_a_semicolon_delimited_file_is_named_so(tmp_path, earlier):
    lines = [line.replace(",", ";") for line in rows()]
    generate_refuses(tmp_path, earlier, write_csv(tmp_path / "day1.csv", lines, HEADER.replace(",", ";")),
                     ["line 1", "no column 't_s'", "the file looks ';'-delimited; drivefed reads ','"])


@pytest.mark.parametrize("cell", ["NA", "nan", "NaN", "-"])
def test_only_an_empty_cell_is_missing_any_other_text_is_refused_by_its_cell(tmp_path, earlier, cell):
    lines = rows()
    lines[40] = ",".join([*lines[40].split(",")[:3], cell, *lines[40].split(",")[4:]])
    generate_refuses(tmp_path, earlier, write_csv(tmp_path / "day1.csv", lines),
                     ["line 42", "column 'v_mps'", f"not a number: {cell!r}", "leave the cell empty"])


def test_an_empty_cell_is_a_missing_sample(tmp_path, earlier):
    results, _ = earlier
    lines = rows()
    lines[40] = ",".join([*lines[40].split(",")[:3], "", *lines[40].split(",")[4:]])
    config = pairs_config(tmp_path / "exp.toml", [write_csv(tmp_path / "day1.csv", lines)])
    assert run_inprocess(sim_main, ["generate", str(config)]).code == 0
    totals = json.loads((results / "exp" / "data" / "manifest.json").read_text())["import"]["totals"]
    assert totals["cells_interpolated"]["speed"] == 1


def test_a_config_and_a_csv_saved_with_a_bom_are_read(tmp_path, earlier):
    """Windows editors write a UTF-8 BOM before the first line: a config and a recorded file's header both read."""
    results, _ = earlier
    data = tmp_path / "day1.csv"
    data.write_bytes("\ufeff".encode() + "\n".join([HEADER, *rows()]).encode() + b"\n")
    config = pairs_config(tmp_path / "exp.toml", [data])
    config.write_bytes("\ufeff".encode() + config.read_bytes())
    outcome = run_inprocess(sim_main, ["generate", str(config)])
    assert outcome.code == 0, outcome.stderr
    manifest = json.loads((results / "exp" / "data" / "manifest.json").read_text())
    assert list(manifest["vehicles"]) == ["car1"]
    from sim.config.experiment import load_config, parse_config
    assert parse_config(config.read_text(encoding="utf-8"), "exp", base_dir=tmp_path).sim_hash == load_config(config).sim_hash


# ------------------------------------------------------------------ the stale-data refusal names what changed

def stale_changes(outcome, config: Path) -> list[str]:
    """The changes a stale refusal lists (between the config's name and "; rerun")."""
    line = error_lines(outcome.stderr)[0]
    m = re.search(rf"stale datasets, made from another version of {re.escape(str(config))}: (.*); rerun", line)
    assert m, line
    return m.group(1).split(", ")


@pytest.fixture
def recorded_experiment(tmp_path, earlier):
    """A generated [recorded] experiment of two cars in two pairs files: (config, train file, test file)."""
    train = write_csv(tmp_path / "day1.csv", [*rows("car_a"), *rows("car_b", phase=1.0)])
    test = write_csv(tmp_path / "day2.csv", [*rows("car_a", phase=2.0), *rows("car_b", phase=3.0)])
    config = pairs_config(tmp_path / "exp.toml", [train], [test],
                          extra='[recorded.cleaning]\nmin_length = 30.0\n[model]\npreset = "dynamic"\n'
                                'inputs = ["gap", "dv", "speed", "leader_accel", "accel"]\n')
    assert run_inprocess(sim_main, ["generate", str(config)]).code == 0
    return config, train, test


def test_stale_recorded_data_name_only_the_cleaning_key_that_changed(earlier, recorded_experiment):
    results = earlier[0]
    config, _, _ = recorded_experiment
    config.write_text(config.read_text().replace("min_length = 30.0", "min_length = 20.0"))
    before = snapshot(results)
    outcome = run_inprocess(federated_main, ["train", str(config)])
    check_failure(outcome, 2, ["manifest.json", "make scenarios CONFIG="], before=before, results=results)
    assert stale_changes(outcome, config) == ["recorded.cleaning.min_length changed"]


def test_stale_recorded_data_name_the_changed_files_and_the_car_they_lost(earlier, recorded_experiment):
    results = earlier[0]
    config, train, test = recorded_experiment
    for path in (train, test):
        path.write_text("".join(line for line in path.read_text().splitlines(keepends=True) if ",car_b," not in line))
    before = snapshot(results)
    outcome = run_inprocess(federated_main, ["train", str(config)])
    check_failure(outcome, 2, ["manifest.json"], before=before, results=results)
    assert stale_changes(outcome, config) == [f"{train}: content changed", f"{test}: content changed",
                                              "vehicles.car_b removed"]


def test_stale_network_data_name_the_network_key_that_changed(tmp_path, earlier):
    """A SUMO ring (real SUMO, 60 s) with 4 AVs: its datasets, then the ring made longer."""
    results = earlier[0]
    text = (RING.read_text().replace("duration = 600.0 ", "duration = 60.0 ").replace("warmup = 300.0 ", "warmup = 0.0 ")
            .replace("penetration = 0 ", "penetration = 4 ")
            + '\n[model]\npreset = "dynamic"\ninputs = ["gap", "dv", "speed", "leader_accel", "accel"]\n')
    config = tmp_path / "ring.toml"
    config.write_text(text)
    assert run_inprocess(sim_main, ["generate", str(config)]).code == 0
    config.write_text(text.replace("length = 230.0 ", "length = 240.0 "))
    before = snapshot(results)
    outcome = run_inprocess(federated_main, ["train", str(config)])
    check_failure(outcome, 2, ["manifest.json"], before=before, results=results)
    assert stale_changes(outcome, config) == ["network.ring.length changed"]
