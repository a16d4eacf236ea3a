"""Timing helpers: compile time apart from run time, medians over repeats, numpy in the same process."""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import numpy as np


@dataclasses.dataclass
class Row:
    """One measured case. Throughput is features x observations per second of the median run."""

    benchmark: str
    case: str
    features: int
    observations: int
    compile_s: float
    run_s: float
    numpy_s: float | None = None
    runs_s: list = dataclasses.field(default_factory=list)
    numpy_runs_s: list = dataclasses.field(default_factory=list)
    notes: dict = dataclasses.field(default_factory=dict)

    @property
    def throughput(self) -> float:
        return self.features * self.observations / self.run_s

    @property
    def ratio(self) -> float | None:
        """How many times faster than numpy (median over median)."""
        return None if self.numpy_s is None else self.numpy_s / self.run_s

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "throughput": self.throughput, "ratio": self.ratio}


def time_jax(function: Callable, *args, repeats: int = 5) -> tuple[float, list[float]]:
    """(seconds of the first call, which compiles, [seconds of each later call])."""
    start = time.perf_counter()
    jax.block_until_ready(function(*args))
    first = time.perf_counter() - start
    return first, _repeat(lambda: jax.block_until_ready(function(*args)), repeats)


def time_numpy(function: Callable, *args, repeats: int = 3) -> list[float]:
    return _repeat(lambda: function(*args), repeats)


def _repeat(call: Callable, repeats: int) -> list[float]:
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        seconds.append(time.perf_counter() - start)
    return seconds


def median(values) -> float:
    return float(np.median(values))


def format_table(rows: list[Row]) -> str:
    header = ("benchmark", "case", "features", "obs", "compile s", "run ms", "feat*obs/s",
              "numpy ms", "x numpy")
    lines = [header]
    for row in rows:
        lines.append((row.benchmark, row.case, f"{row.features:.0e}", str(row.observations),
                      f"{row.compile_s:.2f}", f"{row.run_s * 1e3:.1f}", f"{row.throughput:.3g}",
                      "-" if row.numpy_s is None else f"{row.numpy_s * 1e3:.1f}",
                      "-" if row.ratio is None else f"{row.ratio:.1f}"))
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return "\n".join("  ".join(cell.rjust(w) if i >= 2 else cell.ljust(w)
                               for i, (cell, w) in enumerate(zip(line, widths))) for line in lines)
