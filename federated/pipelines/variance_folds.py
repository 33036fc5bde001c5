"""``python -m federated.pipelines.variance_folds CONFIG``: the fold table of
:mod:`federated.model.variance_folds` (both residual variances on the training-file folds)
and its decision, for the trained models of a recorded experiment (``results/<exp>/models``,
checked against the config's model_hash). Reads the experiment's data; the table reads
only each car's training files.
"""
from __future__ import annotations

import sys
from pathlib import Path

from federated.config import load_setup
from federated.data import load_experiment
from federated.model.driver_model import load_model
from federated.model.physics_mean import PhysicsMeanGP
from federated.model.variance_folds import format_table, variance_table


def trained_models(setup, methods=None) -> dict:
    """{method: {car: PhysicsMeanGP}} from ``results/<exp>/models`` (files checked against the config's model_hash)."""
    out = {}
    root = setup.out_dir / "models"
    for mdir in sorted(p for p in root.iterdir() if p.is_dir()):
        if methods is not None and mdir.name not in methods:
            continue
        got = {p.stem: load_model(p, {"method": mdir.name, "model_hash": setup.model_hash})
               for p in sorted(mdir.glob("*.pt"))}
        if got and all(isinstance(m, PhysicsMeanGP) for m in got.values()):
            out[mdir.name] = got
    return out


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m federated.pipelines.variance_folds CONFIG", file=sys.stderr)
        return 2
    setup = load_setup(Path(args[0]))
    data = load_experiment(setup.data_dir, setup.experiment.name)
    table = variance_table(trained_models(setup), data.vehicles)
    print(format_table(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
