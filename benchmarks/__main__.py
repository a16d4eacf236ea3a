"""python -m benchmarks [NAME ...] [--sizes 1e4,1e5,1e6] [--repeats 5] [--out FILE.json]"""
from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time

import jax

from . import BENCHMARKS
from ._harness import format_table


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"benchmarks to run (default: all of {', '.join(BENCHMARKS)})")
    parser.add_argument("--sizes", default="1e4,1e5,1e6",
                        help="comma-separated numbers of features (default: 1e4,1e5,1e6)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per case (median)")
    parser.add_argument("--out", default="bench-results.json", help="JSON file to write")


def run(args) -> int:
    names = args.names or BENCHMARKS
    unknown = sorted(set(names) - set(BENCHMARKS))
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; choose from {BENCHMARKS}")
    sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    rows = []
    for name in names:
        module = importlib.import_module(f"benchmarks.bench_{name}")
        rows += module.run(sizes, args.repeats)
    print(format_table(rows), flush=True)
    report = {"created": time.strftime("%Y-%m-%dT%H:%M:%S"), "jax": jax.__version__,
              "device": str(jax.devices()[0]), "machine": platform.machine(),
              "rows": [row.as_dict() for row in rows]}
    with open(args.out, "w") as file:
        json.dump(report, file, indent=2)
    print(f"wrote {args.out}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
