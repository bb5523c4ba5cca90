"""Shards: the training tuples of a dataset in WebDataset tar files, and a streaming loader.

See :mod:`njf_data.shards.loader` for the five-line example and the tensors it yields.
"""

from njf_data.shards.loader import ShardDataset, ShardIndex, to_tensors
from njf_data.shards.sample import TrainingTuple
from njf_data.shards.tar import ShardError

__all__ = ["ShardDataset", "ShardError", "ShardIndex", "TrainingTuple", "to_tensors"]
