"""studies.response_delay: the Eq. 1-2 law with a dead time as a candidate, chosen by
leave-one-training-file-out. A synthetic car driven by a known delayed law; small and fast."""
from __future__ import annotations

import numpy as np
import pytest

from sim.datasets.trace import Trace
from sim.recorded.calibration import padded_batch, rollout_windows, vehicle_class

from federated.data import VehicleData
from studies import response_delay
from test_setting_law import DT, TRUE, drive

DELAY = 6  # steps: 0.6 s of dead time
THETA = np.array(TRUE["A"])


def delayed_drive(seed: int, stem: str, delay: int = DELAY) -> Trace:
    """A recorded-like trace of car A behind test_setting_law's leader, driven by the delayed law."""
    base = drive(THETA, seed, "short", "A", stem)
    speed, gap = response_delay.rollout_delayed(THETA, padded_batch([base]), DT, delay)
    v, g = speed[:, 0, 0], gap[:, 0, 0]
    return Trace("A", stem, DT, base.time, base.leader_speed, base.leader_accel, v, np.append(np.diff(v) / DT, 0.0),
                 g, 0, "short")


def test_without_dead_time_the_sampled_law_is_the_shipped_law_to_within_its_sampling():
    track = drive(THETA, 3, "short", "A", "f")
    shipped = rollout_windows(vehicle_class("A", THETA, True), [track], DT, np.inf)[0]
    speed, gap = response_delay.rollout_delayed(THETA, padded_batch([track]), DT, 0)
    # a command held over 0.1 s lags the continuous law by about half a step: 0.05 m/s here, one step 0.14
    assert np.abs(speed[:, 0, 0] - shipped.speed).max() < 0.07
    delayed, _ = response_delay.rollout_delayed(THETA, padded_batch([track]), DT, DELAY)
    assert np.abs(delayed[:, 0, 0] - shipped.speed).max() > 0.5  # 0.6 s of dead time: 0.78 m/s


@pytest.fixture(scope="module")
def result():
    train = {f"f{k}": delayed_drive(k, f"f{k}") for k in range(3)}
    vehicles = {"A": VehicleData("A", "recorded", train, {})}
    start = THETA * [1.3, 0.8, 1.0, 1.2, 0.8, 1.5]  # away from the truth: the fit has to find it
    return response_delay.compare(vehicles, {"A": start}, DT, delays=(0, DELAY))


def test_the_folds_prefer_the_true_dead_time(result):
    med = result["medians"]
    assert result["preferred"] == f"delay_{DELAY}"
    assert set(result["folds"][f"delay_{DELAY}"]) == {"A/f0", "A/f1", "A/f2"}
    assert med[f"delay_{DELAY}"]["speed_rmse"] < 0.5 * min(med["shipped"]["speed_rmse"], med["delay_0"]["speed_rmse"])
    assert med[f"delay_{DELAY}"]["speed_rmse"] < 0.01


def test_the_delayed_fit_recovers_the_law():
    tracks = [delayed_drive(k, f"f{k}") for k in range(2)]
    got = response_delay.fit_delayed(tracks, DT, THETA * [1.2, 0.9, 1.0, 1.1, 0.9, 1.3], DELAY)
    assert got[[0, 1, 3, 5]] == pytest.approx(THETA[[0, 1, 3, 5]], rel=0.05)
    assert got[3] * 12 + got[4] == pytest.approx(THETA[3] * 12 + THETA[4], rel=0.02)  # d* at the leader's mean speed


def test_the_table_names_every_candidate(result):
    text = response_delay.format_table(result)
    assert "shipped" in text and f"delay_{DELAY}" in text and f"preferred: delay_{DELAY}" in text
