"""The options every command spells the same way, their readers, and the checks of a command's
outputs and extras that run before any work.

Nothing here imports JAX, OpenCV or an optional extra: parsing (and `--help`) stays instant.
One vocabulary: `--out` names what a command writes, `--quiet` turns progress bars off, `--seed`
seeds the command's random draws, `--cache DIR` / `--no-cache` choose the feature cache, `*-px`
options are pixels. An older spelling stays as a hidden alias that warns once on stderr.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

# jax.random.key keeps the low 32 bits of a larger seed (without jax_enable_x64): 2**32 would be
# the seed 0 again.
SEED_MAX = 2**32 - 1


def boolean(text: str) -> bool:
    """true/false, yes/no, on/off or 1/0, in any case (the reader of every boolean model, strategy
    and node parameter: `tempjax.models.registry.flag`)."""
    from ..models.registry import flag

    try:
        return flag(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"{text!r}: {error}") from None


def seed(text: str) -> int:
    """A seed: a whole number in [0, 2**32 - 1]."""
    try:
        value = int(text.strip())
    except ValueError:
        value = None
    if value is None or not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{text!r} is not a seed: seeds are whole numbers in "
                                         f"[0, {SEED_MAX}] (2**32 - 1)")
    return value


def add_seed(parser, purpose: str) -> argparse.Action:
    return parser.add_argument("--seed", type=seed, default=0, metavar="SEED",
                               help=f"random seed of {purpose}, 0 to 2**32 - 1 (default: 0)")


def add_quiet(parser, *old: str) -> argparse.Action:
    """--quiet, and `old` spellings of it kept as aliases."""
    action = parser.add_argument("--quiet", action="store_true", help="no progress bars")
    alias(parser, action, *old)
    return action


def add_cache(parser) -> None:
    parser.add_argument("--cache", default=None, metavar="DIR",
                        help="feature cache (default: $TEMPJAX_CACHE or ~/.cache/tempjax)")
    parser.add_argument("--no-cache", action="store_true",
                        help="compute features afresh, write no cache")


# Pixel distances are float32 in the kernels: beyond 2**24 px they lose whole pixels (and 1e39
# would be inf).
PIXELS_MAX = float(1 << 24)


def pixels(text: str) -> float:
    """A distance in pixels: a number in (0, 2**24]."""
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is None or not 0.0 < value <= PIXELS_MAX:
        raise argparse.ArgumentTypeError(f"{text!r} is not a distance in pixels in (0, "
                                         f"{PIXELS_MAX:.0f}] (2**24)")
    return value


def add_pixels(parser, name: str, default: float, help: str, *old: str) -> argparse.Action:
    """A distance in pixels, `--NAME-px PX`, with `old` spellings kept as aliases."""
    action = parser.add_argument(f"--{name}-px", type=pixels, default=default, metavar="PX",
                                 help=f"{help} (default: {default:g})")
    alias(parser, action, *old)
    return action


def feature_cache(args):
    """The FeatureCache of --cache / --no-cache (False: none), its folder checked writable."""
    from ..vision import FeatureCache

    if args.no_cache:
        return False
    cache = FeatureCache(args.cache)
    check_folder(cache.folder, "--cache")
    return cache


class _Renamed(argparse.Action):
    """An old spelling of an option: sets the new option's value and says so on stderr."""

    def __init__(self, option_strings, dest, new: str, **kwargs):
        self.new = new
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        deprecated(parser.prog, option_string, self.new)
        setattr(namespace, self.dest, self.const if self.nargs == 0 else values)


def alias(parser, action: argparse.Action, *old: str) -> None:
    """Add `old` spellings of `action`'s option (same value), hidden from --help."""
    for spelling in old:
        parser.add_argument(spelling, dest=action.dest, action=_Renamed,
                            new=action.option_strings[0], nargs=action.nargs, const=action.const,
                            type=action.type, choices=action.choices, metavar=action.metavar,
                            default=argparse.SUPPRESS, help=argparse.SUPPRESS)


def deprecated(prog: str, old: str, new: str) -> None:
    print(f"{prog}: warning: {old} is deprecated and will be removed in the next release; use "
          f"{new}", file=sys.stderr)


def add_out_positional(parser, action: argparse.Action, name: str) -> None:
    """The positional spelling of --out that a command used to take (hidden, deprecated);
    `out_from_args` reads either."""
    parser.add_argument(f"_positional_{action.dest}", nargs="?", metavar=name,
                        default=None, help=argparse.SUPPRESS)


def out_from_args(args, prog: str, name: str, dest: str = "out"):
    """--out, or the deprecated positional `name`; exactly one of them."""
    positional = getattr(args, f"_positional_{dest}")
    given = getattr(args, dest)
    if positional is not None:
        if given is not None:
            raise ValueError(f"{name} given twice: as --out {given} and as the positional "
                             f"{positional}")
        deprecated(prog, f"the positional {name}", f"--out {positional}")
        return positional
    if given is None:
        raise ValueError("--out is required")
    return given


# -- outputs: checked before any work, written all or nothing -----------------------------------


def check_file(path, option: str = "--out", suffixes: tuple = ()) -> Path:
    """`path` as an output file that can be written: ends in one of `suffixes` (where given), is
    not a folder, and its folder exists and can be written."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; a file is written there")
    if suffixes and path.suffix not in suffixes:
        raise ValueError(f"{option} {path}: the file must end in {' or '.join(suffixes)}")
    folder = path.parent
    if not folder.is_dir():
        raise ValueError(f"{option} {path}: the folder {folder} "
                         + ("is not a folder" if folder.exists() else "does not exist"))
    _check_writable(folder, option, path)
    return path


def check_folder(path, option: str = "--out") -> Path:
    """`path` as an output folder (created with its parents if absent): not a file, and the
    folder beside which it is staged can be written."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path}: exists and is not a folder")
    existing = path.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{option} {path}: {existing} is not a folder")
    _check_writable(existing, option, path)
    return path


def _check_writable(folder: Path, option: str, path: Path) -> None:
    # access(2) also reports a read-only file system (EROFS), for every user.
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: {folder} cannot be written (permission denied or a "
                         "read-only file system)")


@contextlib.contextmanager
def output_file(path, partial=None, names_errors: bool = True):
    """A name beside `path` to write to (`partial`, default .NAME.partial-PID.SUFFIX), renamed to
    `path` when the block succeeds and removed when it fails: a full disk or an interruption
    leaves `path` as it was. An OSError that names no file (a failed write) is given `path`
    (with names_errors; else left to an enclosing output_file, for a file written with it)."""
    path = Path(path)
    partial = Path(partial) if partial is not None else path.with_name(
        f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        yield partial
        os.replace(partial, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            partial.unlink()
        if names_errors and isinstance(error, OSError) and error.filename in (None,
                                                                             str(partial)):
            raise OSError(error.errno, error.strerror or str(error), str(path)) from None
        raise


# -- optional extras: checked before any work --------------------------------------------------


def require(*needs: tuple) -> None:
    """Check every (module, purpose) of `needs` before the work, naming the extra to install."""
    from .._optional import require as import_or_explain

    for module, purpose in needs:
        import_or_explain(module, purpose)


def progress_bars(quiet: bool) -> tuple:
    """The need of progress bars (tqdm, the 'progress' extra) unless --quiet."""
    return () if quiet else (("tqdm", "progress bars (or --quiet)"),)
