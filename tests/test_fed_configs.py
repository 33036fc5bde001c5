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
