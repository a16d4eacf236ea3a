"""Readers and writers for the file formats robots record."""
from .bearnav import read_history, write_history

__all__ = ["read_history", "write_history"]
