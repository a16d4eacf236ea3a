"""The `tempjax` command line: one module per command, each with `register(subparsers)`.

A command's `register` adds its sub-parser and sets `run=<function(args) -> int>` as its default.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# Module names under tempjax.cli, in the order `tempjax --help` lists them.
COMMANDS = ["demo", "simulate", "predict", "select", "evaluate", "features", "store",
            "import_bag", "export_bag", "ros"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tempjax",
        description="Temporally local maps for teach-and-repeat navigation: temporal feature "
                    "models, selection strategies, heading voting and evaluation.")
    from .. import __version__
    parser.add_argument("--version", action="version", version=f"tempjax {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(commands)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (ValueError, TypeError, FileNotFoundError, ImportError) as error:
        print(f"tempjax {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
