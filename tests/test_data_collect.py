"""vfmpc collect: determinism, worker-count independence, kill + resume, manifest checks."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from vfmpc.data import shards as shard_io
from vfmpc.data.collect import CollectConfig, collect, motion_share
from vfmpc.files import TEMP_MARK

SMALL = CollectConfig(episodes=4, steps=4, seed=3, image_size=32, episodes_per_shard=1)


def read_all(root: Path) -> dict:
    out = {}
    for path in shard_io.list_shards(root):
        with h5py.File(path, "r") as f:
            out[path.name] = ({name: f[name][()] for name in f}, dict(f.attrs))
    return out


def assert_same_collection(a: Path, b: Path) -> None:
    da, db = read_all(a), read_all(b)
    assert sorted(da) == sorted(db) and da
    for name in da:
        (arrays_a, attrs_a), (arrays_b, attrs_b) = da[name], db[name]
        assert sorted(arrays_a) == sorted(arrays_b)
        for key in arrays_a:
            np.testing.assert_array_equal(arrays_a[key], arrays_b[key], err_msg=f"{name}:{key}")
        assert attrs_a.keys() == attrs_b.keys()
        for key in attrs_a:
            assert attrs_a[key] == attrs_b[key], (name, key)


def leftovers(root: Path) -> list:
    return [p.name for p in root.iterdir() if TEMP_MARK in p.name]


def test_shard_layout(tmp_path):
    cfg = CollectConfig(episodes=3, steps=5, seed=1, image_size=32, episodes_per_shard=2,
                        num_objects=(2, 3))
    totals = collect(cfg, tmp_path, workers=1, progress=False)
    assert totals["episodes"] == 3 and totals["frames"] == 3 * 6
    paths = shard_io.list_shards(tmp_path)
    assert [p.name for p in paths] == ["shard-00000.h5", "shard-00001.h5"]
    with h5py.File(paths[0], "r") as f:
        assert f["images"].shape == (2, 6, 32, 32, 3) and f["images"].dtype == np.uint8
        assert f["actions"].shape == (2, 5, 2) and f["actions"].dtype == np.float32
        assert f["states"].shape == (2, 6, 3) and f["states"].dtype == np.float32
        assert f["robot"].dtype == np.int32 and f["seeds"].dtype == np.int64
        assert f["object_poses"].shape == (2, 6, 3, 3)
        assert list(f["episode_index"][()]) == [0, 1]
        assert f.attrs["image_size"] == 32 and f.attrs["steps"] == 5
        assert f.attrs["family"] == "train" and f.attrs["format_version"] == shard_io.FORMAT_VERSION
        actions = f["actions"][()]
        assert np.all(np.abs(actions) <= 1.0)
        # states[t + 1] follows actions[t]: the pusher moves at most max_step per axis
        steps = np.diff(f["states"][()][..., :2], axis=1)
        assert np.all(np.abs(steps) <= f.attrs["max_step"] + 2e-3)
        counts = f["object_count"][()]
        scenes = [json.loads(s) for s in f["scenes"].asstr()[()]]
        assert [len(s["objects"]) for s in scenes] == list(counts)
        poses = f["object_poses"][()]
        for e, s in enumerate(scenes):
            np.testing.assert_allclose(poses[e, 0, :counts[e], :2],
                                       [o["pos"] for o in s["objects"]], atol=2e-3)
            assert np.all(np.isnan(poses[e, :, counts[e]:]))
    with h5py.File(paths[1], "r") as f:
        assert f["images"].shape[0] == 1
    assert json.loads((tmp_path / "collection.json").read_text())["episodes"] == 3


def test_one_and_two_workers_give_identical_data(tmp_path):
    collect(SMALL, tmp_path / "one", workers=1, progress=False)
    collect(SMALL, tmp_path / "two", workers=2, progress=False)
    assert_same_collection(tmp_path / "one", tmp_path / "two")
    with h5py.File(tmp_path / "one" / "shard-00000.h5", "r") as f0, \
            h5py.File(tmp_path / "one" / "shard-00001.h5", "r") as f1:
        assert not np.array_equal(f0["images"][()], f1["images"][()])


def test_rerun_skips_finished_shards_and_refuses_other_settings(tmp_path):
    collect(SMALL, tmp_path, workers=1, progress=False)
    mtimes = {p.name: p.stat().st_mtime_ns for p in shard_io.list_shards(tmp_path)}
    totals = collect(SMALL, tmp_path, workers=1, progress=False)
    assert totals["episodes"] == 0 and totals["skipped_shards"] == 4
    assert mtimes == {p.name: p.stat().st_mtime_ns for p in shard_io.list_shards(tmp_path)}
    other = CollectConfig(**{**SMALL.__dict__, "seed": 4})
    with pytest.raises(ValueError, match="seed"):
        collect(other, tmp_path, workers=1, progress=False)


def test_corrupt_finished_shard_is_an_error_naming_the_file(tmp_path):
    collect(SMALL, tmp_path, workers=1, progress=False)
    broken = tmp_path / "shard-00002.h5"
    broken.write_bytes(broken.read_bytes()[:500])
    with pytest.raises(shard_io.ShardError, match="shard-00002.h5"):
        collect(SMALL, tmp_path, workers=1, progress=False)


def worker_pids(parent: int) -> list[int]:
    try:
        children = Path(f"/proc/{parent}/task/{parent}/children").read_text().split()
    except FileNotFoundError:
        return []
    pids = []
    for child in children:
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
        except FileNotFoundError:
            continue
        if b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
            pids.append(int(child))
    return pids


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    cfg = CollectConfig(episodes=24, steps=12, seed=9, image_size=32, episodes_per_shard=2)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "vfmpc.cli", "collect", "--out", str(out), "--episodes", "24",
           "--steps", "12", "--seed", "9", "--image-size", "32", "--episodes-per-shard", "2",
           "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    killed = False
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if out.exists() and shard_io.list_shards(out):
            pids = worker_pids(proc.pid)
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                killed = True
                break
        time.sleep(0.01)
    _, stderr = proc.communicate(timeout=120)
    assert killed, "the run finished before a worker could be killed"
    assert proc.returncode != 0, stderr.decode()
    finished_before = len(shard_io.list_shards(out))
    assert finished_before < cfg.num_shards
    totals = collect(cfg, out, workers=2, progress=False)
    assert totals["skipped_shards"] == finished_before
    assert not leftovers(out)
    collect(cfg, tmp_path / "reference", workers=1, progress=False)
    assert_same_collection(out, tmp_path / "reference")


def test_pushes_move_objects_often(tmp_path):
    cfg = CollectConfig(episodes=6, steps=20, seed=0, image_size=16, episodes_per_shard=6)
    collect(cfg, tmp_path, workers=1, progress=False)
    share, steps = motion_share(tmp_path)
    assert steps == 120
    assert share > 0.3  # measured ~0.5 on larger runs; random flailing alone gives far less


def test_cli_collect_and_preview(tmp_path, capsys):
    from vfmpc.cli import main

    rc = main(["collect", "--out", str(tmp_path), "--episodes", "2", "--steps", "3",
               "--image-size", "16", "--no-progress", "--objects", "novel", "--num-objects", "2"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "object-motion share" in printed
    with h5py.File(tmp_path / "shard-00000.h5", "r") as f:
        assert f.attrs["family"] == "novel" and set(f["object_count"][()]) == {2}
    assert main(["collect", "--out", str(tmp_path / "p"), "--preview", "--image-size", "32"]) == 0
    import imageio.v3 as iio

    sheet = iio.imread(tmp_path / "p" / "preview.png")
    assert sheet.ndim == 3 and sheet.shape[0] >= 8 * 64 and sheet.shape[2] == 3


def test_speed_range_scales_the_moves_and_is_part_of_the_settings(tmp_path):
    slow = CollectConfig(**{**SMALL.__dict__, "speed": (0.1, 0.3)})
    collect(SMALL, tmp_path / "default", workers=1, progress=False)
    collect(slow, tmp_path / "slow", workers=1, progress=False)
    manifest = json.loads((tmp_path / "default" / "collection.json").read_text())
    assert "speed" not in manifest  # collections made before the setting still resume
    assert json.loads((tmp_path / "slow" / "collection.json").read_text())["speed"] == [0.1, 0.3]

    def moves(root):
        actions = []
        for path in shard_io.list_shards(root):
            with h5py.File(path, "r") as f:
                actions.append(f["actions"][()].reshape(-1, 2))
        return np.concatenate(actions)

    fast, short = np.abs(moves(tmp_path / "default")), np.abs(moves(tmp_path / "slow"))
    assert fast.shape == short.shape
    # the same targets (same seeds), scaled by 0.1-0.3 instead of 0.6-1.0, plus the same noise
    assert np.median(np.linalg.norm(short, axis=1)) < 0.7 * np.median(np.linalg.norm(fast, axis=1))
    with pytest.raises(ValueError, match="speed"):
        collect(slow, tmp_path / "default", workers=1, progress=False)
    with pytest.raises(ValueError, match="speed"):
        CollectConfig(**{**SMALL.__dict__, "speed": (0.5, 0.2)}).validate()


def test_cli_speed_must_be_a_range_in_unit_interval(tmp_path, capsys):
    from vfmpc.cli import main

    for bad in ("0.5", "0.8-0.2", "a-b", "0.1-1.5"):
        with pytest.raises(SystemExit):
            main(["collect", "--out", str(tmp_path), "--speed", bad, "--no-progress"])
        assert "--speed" in capsys.readouterr().err


def test_straight_pushes_are_a_seeded_share_of_episodes_and_part_of_the_settings(tmp_path):
    base = CollectConfig(episodes=12, steps=6, seed=5, image_size=32, episodes_per_shard=4)
    mixed = CollectConfig(**{**base.__dict__, "through_share": 0.5})
    collect(base, tmp_path / "random", workers=1, progress=False)
    collect(mixed, tmp_path / "mixed", workers=1, progress=False)
    assert "through_share" not in json.loads((tmp_path / "random" / "collection.json").read_text())
    assert json.loads((tmp_path / "mixed" / "collection.json").read_text())["through_share"] == 0.5
    data = read_all(tmp_path / "mixed")
    straight = np.concatenate([arrays["straight_push"] for arrays, _ in data.values()])
    actions = np.concatenate([arrays["actions"] for arrays, _ in data.values()])
    assert 0 < straight.sum() < straight.size
    assert not np.concatenate([a["straight_push"] for a, _ in read_all(tmp_path / "random").values()]).any()
    # a straight push keeps one direction (noise 0.05 per axis); random pushes turn
    def turn(a):
        unit = a / np.linalg.norm(a, axis=-1, keepdims=True)
        return np.degrees(np.arccos(np.clip((unit[:, 1:] * unit[:, :-1]).sum(-1), -1, 1)))
    assert np.median(turn(actions[straight])) < 10.0 < np.median(turn(actions[~straight]))
    # the draw is seeded: a second run of the same settings writes the same shards
    collect(mixed, tmp_path / "again", workers=1, progress=False)
    assert_same_collection(tmp_path / "mixed", tmp_path / "again")
    with pytest.raises(ValueError, match="through_share"):
        CollectConfig(**{**base.__dict__, "through_share": 1.5}).validate()


def test_cli_through_share_must_be_a_share(tmp_path, capsys):
    from vfmpc.cli import main

    for bad in ("-0.1", "1.2", "x"):
        with pytest.raises(SystemExit):
            main(["collect", "--out", str(tmp_path), "--through-share", bad, "--no-progress"])
        assert "--through-share" in capsys.readouterr().err


def test_straight_pusher_drives_through_the_nearest_object():
    from vfmpc.data.pushes import StraightPusher, moved_objects
    from vfmpc.sim import PushEnv

    env = PushEnv(image_size=32, num_objects=(1, 1))
    try:
        scene = {"robot": 0, "pusher": [-0.08, 0.0], "objects": [
            {"shape": "box", "size": [0.03, 0.03, 0.02], "pos": [0.0, 0.0], "rgba": [0.8, 0.2, 0.1, 1],
             "mass": 0.1, "friction": 0.6}]}
        _, info = env.reset(seed=0, options={"scene": scene})
        start = info["object_poses"].copy()
        policy = StraightPusher(np.random.default_rng(0), speed=(0.4, 0.4), offset=0.0)
        for _ in range(8):
            action = policy.action(env)
            _, _, _, _, info = env.step(action)
        assert action[0] > 0.3 and abs(action[1]) < 0.2  # towards +x, through the box's centre
        assert moved_objects(start, info["object_poses"]).all()
        assert info["object_poses"][0, 0] > 0.005  # pushed along +x
        with pytest.raises(ValueError, match="speed"):
            StraightPusher(np.random.default_rng(0), speed=(0.6, 0.2))
    finally:
        env.close()
