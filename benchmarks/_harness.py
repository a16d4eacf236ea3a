"""Timing helpers: compile time apart from run time, medians over repeats, numpy in the same process."""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from tempjax._time import bucket
from tempjax.models.base import device_observations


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
    stream_s: float | None = None  # one streaming pass over the same input (memory bandwidth)

    @property
    def throughput(self) -> float:
        return self.features * self.observations / self.run_s

    @property
    def ratio(self) -> float | None:
        """How many times faster than numpy (median over median)."""
        return None if self.numpy_s is None else self.numpy_s / self.run_s

    @property
    def stream_ratio(self) -> float | None:
        """How many streaming passes the median run takes."""
        return None if self.stream_s is None else self.run_s / self.stream_s

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "throughput": self.throughput, "ratio": self.ratio,
                "stream_ratio": self.stream_ratio}


def time_jax(function: Callable, *args, repeats: int = 5) -> tuple[float, list[float]]:
    """(seconds of the first call, which compiles, [seconds of each later call])."""
    start = time.perf_counter()
    jax.block_until_ready(function(*args))
    first = time.perf_counter() - start
    return first, _repeat(lambda: jax.block_until_ready(function(*args)), repeats)


def time_numpy(function: Callable, *args, repeats: int = 3) -> list[float]:
    return _repeat(lambda: function(*args), repeats)


def time_interleaved(calls: dict[str, Callable], repeats: int) -> dict[str, list[float]]:
    """Seconds of each zero-argument call, `repeats` rounds of one call each (jax results waited
    for): on a shared machine every candidate then sees the same background load."""
    seconds = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(call())
            seconds[name].append(time.perf_counter() - start)
    return seconds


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
    streams = any(row.stream_s is not None for row in rows)
    if streams:
        header += ("stream ms", "/ stream")
    lines = [header]
    for row in rows:
        line = (row.benchmark, row.case, f"{row.features:.0e}", str(row.observations),
                f"{row.compile_s:.2f}", f"{row.run_s * 1e3:.1f}", f"{row.throughput:.3g}",
                "-" if row.numpy_s is None else f"{row.numpy_s * 1e3:.1f}",
                "-" if row.ratio is None else f"{row.ratio:.1f}")
        if streams:
            line += ("-" if row.stream_s is None else f"{row.stream_s * 1e3:.1f}",
                     "-" if row.stream_ratio is None else f"{row.stream_ratio:.2f}")
        lines.append(line)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return "\n".join("  ".join(cell.rjust(w) if i >= 2 else cell.ljust(w)
                               for i, (cell, w) in enumerate(zip(line, widths))) for line in lines)


def bare_kernel(model, history, query: float):
    """The model's update + predict kernels compiled together, from its initial state, and their
    device arguments: a fit + predict at `query` without the host wrapper."""
    kernel = model.kernel

    @jax.jit
    def update_and_predict(stats, obs, offsets):
        return kernel.predict(kernel.update(stats, obs), offsets)

    obs = device_observations(history, bucket(history.num_features), history.origin)
    stats = model.init(history.num_features).stats
    offsets = jnp.asarray([query - history.origin], jnp.float32)
    return update_and_predict, (stats, obs, offsets)
