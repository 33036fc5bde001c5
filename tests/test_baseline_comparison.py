"""Every sharing method against its local one across experiments (federated.report.baseline_comparison): the
ratio is to the local method of the same family and options, a difference below the resolution is a tie whatever
the ratio, a method without its local method is left out, and ``python -m federated docs`` writes the heat map
beside the page it links it from."""
from __future__ import annotations

import json

import pytest

from federated.__main__ import main
from federated.report.baseline_comparison import FIGURE, comparison, comparison_lines, heatmap_png
from federated.report.results import ExperimentResults
from federated.report.results_page import fmt, headline, readme_table

PNG = b"\x89PNG\r\n\x1a\n"


def experiment(root, name: str, rmse: dict[str, float]) -> ExperimentResults:
    """A simulated experiment of one vehicle and one test scenario whose methods score ``rmse`` (m/s)."""
    folder = root / name
    folder.mkdir(parents=True)
    metrics = {"experiment": name, "rmse": {m: {"v": {"wave": x}} for m, x in rmse.items()},
               "settings": {"vehicles": {"v": {"class": "c"}}, "features": {"preset": "dynamic"}}}
    (folder / "metrics.json").write_text(json.dumps(metrics))
    return ExperimentResults(folder)


def test_each_method_is_divided_by_its_own_local_method_and_ties_say_so(tmp_path):
    runs = [experiment(tmp_path, "big", {"local": 1.0, "local_mean": 0.5, "ifca": 0.25, "ifca_mean": 1.0,
                                         "pooled": 1.004, "ditto": 2.0}),
            experiment(tmp_path, "tiny", {"local": 1e-4, "ifca": 2e-4, "personalized": 5e-5}),
            experiment(tmp_path, "nolocal", {"federated": 0.3, "ditto": 0.2})]
    comp = comparison(runs, headline)
    assert comp.experiments == ("big", "tiny")  # no local method: no row
    assert comp.cell("big", "ifca").ratio == pytest.approx(0.25) and comp.cell("big", "ifca").local == "local"
    assert comp.cell("big", "ifca_mean").local == "local_mean" and comp.cell("big", "ifca_mean").ratio == pytest.approx(2.0)
    assert comp.cell("big", "pooled").tie  # 0.4 % apart: below 1 %
    tiny = comp.cell("tiny", "ifca")
    assert tiny.ratio == pytest.approx(2.0) and tiny.tie  # 1e-4 m/s apart: below 1e-3 m/s
    assert comp.cell("tiny", "ditto") is None and comp.cell("big", "local") is None
    assert comp.wins("ifca") == (1, 1, 0) and comp.wins("ditto") == (0, 0, 1)
    lines = "\n".join(comparison_lines(comp, fmt))
    assert "| `ifca` | 0.25 | tie | 1 | 1 | 0 |" in lines
    assert "| `ifca_mean` | 2 | — | 0 | 0 | 1 |" in lines
    assert f"]({FIGURE})" in lines
    assert heatmap_png(comp).startswith(PNG)


def test_no_sharing_method_no_section(tmp_path):
    comp = comparison([experiment(tmp_path, "alone", {"local": 1.0, "local_mean": 0.9})], headline)
    assert not comp.cells and comparison_lines(comp, fmt) == []


def test_the_docs_command_writes_the_figure_beside_the_page(tmp_path, monkeypatch):
    root = tmp_path / "results"
    experiment(root, "e1", {"local": 1.0, "federated": 0.5})
    out = tmp_path / "docs" / "results.md"
    monkeypatch.setenv("DRIVEFED_RESULTS", str(root))
    assert main(["docs", "--out", str(out)]) == 0
    figure = out.parent / FIGURE
    assert figure.read_bytes().startswith(PNG)
    assert f"]({FIGURE})" in out.read_text() and "| `federated` | 0.5 | 1 | 0 | 0 |" in out.read_text()
    first = figure.read_bytes()
    assert main(["docs", "--out", str(out)]) == 0
    assert figure.read_bytes() == first  # the same results, the same bytes


def test_the_readme_leaves_the_baselines_to_the_page(tmp_path):
    """The README's compact table keeps the paper's methods; a trained baseline is in the page's comparison."""
    runs = [experiment(tmp_path, "e", {"local": 1.0, "personalized": 0.9, "ifca_mean": 0.5, "local_mean": 1.0})]
    head = readme_table(runs).splitlines()[0]
    assert "`personalized`" in head and "ifca" not in head
    assert "`ifca_mean` 0.5" in readme_table(runs)  # the best is still named
    assert "| `ifca_mean` | 0.5 |" in "\n".join(comparison_lines(comparison(runs, headline), fmt))
