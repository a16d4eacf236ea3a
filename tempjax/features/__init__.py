"""Binary descriptors of tables of pixel comparisons (BRIEF, and GRIEF's evolved tables), their
evolution on seasonal image pairs, and the feature benchmark of the GRIEF paper.

`describe` is a batched JAX kernel; `tempjax.vision` uses it for the 'brief' and 'grief'
descriptors. `evolve` and `benchmark` are what `tempjax features evolve|benchmark` run.
"""
from .brief import BinaryDescriptors, describe
from .pairs import PairTable, brief_table, grief_table, load_table, random_table

__all__ = ["BinaryDescriptors", "PairTable", "brief_table", "describe", "grief_table",
           "load_table", "random_table"]
