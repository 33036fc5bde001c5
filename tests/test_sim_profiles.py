"""Leader profiles on the step grid, and recorded (csv) profiles with their error messages."""
from __future__ import annotations

import numpy as np
import pytest

from sim.config.experiment import ProfileSpec
from sim.sumo.profiles import ProfileError, distance, leader_accels, leader_speeds


def spec(kind: str, source=None, **params) -> ProfileSpec:
    return ProfileSpec(name="p", kind=kind, params=tuple(sorted(params.items())), source=source)


def test_cruise_has_round_duration_over_dt_samples():
    v = leader_speeds(spec("cruise", speed=15.0, duration=19.7), 0.1)
    assert v.shape == (197,) and np.all(v == 15.0)


def test_decel_ramps_at_the_rate_between_start_and_end():
    v = leader_speeds(spec("decel", speed_start=15.0, speed_end=5.0, rate=1.0, start=4.0, duration=19.7), 0.1)
    t = np.arange(v.size) * 0.1
    assert np.all(v[t <= 4.0] == 15.0) and np.all(v[t >= 14.0 - 1e-9] == pytest.approx(5.0))
    a = leader_accels(v, 0.1)
    ramp = (t > 4.05) & (t < 13.95)
    np.testing.assert_allclose(a[ramp], -1.0, atol=1e-9)
    assert v.min() == pytest.approx(5.0)


def test_accel_ramp_off_the_grid_is_sampled_not_rounded():
    v = leader_speeds(spec("accel", speed_start=5.0, speed_end=6.0, rate=2.0, start=0.25, duration=2.0), 0.1)
    # ramp from t = 0.25 s to 0.75 s: at t = 0.3 s the speed is 5.1, at 0.7 s 5.9
    assert v[3] == pytest.approx(5.1) and v[7] == pytest.approx(5.9) and v[8] == pytest.approx(6.0)


def test_oscillation_phases():
    v = leader_speeds(spec("oscillation", speed_high=15.0, speed_low=5.0, decel_rate=1.0, accel_rate=2.0,
                           cruise_before=10.0, hold_low=5.0, duration=40.0), 0.1)
    t = np.arange(v.size) * 0.1
    assert v.size == 400
    assert np.all(v[t <= 10] == 15.0)
    assert np.all(np.abs(v[(t >= 20) & (t <= 25)] - 5.0) < 1e-9)
    # 5 -> 15 m/s at 2 m/s² takes 5 s: halfway at 27.5 s, done at 30 s
    assert v[275] == pytest.approx(10.0) and np.all(v[t >= 30 - 1e-9] == pytest.approx(15.0))
    a = leader_accels(v, 0.1)
    assert a.min() == pytest.approx(-1.0) and a.max() == pytest.approx(2.0)
    # distance: trapezoid sum equals the analytic area under v(t) up to the last sample
    expected = 15 * 10 + 10 * 10 + 5 * 5 + 10 * 5 + 15 * (39.9 - 30)
    assert distance(v, 0.1) == pytest.approx(expected)


def write(tmp_path, text: str):
    path = tmp_path / "rec.csv"
    path.write_text(text)
    return path


def test_csv_is_resampled_linearly_and_shifted_to_start_at_zero(tmp_path):
    path = write(tmp_path, "time,speed,other\n100.0,10,x\n100.25,11,y\n101.0,11,z\n")
    v = leader_speeds(spec("csv", path=path, time_column="time", speed_column="speed", duration=None), 0.1)
    assert v.size == 11
    np.testing.assert_allclose(v[:4], [10.0, 10.4, 10.8, 11.0])
    v = leader_speeds(spec("csv", path=path, time_column="time", speed_column="speed", duration=0.5), 0.1)
    assert v.size == 5


@pytest.mark.parametrize("body,row,phrase", [
    ("0,10\n0.1,10\n0.1,11\n", 4, "is not after the previous row"),
    ("0,10\n0.2,10\n0.1,11\n", 4, "is not after the previous row"),
    ("0,10\n0.1,-1\n", 3, "negative speed"),
    ("0,10\n0.1,nan\n0.2,3\n", 3, "NaN"),
    ("0,10\nnan,3\n", 3, "NaN"),
    ("0,10\n0.1,fast\n", 3, "not a number"),
    ("0,10\n0.1\n", 3, "not a number"),
])
def test_csv_errors_name_file_and_row(tmp_path, body, row, phrase):
    path = write(tmp_path, "time,speed\n" + body)
    with pytest.raises(ProfileError) as err:
        leader_speeds(spec("csv", path=path, time_column="time", speed_column="speed", duration=None), 0.1)
    assert str(err.value).startswith(f"{path}: row {row}: "), str(err.value)
    assert phrase in str(err.value)


def test_csv_missing_column_short_file_and_too_long_duration(tmp_path):
    path = write(tmp_path, "t,v\n0,1\n1,2\n")
    with pytest.raises(ProfileError, match=r"rec\.csv: row 1: no column 'time'"):
        leader_speeds(spec("csv", path=path, time_column="time", speed_column="v", duration=None), 0.1)
    path = write(tmp_path, "time,speed\n0,1\n")
    with pytest.raises(ProfileError, match="at least 2 data rows"):
        leader_speeds(spec("csv", path=path, time_column="time", speed_column="speed", duration=None), 0.1)
    path = write(tmp_path, "time,speed\n0,1\n1,2\n")
    with pytest.raises(ProfileError, match="recording spans 1 s"):
        leader_speeds(spec("csv", path=path, time_column="time", speed_column="speed", duration=2.0), 0.1)
