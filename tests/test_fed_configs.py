"""Shipped experiment configs: learning tables parse; variants copy their base's sim part."""
from __future__ import annotations

from pathlib import Path

import pytest

from federated.config import load_setup
from sim.config.experiment import load_config

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
VARIANTS = {
    "exp1_knowledge_sharing_dynamic": "exp1_knowledge_sharing",
    "exp2_heterogeneity_dynamic": "exp2_heterogeneity",
    "exp2_heterogeneity_nogap_dynamic": "exp2_heterogeneity",
}


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_config_learning_tables_parse(path):
    setup = load_setup(path)
    assert setup.fed.runner == "inprocess"
    assert setup.features.dim == len(setup.features.inputs) >= 1


@pytest.mark.parametrize("variant, base", sorted(VARIANTS.items()))
def test_variant_sim_part_equals_its_base(variant, base):
    v, b = load_config(SCENARIOS / f"{variant}.toml"), load_config(SCENARIOS / f"{base}.toml")
    assert (v.seed, v.step_length, v.test) == (b.seed, b.step_length, b.test)
    assert {n: p.params for n, p in v.profiles.items()} == {n: p.params for n, p in b.profiles.items()}
    assert v.classes == b.classes
    assert v.vehicles == b.vehicles
    assert load_setup(SCENARIOS / f"{variant}.toml").model.preset == "dynamic"


def test_report_table_decides_which_paper_claims_the_report_checks(tmp_path):
    """[report] paper_claims (not the experiment's file name) selects the paper's checks in report.md."""
    import json
    from federated.config import ReportConfig, parse_report
    from federated.report.results import ExperimentResults
    from federated.report.train_sections import section_targets
    assert parse_report(None, tmp_path / "x.toml") == ReportConfig()
    assert parse_report({"paper_claims": "heterogeneity"}, tmp_path / "x.toml").paper_claims == "heterogeneity"
    rmse = {m: {"v1_cruise": {"oscillation": r}, "v2": {"oscillation": 0.1}} for m, r in (("local", 0.9), ("federated", 0.1))}
    metrics = {"experiment": "any_name", "rmse": rmse, "settings": {"vehicles": {"v1_cruise": {}, "v2": {}}}}
    folder = tmp_path / "any_name"
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps(metrics))
    assert section_targets(ExperimentResults(folder)) is None  # no [report]: no paper checks, whatever the name
    metrics["settings"]["report"] = {"paper_claims": "knowledge_sharing"}
    (folder / "metrics.json").write_text(json.dumps(metrics))
    text = section_targets(ExperimentResults(folder))
    assert "## Checks against the paper's claims" in text and "| federated | yes | 9× | **yes** |" in text
