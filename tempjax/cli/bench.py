"""tempjax bench: run the benchmarks in benchmarks/ (the same as python -m benchmarks)."""


def register(commands) -> None:
    parser = commands.add_parser(
        "bench", help="time the kernels against numpy",
        description="Time the tempjax kernels: features x observations per second, compile time "
                    "apart, and the ratio to numpy computing the same formula in the same process.")
    try:
        from benchmarks.__main__ import add_arguments, run
    except ImportError:
        parser.set_defaults(run=_missing)
        return
    add_arguments(parser)
    parser.set_defaults(run=run)


def _missing(args) -> int:
    raise ImportError("the benchmarks package is not installed; run tempjax bench from a "
                      "source checkout (pip install -e .)")
