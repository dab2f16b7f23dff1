"""``PushDataset``: training windows over collected shards (torch ``Dataset``)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from vfmpc.data.shards import (ShardError, check_same_settings, list_shards, read_failure, read_header,
                               verify_shard, warn_unchecked)
from vfmpc.errors import InputError, InputNotFoundError


def frames_per_episode(root: str | os.PathLike, flag: str = "root") -> int:
    """The fewest frames per episode over the shards in ``root``, the longest window a
    dataset of it can hold; ``InputNotFoundError``/``InputError`` naming ``flag`` if ``root``
    is not a folder of shards, ``ShardError`` if a shard cannot be read."""
    root = Path(root)
    if not root.is_dir():
        raise InputNotFoundError(f"{flag}: {root} is not a folder (expected the --out folder of 'vfmpc collect')")
    paths = list_shards(root)
    if not paths:
        raise InputError(f"{flag}: no shard-*.h5 files in {root} (collect them with 'vfmpc collect --out {root}')")
    return min(int(read_header(p)["shapes"]["images"][1]) for p in paths)


def split_shards(paths: list[Path], split: str, val_fraction: float) -> list[Path]:
    """Deterministic train/val split by shard: the last ``round(val_fraction * n)`` shards
    in index order (at least one when ``val_fraction > 0`` and there are two or more) are
    the validation set."""
    if split not in ("train", "val", "all"):
        raise ValueError(f"split: must be 'train', 'val' or 'all', got {split!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction: must be in [0, 1), got {val_fraction}")
    if split == "all":
        return list(paths)
    n = len(paths)
    n_val = 0 if val_fraction == 0 or n < 2 else min(max(1, round(val_fraction * n)), n - 1)
    if split == "val":
        if n_val == 0:
            raise ValueError(f"split='val' needs at least 2 shards and val_fraction > 0 "
                             f"(found {n} shard(s), val_fraction={val_fraction})")
        return list(paths[n - n_val:])
    return list(paths[:n - n_val])


# uint8 frames times this are the float32 images in [0, 1]
IMAGE_SCALE = np.float32(1.0 / 255.0)


class PushDataset(Dataset):
    """Windows of ``seq_len`` consecutive frames from every episode of the shards in ``root``.

    Item ``i`` is a dict:

    =============  ======================  =========================================
    ``images``     float32 [L, 3, h, w]    frames in [0, 1]
    ``actions``    float32 [L-1, A]        ``actions[t]`` leads from frame t to t+1
    ``states``     float32 [L, S]          pusher (x, y, z) per frame
    =============  ======================  =========================================

    Windows start every ``stride`` frames. Actions and states (small) are read at
    construction; images are read lazily, each file opened once per process (so the dataset
    works with ``DataLoader(num_workers>0)``), or all up front with ``in_memory=True``
    (about 12 KB per 64x64 frame). The split is by shard (see :func:`split_shards`). An unreadable or
    inconsistent shard raises ``ShardError`` (a ``ValueError``) naming the file; nothing is
    skipped silently. Every shard of ``root`` (both splits) must share steps, image size,
    action and state dimensions. With ``verify`` (default) every dataset of the split's
    shards is read once here, so a checksum mismatch stops the construction, not a training
    run hours later; shards written without checksums load with an ``UncheckedShardWarning``.
    """

    def __init__(self, root: str | os.PathLike, seq_len: int, split: str = "train",
                 val_fraction: float = 0.1, stride: int = 1, in_memory: bool = False,
                 verify: bool = True) -> None:
        root = Path(root)
        if not root.is_dir():
            raise ValueError(f"root: {root} is not a folder")
        if isinstance(seq_len, bool) or not isinstance(seq_len, int) or seq_len < 2:
            raise ValueError(f"seq_len: expected an integer >= 2, got {seq_len!r}")
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride: expected an integer >= 1, got {stride!r}")
        all_paths = list_shards(root)
        if not all_paths:
            raise ValueError(f"root: no shard-*.h5 files in {root}")
        self.paths = split_shards(all_paths, split, val_fraction)
        self.seq_len = seq_len
        self.split = split
        # All shards, not just this split's: train and val must hold the same kind of data.
        all_headers = {p: read_header(p) for p in all_paths}
        check_same_settings(all_paths, [all_headers[p] for p in all_paths])
        headers = [all_headers[p] for p in self.paths]
        warn_unchecked(self.paths, headers)
        first = headers[0]
        self.image_size = int(first["image_size"])
        self.action_dim = int(first["action_dim"])
        self.state_dim = int(first["state_dim"])
        index = []
        for shard_id, header in enumerate(headers):
            episodes, frames = header["shapes"]["images"][:2]
            if frames < seq_len:
                raise ValueError(f"seq_len: {seq_len} is longer than the {frames} frames per "
                                 f"episode of {self.paths[shard_id]}")
            for episode in range(episodes):
                for start in range(0, frames - seq_len + 1, stride):
                    index.append((shard_id, episode, start))
        self._index = np.asarray(index, dtype=np.int64).reshape(-1, 3)
        self._files: dict[int, Any] = {}
        self._pid: int | None = None
        # actions and states are small: read once (this also checks they are readable)
        self._actions = [self._read(i, "actions", slice(None)).astype(np.float32)
                         for i in range(len(self.paths))]
        self._states = [self._read(i, "states", slice(None)).astype(np.float32)
                        for i in range(len(self.paths))]
        self.close()
        self._images: list[np.ndarray] | None = None
        if in_memory:  # reading verifies the images' checksums
            self._images = [self._read(i, "images", slice(None)) for i in range(len(self.paths))]
        if verify:
            for path in self.paths:
                verify_shard(path, skip=("images", "actions", "states") if in_memory else ("actions", "states"))

    def __len__(self) -> int:
        return len(self._index)

    def _file(self, shard_id: int):
        import h5py

        if self._pid != os.getpid():  # h5py handles must not cross a fork
            self._files = {}
            self._pid = os.getpid()
        f = self._files.get(shard_id)
        if f is None:
            try:
                f = h5py.File(self.paths[shard_id], "r")
            except OSError as exc:
                raise ShardError(f"{self.paths[shard_id]}: cannot open shard ({exc})") from exc
            self._files[shard_id] = f
        return f

    def _read(self, shard_id: int, name: str, where: Any) -> np.ndarray:
        try:
            return self._file(shard_id)[name][where]
        except ShardError:
            raise
        except (OSError, KeyError, ValueError) as exc:
            raise ShardError(f"{self.paths[shard_id]}: corrupt or truncated shard while reading "
                             f"{name!r}: {read_failure(exc)}") from exc

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= item < len(self):
            raise IndexError(f"index {item} out of range for {len(self)} windows")
        frames, actions, states = self._window(item)
        # numpy, not torch: small per-item ops in torch pay thread-pool overhead in loaders
        images = np.multiply(frames.transpose(0, 3, 1, 2), IMAGE_SCALE, dtype=np.float32)
        return {"images": torch.from_numpy(images), "actions": torch.from_numpy(actions.copy()),
                "states": torch.from_numpy(states.copy())}

    def _window(self, item: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """uint8 frames [L, h, w, 3], actions [L-1, A], states [L, S] of window `item` (views)."""
        shard_id, episode, start = (int(v) for v in self._index[item])
        window = slice(start, start + self.seq_len)
        if self._images is not None:
            frames = self._images[shard_id][episode, window]
        else:
            frames = self._read(shard_id, "images", (episode, window))
        return frames, self._actions[shard_id][episode, start:start + self.seq_len - 1], self._states[shard_id][episode, window]

    def batch(self, items: Any, uint8: bool = False) -> dict[str, torch.Tensor]:
        """``default_collate([self[i] for i in items])`` in one pass: the frames are gathered as
        uint8 and converted once, not converted per window and then copied again by the
        stack. ``uint8=True`` leaves the images uint8 [B, L, 3, h, w] (a quarter of the bytes
        to move to a GPU, a strided view here; ``images.float() * IMAGE_SCALE`` there gives the
        same float32)."""
        items = [int(i) for i in items]
        for item in items:
            if not -len(self) <= item < len(self):
                raise IndexError(f"index {item} out of range for {len(self)} windows")
        windows = [self._window(item) for item in items]
        frames = np.stack([w[0] for w in windows]).transpose(0, 1, 4, 2, 3)  # [B, L, 3, h, w] view
        # Both keep the transposed memory order __getitem__'s images have (colour last in memory).
        images = torch.from_numpy(frames) if uint8 else torch.from_numpy(np.multiply(frames, IMAGE_SCALE, dtype=np.float32))
        return {"images": images, "actions": torch.from_numpy(np.stack([w[1] for w in windows])),
                "states": torch.from_numpy(np.stack([w[2] for w in windows]))}

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_files"] = {}
        state["_pid"] = None
        return state
