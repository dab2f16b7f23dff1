"""Collected random-push data: ``vfmpc collect`` (``vfmpc.data.collect``), the HDF5 shard
format (``vfmpc.data.shards``) and ``PushDataset`` (``vfmpc.data.dataset``, needs torch)."""
from typing import Any

__all__ = ["PushDataset", "ShardError"]


def __getattr__(name: str) -> Any:
    # imported on demand so `vfmpc collect` does not pay for torch
    if name == "PushDataset":
        from vfmpc.data.dataset import PushDataset
        return PushDataset
    if name == "ShardError":
        from vfmpc.data.shards import ShardError
        return ShardError
    raise AttributeError(name)
