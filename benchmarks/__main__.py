"""Run every benchmark module ``benchmarks/bench_*.py`` (or those named on the command line).

Each module exposes ``main(out_dir: pathlib.Path) -> dict`` and writes its own
``results/bench/<name>.json``. Benchmarks report ratios against a baseline measured in
the same run, never absolute timings as pass/fail.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from pathlib import Path

import benchmarks


def main(argv: list[str] | None = None) -> int:
    names = sorted(m.name for m in pkgutil.iter_modules(benchmarks.__path__) if m.name.startswith("bench_"))
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("only", nargs="*", help=f"benchmarks to run (default all): {', '.join(names)}")
    parser.add_argument("--out", type=Path, default=Path("results/bench"), help="output folder")
    args = parser.parse_args(argv)
    chosen = args.only or names
    unknown = [n for n in chosen if n not in names]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; available: {names}")
    args.out.mkdir(parents=True, exist_ok=True)
    for name in chosen:
        print(f"== {name}", flush=True)
        importlib.import_module(f"benchmarks.{name}").main(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
