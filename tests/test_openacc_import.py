"""sim.recorded.openacc / sim.recorded.importer: the JRC OpenACC importer on excerpts of the real files,
its refusals (exit 2 through ``python -m sim generate``, nothing written) and the
[recorded] experiment end to end."""
from __future__ import annotations

import gzip
import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.__main__ import main
from sim.config.experiment import ConfigError, load_config
from sim.recorded.cleaning import Cleaning, glitch_mask, segment_columns
from sim.recorded.openacc import OpenACCError, pair_segments, read_openacc

DATA = Path(__file__).resolve().parent / "data" / "openacc"
MIXED = DATA / "mixed_dynamic_part7_excerpt.csv.gz"  # missing cells, long gaps
PARTIAL = DATA / "short_setting_dynamic_part26_excerpt.csv.gz"  # vehicles 1, 2, 5, 6, 7 only
REPO = Path(__file__).resolve().parents[1]


def lines_of(path: Path) -> list[str]:
    return gzip.decompress(path.read_bytes()).decode().splitlines()


def raw_column(path: Path, name: str) -> np.ndarray:
    """One column of a file, parsed independently of sim.recorded.openacc (empty cell -> NaN)."""
    lines = lines_of(path)
    j = lines[5].split(",").index(name)
    return np.array([float(c) if (c := ln.split(",")[j]) else np.nan for ln in lines[6:]])


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    out, start = [], None
    for i, m in enumerate(list(mask) + [False]):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i))
            start = None
    return out


# ---------------------------------------------------------------- reading the excerpts

def test_partial_file_pairs_by_column_indices():
    f = read_openacc(PARTIAL)
    order = lines_of(PARTIAL)[1].rstrip(",").split(",")[1:]
    assert f.vehicle_order == tuple(order)
    assert sorted(f.speed) == [1, 2, 5, 6, 7] and sorted(f.spacing) == [1, 5, 6]
    assert f.pairs() == [(1, order[0], order[1]), (5, order[4], order[5]), (6, order[5], order[6])]
    assert f.stem == "short_setting_dynamic_part26_excerpt"
    assert f.sha256 == hashlib.sha256(PARTIAL.read_bytes()).hexdigest()
    np.testing.assert_array_equal(f.speed[6], raw_column(PARTIAL, "Speed6"))


def test_plain_csv_reads_as_the_gzip(tmp_path):
    plain = tmp_path / "x.csv"
    plain.write_bytes(gzip.decompress(MIXED.read_bytes()))
    a, b = read_openacc(MIXED), read_openacc(plain)
    assert a.vehicle_order == b.vehicle_order and a.stem != b.stem
    for i in a.spacing:
        np.testing.assert_array_equal(a.spacing[i], b.spacing[i])


def test_missing_cells_interpolated_short_runs_split_long_ones():
    f = read_openacc(MIXED)
    cleaning = Cleaning()
    segments, reports = pair_segments(f, cleaning)
    max_cells, min_rows = round(cleaning.max_fill / 0.1), round(cleaning.min_length / 0.1)
    for i, leader, follower in f.pairs():
        gap = raw_column(MIXED, f"IVS{i}")
        rep = next(r for r in reports if r.follower == follower)
        assert rep.leader == leader and rep.position == i + 1
        if rep.masked["rate"] or rep.masked["drift"]:
            continue  # the expectation below is for spacing nothing was masked from
        holes = runs(np.isnan(gap))
        short = [(a, b) for a, b in holes if a > 0 and b < gap.size and b - a <= max_cells]
        assert rep.cells_interpolated["gap"] == sum(b - a for a, b in short)
        good = ~np.isnan(gap)
        for a, b in short:
            good[a:b] = True
        pieces = runs(good)
        kept = [(a, b) for a, b in pieces if b - a >= min_rows]
        assert rep.segments == len(kept) and rep.dropped_fragments == len(pieces) - len(kept)
        mine = [s for s in segments if s.follower == follower]
        assert [(round((s.start - f.time[0]) / 0.1), s.rows) for s in mine] == [(a, b - a) for a, b in kept]
        for s, (a, b) in zip(mine, kept):
            np.testing.assert_array_equal(s.gap[good[a:b] & ~np.isnan(gap[a:b])], gap[a:b][~np.isnan(gap[a:b])])
            assert np.isfinite(s.gap).all()
    assert any(r.cells_interpolated["gap"] for r in reports)  # the excerpt does exercise both rules
    assert any(r.dropped_fragments for r in reports)


def synthetic(tmp_path: Path, n: int, holes: list[tuple[int, int]]) -> Path:
    """A 3-vehicle file in the published layout, spacing consistent with the speeds, IVS1 cells [a, b) empty."""
    t = 100.0 + np.arange(n) * 0.1
    v = [12 + np.sin(t / 4 + k) for k in range(3)]
    ivs = [15 + np.concatenate([[0], np.cumsum(((v[k] - v[k + 1])[:-1] + (v[k] - v[k + 1])[1:]) * 0.05)])
           for k in range(2)]
    head = ["Time"] + [f"{c}{i}" for i in (1, 2, 3) for c in ("Speed", "E", "N", "Lon", "Lat", "Alt")] + ["IVS1", "IVS2"]
    rows = []
    for r in range(n):
        cells = [f"{t[r]:.1f}"]
        for k in range(3):
            cells += [repr(float(v[k][r])), "0", "0", "16.8", "46.9", "243"]
        cells += [repr(float(ivs[0][r])), repr(float(ivs[1][r]))]
        if any(a <= r < b for a, b in holes):
            cells[-2] = ""
        rows.append(",".join(cells))
    meta = ["Date,8,10,2019", "Vehicle_order,SMART_TARGET,CAR_A,CAR_B,", "Number_of_vehicles,3", "ACC,1",
            "Distance_setting,S"]
    path = tmp_path / f"synthetic_{len(list(tmp_path.glob('synthetic_*')))}.csv"
    path.write_text("\n".join(meta + [",".join(head)] + rows) + "\n")
    return path


@pytest.mark.parametrize("holes, n, segments, filled, dropped", [
    ([(400, 410)], 900, [(0, 900)], 10, 0),                  # 1.0 s: interpolated
    ([(400, 411)], 900, [(0, 400), (411, 900)], 0, 0),       # 1.1 s: split
    ([(0, 5), (895, 900)], 900, [(5, 895)], 0, 0),            # at the ends: trimmed, never filled
    ([(300, 320)], 900, [(0, 300), (320, 900)], 0, 0),       # a 30.0 s fragment is kept
    ([(299, 320)], 900, [(320, 900)], 0, 1),                 # a 29.9 s fragment is dropped
])
def test_fill_split_and_drop_boundaries(tmp_path, holes, n, segments, filled, dropped):
    f = read_openacc(synthetic(tmp_path, n, holes))
    segs, reports = pair_segments(f)
    rep = reports[0]
    assert (rep.follower, rep.leader) == ("CAR_A", "SMART_TARGET") and reports[1].segments == 1
    assert rep.masked == {"rate": 0, "drift": 0}
    mine = [s for s in segs if s.follower == "CAR_A"]
    assert [(round((s.start - 100.0) / 0.1), round((s.start - 100.0) / 0.1) + s.rows) for s in mine] == segments
    assert rep.cells_interpolated["gap"] == filled and rep.dropped_fragments == dropped
    assert rep.segments == len(segments) and [s.index for s in mine] == list(range(len(segments)))


def test_sawtooth_spacing_is_masked():
    f = read_openacc(PARTIAL)
    segments, reports = pair_segments(f)
    bmw = next(r for r in reports if r.position == 2)
    assert bmw.masked["rate"] > 30  # the published IVS1 ramps at ~8 m/s while the speeds say ~0
    seg = next(s for s in segments if s.position == 2)
    dv = seg.leader_speed - seg.speed
    resid = np.diff(seg.gap) / 0.1 - (dv[:-1] + dv[1:]) / 2
    assert np.abs(resid).max() <= Cleaning().rate_tolerance + 1e-9  # what is kept agrees with the speeds


def test_glitch_mask_on_constructed_spacing():
    dt, n = 0.1, 600
    t = np.arange(n) * dt
    vl = 15 + np.sin(t / 5)
    v = 15 + np.sin((t - 1) / 5)
    gap = 20 + np.concatenate([[0], np.cumsum((vl - v)[:-1] + (vl - v)[1:]) * dt / 2])
    clean, counts = glitch_mask(gap, vl, v, dt)
    assert not clean.any() and counts == {"rate": 0, "drift": 0}
    saw = gap.copy()
    saw[200:240] += 0.8 * (np.arange(40) % 5)  # sawtooth: ramps of 8 m/s and jumps back
    mask, counts = glitch_mask(saw, vl, v, dt)
    assert mask[200:240].sum() >= 35 and not mask[:198].any() and not mask[243:].any()
    step = gap.copy()
    step[300:] += 2.5  # a 2.5 m jump: rate rule masks the step
    mask, counts = glitch_mask(step, vl, v, dt)
    assert mask[299] and mask[300] and counts["rate"] == 2


def test_segment_columns_follow_the_engine_conventions():
    f = read_openacc(PARTIAL)
    seg = pair_segments(f)[0][-1]
    c = segment_columns(seg, 0.1)
    np.testing.assert_allclose(c["leader_accel"][:-1], np.diff(seg.leader_speed) / 0.1)
    assert c["leader_accel"][-1] == c["leader_accel"][-2]
    np.testing.assert_allclose(c["accel"][1:], np.diff(seg.speed) / 0.1)
    np.testing.assert_allclose(np.diff(c["pos"]), (seg.speed[1:] + seg.speed[:-1]) * 0.05)
    assert c["leader_pos"][0] - c["pos"][0] == seg.gap[0]
    np.testing.assert_allclose(c["time"], np.arange(seg.rows) * 0.1)


# ---------------------------------------------------------------- refusals, through the CLI

def variant(tmp_path: Path, edit) -> Path:
    """A plain-CSV copy of the partial excerpt with ``edit(lines)`` applied."""
    lines = lines_of(PARTIAL)
    edit(lines)
    path = tmp_path / "bad_file.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def recorded_config(write_config, train: list[Path], test: list[Path] = (), extra: str = "") -> Path:
    quote = lambda ps: ", ".join(f'"{p}"' for p in ps)  # noqa: E731
    return write_config(f"""
        seed = 1
        step_length = 0.1
        {extra}
        [recorded]
        format = "openacc"
        train = [{quote(train)}]
        test = [{quote(test)}]
        """)


def _cell(lines: list[str], row: int, name: str, value: str) -> None:
    j = lines[5].split(",").index(name)
    cells = lines[6 + row].split(",")
    cells[j] = value
    lines[6 + row] = ",".join(cells)


def _swap_times(lines: list[str]) -> None:
    a, b = lines[20].split(","), lines[21].split(",")
    a[0], b[0] = b[0], a[0]
    lines[20], lines[21] = ",".join(a), ",".join(b)


def _rename_group(lines: list[str], old: int, new: int) -> None:
    lines[5] = ",".join(f"{c[:-len(str(old))]}{new}" if c[-len(str(old)):] == str(old) and c.rstrip("0123456789") in
                        ("Speed", "E", "N", "Lon", "Lat", "Alt") else c for c in lines[5].split(","))


REFUSALS = {
    "count mismatch": (lambda ls: ls.__setitem__(2, "Number_of_vehicles,8"), "Number_of_vehicles is 8"),
    "duplicate name": (lambda ls: ls.__setitem__(1, ls[1].replace("TESLA_MODEL3", "TESLA_MODELS")), "more than once"),
    "column beyond the order": (lambda ls: _rename_group(ls, 7, 12), "column Speed12"),
    "partial vehicle columns": (lambda ls: ls.__setitem__(5, ls[5].replace("Lat5", "Lat8")), "vehicle 5 has columns"),
    "ivs without a follower": (lambda ls: ls.__setitem__(5, ls[5].replace("IVS6", "IVS9")), "IVS9"),
    "missing metadata row": (lambda ls: ls.pop(3), "missing metadata row 'ACC'"),
    "non-monotonic time": (_swap_times, "time is not increasing"),
    "negative spacing": (lambda ls: _cell(ls, 40, "IVS5", "-0.5"), "negative spacing"),
    "not a number": (lambda ls: _cell(ls, 7, "Speed2", "fast"), "not a number"),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_refusal_exits_2_naming_file_and_mismatch(case, tmp_path, write_config, results_dir, capsys):
    edit, phrase = REFUSALS[case]
    bad = variant(tmp_path, edit)
    cfg = recorded_config(write_config, [MIXED], [bad])
    previous = results_dir / "exp" / "data"
    previous.mkdir(parents=True)
    (previous / "marker").write_text("old")
    assert main(["generate", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and phrase in err, err
    assert err.count("error:") == 1
    assert sorted(p.name for p in previous.iterdir()) == ["marker"]  # nothing written, old data untouched
    with pytest.raises(OpenACCError):
        read_openacc(bad)


def test_refusal_through_python_m_sim(tmp_path, write_config):
    bad = variant(tmp_path, lambda ls: ls.__setitem__(2, "Number_of_vehicles,10"))
    cfg = recorded_config(write_config, [bad])
    out = tmp_path / "results"
    proc = subprocess.run([sys.executable, "-m", "sim", "generate", str(cfg)], cwd=REPO, capture_output=True,
                          text=True, env={"DRIVEFED_RESULTS": str(out), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 2, proc.stderr
    assert str(bad) in proc.stderr and "Number_of_vehicles is 10" in proc.stderr
    assert not out.exists()


CONFIG_ERRORS = {
    "mixed with profiles": ('[profiles.c]\nkind = "cruise"\nspeed = 10.0\nduration = 5.0\n', "recorded: an experiment on recorded data has no profiles"),
    "top-level test": ('test = ["x"]\n', "has no test"),
}


@pytest.mark.parametrize("case", sorted(CONFIG_ERRORS))
def test_recorded_config_cannot_mix_sumo_tables(case, write_config):
    text, phrase = CONFIG_ERRORS[case]
    path = write_config(f'seed = 1\n{text}\n[recorded]\nformat = "openacc"\ntrain = ["{MIXED}"]\n')
    with pytest.raises(ConfigError, match=phrase):
        load_config(path)


@pytest.mark.parametrize("body, key", [
    ('format = "ngsim"\ntrain = ["{m}"]', "recorded.format"),
    ('format = "openacc"\ntrain = []', "recorded.train"),
    ('format = "openacc"\ntrain = ["nope.csv.gz"]', r"recorded.train\[0\]: file not found"),
    ('format = "openacc"\ntrain = ["{m}"]\ntest = ["{m}"]', "recorded.test"),
    ('format = "openacc"\ntrain = ["{m}"]\nvehicles = []', "recorded.vehicles"),
    ('format = "openacc"\ntrain = ["{m}"]\ncolour = 1', "recorded.colour: unknown key"),
])
def test_recorded_table_is_validated(body, key, write_config):
    path = write_config("seed = 1\n[recorded]\n" + body.format(m=MIXED) + "\n")
    with pytest.raises(ConfigError, match=re.escape(f"{path}: ") + key):
        load_config(path)


def test_step_length_must_be_the_recordings(write_config):
    path = recorded_config(write_config, [MIXED], extra="")
    path.write_text(path.read_text().replace("step_length = 0.1", "step_length = 0.2"))
    with pytest.raises(ConfigError, match="step_length: must be 0.1 s"):
        load_config(path)


def test_unknown_vehicle_subset_exits_2(write_config, results_dir, capsys):
    cfg = recorded_config(write_config, [MIXED])
    cfg.write_text(cfg.read_text() + 'vehicles = ["BMW_I3"]\n')
    assert main(["generate", str(cfg)]) == 2
    assert "recorded.vehicles: ['BMW_I3']" in capsys.readouterr().err
    assert not (results_dir / "exp").exists()


# ---------------------------------------------------------------- end to end

def test_recorded_experiment_end_to_end(write_config, results_dir):
    cfg_path = recorded_config(write_config, [MIXED], [PARTIAL])
    assert main(["generate", str(cfg_path)]) == 0
    data = results_dir / "exp" / "data"
    m = json.loads((data / "manifest.json").read_text())
    cfg = load_config(cfg_path)
    assert m["config_hash"] == cfg.config_hash and m["experiment"] == "exp" and m["step_length"] == 0.1
    mixed, partial = read_openacc(MIXED), read_openacc(PARTIAL)
    train_followers = {fol for _, _, fol in mixed.pairs()}
    test_followers = {fol for _, _, fol in partial.pairs()}
    assert set(m["vehicles"]) == train_followers  # every follower with training data
    for car in test_followers - train_followers:  # only in test files: no training data, left out
        assert m["import"]["excluded"][car] == "follows only in test files (no training data)"
    assert m["import"]["excluded"]["SMART_TARGET"].startswith("never a follower")
    for car, spec in m["vehicles"].items():
        assert spec["train"] == [mixed.stem]
        assert spec["test"] == ([partial.stem] if car in test_followers else [])
    assert m["scenarios"][mixed.stem]["sha256"] == hashlib.sha256(MIXED.read_bytes()).hexdigest()
    # counts: the manifest's totals are the pair reports'
    _, reports = pair_segments(mixed)
    totals = m["import"]["files"][mixed.stem]["totals"]
    assert totals["cells_interpolated"]["gap"] == sum(r.cells_interpolated["gap"] for r in reports)
    assert totals["dropped_fragments"] == sum(r.dropped_fragments for r in reports)
    assert totals["segments"] == sum(r.segments for r in reports)
    listed = sorted(p.name for p in data.iterdir() if p.suffix == ".csv")
    assert listed == sorted(m["files"])
    for name, entry in m["files"].items():
        stem = entry["scenario"]
        suffix = "" if entry["segments"] == 1 else f"~s{entry['segment']}"
        assert name == f"{entry['vehicle']}__{stem}{suffix}.csv"
        rows = (data / name).read_text().splitlines()
        assert rows[0] == "time,leader_speed,leader_accel,speed,accel,gap,leader_pos,pos"
        assert len(rows) - 1 == entry["rows"] >= 300
        first = [float(x) for x in rows[1].split(",")]
        assert first[0] == 0.0 and first[1] == pytest.approx(entry["initial"]["leader_speed"], abs=1e-6)
        assert first[5] == pytest.approx(entry["initial"]["gap"], abs=1e-6)
    # the existing reader takes these datasets as they are (single-segment pairs only here)
    from federated.data import load_experiment

    exp = load_experiment(data, "exp")
    assert set(exp.vehicles) == train_followers
    assert exp.vehicles["TESLA_MODELS"].test[partial.stem].gap.size > 0
