"""Data sets: a synthetic teach-and-repeat route with ground truth."""
from .simulate import BEHAVIOURS, SimulatedRoute, simulate_route

__all__ = ["BEHAVIOURS", "SimulatedRoute", "simulate_route"]
