"""The generated results page (``python -m federated docs``) on a tiny fake results folder: the
tables hold the numbers of metrics.json and replay.json, the README's table is rewritten
between its markers only, and bad input is one error line with exit 2."""
from __future__ import annotations

import json
import statistics

import pytest

from federated.__main__ import main
from federated.report import results_page
from federated.report.results_page import BEGIN, END, ResultsPageError, replace_between_markers


def _one_step(cov: float, nlpd: float) -> dict:
    return {"one_step": {"points": 10, "nlpd": nlpd, "coverage_90": cov - 0.05, "coverage_95": cov,
                         "width_90": 1.0, "width_95": 1.2, "reliability": {}}}


def simulated(root):
    rmse = {"local": {"a1": {"wave": 0.5, "hold": 0.25}, "p1": {"wave": 1.5, "hold": 0.75}},
            "personalized": {"a1": {"wave": 0.125, "hold": 0.0625}, "p1": {"wave": 0.3125, "hold": 0.4375}}}
    unc = {m: {v: {s: _one_step(0.9 + 0.01 * i, -1.0 - i) for i, s in enumerate(per_v)} for v, per_v in rv.items()}
           for m, rv in rmse.items()}
    metrics = {"experiment": "sim_small", "rmse": rmse, "uncertainty": unc,
               "settings": {"vehicles": {"a1": {"class": "aggressive"}, "p1": {"class": "passive"}},
                            "features": {"preset": "dynamic", "target": "next_accel"}},
               "num_examples": {"a1": 100, "p1": 100}}
    run = {"speed_rmse": 0.01, "gap_rmse": 0.1, "collisions": 0}
    replay = {"experiment": "sim_small",
              "replay": {"local": {"a1": {"wave": dict(run, speed_rmse=0.02)}, "p1": {"wave": dict(run, speed_rmse=0.04, collisions=1)}},
                         "personalized": {"a1": {"wave": run}, "p1": {"wave": {"error": "SUMO failed"}}}},
              "true": {"a1": {"wave": {"collisions": 0}}, "p1": {"wave": {"collisions": 0}}},
              "string_stability": {"classes": {"aggressive": {"analytic": {"string_stable": True}, "empirical": {"string_stable": True}},
                                               "passive": {"analytic": {"string_stable": False}, "empirical": {"string_stable": False}}},
                                   "learned": {"personalized": {"a1": {"matches_true": True}, "p1": {"matches_true": False}}}}}
    exp = root / "sim_small"
    exp.mkdir(parents=True)
    (exp / "metrics.json").write_text(json.dumps(metrics))
    (exp / "replay.json").write_text(json.dumps(replay))
    return metrics, replay


def recorded(root):
    def entry(speed, windows=2):
        return {"speed_rmse_windows": speed, "gap_rmse_windows": 2.0, "crashes_windows": 0, "windows": windows,
                "speed_rmse_whole": speed, "gap_rmse_whole": 3.0, "crashes_whole": 0}
    rec = {"calibrated": {"CAR_A": {"f1": entry(0.3)}, "CAR_B": {"f1": entry(0.5)}, "CAR_C": {"f1": entry(0.7)}},
           "personalized": {"CAR_A": {"f1": entry(0.2)}, "CAR_B": {"f1": entry(0.6)}, "CAR_C": {"f1": entry(0.4)}}}
    metrics = {"experiment": "real_cars", "recorded": rec, "rmse": {}, "settings": {"features": {"preset": "dynamic"}}}
    exp = root / "real_cars"
    exp.mkdir(parents=True)
    (exp / "metrics.json").write_text(json.dumps(metrics))
    return metrics


def test_the_page_and_the_readme_hold_the_numbers_of_the_results(tmp_path, monkeypatch, capsys):
    root = tmp_path / "results"
    metrics, replay = simulated(root)
    recorded(root)
    (root / "bench").mkdir()  # no metrics.json: not an experiment; its ratios get their own table
    (root / "bench" / "training.json").write_text(json.dumps({"ratio": 0.97, "target_ratio": 1.5,
                                                              "runs": [{"cpu_ratio": 1.25}]}))
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n{BEGIN}\nold table\n{END}\nafter\n")
    out = tmp_path / "docs" / "results.md"
    out.parent.mkdir()
    monkeypatch.setenv("DRIVEFED_RESULTS", str(root))
    assert main(["docs", "--out", str(out), "--readme", str(readme)]) == 0
    assert "wrote" in capsys.readouterr().out
    page = out.read_text()
    assert "## sim_small" in page and "## real_cars" in page and "## bench" not in page

    # method × median over (vehicle, scenario), with min and max, and the one-step uncertainty medians
    for method, per_v in metrics["rmse"].items():
        cells = [x for s in per_v.values() for x in s.values()]
        unc = [r["one_step"] for v in metrics["uncertainty"][method].values() for r in v.values()]
        row = (f"| `{method}` | {statistics.median(cells):.3g} | {min(cells):.3g} | {max(cells):.3g} | "
               f"{statistics.median(r['coverage_95'] for r in unc):.3g} | {statistics.median(r['nlpd'] for r in unc):.3g} |")
        assert row in page, row
    # the per-vehicle table of a small fleet
    assert "| `personalized` | 0.125 | 0.312 |" in page  # wave: a1, p1
    # replay: median closed-loop speed RMSE and runs with a collision (a run that did not complete: not run)
    assert "| `local` | 0.03 | 0.1 | 1 / 2 |" in page
    assert "| `personalized` | 0.01 | 0.1 | 0 / 1, 1 not run |" in page
    assert "| `aggressive` | stable | stable |" in page and "| `passive` | unstable | unstable |" in page
    assert "| `personalized` | 1 / 2 |" in page
    # recorded: the median over cars of the 60 s window speed RMSE
    assert "| `calibrated` | 0.5 | 0.3 | 0.7 | — | — |" in page
    assert "| `personalized` | 0.4 | 0.2 | 0.6 | — | — |" in page
    # make bench's ratios, not its thresholds
    assert "| `training.json` | `ratio` | 0.97 |" in page and "| `training.json` | `runs[0].cpu_ratio` | 1.25 |" in page
    assert "target_ratio" not in page

    text = readme.read_text()
    assert text.startswith("# x\n\nbefore\n" + BEGIN + "\n") and text.endswith(END + "\nafter\n")
    assert "old table" not in text
    table = text.split(BEGIN)[1].split(END)[0]
    assert "| `sim_small` | simulated | 2 | 0.625 | — | — | 0.219 | — | `personalized` 0.219 | 1 / 3, 1 not run |" in table
    assert "| `real_cars` | recorded | 3 | — | — | — | 0.4 | — | `personalized` 0.4 | — |" in table
    assert table.strip() in page  # the page opens with the same table

    # a second run changes nothing
    before = (page, text)
    assert main(["docs", "--out", str(out), "--readme", str(readme)]) == 0
    assert (out.read_text(), readme.read_text()) == before


def test_bad_input_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DRIVEFED_RESULTS", str(tmp_path / "nothing"))
    assert main(["docs", "--out", str(tmp_path / "r.md"), "--readme", str(tmp_path / "README.md")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "no experiment results" in err
    assert not (tmp_path / "r.md").exists()

    root = tmp_path / "results"
    simulated(root)
    monkeypatch.setenv("DRIVEFED_RESULTS", str(root))
    readme = tmp_path / "README.md"
    readme.write_text("# no markers\n")
    assert main(["docs", "--out", str(tmp_path / "r.md"), "--readme", str(readme)]) == 2
    assert "markers" in capsys.readouterr().err and readme.read_text() == "# no markers\n"
    assert not (tmp_path / "r.md").exists()  # nothing written

    (root / "sim_small" / "metrics.json").write_text("{not json")
    assert main(["docs", "--out", str(tmp_path / "r.md"), "--readme", str(readme)]) == 2
    assert "unreadable results" in capsys.readouterr().err


def test_markers_are_replaced_and_only_them():
    assert replace_between_markers(f"a\n{BEGIN}\nx\n{END}\nb", "T") == f"a\n{BEGIN}\nT\n{END}\nb"
    with pytest.raises(ResultsPageError):
        replace_between_markers(f"{END}\n{BEGIN}\n", "T")
    assert results_page.fmt(None) == "—" and results_page.fmt(0.000025) == "2.5e-05"


def test_a_fleet_is_summarised_per_family(tmp_path):
    root = tmp_path / "results"
    rmse = {"local": {"f1": {"wave": 0.1, "hold": 0.3}, "f2": {"wave": 0.4}, "g1": {"wave": 1.0}},
            "personalized": {"f1": {"wave": 0.1}, "f2": {"wave": 0.2}, "g1": {"wave": 3.0}}}
    metrics = {"experiment": "fleet", "rmse": rmse, "fleet": {"vehicle_family": {"f1": "fam", "f2": "fam", "g1": "gam"}},
               "settings": {"vehicles": {v: {} for v in ("f1", "f2", "g1")}, "features": {"preset": "dynamic"}}}
    (root / "fleet").mkdir(parents=True)
    (root / "fleet" / "metrics.json").write_text(json.dumps(metrics))
    page = results_page.results_page(results_page.experiments(root), root)
    # each vehicle is its mean over its test scenarios (f1 local: 0.2); medians per family and over the fleet
    assert "| `local` | 0.4 | 0.2 | 1 | — | — |" in page
    assert "| `fam` (2) | 0.3 | 0.15 |" in page and "| `gam` (1) | 1 | 3 |" in page
    assert "| `fleet` | fleet | 3 | 0.4 | — | — | 0.2 | — | `personalized` 0.2 | — |" in page


def test_exported_vtypes_are_tabled_when_vtypes_json_exists(tmp_path):
    root = tmp_path / "results"
    recorded(root)
    page = results_page.results_page(results_page.experiments(root), root)
    assert "SUMO ACC vType" not in page
    cars = {"CAR_A": {"lag_free": {"speed_rmse": 0.0371}, "as_calibrated": {"speed_rmse": 0.0955}, "actuator_lag": 0.49},
            "CAR_B": {"lag_free": {"speed_rmse": 0.0069}, "as_calibrated": {"speed_rmse": 0.333}, "actuator_lag": 2.0}}
    (root / "real_cars" / "vtypes.json").write_text(json.dumps({"cars": cars}))
    page = results_page.results_page(results_page.experiments(root), root)
    assert "| `CAR_A` | 0.0371 | 0.0955 | 0.49 |" in page and "| `CAR_B` | 0.0069 | 0.333 | 2.00 |" in page
