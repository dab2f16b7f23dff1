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
``scenes``             bytes [E]               the initial Scene as JSON (Scene.to_dict),
                                               fixed-length ASCII (``asstr()`` decodes it)
=====================  ======================  ==========================================

Checksums (format 2): every dataset carries HDF5's Fletcher-32 checksum per chunk, and the
file is written with the HDF5 1.10 object format, whose headers (attributes, layout) are
checksummed too; a read of changed bytes fails, and every reader reports it as a
``ShardError`` naming the file. Format-1 shards (no checksums) still load, with a warning.

File attributes: ``format_version``, ``image_size``, ``steps``, ``family``, ``action_dim``,
``state_dim``, ``lift``, ``max_step``, ``control_dt``, ``seed``, ``shard_index``,
``first_episode``, ``episodes``, ``shape_names`` (JSON), ``mujoco_version``.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from vfmpc import files
from vfmpc.errors import InputError
from vfmpc.files import atomic_write

FORMAT_VERSION = 2
# Formats this vfmpc reads; 1 is format 2 without checksums (vlen-string scenes).
READABLE_VERSIONS = (1, 2)
SHARD_GLOB = "shard-*.h5"
REQUIRED_DATASETS = ("images", "actions", "states", "robot", "seeds")
# The settings every shard of one folder must share (a model trains on one of each).
SHARED_ATTRS = ("steps", "image_size", "action_dim", "state_dim")
# HDF5 1.10 object headers carry checksums (1.8's do not); 1.10 is from 2017.
_LIBVER = ("v110", "latest")


class ShardError(InputError):
    """A shard file is missing, corrupt (checksum mismatch), truncated or inconsistent."""

    def __init__(self, message: str = "") -> None:
        # torch's DataLoader re-raises a worker's exception as type(exc)(formatted traceback);
        # keep the original one-line message, whose last line is "...ShardError: <message>".
        if "\nOriginal Traceback" in message:
            last = message.rstrip().splitlines()[-1]
            message = last.split("ShardError: ", 1)[-1]
        super().__init__(message)


class UncheckedShardWarning(UserWarning):
    """Shards written before checksums (format 1): corruption in them goes undetected."""


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.h5"


def write_shard(path: Path, arrays: dict[str, np.ndarray], scenes: list[str],
                attrs: dict[str, Any]) -> None:
    """Write a shard atomically: to a temporary name in the same folder, then rename."""
    import h5py

    with atomic_write(path) as tmp, h5py.File(tmp, "w", libver=_LIBVER) as f:
        for name, value in arrays.items():
            if name == "images":
                # one chunk per episode: a training window reads one decompression
                f.create_dataset(name, data=value, chunks=(1, *value.shape[1:]),
                                 compression="lzf", fletcher32=True)
            else:
                f.create_dataset(name, data=value, fletcher32=True)
        # Fixed-length bytes: HDF5 filters (the checksum) cannot apply to variable-length
        # strings. Scene JSON is ASCII (json.dumps escapes the rest).
        encoded = [s.encode("ascii") for s in scenes]
        f.create_dataset("scenes", data=np.array(encoded, dtype=f"S{max(map(len, encoded), default=1)}"),
                         fletcher32=True)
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
            header["checksums"] = all(f[name].fletcher32 for name in f)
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
    version = header.get("format_version")
    if version not in READABLE_VERSIONS:
        raise ShardError(f"{path}: format_version {version!r}, this vfmpc reads "
                         f"{', '.join(map(str, READABLE_VERSIONS))}")
    if version >= 2 and not header["checksums"]:
        raise ShardError(f"{path}: format {version} shard without its checksums (rewritten by another tool?)")
    return header


def warn_unchecked(paths: list[Path], headers: list[dict[str, Any]]) -> None:
    """One warning naming the shards among ``paths`` that carry no checksums."""
    unchecked = [p for p, h in zip(paths, headers) if not h["checksums"]]
    if unchecked:
        names = ", ".join(p.name for p in unchecked[:3]) + (", ..." if len(unchecked) > 3 else "")
        warnings.warn(f"{unchecked[0].parent}: {len(unchecked)} shard(s) written without checksums "
                      f"({names}); corruption in them cannot be detected (collect again for "
                      f"checksummed shards)", UncheckedShardWarning, stacklevel=3)


def check_same_settings(paths: list[Path], headers: list[dict[str, Any]]) -> None:
    """``ShardError`` naming two shards that disagree on one of ``SHARED_ATTRS``."""
    first = headers[0]
    for path, header in zip(paths, headers):
        for key in SHARED_ATTRS:
            if header.get(key) != first.get(key):
                raise ShardError(f"{path.parent}: shards disagree on {key}: {paths[0].name} has "
                                 f"{first.get(key)}, {path.name} has {header.get(key)} (collect each "
                                 f"setting into its own folder)")


def verify_shard(path: Path, skip: tuple[str, ...] = ()) -> None:
    """Reads every dataset of ``path`` (but ``skip``) once, so that a checksum mismatch
    anywhere is a ``ShardError`` now rather than in the middle of a training run."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            for name in f:
                if name in skip:
                    continue
                data = f[name]
                if data.chunks and data.ndim:  # chunk by chunk: one episode of images at a time
                    for start in range(0, data.shape[0], data.chunks[0]):
                        data[start:start + data.chunks[0]]
                else:
                    data[()]
    except (OSError, KeyError, RuntimeError) as exc:
        raise ShardError(f"{path}: corrupt shard, {read_failure(exc)}") from exc


def read_failure(exc: BaseException) -> str:
    """What a failed HDF5 read means, for a one-line error."""
    if "filter returned failure" in str(exc):
        return f"checksum mismatch ({exc})"
    return f"unreadable data ({exc})"


def list_shards(root: Path) -> list[Path]:
    """Finished shard files under ``root`` in index order (temporary files excluded)."""
    return files.list_finished(root, SHARD_GLOB)


def remove_stale_temporaries(root: Path) -> list[Path]:
    """Delete leftovers of interrupted shard and manifest writes (a killed worker cannot
    clean up); only while no other process writes into ``root``."""
    return files.remove_stale_temporaries(root, (SHARD_GLOB, "*.json"))


def shape_names_json(names: tuple[str, ...]) -> str:
    return json.dumps(list(names))
