"""Scoring a history store on a Dask cluster (dask.distributed): one task per block of whole maps.

    route = tj.store.open("fleet.zarr")["robot-7"]
    tj.distributed.fit_predict(route, tj.models.fremen(order=2), times, out="scores.zarr")
    scores, selected = tj.distributed.read_scores("scores.zarr")

Each task runs the model's compiled kernels on one block and writes its chunk of the output; give
`client=` to use an existing cluster (dask-jobqueue, Kubernetes, cloud), or `workers=` for a local
one.
"""
from .scoring import fit_predict, read_scores

__all__ = ["fit_predict", "read_scores"]
