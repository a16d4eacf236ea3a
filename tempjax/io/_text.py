"""Text files read line by line as UTF-8, every error naming the file and the line."""
from __future__ import annotations

import codecs
from pathlib import Path
from typing import Iterator


def text_lines(path) -> Iterator[tuple[int, str]]:
    """(number from 1, text) of every line of the UTF-8 file `path`, without the byte-order mark
    some editors put first; a file that cannot be read, or a line that is not UTF-8, is a
    ValueError naming the file (and the line and byte)."""
    path = Path(path)
    try:
        file = open(path, "rb")
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error.strerror or error})") from None
    with file:
        for number, raw in enumerate(file, start=1):
            if number == 1 and raw.startswith(codecs.BOM_UTF8):
                raw = raw[len(codecs.BOM_UTF8):]
            try:
                yield number, raw.decode("utf-8")
            except UnicodeDecodeError as error:
                raise ValueError(f"{path}, line {number}: byte {raw[error.start]:#04x} at byte "
                                 f"{error.start + 1} of the line is not UTF-8 text") from None
