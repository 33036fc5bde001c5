"""Differential privacy: clipping, the noise's law, the accountant, the config, DP off = unchanged."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from federated.config import load_setup
from federated.federation import accountant
from federated.federation.builders import make_strategy, make_template
from federated.federation.client import Reply
from federated.federation.privacy import DPFedAvg, Mechanism, NormRecorder, clip, flatten, gaussian_noise, unflatten
from federated.federation.strategies.fedavg import FedAvg
from sim.config.experiment import ConfigError

SMOKE = Path(__file__).resolve().parents[1] / "scenarios" / "smoke" / "smoke.toml"
TEMPLATE = {"a": np.zeros(1), "b": np.zeros(2), "w": np.zeros(2)}
BOUNDS = {k: (-1e6, 1e6) for k in TEMPLATE}


def reply(name: str, vector: np.ndarray, n: int = 10) -> Reply:
    return Reply(name, unflatten(np.asarray(vector, dtype=np.float64), TEMPLATE), n, {"loss_at_global": 0.0})


def test_clip_bounds_the_norm_and_keeps_direction():
    rng = np.random.default_rng(0)
    for scale in (1e-3, 0.5, 1.0, 3.0, 1e3):
        u = rng.normal(size=5) * scale
        c = clip(u, 1.0)
        assert np.linalg.norm(c) <= 1.0 + 1e-12
        np.testing.assert_allclose(c / np.linalg.norm(c), u / np.linalg.norm(u), atol=1e-12)
        if np.linalg.norm(u) <= 1.0:
            np.testing.assert_array_equal(c, u)
    assert np.all(clip(np.zeros(3), 1.0) == 0)


def test_flatten_is_sorted_names_and_round_trips():
    params = {"w": np.array([5.0, 6.0]), "a": np.array([1.0]), "b": np.array([2.0, 3.0])}
    np.testing.assert_array_equal(flatten(params), [1, 2, 3, 5, 6])
    back = unflatten(flatten(params), params)
    assert all(np.array_equal(back[k], params[k]) for k in params)


def test_dp_aggregate_is_start_plus_clipped_sum_plus_noise_over_fleet():
    m = Mechanism(clip=0.5, noise_multiplier=2.0, fleet_size=4, seed=3)
    strategy = DPFedAvg(TEMPLATE, BOUNDS, m)
    start = unflatten(np.array([0.1, -0.2, 0.3, 0.0, 1.0]), TEMPLATE)
    updates = [np.array([10.0, 0, 0, 0, 0]), np.array([0, 0.1, 0, 0, 0]), np.array([0, 0, -3.0, 4.0, 0])]
    replies = [reply(f"v{i}", flatten(start) + u, n=10 ** i) for i, u in enumerate(updates)]  # N_v must not matter
    out = flatten(strategy.aggregate(replies, start=start, round_index=7))
    expected = flatten(start) + (sum(clip(u, 0.5) for u in updates) + gaussian_noise(5, 1.0, 3, 7)) / 4
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-14)
    np.testing.assert_allclose(strategy.norms, [10.0, 0.1, 5.0])
    # without the noise, one vehicle moves θ̂ by at most C/n whatever it sends
    moved = out - flatten(start) - gaussian_noise(5, 1.0, 3, 7) / 4
    assert np.linalg.norm(moved) <= 3 * 0.5 / 4 + 1e-12


def test_noise_has_the_configured_std_and_fresh_draws_per_round():
    z, c, n = 1.5, 0.4, 3
    strategy = DPFedAvg(TEMPLATE, BOUNDS, Mechanism(c, z, n, seed=11))
    start = unflatten(np.zeros(5), TEMPLATE)
    same = [reply(f"v{i}", np.zeros(5)) for i in range(n)]  # zero updates: θ̂ moves by noise / n only
    draws = np.array([flatten(strategy.aggregate(same, start=start, round_index=r)) for r in range(4000)])
    expected = z * c / n  # 0.2
    # 20000 samples: the sample std's standard error is 0.5 %; 3 % is six of them
    assert abs(draws.std() / expected - 1) < 0.03, draws.std()
    assert abs(draws.mean()) < 4 * expected / math.sqrt(draws.size)
    assert abs(np.corrcoef(draws[:-1, 0], draws[1:, 0])[0, 1]) < 0.05  # rounds draw independently
    again = DPFedAvg(TEMPLATE, BOUNDS, Mechanism(c, z, n, seed=11)).aggregate(same, start=start, round_index=5)
    np.testing.assert_array_equal(flatten(again), draws[5])  # seeded by (seed, round) alone
    other = DPFedAvg(TEMPLATE, BOUNDS, Mechanism(c, z, n, seed=12)).aggregate(same, start=start, round_index=5)
    assert not np.allclose(flatten(other), draws[5])


def test_noisy_params_are_projected_into_the_plausible_box():
    bounds = {k: (-0.01, 0.01) for k in TEMPLATE}
    strategy = DPFedAvg(TEMPLATE, bounds, Mechanism(1.0, 10.0, 1, seed=0))
    out = flatten(strategy.aggregate([reply("v", np.zeros(5))], start=unflatten(np.zeros(5), TEMPLATE)))
    assert np.all(np.abs(out) <= 0.01) and np.any(np.abs(out) == 0.01)


def test_norm_recorder_aggregates_as_fedavg():
    start = unflatten(np.zeros(5), TEMPLATE)
    replies = [reply("a", np.arange(5.0), 1), reply("b", -np.ones(5), 3)]
    rec = NormRecorder(TEMPLATE, BOUNDS)
    got, want = rec.aggregate(replies, start=start), FedAvg(TEMPLATE, BOUNDS).aggregate(replies)
    assert all(np.array_equal(got[k], want[k]) for k in TEMPLATE)
    np.testing.assert_allclose(rec.norms, [math.sqrt(30), math.sqrt(5)])


# (z, S) -> ε at δ = 1e-5 from Google's dp_accounting 0.6.0: RdpAccountant (same orders)
# and PLDAccountant (numerically tight), GaussianDpEvent(z) composed S times.
DP_ACCOUNTING = {
    (1.0, 1): (4.728507067217623, 4.37717810002493),
    (2.0, 20): (12.301691480042894, 11.480022811714345),
    (4.0, 20): (5.377728336819822, 4.983306407376121),
    (1.1, 100): (83.09977949943618, 79.27549552666991),
    (0.8, 10): (25.51842095026798, 23.995358989263888),
    (6.0, 20): (3.3840643946814004, 3.1246483939301903),
}


@pytest.mark.parametrize("z, rounds", sorted(DP_ACCOUNTING))
def test_accountant_matches_dp_accounting(z, rounds):
    rdp, pld = DP_ACCOUNTING[(z, rounds)]
    assert accountant.epsilon_rdp(z, rounds, 1e-5) == pytest.approx(rdp, rel=1e-9)
    assert accountant.epsilon_exact(z, rounds, 1e-5) == pytest.approx(pld, rel=1e-6)
    assert accountant.epsilon_rdp(z, rounds, 1e-5) >= accountant.epsilon_exact(z, rounds, 1e-5)


def test_exact_epsilon_solves_the_analytic_gaussian_and_beats_the_classical_bound():
    # Dwork & Roth 2014, Thm. A.1: σ ≥ √(2 ln(1.25/δ))/ε gives (ε, δ)-DP for ε < 1, so the tight ε is below
    for eps, delta in ((0.5, 1e-5), (0.9, 1e-6), (0.2, 1e-3)):
        z = math.sqrt(2 * math.log(1.25 / delta)) / eps
        exact = accountant.epsilon_exact(z, 1, delta)
        assert exact < eps
        assert accountant.gaussian_delta(exact, 1 / z) == pytest.approx(delta, rel=1e-6)
    # S rounds at z equal one release at z/√S (μ = √S/z)
    assert accountant.epsilon_exact(3.0, 9, 1e-5) == pytest.approx(accountant.epsilon_exact(1.0, 1, 1e-5), rel=1e-9)
    eps = [accountant.epsilon_rdp(z, 20, 1e-5) for z in (0.5, 1, 2, 4, 8)]
    assert all(a > b for a, b in zip(eps, eps[1:]))


def write(tmp_path: Path, federated: str) -> Path:
    cfg = tmp_path / "smoke.toml"
    cfg.write_text(SMOKE.read_text() + "\n[federated]\n" + federated + "\n")
    return cfg


@pytest.mark.parametrize("line, message", [
    ("dp = 1.0", "federated.dp: must be a table"),
    ("dp = {noise_multiplier = 1.0}", "federated.dp.clip: missing"),
    ("dp = {clip = 1.0}", "federated.dp.noise_multiplier: missing"),
    ("dp = {clip = 0.0, noise_multiplier = 1.0}", "federated.dp.clip: must be > 0"),
    ("dp = {clip = 1.0, noise_multiplier = -1.0}", "federated.dp.noise_multiplier: must be > 0"),
    ("dp = {clip = 1.0, noise_multiplier = 1.0, delta = 1.0}", "federated.dp.delta: must be < 1"),
    ("dp = {clip = 1.0, noise_multiplier = 1.0, sigma = 2}", "federated.dp.sigma: unknown key"),
    ("dp = {clip = 1.0, noise_multiplier = 1.0, noise_seed = -1}", "federated.dp.noise_seed: must be an integer >= 0"),
    ("privacy_sweep = {noise_multipliers = []}", "federated.privacy_sweep.noise_multipliers: must be a non-empty list"),
    ("privacy_sweep = {noise_multipliers = [1.0, 1.0]}", "federated.privacy_sweep.noise_multipliers: has repeated"),
    ("privacy_sweep = {noise_multipliers = [1.0], clip = \"mean\"}", "federated.privacy_sweep.clip: must be a number > 0 or \"median\""),
    ("privacy_sweep = {noise_multipliers = [1.0], methods = [\"local\"]}", "federated.privacy_sweep.methods: 'local' is not a federated"),
    ("privacy_sweep = {noise_multipliers = [1.0], methods = [\"personalized_mean\"]}", "list that too"),
    ("privacy_sweep = {noise_multipliers = [1.0], repeats = 0}", "federated.privacy_sweep.repeats: must be an integer >= 1"),
])
def test_dp_config_errors_name_the_key_and_file(tmp_path, line, message):
    cfg = write(tmp_path, line)
    with pytest.raises(ConfigError) as err:
        load_setup(cfg)
    assert str(cfg) in str(err.value) and message in str(err.value)


def test_dp_config_parses_and_builds_the_private_strategy(tmp_path):
    setup = load_setup(write(tmp_path, "dp = {clip = 0.3, noise_multiplier = 2}\n"
                                       "privacy_sweep = {noise_multipliers = [1, 2], repeats = 2}"))
    assert (setup.fed.dp.clip, setup.fed.dp.noise_multiplier, setup.fed.dp.delta) == (0.3, 2.0, 1e-5)
    assert set(setup.fed.privacy_sweep.methods) == {"federated", "federated_mean", "personalized", "personalized_mean"}
    assert setup.fed.privacy_sweep.clip == "median"
    strategy = make_strategy(make_template(setup, "linear"), setup.fed, fleet_size=2)
    assert isinstance(strategy, DPFedAvg)
    assert strategy.mechanism == Mechanism(0.3, 2.0, 2, setup.fed.seed)
    with pytest.raises(ValueError, match="fleet_size"):
        make_strategy(make_template(setup, "linear"), setup.fed)
    assert load_setup(write(tmp_path, "dp = {clip = 0.3, noise_multiplier = 2}"), runner="flower").fed.dp == setup.fed.dp


def test_dp_off_is_plain_fedavg():
    setup = load_setup(SMOKE)
    assert setup.fed.dp is None and setup.fed.privacy_sweep is None
    strategy = make_strategy(make_template(setup, "linear"), setup.fed)
    assert type(strategy) is FedAvg


def test_no_privacy_section_without_dp(tmp_path):
    from federated.report.privacy_sections import section_privacy
    from federated.report.results import ExperimentResults

    (tmp_path / "metrics.json").write_text('{"rmse": {}}')
    assert section_privacy(ExperimentResults(tmp_path)) is None
