"""Benchmarks of the tempjax kernels against plain numpy implementations of the same formulas.

Run them with `python -m benchmarks` or `tempjax bench`. Each module `bench_<name>.py` has
`run(sizes, repeats) -> list[Row]`; the runner prints a table and writes JSON.
"""

# Benchmark modules, by the name `tempjax bench NAME` takes.
BENCHMARKS = ["counting", "fremen", "persistence", "periodic", "strategies", "heading", "repeat"]
