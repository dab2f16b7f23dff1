"""PushDataset: windows match the shard contents, split by shard, corrupt shards are errors."""
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from vfmpc.data import PushDataset, ShardError
from vfmpc.data.collect import CollectConfig, collect

CFG = CollectConfig(episodes=5, steps=6, seed=2, image_size=16, episodes_per_shard=1)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("shards")
    collect(CFG, path, workers=1, progress=False)
    return path


def test_items_are_the_shard_windows(root):
    ds = PushDataset(root, seq_len=4, split="all")
    windows_per_episode = CFG.steps + 1 - 4 + 1
    assert len(ds) == CFG.episodes * windows_per_episode
    item = ds[windows_per_episode + 2]  # episode 1 (shard 1), window starting at frame 2
    assert item["images"].shape == (4, 3, 16, 16) and item["images"].dtype == torch.float32
    assert item["actions"].shape == (3, 2) and item["states"].shape == (4, 3)
    with h5py.File(root / "shard-00001.h5", "r") as f:
        images = f["images"][0, 2:6]
        np.testing.assert_allclose(item["images"].numpy(),
                                   images.transpose(0, 3, 1, 2).astype(np.float32) / 255.0)
        np.testing.assert_array_equal(item["actions"].numpy(), f["actions"][0, 2:5])
        np.testing.assert_array_equal(item["states"].numpy(), f["states"][0, 2:6])
    assert float(item["images"].min()) >= 0.0 and float(item["images"].max()) <= 1.0
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_split_by_shard_is_deterministic_and_disjoint(root):
    train = PushDataset(root, seq_len=3, split="train", val_fraction=0.4)
    val = PushDataset(root, seq_len=3, split="val", val_fraction=0.4)
    every = PushDataset(root, seq_len=3, split="all")
    assert [p.name for p in val.paths] == ["shard-00003.h5", "shard-00004.h5"]
    assert set(train.paths).isdisjoint(val.paths)
    assert sorted(train.paths + val.paths) == every.paths
    assert len(train) + len(val) == len(every)
    again = PushDataset(root, seq_len=3, split="train", val_fraction=0.4)
    assert again.paths == train.paths


def test_in_memory_and_loader_agree(root):
    lazy = PushDataset(root, seq_len=5, split="all", stride=2)
    eager = PushDataset(root, seq_len=5, split="all", stride=2, in_memory=True)
    assert len(lazy) == CFG.episodes * 2
    for i in (0, 3, len(lazy) - 1):
        for key in ("images", "actions", "states"):
            assert torch.equal(lazy[i][key], eager[i][key])
    loader = torch.utils.data.DataLoader(lazy, batch_size=4, num_workers=1)
    batch = next(iter(loader))
    assert batch["images"].shape == (4, 5, 3, 16, 16)
    assert torch.equal(batch["images"][1], lazy[1]["images"])


def test_bad_arguments(root, tmp_path):
    with pytest.raises(ValueError, match="seq_len"):
        PushDataset(root, seq_len=1)
    with pytest.raises(ValueError, match="seq_len"):
        PushDataset(root, seq_len=CFG.steps + 2)
    with pytest.raises(ValueError, match="split"):
        PushDataset(root, seq_len=3, split="test")
    with pytest.raises(ValueError, match="root"):
        PushDataset(tmp_path, seq_len=3)
    with pytest.raises(ValueError, match="val"):
        PushDataset(root, seq_len=3, split="val", val_fraction=0.0)


def test_corrupt_or_truncated_shard_is_an_error_naming_the_file(root, tmp_path):
    for name in ("shard-00000.h5", "shard-00001.h5"):
        (tmp_path / name).write_bytes((root / name).read_bytes())
    bad = tmp_path / "shard-00001.h5"
    bad.write_bytes(bad.read_bytes()[:1000])  # truncated mid-file
    with pytest.raises(ShardError, match="shard-00001.h5"):
        PushDataset(tmp_path, seq_len=3, split="all")
    bad.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(ShardError, match="shard-00001.h5"):
        PushDataset(tmp_path, seq_len=3, split="all")
    # damaged image data behind an intact header: the read fails loudly, naming the file
    (tmp_path / "shard-00001.h5").write_bytes((root / "shard-00001.h5").read_bytes())
    with h5py.File(tmp_path / "shard-00001.h5", "r") as f:
        offset = f["images"].id.get_chunk_info(0).byte_offset
    data = bytearray((tmp_path / "shard-00001.h5").read_bytes())
    data[offset:offset + 64] = b"\xff" * 64
    (tmp_path / "shard-00001.h5").write_bytes(bytes(data))
    # The chunk's checksum no longer matches: the construction reads everything once.
    with pytest.raises(ShardError, match=r"shard-00001\.h5: corrupt shard, checksum mismatch"):
        PushDataset(tmp_path, seq_len=3, split="all")
    ds = PushDataset(tmp_path, seq_len=3, split="all", verify=False)
    with pytest.raises(ShardError, match=r"shard-00001\.h5: .*checksum mismatch"):
        for i in range(len(ds)):
            ds[i]
