"""Bad pairs files (``[recorded] format = "pairs"``) through ``python -m sim generate``: exit 2, one
``error:`` line naming the file, the line and the column, and the earlier results untouched."""
from __future__ import annotations

import gzip

import numpy as np
import pytest

from badinput import check_failure, run_inprocess, snapshot
from sim.__main__ import main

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


def good_lines(vehicle: str = "car1", n: int = 400) -> list[str]:
    t = np.arange(n) * 0.1
    vl, v = 14 + np.sin(t / 5), 14 + np.sin((t - 1) / 5)
    gap = 20 + np.concatenate([[0.0], np.cumsum(((vl - v)[:-1] + (vl - v)[1:]) * 0.05)])
    return [f"{t[k]:.1f},{vehicle},r1,{v[k]:.6f},{vl[k]:.6f},{gap[k]:.6f}" for k in range(n)]


def set_cell(lines: list[str], row: int, column: int, value: str) -> None:
    """Row ``row`` of the data (0-based, file line row + 2), column index ``column``."""
    cells = lines[row].split(",")
    cells[column] = value
    lines[row] = ",".join(cells)


def swap_times(lines):
    a, b = lines[50].split(","), lines[51].split(",")
    a[0], b[0] = b[0], a[0]
    lines[50], lines[51] = ",".join(a), ",".join(b)


REFUSE_IMPOSSIBLE = '[recorded.cleaning]\nimpossible = "refuse"\n'  # else an impossible sample is masked

# (id, header, edit(data lines), extra config, substrings of the error besides the file)
CASES = [
    ("missing_column", HEADER.replace("spacing_m", "gap_m"), None, "",
     ["line 1", "no column 'spacing_m'", "recorded.columns.gap", "the header has: 't_s', 'follower_id', 'run_id', "
      "'v_mps', 'v_lead_mps', 'gap_m'"]),
    ("not_a_number", HEADER, lambda ls: set_cell(ls, 7, 3, "fast"), "", ["line 9", "column 'v_mps'", "not a number: 'fast'"]),
    ("infinite", HEADER, lambda ls: set_cell(ls, 3, 5, "inf"), "", ["line 5", "column 'spacing_m'", "not a finite number"]),
    ("time_backwards", HEADER, swap_times, "", ["line 53", "column 't_s'", "time goes backwards within run 'r1', vehicle 'car1'"]),
    ("time_repeats", HEADER, lambda ls: set_cell(ls, 20, 0, ls[19].split(",")[0]), "", ["line 22", "column 't_s'", "time repeats"]),
    ("time_missing", HEADER, lambda ls: set_cell(ls, 10, 0, ""), "", ["line 12", "column 't_s'", "missing time"]),
    ("negative_gap", HEADER, lambda ls: set_cell(ls, 40, 5, "-0.5"), REFUSE_IMPOSSIBLE,
     ["line 42", "column 'spacing_m'", "negative gap -0.5 m", 'impossible = "refuse"']),
    ("negative_speed", HEADER, lambda ls: set_cell(ls, 40, 4, "-1"), REFUSE_IMPOSSIBLE,
     ["line 42", "column 'v_lead_mps'", "negative speed"]),
    ("bad_vehicle_name", HEADER, lambda ls: set_cell(ls, 0, 1, "car 1"), "", ["line 2", "column 'follower_id'", "'car 1'"]),
    ("empty_run", HEADER, lambda ls: set_cell(ls, 5, 2, ""), "", ["line 7", "column 'run_id'", "empty run"]),
    ("short_row", HEADER, lambda ls: ls.__setitem__(30, ls[30].rsplit(",", 1)[0]), "", ["line 32", "5 cells, the header has 6"]),
    ("off_grid", HEADER, lambda ls: set_cell(ls, 60, 0, "6.04"), "", ["line 62", "column 't_s'", "off the 0.1 s grid"]),
    ("period", HEADER, lambda ls: [set_cell(ls, k, 0, f"{k * 0.2:.1f}") for k in range(len(ls))], "",
     ["column 't_s'", "sampling period 0.2 s", "step_length 0.1 s", "recorded.resample = true"]),
    ("empty_file", None, None, "", ["empty file (no header row)"]),
    ("header_only", HEADER, lambda ls: ls.clear(), "", ["line 1", "no data rows"]),
    ("unit_unknown", HEADER, None, '[recorded.units]\nspeed = "knots"\n',
     ["recorded.units.speed", "must be one of m/s | km/h | mph | ft/s", "'knots'"]),
    ("gap_unit_unknown", HEADER, None, '[recorded.units]\ngap = "yd"\n', ["recorded.units.gap", "m | ft"]),
]


@pytest.fixture
def earlier(tmp_path):
    """A results folder holding an earlier experiment's data, and its snapshot."""
    results = tmp_path / "results"
    (results / "exp" / "data").mkdir(parents=True)
    (results / "exp" / "data" / "manifest.json").write_text('{"experiment": "exp"}\n')
    (results / "exp" / "data" / "car1__day1.csv").write_text("old\n")
    return results, snapshot(results)


def config(tmp_path, train: list, test: list = (), extra: str = ""):
    quote = lambda ps: ", ".join(f'"{p}"' for p in ps)  # noqa: E731
    path = tmp_path / "exp.toml"
    path.write_text(f'seed = 1\nstep_length = 0.1\n[recorded]\nformat = "pairs"\ntrain = [{quote(train)}]\n'
                    f"test = [{quote(test)}]\n{COLUMNS}\n{extra}")
    return path


@pytest.mark.parametrize("name, header, edit, extra, names", CASES, ids=[c[0] for c in CASES])
def test_bad_pairs_file(tmp_path, monkeypatch, earlier, name, header, edit, extra, names):
    results, before = earlier
    monkeypatch.setenv("DRIVEFED_RESULTS", str(results))
    lines = good_lines()
    if edit is not None:
        edit(lines)
    bad = tmp_path / "day1.csv.gz"
    text = "" if header is None else "\n".join([header, *lines]) + "\n"
    bad.write_bytes(gzip.compress(text.encode(), mtime=0))
    where = [] if name.startswith(("unit", "gap_unit")) else [str(bad)]
    outcome = run_inprocess(main, ["generate", str(config(tmp_path, [bad], extra=extra))])
    check_failure(outcome, 2, [*where, *names], before=before, results=results)


def test_vehicle_with_no_training_data(tmp_path, monkeypatch, earlier):
    """A vehicle of a test file that never drives in a training file is refused where the test file names it."""
    results, before = earlier
    monkeypatch.setenv("DRIVEFED_RESULTS", str(results))
    train, test = tmp_path / "day1.csv", tmp_path / "day2.csv"
    train.write_text("\n".join([HEADER, *good_lines("car1")]) + "\n")
    test.write_text("\n".join([HEADER, *good_lines("car1"), *good_lines("car9")]) + "\n")
    outcome = run_inprocess(main, ["generate", str(config(tmp_path, [train], [test]))])
    check_failure(outcome, 2, [str(test), "line 402", "column 'follower_id'", "vehicle 'car9' has no training data"],
                  before=before, results=results)
    # a vehicle whose training rows leave no segment long enough (20 s < min_length 30 s)
    train.write_text("\n".join([HEADER, *good_lines("car1"), *good_lines("car2", n=200)]) + "\n")
    outcome = run_inprocess(main, ["generate", str(config(tmp_path, [train]))])
    check_failure(outcome, 2, [str(train), "line 402", "vehicle 'car2' has no training data", "at least 30 s"],
                  before=before, results=results)


def test_config_errors_name_the_key(tmp_path, monkeypatch, earlier):
    results, before = earlier
    monkeypatch.setenv("DRIVEFED_RESULTS", str(results))
    good = tmp_path / "day1.csv"
    good.write_text("\n".join([HEADER, *good_lines()]) + "\n")
    path = config(tmp_path, [good])
    path.write_text(path.read_text().replace('gap = "spacing_m"\n', ""))
    check_failure(run_inprocess(main, ["generate", str(path)]), 2, [str(path), "recorded.columns.gap: missing"],
                  before=before, results=results)
    path = config(tmp_path, [good], extra="resample = 1\n")
    path.write_text(path.read_text().replace("resample = 1\n", "").replace('format = "pairs"', 'format = "pairs"\nresample = 1'))
    check_failure(run_inprocess(main, ["generate", str(path)]), 2, [str(path), "recorded.resample", "true or false"],
                  before=before, results=results)
