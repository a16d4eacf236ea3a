"""Progress bars on long work: tqdm when installed (the `progress` extra), otherwise none."""
from __future__ import annotations

import sys

_warned = False


def progress(iterable=None, total=None, desc=None, enabled=True, **kwargs):
    """An iterable (or, with `iterable=None`, a manual bar with `.update(n)`) that shows progress."""
    global _warned
    try:
        from tqdm.auto import tqdm
    except ImportError:
        if enabled and not _warned:
            print("(install 'tempjax[progress]' for progress bars)", file=sys.stderr)
            _warned = True
        return _Silent(iterable)
    return tqdm(iterable, total=total, desc=desc, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, **kwargs)


class _Silent:
    def __init__(self, iterable):
        self._iterable = iterable

    def __iter__(self):
        return iter(self._iterable)

    def update(self, n=1):
        pass

    def set_postfix_str(self, text):
        pass

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
