"""Data sets: a synthetic teach-and-repeat route with ground truth."""
from .grief import GriefDataset, load_grief
from .local_maps import (LocalMap, Route, read_local_map, read_path_profile, read_route,
                         write_local_map, write_path_profile)
from .perpetua import PresenceSequence, read_presence_sequence
from .simulate import BEHAVIOURS, SimulatedRoute, simulate_route

__all__ = ["BEHAVIOURS", "SimulatedRoute", "simulate_route",
           "GriefDataset", "load_grief", "LocalMap", "Route", "read_local_map", "read_path_profile",
           "read_route", "write_local_map", "write_path_profile", "PresenceSequence",
           "read_presence_sequence"]
