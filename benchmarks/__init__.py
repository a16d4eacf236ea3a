"""Benchmarks of the tempjax kernels against plain numpy implementations of the same formulas.

Run them from the repository root with `python -m benchmarks` (a folder of the repository, not
installed with the package). Each module `bench_<name>.py` (dashes of the name as underscores) has
`run(sizes, repeats) -> list[Row]`; the runner prints a table and writes JSON.
"""

# Benchmark modules, by the name `python -m benchmarks NAME` takes.
BENCHMARKS = ["counting", "fremen", "persistence", "periodic", "strategies", "heading", "repeat",
              "brief", "perpetua", "scale", "hypertime", "first-call"]
