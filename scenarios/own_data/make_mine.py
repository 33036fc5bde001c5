"""Write the example of docs/own-data.md: a SUMO platoon as "your own" pairs files.

    python scenarios/own_data/make_mine.py [OUT_DIR]    (default: scenarios/own_data/data)

Simulates platoon.toml (car_b behind car_a behind the profile's leader) in memory with
``sim.run_scenario`` and writes one ``<scenario>.csv.gz`` per profile, one row per
follower sample, in a layout that is not drivefed's: other column names, speeds in km/h,
spacing in feet, rounded as a logger would. mine.toml imports them.
"""
from __future__ import annotations

import csv
import gzip
import io
import sys
from pathlib import Path

import sim

HERE = Path(__file__).resolve().parent
HEADER = ["t_s", "follower_id", "run_id", "v_follower_kmh", "v_leader_kmh", "spacing_ft"]


def write_example(out_dir: Path = HERE / "data") -> list[Path]:
    """Simulate platoon.toml and write its pairs files into ``out_dir``; returns their paths."""
    cfg = sim.load_config(HERE / "platoon.toml")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for scenario in ("waves", "wave"):
        buf = io.StringIO()
        rows = csv.writer(buf, lineterminator="\n")
        rows.writerow(HEADER)
        for vehicle in cfg.vehicles:
            traj = sim.run_scenario(cfg, vehicle, scenario)
            for t, v, vl, g in zip(traj.time, traj.speed[:, 0], traj.leader_speed, traj.gap[:, 0]):
                rows.writerow([f"{t:.2f}", vehicle, f"{scenario}-1", f"{v * 3.6:.4f}", f"{vl * 3.6:.4f}",
                               f"{g / 0.3048:.4f}"])
        path = out_dir / f"{scenario}.csv.gz"
        path.write_bytes(gzip.compress(buf.getvalue().encode(), mtime=0))
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_example(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "data"):
        print(f"wrote {p}")
