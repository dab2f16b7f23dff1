"""Issue 16's data reproducers: corrupted shard bytes are detected (checksums) with a
one-line error naming the file in PushDataset, `vfmpc train` and `vfmpc model-eval`; old
shards without checksums load with a warning; collect refuses a folder of shards without
its manifest; train refuses shards that disagree on steps, image size or action dimension;
killed writes leave no temporary files after the next start."""
from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from vfmpc.cli import main as cli_main
from vfmpc.data import PushDataset, ShardError
from vfmpc.data import shards as shard_io
from vfmpc.data.collect import MANIFEST, CollectConfig, collect
from vfmpc.files import TEMP_MARK

CFG = CollectConfig(episodes=4, steps=5, seed=3, image_size=16, episodes_per_shard=2)


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("clean")
    collect(CFG, path, workers=1, progress=False)
    return path


def copy_of(folder: Path, dest: Path) -> Path:
    shutil.copytree(folder, dest)
    return dest


def read_everything(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        out = {name: f[name][()] for name in f}
        out["attrs"] = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in f.attrs.items()}
    return out


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        a[k] == b[k] if k == "attrs" else np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a)


def test_every_dataset_carries_a_checksum(clean):
    for path in shard_io.list_shards(clean):
        with h5py.File(path, "r") as f:
            assert f.attrs["format_version"] == 2
            assert all(f[name].fletcher32 for name in f), [n for n in f if not f[n].fletcher32]
            scenes = [json.loads(s) for s in f["scenes"].asstr()[()]]
            assert len(scenes) == CFG.episodes_per_shard and "objects" in scenes[0]


def overwrite(path: Path, offset: int, count: int, rng: np.random.Generator) -> None:
    data = bytearray(path.read_bytes())
    data[offset:offset + count] = rng.integers(0, 256, count, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))


def test_overwritten_bytes_never_pass_silently(clean, tmp_path):
    # The reproducer (512 bytes inside a shard), at 40 seeded offsets over the whole
    # file: metadata, every dataset, images. Each either fails with a ShardError naming the
    # file or changed nothing that can be read.
    rng = np.random.default_rng(16)
    original = clean / "shard-00001.h5"
    reference = read_everything(original)
    size = original.stat().st_size
    detected = 0
    for trial in range(40):
        folder = copy_of(clean, tmp_path / f"t{trial}")
        bad = folder / original.name
        overwrite(bad, int(rng.integers(0, size - 512)), 512, rng)
        try:
            PushDataset(folder, seq_len=3, split="all")
        except ShardError as exc:
            assert str(exc).startswith(f"{bad}: ") and "\n" not in str(exc), str(exc)
            detected += 1
            continue
        assert same(read_everything(bad), reference), f"trial {trial}: silent corruption"
    assert detected >= 25  # most of a 16-px shard is data or metadata (33 of these 40 hit them)


def corrupt_first_image_chunk(folder: Path) -> Path:
    bad = folder / "shard-00001.h5"
    with h5py.File(bad, "r") as f:
        offset = f["images"].id.get_chunk_info(0).byte_offset
    overwrite(bad, offset + 8, 512, np.random.default_rng(0))
    return bad


def test_corrupt_images_stop_train_and_model_eval_with_one_line(clean, tmp_path, capsys):
    folder = copy_of(clean, tmp_path / "data")
    bad = corrupt_first_image_chunk(folder)
    with pytest.raises(ShardError, match=r"checksum mismatch"):
        PushDataset(folder, seq_len=3, split="all")
    assert cli_main(["train", "--data", str(folder), "--out", str(tmp_path / "run"), "--steps", "1",
                     "--batch", "2", "--seq-len", "3", "--no-progress"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"vfmpc train: error: {bad}: corrupt shard, checksum mismatch"), err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()

    from vfmpc.model.cdna import CDNA, CDNAConfig
    from vfmpc.model.checkpoint import save_weights

    config = CDNAConfig(image_size=16, width=0.25)
    save_weights(tmp_path / "model.pt", config, CDNA(config).state_dict())
    assert cli_main(["model-eval", "--checkpoint", str(tmp_path / "model.pt"), "--data", str(folder),
                     "--horizons", "1", "--json", str(tmp_path / "eval.json")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"vfmpc model-eval: error: {bad}: corrupt shard, checksum mismatch"), err


def test_a_worker_process_error_keeps_its_one_line_message():
    # torch's DataLoader re-raises a worker's exception from its formatted traceback.
    wrapped = ("Caught ShardError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\n"
               '  File "x.py", line 1, in <module>\nvfmpc.data.shards.ShardError: /d/shard-00001.h5: corrupt shard, '
               "checksum mismatch (x)\n")
    assert str(ShardError(wrapped)) == "/d/shard-00001.h5: corrupt shard, checksum mismatch (x)"


def write_format_1(src: Path, dest: Path) -> None:
    """The shard as vfmpc wrote it before checksums: no filters, scenes as vlen strings."""
    data = read_everything(src)
    with h5py.File(dest, "w") as f:
        for name, value in data.items():
            if name == "attrs":
                continue
            if name == "scenes":
                f.create_dataset(name, data=np.array([s.decode() for s in value], dtype=object),
                                 dtype=h5py.string_dtype())
            elif name == "images":
                f.create_dataset(name, data=value, chunks=(1, *value.shape[1:]), compression="lzf")
            else:
                f.create_dataset(name, data=value)
        for key, value in data["attrs"].items():
            f.attrs[key] = value
        f.attrs["format_version"] = 1


def test_shards_without_checksums_still_load_with_a_warning(clean, tmp_path):
    folder = tmp_path / "old"
    folder.mkdir()
    for path in shard_io.list_shards(clean):
        write_format_1(path, folder / path.name)
    with pytest.warns(shard_io.UncheckedShardWarning, match=r"2 shard\(s\) written without checksums"):
        old = PushDataset(folder, seq_len=3, split="all")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        new = PushDataset(clean, seq_len=3, split="all")
    assert len(old) == len(new)
    for i in (0, len(new) - 1):
        for key in ("images", "actions", "states"):
            assert np.array_equal(old[i][key], new[i][key])


def test_collect_refuses_shards_without_a_manifest(clean, tmp_path, capsys):
    folder = copy_of(clean, tmp_path / "orphaned")
    (folder / MANIFEST).unlink()
    before = sorted(p.name for p in folder.iterdir())
    other = CollectConfig(episodes=4, steps=7, seed=3, image_size=16, episodes_per_shard=2)
    with pytest.raises(ValueError, match=r"holds 2 shard file\(s\) but no collection\.json"):
        collect(other, folder, progress=False)
    assert cli_main(["collect", "--out", str(folder), "--episodes", "4", "--steps", "7", "--image-size", "16",
                     "--episodes-per-shard", "2", "--seed", "3", "--no-progress"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"vfmpc collect: error: --out {folder}: holds 2 shard file(s)")
    assert "collect into a new folder" in err[0]
    assert sorted(p.name for p in folder.iterdir()) == before  # nothing appended or rewritten


def test_collect_refuses_a_shard_made_with_other_settings_than_its_manifest(clean, tmp_path):
    folder = copy_of(clean, tmp_path / "swapped")
    seven = tmp_path / "seven"
    collect(CollectConfig(episodes=2, steps=7, seed=3, image_size=16, episodes_per_shard=2), seven, progress=False)
    shutil.copy(seven / "shard-00000.h5", folder / "shard-00001.h5")
    with pytest.raises(ShardError, match=r"shard-00001\.h5: collected with other settings than collection\.json: steps 7"):
        collect(CFG, folder, progress=False)


def test_train_refuses_shards_that_disagree(clean, tmp_path, capsys):
    seven = tmp_path / "seven"
    collect(CollectConfig(episodes=2, steps=7, seed=4, image_size=16, episodes_per_shard=2), seven, progress=False)
    mixed = copy_of(clean, tmp_path / "mixed")
    shutil.copy(seven / "shard-00000.h5", mixed / "shard-00002.h5")
    # The odd shard falls in the validation split: the training split alone looks fine.
    for split in ("train", "val", "all"):
        with pytest.raises(ShardError, match=r"shards disagree on steps: shard-00000\.h5 has 5, shard-00002\.h5 has 7"):
            PushDataset(mixed, seq_len=3, split=split, val_fraction=0.3)
    assert cli_main(["train", "--data", str(mixed), "--out", str(tmp_path / "run"), "--steps", "1",
                     "--batch", "2", "--seq-len", "3", "--no-progress"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "shards disagree on steps" in err[0] and err[0].startswith("vfmpc train: error: ")


def test_collect_removes_what_killed_writes_left(clean, tmp_path):
    folder = copy_of(clean, tmp_path / "killed")
    stale = [folder / f"shard-00002.h5{TEMP_MARK}4242.h5", folder / f"{MANIFEST}{TEMP_MARK}4242.json"]
    for p in stale:
        p.write_bytes(b"half")
    totals = collect(CFG, folder, progress=False)  # the same command again: nothing left to do
    assert totals["skipped_shards"] == 2
    assert not [p for p in folder.iterdir() if TEMP_MARK in p.name]
