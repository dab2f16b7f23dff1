"""Synthetic push-like sequences for the model tests: a bright square "pusher" moved by the
actions over a textured background, in the PushDataset layout (images float32 [L, 3, h, w] in
[0, 1], actions float32 [L-1, A], states float32 [L, S]), and as HDF5 shards in the
collector's on-disk layout."""
from __future__ import annotations

from pathlib import Path

import numpy as np

PIXELS_PER_ACTION = 2.0


def synthetic_episode(rng: np.random.Generator, steps: int, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uint8 images [T+1, h, w, 3], actions float32 [T, 2], states float32 [T+1, 3]."""
    yy, xx = np.mgrid[0:size, 0:size]
    background = np.stack([0.3 + 0.2 * np.sin(xx / 3.0), 0.3 + 0.2 * np.cos(yy / 4.0), 0.4 * np.ones_like(xx)], -1)
    pos = rng.uniform(size * 0.3, size * 0.7, 2)
    actions = rng.uniform(-1, 1, (steps, 2)).astype(np.float32)
    images, states = [], []
    for t in range(steps + 1):
        img = background.copy()
        r0, c0 = int(round(pos[0])), int(round(pos[1]))
        img[max(r0 - 2, 0) : r0 + 2, max(c0 - 2, 0) : c0 + 2] = (0.95, 0.9, 0.2)
        images.append((img * 255).astype(np.uint8))
        states.append([pos[0] / size, pos[1] / size, 0.0])
        if t < steps:
            pos = np.clip(pos + PIXELS_PER_ACTION * actions[t], 2, size - 3)
    return np.stack(images), actions, np.asarray(states, np.float32)


class SyntheticSequences:
    """An in-memory dataset of `count` windows of `seq_len` frames."""

    def __init__(self, count: int, seq_len: int, size: int = 16, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.items = []
        for _ in range(count):
            images, actions, states = synthetic_episode(rng, seq_len - 1, size)
            self.items.append({
                "images": images.transpose(0, 3, 1, 2).astype(np.float32) / 255.0,
                "actions": actions,
                "states": states,
            })

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def write_shards(root: Path, episodes: int, steps: int, size: int, seed: int = 0, per_shard: int = 16) -> Path:
    """HDF5 shards in the collector's layout, written with the collector's own writer."""
    from vfmpc.data.shards import FORMAT_VERSION, shard_name, write_shard

    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    eps = [synthetic_episode(rng, steps, size) for _ in range(episodes)]
    for s, start in enumerate(range(0, episodes, per_shard)):
        chunk = eps[start : start + per_shard]
        arrays = {
            "images": np.stack([e[0] for e in chunk]),
            "actions": np.stack([e[1] for e in chunk]),
            "states": np.stack([e[2] for e in chunk]),
            "robot": np.zeros(len(chunk), np.int32),
            "seeds": np.arange(start, start + len(chunk), dtype=np.int64),
        }
        attrs = {"format_version": FORMAT_VERSION, "image_size": size, "steps": steps, "family": "synthetic",
                 "action_dim": 2, "state_dim": 3, "shard_index": s, "episodes": len(chunk)}
        write_shard(root / shard_name(s), arrays, ["{}"] * len(chunk), attrs)
    return root
