"""The feature axis over every local device, when a process has several (e.g. 8 GPUs).

Arrays with a feature axis (states [F, T], a feature's map [F], scores [..., F]) are placed on a
one-axis Mesh of the local devices with a NamedSharding that splits that axis; the per-map arrays
(times, mask [M, T]) stay unplaced, so XLA replicates them. Compiled code then runs partitioned
over the devices and gives the results of one device. Padded feature counts (shape buckets) are
multiples of 8, so they divide evenly over 2, 4 or 8 devices; any other count stays on one device.
"""
from __future__ import annotations

import functools

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "features"


@functools.lru_cache(maxsize=None)
def _mesh(devices: tuple) -> Mesh:
    return Mesh(np.array(devices), (AXIS,))


def place_features(array, axis: int = 0):
    """`array` on the device(s): its `axis` split over all local devices where there are several
    and they divide it, else as `jax.device_put` places it (on the CPU without a copy)."""
    devices = tuple(jax.local_devices())
    shape = np.shape(array)
    if len(devices) < 2 or not shape or shape[axis] % len(devices):
        return jax.device_put(array)
    spec = [None] * len(shape)
    spec[axis] = AXIS
    return jax.device_put(array, NamedSharding(_mesh(devices), PartitionSpec(*spec)))
