"""The `tempjax` command line: one module per command, each with `register(parser)`.

A command's `register` fills in its sub-parser (description, options) and sets
`run=<function(args) -> int>` as its default. Only the command being run is registered, and a
`register` imports nothing heavy: `tempjax --help` and `tempjax COMMAND --help` load neither JAX
nor OpenCV.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# {command: one line of `tempjax --help`}, in the order it lists them; the module of a command
# is its name with underscores.
COMMANDS = {
    "demo": "simulate a route and compare the temporal models on it",
    "simulate": "write a synthetic route with ground truth",
    "predict": "score every feature of a history at given times",
    "select": "select the features worth matching at a time",
    "evaluate": "evaluate every model x strategy on seasonal images",
    "features": "benchmark image features on seasonal pairs; evolve GRIEF comparisons",
    "store": "import histories into a chunked history store, or export them",
    "import-bag": "turn recorded ROS bags of one route into a data set or local maps",
    "export-bag": "write a history into a ROS bag for inspection",
    "ros": "run a live ROS 1 node beside a teach-and-repeat navigator",
}


def build_parser(command: str | None = "all", help_only: bool = False
                 ) -> argparse.ArgumentParser:
    """The parser of `tempjax`, with the options of `command` ("all": of every command; None:
    of none, enough for `tempjax --help`). help_only: the parser only shows --help, so option
    lists may come from the copies in `_names` instead of the modules that load JAX."""
    parser = argparse.ArgumentParser(
        prog="tempjax",
        description="Temporally local maps for teach-and-repeat navigation: temporal feature "
                    "models, selection strategies, heading voting and evaluation.")
    from .. import __version__
    parser.add_argument("--version", action="version", version=f"tempjax {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, about in COMMANDS.items():
        sub = commands.add_parser(name, help=about, description=about)
        sub.help_only = help_only
        if command in ("all", name):
            module = importlib.import_module(f"{__name__}.{name.replace('-', '_')}")
            module.register(sub)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # The top level takes no option with a value: the first other word names the command.
    command = next((word for word in argv if not word.startswith("-")), None)
    words = argv[:argv.index("--")] if "--" in argv else argv
    help_only = "-h" in words or "--help" in words
    args = build_parser(command if command in COMMANDS else None, help_only).parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print(f"tempjax {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of standard output is gone (`| head`): nothing more to say to it.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except (ValueError, TypeError, ImportError, OSError) as error:
        print(f"tempjax {args.command}: error: {_message(error)}", file=sys.stderr)
        return 2


def _message(error: Exception) -> str:
    """One line: an OSError as 'PATH: reason', anything else as its text."""
    if isinstance(error, OSError) and error.filename is not None:
        paths = " -> ".join(str(name) for name in (error.filename, error.filename2)
                            if name is not None)
        return f"{paths}: {error.strerror or error}"
    return " ".join(str(error).split("\n"))


if __name__ == "__main__":
    sys.exit(main())
