"""Where every feature of a route lives in a store: slots in blocks of whole local maps.

A store keeps the features map by map in `slots`: block b holds slots [b * C, (b + 1) * C) of C =
`block_features` and only whole maps, so that one chunk of the feature axis is one task's input and
never splits a map. Slots a block's maps leave free are padding (feature index -1). In the event
layout every feature is its own row and the blocks are plain runs of C features.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Layout(NamedTuple):
    """feature_index: [S] int64 the route's feature of every slot (-1: padding).
    block_rows: [B + 1] int64 first row (map, or feature in the event layout) of every block.
    block_features: C, the slots per block."""

    feature_index: np.ndarray
    block_rows: np.ndarray
    block_features: int

    @property
    def num_blocks(self) -> int:
        return len(self.block_rows) - 1

    def slots(self, block: int) -> slice:
        start = block * self.block_features
        return slice(start, min(start + self.block_features, self.feature_index.shape[0]))


def pack_maps(feature_map: np.ndarray, num_maps: int, block_features: int) -> Layout:
    """Maps in index order into blocks of `block_features` slots, each map whole in one block; a
    map larger than `block_features` makes every block that large. Features of a map keep their
    order."""
    sizes = np.bincount(feature_map, minlength=num_maps).astype(np.int64)
    capacity = max(int(block_features), int(sizes.max(initial=0)), 1)
    map_slot = np.empty(num_maps, np.int64)
    block_rows = [0]
    block, used = 0, 0
    for index, size in enumerate(sizes.tolist()):
        if used + size > capacity:
            block, used = block + 1, 0
            block_rows.append(index)
        map_slot[index] = block * capacity + used
        used += size
    block_rows.append(num_maps)
    order = np.argsort(feature_map, kind="stable")
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    sorted_maps = feature_map[order]
    slot_of_sorted = map_slot[sorted_maps] + (np.arange(len(order)) - first[sorted_maps])
    num_slots = (block + 1) * capacity if num_maps else 0
    feature_index = np.full(num_slots, -1, np.int64)
    feature_index[slot_of_sorted] = order
    # Trailing free slots of the last block are not stored.
    used_slots = int(slot_of_sorted.max()) + 1 if len(order) else 0
    return Layout(feature_index[:max(used_slots, block * capacity)],
                  np.asarray(block_rows, np.int64), capacity)


def pack_events(num_features: int, block_features: int) -> Layout:
    """Features in their order, `block_features` per block."""
    capacity = max(int(block_features), 1)
    starts = list(range(0, num_features, capacity)) + [num_features]
    return Layout(np.arange(num_features, dtype=np.int64), np.asarray(starts, np.int64), capacity)


def slot_of_feature(feature_index: np.ndarray, num_features: int) -> np.ndarray:
    """[F] the slot of every feature (the inverse of `feature_index`)."""
    valid = np.flatnonzero(feature_index >= 0)
    slots = np.empty(num_features, np.int64)
    slots[feature_index[valid]] = valid
    return slots
