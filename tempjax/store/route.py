"""One route of a store: a zarr group of chunked, appendable arrays, read as Histories.

Arrays (S slots, R rows: maps, or features in the event layout, T visit capacity):
  states [S, T] int8, chunks (C, visit_chunk); offsets [R, T] float32 and mask [R, T] bool, seconds
  since `origin`; feature_index [S] int64 (-1: padding slot); feature_map [S] int32 (map layout);
  block_rows [B + 1] int64; keypoints [S, 6] float64 and ids [S] str when the history has them.
Attributes: format_version, layout, origin (exact integer, as text), num_features, num_maps,
num_steps (the committed length), block_features, visit_chunk.

Appending writes the new visit's column (only the chunks of its visit-chunk column, each written
whole and atomically by the store) and then commits it by rewriting the route's attributes; a reader
sees `num_steps` visits, so a writer killed before that commit leaves the route at its previous
length. One writer per route at a time; routes are independent.
"""
from __future__ import annotations

import numpy as np

from .. import _checks
from .._aligned import aligned_zeros
from .._time import bucket
from ..history import KEYPOINT_FIELDS, History, Observations, checked_visit
from . import layout as _layout

FORMAT_VERSION = 1
DEFAULT_BLOCK_FEATURES = 1 << 16
DEFAULT_VISIT_CHUNK = 16
_ROW_CHUNK = 1 << 14  # at most, rows (maps) per chunk of offsets and mask


class Route:
    """A route of a `Store` (see `Store.create`, `store[name]`)."""

    def __init__(self, group, name: str, url: str | None = None,
                 storage_options: dict | None = None):
        self._group = group
        self.name = name
        self.store_url = url
        self.storage_options = storage_options
        attrs = dict(group.attrs)
        if attrs.get("format_version", 0) > FORMAT_VERSION:
            raise ValueError(f"route {name!r}: written by a newer tempjax (format "
                             f"{attrs['format_version']})")
        self._attrs = attrs
        self._layout = None
        self._blocks_layout = None
        self._slots = None
        self._arrays = {}

    # -- creation -------------------------------------------------------------------------------

    @classmethod
    def create(cls, group, name: str, history: History, block_features: int,
               visit_chunk: int, url: str | None = None, storage_options: dict | None = None,
               compress: bool = True) -> "Route":
        block_features = _checks.count("block_features", block_features)
        visit_chunk = _checks.count("visit_chunk", visit_chunk)
        if block_features < 1 or visit_chunk < 1:
            raise ValueError(f"block_features and visit_chunk must be >= 1, got "
                             f"{block_features} and {visit_chunk}")
        if not isinstance(history, History):
            raise TypeError(f"history must be a tempjax History, got {type(history).__name__}")
        maps = history.layout == "maps"
        obs = history.observations()
        rows = len(obs.mask)
        packed = (_layout.pack_maps(history.feature_map, rows, block_features) if maps
                  else _layout.pack_events(history.num_features, block_features))
        slots, block = len(packed.feature_index), packed.block_features
        steps = history.num_steps
        capacity = max(-(-steps // visit_chunk) * visit_chunk, visit_chunk)
        # About one block's maps per chunk: a block reads one or two chunks of offsets and mask.
        row_chunk = block if not maps else max(1, min(_ROW_CHUNK, -(-rows // packed.num_blocks)))

        def array(key, shape, dtype, chunks):
            return group.create_array(key, shape=shape, dtype=dtype, chunks=chunks, fill_value=0)

        states = group.create_array("states", shape=(slots, capacity), dtype="int8",
                                    chunks=(block, visit_chunk), fill_value=0,
                                    compressors="auto" if compress else None)
        offsets = array("offsets", (rows, capacity), "float32", (row_chunk, visit_chunk))
        mask = array("mask", (rows, capacity), "bool", (row_chunk, visit_chunk))
        array("feature_index", (slots,), "int64", (block,))[:] = packed.feature_index
        array("block_rows", (len(packed.block_rows),), "int64",
              (len(packed.block_rows),))[:] = packed.block_rows
        if steps:
            offsets[:, :steps] = obs.times
            mask[:, :steps] = obs.mask
        keypoints = ids = feature_map = None
        if maps:
            feature_map = array("feature_map", (slots,), "int32", (block,))
        if history.keypoints is not None:
            keypoints = array("keypoints", (slots, len(KEYPOINT_FIELDS)), "float64",
                              (block, len(KEYPOINT_FIELDS)))
        if history.ids is not None:
            ids = group.create_array("ids", shape=(slots,), dtype=str, chunks=(block,))
        # Block by block, so that a history is written with one block's copy at a time.
        for index in range(packed.num_blocks):
            where = packed.slots(index)
            features = packed.feature_index[where]
            real = features >= 0
            chosen = features[real]

            def by_slot(values, fill=0, dtype=None):
                out = np.full((len(features),) + values.shape[1:], fill,
                              dtype or values.dtype)
                out[real] = values[chosen]
                return out

            if steps:
                states[where, :steps] = by_slot(obs.states)
            if feature_map is not None:
                feature_map[where] = by_slot(history.feature_map, fill=-1)
            if keypoints is not None:
                keypoints[where] = by_slot(history.keypoints)
            if ids is not None:
                ids[where] = by_slot(history.ids, fill="", dtype=object).astype(str)
        group.attrs.update(dict(
            format_version=FORMAT_VERSION, layout=history.layout, origin=str(history.origin),
            num_features=history.num_features, num_maps=rows if maps else None,
            num_steps=steps, block_features=block, visit_chunk=visit_chunk))
        return cls(group, name, url, storage_options)

    # -- description ----------------------------------------------------------------------------

    @property
    def layout(self) -> str:
        """'maps' or 'events'."""
        return self._attrs["layout"]

    @property
    def origin(self) -> int:
        """Exact integer seconds that the stored offsets are relative to."""
        return int(self._attrs["origin"])

    @property
    def num_features(self) -> int:
        return int(self._attrs["num_features"])

    @property
    def num_maps(self) -> int | None:
        return self._attrs["num_maps"]

    @property
    def num_steps(self) -> int:
        """Committed visits (traversals in the map layout)."""
        return int(self._attrs["num_steps"])

    @property
    def num_blocks(self) -> int:
        """Chunks of the feature axis, each of whole maps (the unit of distributed work)."""
        return self._blocks().num_blocks

    @property
    def block_features(self) -> int:
        return int(self._attrs["block_features"])

    def block_rows(self, block: int) -> slice:
        """The maps (event layout: features) of block `block`."""
        rows = self._blocks().block_rows
        block = self._block_index(block)
        return slice(int(rows[block]), int(rows[block + 1]))

    def block_slots(self, block: int) -> slice:
        """The slots of block `block` (their features: `feature_index()[slots]`)."""
        return self._blocks().slots(self._block_index(block))

    def real_runs(self, slots: slice) -> list[slice]:
        """The runs of consecutive real (not padding) slots within `slots`."""
        return real_runs(self._blocks().feature_index, slots)

    def feature_index(self) -> np.ndarray:
        """[S] the route's feature in every slot, -1 for padding slots."""
        return self._packed().feature_index

    def slot_maps(self, runs: list[slice]) -> np.ndarray:
        """[n] int32 the map of every slot of `runs` (slices of slots), in order (map layout)."""
        feature_map = self._array("feature_map")
        return np.concatenate([feature_map[run] for run in runs] or [np.zeros(0, np.int32)])

    def __repr__(self) -> str:
        maps = f", num_maps={self.num_maps}" if self.num_maps is not None else ""
        return (f"Route({self.name!r}, layout={self.layout!r}, num_features={self.num_features}, "
                f"num_steps={self.num_steps}{maps}, num_blocks={self.num_blocks})")

    # -- reads ----------------------------------------------------------------------------------

    def to_history(self) -> History:
        """The whole route as a History, features in their original order (lossless)."""
        return self.read()

    def read(self, maps=None, steps=None) -> History:
        """A History of the maps `maps` (a slice of map indices; event layout: of features) and
        visits `steps` (a slice; default: all committed), features in their original order, with
        feature_map counted from the first map read. Only the blocks holding those maps are read."""
        rows = _as_range("maps", maps, self.num_maps if self.layout == "maps"
                         else self.num_features)
        packed = self._packed()
        first = int(np.searchsorted(packed.block_rows, rows.start, side="right")) - 1
        last = int(np.searchsorted(packed.block_rows, rows.stop, side="left"))
        slots = slice(packed.slots(max(first, 0)).start,
                      packed.slots(max(last - 1, 0)).stop) if rows.stop > rows.start else (
                          slice(0, 0))
        return self._read(slots, rows, steps)

    def read_block(self, block: int, steps=None) -> tuple[History, np.ndarray]:
        """(History of block `block`, in slot order with padding slots left out; [F_block] the
        route's index of each of its features)."""
        return self.read_blocks(block, block + 1, steps)

    def read_blocks(self, first: int, stop: int, steps=None) -> tuple[History, np.ndarray]:
        """`read_block` of the blocks first .. stop - 1 together (their maps are consecutive):
        one History, one read of all their chunks."""
        first = self._block_index(first)
        stop = _checks.count("stop", stop)
        if not first < stop <= self.num_blocks:
            raise ValueError(f"stop = {stop} is outside ({first}, {self.num_blocks}]")
        packed = self._blocks()
        slots = slice(packed.slots(first).start, packed.slots(stop - 1).stop)
        rows = slice(int(packed.block_rows[first]), int(packed.block_rows[stop]))
        return self.read_slots(self.real_runs(slots), rows, steps)

    def read_slots(self, runs: list[slice], rows: slice, steps=None
                   ) -> tuple[History, np.ndarray]:
        """(History of the slots of `runs` (slices of real slots, in order, whose maps are
        exactly the rows `rows`; event layout: rows are the slots), [F] their features' route
        indices). Every array is read by zarr straight into the History's padded, aligned
        buffers, all chunks in flight at once (stored arrays are 0 where nothing was observed,
        as a History keeps them): no copy after the chunks' decoding."""
        steps = _as_range("steps", steps, self.num_steps)
        sizes = [run.stop - run.start for run in runs]
        features, num_rows = sum(sizes), rows.stop - rows.start
        num_steps = steps.stop - steps.start
        maps = self.layout == "maps"
        padded_features, padded_steps = bucket(features), bucket(num_steps)
        padded_rows = bucket(num_rows) if maps else padded_features
        states = aligned_zeros((padded_features, padded_steps), np.int8)
        offsets = aligned_zeros((padded_rows, padded_steps), np.float32)
        mask = aligned_zeros((padded_rows, padded_steps), np.bool_)
        group = aligned_zeros((padded_features,), np.int32) if maps else None
        reads = []
        if num_steps:
            reads += [("offsets", (rows, steps), offsets[:num_rows, :num_steps]),
                      ("mask", (rows, steps), mask[:num_rows, :num_steps])]
        at = np.cumsum([0] + sizes)
        for run, start, stop in zip(runs, at[:-1], at[1:]):
            if num_steps:
                reads.append(("states", (run, steps), states[start:stop, :num_steps]))
            if maps:
                reads.append(("feature_map", (run,), group[start:stop]))
        self._read_into(reads)
        if maps:
            group[:features] -= rows.start
        keypoints, ids = self._array("keypoints"), self._array("ids")
        if keypoints is not None:
            keypoints = np.concatenate([keypoints[run] for run in runs] or
                                       [np.zeros((0, len(KEYPOINT_FIELDS)))])
        if ids is not None:
            ids = np.array(sum((ids[run].tolist() for run in runs), []), dtype=str)
        index = self._blocks().feature_index
        history = History._of_padded(Observations(states, offsets, mask, group), features,
                                     num_rows, num_steps, self.origin, keypoints, ids)
        return history, np.concatenate([index[run] for run in runs] or [np.zeros(0, np.int64)])

    def _read_into(self, reads) -> None:
        """Reads of (array key, selection of slices, numpy out) all at once: every chunk of
        every array in flight together (one after the other, each read's chunk fetches and
        thread hand-offs wait for the one before)."""
        import asyncio

        from zarr.buffer import default_buffer_prototype
        from zarr.core.sync import sync  # no public call runs several reads at once

        wrap = default_buffer_prototype().nd_buffer.from_numpy_array
        arrays = [self._array(key).async_array for key, _, _ in reads]  # opened outside the loop

        async def everything():
            await asyncio.gather(*(array.get_orthogonal_selection(selection, out=wrap(out))
                                   for array, (_, selection, out) in zip(arrays, reads)))

        sync(everything())

    def _read(self, slots: slice, rows: slice, steps):
        steps = _as_range("steps", steps, self.num_steps)
        index = self.feature_index()[slots]
        maps = self.layout == "maps"
        if maps:
            feature_map = self._array("feature_map")[slots]
            chosen = (feature_map >= rows.start) & (feature_map < rows.stop) & (index >= 0)
        else:
            feature_map = None
            chosen = (np.arange(slots.start, slots.stop) >= rows.start) & (
                np.arange(slots.start, slots.stop) < rows.stop)
        order = np.flatnonzero(chosen)
        order = order[np.argsort(index[order], kind="stable")]
        states = self._array("states")[slots, steps][order]
        offsets = self._array("offsets")[rows, steps]
        mask = self._array("mask")[rows, steps]
        keypoints, ids = self._array("keypoints"), self._array("ids")
        keypoints = None if keypoints is None else keypoints[slots][order]
        ids = None if ids is None else np.array(ids[slots][order].tolist(), dtype=str)
        return History(states, offsets, mask, self.origin,
                       None if not maps else (feature_map[order] - rows.start), keypoints, ids)

    # -- appends --------------------------------------------------------------------------------

    def append(self, times, states, visited=None) -> None:
        """Append one visit, as `History.append_visit`: a traversal (map layout: `times` [M],
        `visited` [M]) or one observation per feature (event layout: [F]); `states` [F] in the
        route's feature order. Absolute seconds. Committed only once every chunk is written."""
        rows = self.num_maps if self.layout == "maps" else self.num_features
        states, offsets, visited = checked_visit(times, states, visited, rows, self.num_features,
                                                 self.origin)
        step = self.num_steps
        group = self._group
        feature_visited = visited if self.layout == "events" else visited[self._feature_map()]
        slot_states = np.zeros(len(self.feature_index()), np.int8)
        slot_states[self._slot_of_feature()] = np.where(feature_visited, states, 0)
        arrays = {"states": slot_states, "offsets": offsets, "mask": visited}
        for key, column in arrays.items():
            array = self._array(key)
            if array.shape[1] <= step:  # grow by whole visit chunks
                chunk = int(self._attrs["visit_chunk"])
                array.resize((array.shape[0], -(-(step + 1) // chunk) * chunk))
            array[:, step] = column
        self._attrs["num_steps"] = step + 1
        group.attrs.update(num_steps=step + 1)  # the commit

    # -- helpers --------------------------------------------------------------------------------

    def _array(self, key: str):
        """The route's zarr array `key` (None where the route has none), opened once: each
        opening reads its metadata."""
        if key not in self._arrays:
            self._arrays[key] = self._group[key] if key in self._group else None
        return self._arrays[key]

    def _packed(self) -> _layout.Layout:
        if self._layout is None:
            self._layout = _layout.Layout(self._array("feature_index")[:],
                                          self._array("block_rows")[:], self.block_features)
        return self._layout

    def _blocks(self) -> _layout.Layout:
        """The layout, its feature index left in the store (read slice by slice) until the whole
        of it is needed: a worker holds only its blocks' part (1e7 slots: 80 MB)."""
        if self._layout is not None:
            return self._layout
        if self._blocks_layout is None:
            self._blocks_layout = _layout.Layout(self._array("feature_index"),
                                                 self._array("block_rows")[:], self.block_features)
        return self._blocks_layout

    def _slot_of_feature(self) -> np.ndarray:
        if self._slots is None:
            self._slots = _layout.slot_of_feature(self.feature_index(), self.num_features)
        return self._slots

    def _feature_map(self) -> np.ndarray:
        """[F] the map of every feature, in the route's feature order."""
        return self._array("feature_map")[:][self._slot_of_feature()]

    def _block_index(self, block) -> int:
        block = _checks.count("block", block)
        if block >= self.num_blocks:
            raise ValueError(f"block = {block} is outside [0, {self.num_blocks})")
        return block


def real_runs(feature_index: np.ndarray, slots: slice) -> list[slice]:
    """The runs of consecutive real (not padding) slots within `slots`."""
    real = np.concatenate([[False], feature_index[slots] >= 0, [False]])
    edges = np.flatnonzero(real[1:] != real[:-1]) + slots.start
    return [slice(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _as_range(name: str, value, size: int) -> slice:
    if value is None:
        return slice(0, size)
    if not isinstance(value, slice) or value.step not in (None, 1):
        raise TypeError(f"{name} must be a slice with step 1, got {value!r}")
    start, stop, _ = value.indices(size)
    return slice(start, max(start, stop))
