"""Data sets in the GRIEF layout: one image per place and session, hand-made heading offsets.

```
DATASET/images/SSLL.png|ppm          session SS, place LL (two digits each; any image OpenCV reads)
DATASET/ground_truth/angles.txt      places x sessions: horizontal offset (px) of each session's image
                                     relative to the first session
DATASET/ground_truth/location_L.txt  optional, sessions x sessions for place L: entry [a][b] is the
                                     offset of session b relative to session a
DATASET/session_times.txt            optional, one number per session (file-name order): its
                                     time in seconds (e.g. Unix; `tempjax import-bag` writes it)
```
For a map image of session a and a view image of session b of one place, the true offset is
`angles[place, b] - angles[place, a]` (or the pairwise table's entry, where there is one), and a correct
match has `x_map - x_view = -offset`.
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import _checks
from .._time import TIME_LIMIT
from ..io._text import text_lines

IMAGE_SUFFIXES = (".png", ".ppm", ".pgm", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DAY = 86400
_NAME = re.compile(r"^(\d{2})(\d{2})$")


class GriefDataset(NamedTuple):
    """A GRIEF-layout data set.

    images: [P, S] paths (place x session). places, sessions: [P], [S] the numbers in the file
    names. session_times: [S] int64 seconds. angles: [P, S] float64 offsets relative to the first
    session, or None without ground truth. offsets: [P, S, S] float64, offsets[p, a, b] = offset of
    session b relative to session a (px), or None.
    """

    root: Path
    images: np.ndarray
    places: np.ndarray
    sessions: np.ndarray
    session_times: np.ndarray
    angles: np.ndarray | None
    offsets: np.ndarray | None

    @property
    def num_places(self) -> int:
        return len(self.places)

    @property
    def num_sessions(self) -> int:
        return len(self.sessions)

    def subset(self, places=None, sessions=None) -> "GriefDataset":
        """Only the given place and session numbers (None: all), e.g. for a quick run."""
        rows = self._indices("place", self.places, places)
        columns = self._indices("session", self.sessions, sessions)
        return self._replace(
            images=self.images[np.ix_(rows, columns)], places=self.places[rows],
            sessions=self.sessions[columns], session_times=self.session_times[columns],
            angles=None if self.angles is None else self.angles[np.ix_(rows, columns)],
            offsets=None if self.offsets is None else self.offsets[np.ix_(rows, columns, columns)])

    def _indices(self, what: str, numbers: np.ndarray, wanted) -> np.ndarray:
        if wanted is None:
            return np.arange(len(numbers))
        indices = []
        for number in wanted:
            found = np.flatnonzero(numbers == number)
            if not len(found):
                raise ValueError(f"{what} {number} is not in {self.root} ({what}s "
                                 f"{_span(numbers)})")
            indices.append(int(found[0]))
        return np.array(indices, int)

    def session_index(self, session: int) -> int:
        """Column of session number `session` (as in the file names)."""
        found = np.flatnonzero(self.sessions == session)
        if not len(found):
            raise ValueError(f"session {session} is not in {self.root} (sessions "
                             f"{_span(self.sessions)})")
        return int(found[0])


def load_grief(root, session_times=None, spacing: float = 30 * DAY) -> GriefDataset:
    """Read a GRIEF-layout folder.

    session_times: [S] seconds of the sessions in file-name order; default those of
    DATASET/session_times.txt, else session number x `spacing` (30 days), as the GRIEF sets
    publish no dates. Missing images, malformed tables and
    tables that disagree with the images raise ValueError naming the file.
    """
    root = Path(root)
    image_folder = root / "images"
    if not image_folder.is_dir():
        raise ValueError(f"{image_folder}: no images folder (expected {root}/images/SSLL.png)")
    found = _image_files(image_folder)
    angles_path = root / "ground_truth" / "angles.txt"
    angles = None
    if angles_path.is_file():
        try:
            angles = _read_table(angles_path)
        except ValueError as error:
            # Complete pairwise tables can stand in for a malformed angles.txt.
            angles = _angles_from_pairwise(root, found, angles_path, error)
            if angles is None:
                raise
    else:
        angles = _angles_from_pairwise(root, found, angles_path)
    if angles is None:
        places = np.array(sorted({place for _, place in found}))
        sessions = np.array(sorted({session for session, _ in found}))
    else:
        # The table fixes the grid: places 1..P (rows) and sessions 1..S (columns).
        places = np.arange(1, angles.shape[0] + 1)
        sessions = np.arange(1, angles.shape[1] + 1)
        outside = sorted(key for key in found if key[1] > len(places) or key[0] > len(sessions))
        if outside:
            session, place = outside[0]
            raise ValueError(f"{found[outside[0]]}: session {session}, place {place} is outside "
                             f"{angles_path} ({len(places)} places x {len(sessions)} sessions)")
    images = np.empty((len(places), len(sessions)), object)
    for row, place in enumerate(places):
        for column, session in enumerate(sessions):
            path = found.get((int(session), int(place)))
            if path is None:
                raise ValueError(f"{image_folder / f'{session:02d}{place:02d}.png'}: missing image "
                                 f"(session {session}, place {place}; no file of that name with "
                                 f"any of {', '.join(IMAGE_SUFFIXES)})")
            images[row, column] = path
    offsets = None
    if angles is not None:
        offsets = angles[:, None, :] - angles[:, :, None]
        for row, place in enumerate(places):
            pairwise_path = root / "ground_truth" / f"location_{place}.txt"
            if pairwise_path.is_file():
                table = _read_table(pairwise_path)
                if table.shape != (len(sessions), len(sessions)):
                    raise ValueError(f"{pairwise_path}: expected {len(sessions)} x {len(sessions)} "
                                     f"offsets (sessions x sessions), found {table.shape[0]} x "
                                     f"{table.shape[1]}")
                offsets[row] = table
    times_path = root / "session_times.txt"
    if session_times is None and times_path.is_file():
        table = _read_table(times_path).reshape(-1)
        if len(table) != len(sessions):
            raise ValueError(f"{times_path}: {len(table)} times for {len(sessions)} sessions")
        try:
            times = _session_times(table, sessions, spacing)
        except ValueError as error:
            raise ValueError(f"{times_path}: {error}") from None
    else:
        times = _session_times(session_times, sessions, spacing)
    return GriefDataset(root, images, places, sessions, times, angles, offsets)


def _angles_from_pairwise(root: Path, found: dict, angles_path: Path, error=None):
    """[P, S] offsets relative to the first session from the pairwise tables (row 0 of
    location_L.txt) where every place of the images has a complete S x S table, with a warning
    naming angles.txt (missing, or `error`); None where any table is absent or incomplete."""
    places = sorted({place for _, place in found})
    sessions = sorted({session for session, _ in found})
    if places != list(range(1, len(places) + 1)) or sessions != list(range(1, len(sessions) + 1)):
        return None
    rows = []
    for place in places:
        path = root / "ground_truth" / f"location_{place}.txt"
        if not path.is_file():
            return None
        try:
            table = _read_table(path)
        except ValueError:
            return None
        if table.shape != (len(sessions), len(sessions)):
            return None
        rows.append(table[0])
    problem = "is missing" if error is None else f"is malformed ({error})"
    warnings.warn(f"{angles_path} {problem}: the ground truth is read from the pairwise tables "
                  f"{root / 'ground_truth'}/location_1..{len(places)}.txt", stacklevel=3)
    return np.array(rows, np.float64)


def _image_files(folder: Path) -> dict:
    found = {}
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        name = _NAME.match(path.stem)
        if name is None:
            raise ValueError(f"{path}: image name is not SSLL (two-digit session, two-digit place)")
        key = (int(name.group(1)), int(name.group(2)))
        if key in found:
            raise ValueError(f"{path}: session {key[0]}, place {key[1]} also has {found[key].name}")
        found[key] = path
    if not found:
        raise ValueError(f"{folder}: no images (expected names like 0101.png)")
    return found


def _read_table(path: Path) -> np.ndarray:
    """A whitespace-separated table of numbers; errors name the file and the line."""
    rows, widths = [], []
    for number, line in text_lines(path):
        fields = line.split()
        if not fields:
            continue
        values = []
        for column, text in enumerate(fields, start=1):
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"{path}, line {number}, column {column}: {text!r} is not a "
                                 "number") from None
            if not np.isfinite(value):
                raise ValueError(f"{path}, line {number}, column {column}: {text!r} is not "
                                 "finite")
            values.append(value)
        if widths and len(values) != widths[0]:
            raise ValueError(f"{path}, line {number}: {len(values)} values, but the first row "
                             f"has {widths[0]}")
        rows.append(values)
        widths.append(len(values))
    if not rows:
        raise ValueError(f"{path}: the table is empty")
    return np.array(rows, np.float64)


def _session_times(session_times, sessions: np.ndarray, spacing) -> np.ndarray:
    if session_times is None:
        spacing = _checks.positive("spacing", spacing)
        last = float(sessions.max()) * spacing
        if last > TIME_LIMIT:  # int64 would wrap; histories hold times up to 2**53 s
            raise ValueError(f"spacing = {spacing!r} s puts session {int(sessions.max())} at "
                             f"{last!r} s, beyond +-2**53 s, the times tempjax holds")
        return np.round(sessions * spacing).astype(np.int64)
    times = _checks.as_numeric("session_times", session_times, ndim=1)
    _checks.check_same("len(session_times)", len(times), "number of sessions", len(sessions))
    _checks.check_finite("session_times", times)
    beyond = np.abs(times.astype(np.float64)) > TIME_LIMIT
    if beyond.any():
        index = int(np.flatnonzero(beyond)[0])
        raise ValueError(f"session_times[{index}] = {times[index].item()!r} s is beyond +-2**53 "
                         "s, the times tempjax holds (seconds, not milliseconds or nanoseconds?)")
    increasing = np.diff(times) > 0
    if not increasing.all():
        index = int(np.flatnonzero(~increasing)[0]) + 1
        raise ValueError(f"session_times[{index}] = {times[index].item()!r} is not after "
                         f"session_times[{index - 1}] = {times[index - 1].item()!r}")
    return times


def _span(numbers) -> str:
    return f"{int(numbers[0])}..{int(numbers[-1])}" if len(numbers) else "none"
