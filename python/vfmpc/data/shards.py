"""The HDF5 shard format of collected episodes (one job: write and check shard files).

``shard-00000.h5`` holds E episodes of T steps:

=====================  ======================  ==========================================
dataset                dtype, shape            meaning
=====================  ======================  ==========================================
``images``             uint8 [E, T+1, h, w, 3] camera frames; ``images[:, t]`` is the
                                               frame before ``actions[:, t]``
``actions``            float32 [E, T, A]       actions in [-1, 1] (A = 2, 3 with lift)
``states``             float32 [E, T+1, S]     pusher (x, y, z) in metres (S = 3)
``robot``              int32 [E]               camera pose id
``seeds``              int64 [E]               per-episode seed (from --seed and index)
``episode_index``      int64 [E]               global episode number
``object_count``       int32 [E]               objects in the episode (<= N)
``object_shape``       int8 [E, N]             index into attr ``shape_names``; -1 pad
``object_size``        float32 [E, N, 4]       half-extents (see vfmpc.sim.objects); NaN pad
``object_rgba``        float32 [E, N, 4]       colours; NaN pad
``object_mass``        float32 [E, N]          kg; NaN pad
``object_friction``    float32 [E, N]          sliding friction; NaN pad
``object_poses``       float32 [E, T+1, N, 3]  (x, y, yaw) per frame; NaN pad
``object_moved``       bool [E, T]             an object moved during step t
``straight_push``      bool [E]                a straight push through an object (``collect
                                               --through-share``), else random pushes
``scenes``             str [E]                 the initial Scene as JSON (Scene.to_dict)
=====================  ======================  ==========================================

File attributes: ``format_version``, ``image_size``, ``steps``, ``family``, ``action_dim``,
``state_dim``, ``lift``, ``max_step``, ``control_dt``, ``seed``, ``shard_index``,
``first_episode``, ``episodes``, ``shape_names`` (JSON), ``mujoco_version``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from vfmpc.errors import InputError
from vfmpc.files import TEMP_MARK, atomic_write

FORMAT_VERSION = 1
SHARD_GLOB = "shard-*.h5"
REQUIRED_DATASETS = ("images", "actions", "states", "robot", "seeds")


class ShardError(InputError):
    """A shard file is missing, corrupt, truncated or inconsistent."""


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.h5"


def write_shard(path: Path, arrays: dict[str, np.ndarray], scenes: list[str],
                attrs: dict[str, Any]) -> None:
    """Write a shard atomically: to a temporary name in the same folder, then rename."""
    import h5py

    with atomic_write(path) as tmp, h5py.File(tmp, "w") as f:
        for name, value in arrays.items():
            if name == "images":
                # one chunk per episode: a training window reads one decompression
                f.create_dataset(name, data=value, chunks=(1, *value.shape[1:]),
                                 compression="lzf")
            else:
                f.create_dataset(name, data=value)
        f.create_dataset("scenes", data=np.array(scenes, dtype=object),
                         dtype=h5py.string_dtype())
        for key, value in attrs.items():
            f.attrs[key] = value


def read_header(path: Path) -> dict[str, Any]:
    """Attributes and dataset shapes of a shard; ``ShardError`` naming the file if it cannot
    be read or lacks the expected layout."""
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            missing = [d for d in REQUIRED_DATASETS if d not in f]
            if missing:
                raise ShardError(f"{path}: corrupt shard, missing datasets {missing}")
            header = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
            header["shapes"] = {name: tuple(f[name].shape) for name in f}
    except ShardError:
        raise
    except (OSError, KeyError, RuntimeError) as exc:
        raise ShardError(f"{path}: corrupt or truncated shard ({exc})") from exc
    shapes = header["shapes"]
    e, t1 = shapes["images"][:2]
    if len(shapes["images"]) != 5 or shapes["images"][4] != 3:
        raise ShardError(f"{path}: images must be [E, T+1, h, w, 3], got {shapes['images']}")
    if shapes["actions"][:2] != (e, t1 - 1) or shapes["states"][:2] != (e, t1):
        raise ShardError(f"{path}: inconsistent shapes images {shapes['images']}, "
                         f"actions {shapes['actions']}, states {shapes['states']}")
    if header.get("format_version") != FORMAT_VERSION:
        raise ShardError(f"{path}: format_version {header.get('format_version')!r}, "
                         f"expected {FORMAT_VERSION}")
    return header


def list_shards(root: Path) -> list[Path]:
    """Finished shard files under ``root`` in index order (temporary files excluded)."""
    root = Path(root)
    return sorted(p for p in root.glob(SHARD_GLOB) if TEMP_MARK not in p.name)


def remove_stale_temporaries(root: Path) -> list[Path]:
    """Delete leftovers of interrupted writes (a killed worker cannot clean up)."""
    root = Path(root)
    stale = sorted([*root.glob(f"shard-*.h5{TEMP_MARK}*"), *root.glob(f"*.json{TEMP_MARK}*")])
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def shape_names_json(names: tuple[str, ...]) -> str:
    return json.dumps(list(names))
