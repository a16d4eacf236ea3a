"""python -m benchmarks [NAME ...] [--sizes 1e4,1e5,1e6] [--repeats 5] [--out FILE.json]"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import platform
import sys
import threading
import time

import jax

from . import BENCHMARKS
from ._harness import format_table


_MAX_SIZE = 2**31 - 1  # the kernels index features with int32


def _sizes(text: str) -> list[int]:
    """Comma-separated whole numbers of features in [1, 2**31 - 1], e.g. `1e4,1e5`."""
    sizes = []
    for item in filter(None, (part.strip() for part in text.split(","))):
        try:
            value = float(item)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{item!r} is not a number of features (e.g. "
                                             "1e4,1e5)") from None
        if not (1 <= value <= _MAX_SIZE and value == int(value)):
            raise argparse.ArgumentTypeError(f"{item!r} is not a whole number of features in "
                                             f"[1, {_MAX_SIZE}]")
        sizes.append(int(value))
    if not sizes:
        raise argparse.ArgumentTypeError(f"{text!r} names no size (e.g. 1e4,1e5)")
    return sizes


def _repeats(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not >= 1")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"benchmarks to run (default: all of {', '.join(BENCHMARKS)})")
    parser.add_argument("--sizes", type=_sizes, default="1e4,1e5,1e6",
                        help="comma-separated numbers of features (default: 1e4,1e5,1e6)")
    parser.add_argument("--repeats", type=_repeats, default=5,
                        help="timed runs per case (median)")
    parser.add_argument("--out", default="bench-results.json", help="JSON file to write")


_HEARTBEAT_S = 30.0


@contextlib.contextmanager
def _progress(name: str, sizes: list, repeats: int):
    """Lines on stderr while benchmark `name` runs (a benchmark can take minutes): when it starts,
    every _HEARTBEAT_S seconds while it runs, and when it ends."""
    start = time.perf_counter()
    print(f"{name}: running {', '.join(f'{size:.0e}' for size in sizes)} features x {repeats} "
          "repeats", file=sys.stderr, flush=True)
    done = threading.Event()

    def beat():
        while not done.wait(_HEARTBEAT_S):
            print(f"{name}: still running ({time.perf_counter() - start:.0f} s)",
                  file=sys.stderr, flush=True)

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
    print(f"{name}: done in {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)


def run(args) -> int:
    rows = []
    for name in args.names or BENCHMARKS:
        module = importlib.import_module(f"benchmarks.bench_{name.replace('-', '_')}")
        with _progress(name, args.sizes, args.repeats):
            found = module.run(args.sizes, args.repeats)
        # Each benchmark's table as soon as it is measured, not all of them at the end.
        print(format_table(found), flush=True)
        rows += found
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
    args = parser.parse_args(argv)
    unknown = sorted(set(args.names) - set(BENCHMARKS))
    if unknown:
        parser.error(f"unknown benchmark(s) {', '.join(unknown)}; choose from "
                     f"{', '.join(BENCHMARKS)}")
    # The report is written after minutes of work: a place it cannot go is refused first.
    folder = os.path.dirname(os.path.abspath(args.out))
    if os.path.isdir(args.out) or not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        parser.error(f"argument --out: {args.out!r} cannot be written (a folder, or a folder "
                     "that does not exist or is not writable)")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
