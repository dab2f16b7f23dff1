"""``vfmpc collect``: random-push episodes from ``PushEnv`` into HDF5 shards.

Episodes come from ``vfmpc.data.episodes`` (each from its seed alone, so the data do not
depend on the number of workers or on interruptions). Shards are written to a
temporary name and renamed when complete; rerunning the same command skips finished shards.
A ``collection.json`` in the output folder records the settings, and a rerun with different
settings is refused (use a new ``--out``), as is a folder that holds shards but no
``collection.json`` (their settings are unknown) and a finished shard whose own settings
differ from the manifest's. Only one ``vfmpc collect`` may write to a folder at a time; it
removes what killed writes left there when it starts.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from vfmpc.data import shards as shard_io
from vfmpc.data.episodes import DEFAULT_SPEED, CollectConfig, make_env, run_episode
from vfmpc.errors import InputError, user_input
from vfmpc.files import write_json_atomic

MANIFEST = "collection.json"


def _pack_shard(cfg: CollectConfig, episodes: list[dict[str, Any]], indices: range
                ) -> tuple[dict[str, np.ndarray], list[str]]:
    from vfmpc.sim.objects import SHAPES

    e, n_max, t = len(episodes), cfg.num_objects[1], cfg.steps
    arrays: dict[str, np.ndarray] = {
        "images": np.stack([ep["images"] for ep in episodes]).astype(np.uint8),
        "actions": np.stack([ep["actions"] for ep in episodes]).astype(np.float32),
        "states": np.stack([ep["states"] for ep in episodes]).astype(np.float32),
        "robot": np.array([ep["robot"] for ep in episodes], dtype=np.int32),
        "seeds": np.array([ep["seed"] for ep in episodes], dtype=np.int64),
        "episode_index": np.array(list(indices), dtype=np.int64),
        "object_count": np.array([len(ep["scene"].objects) for ep in episodes], dtype=np.int32),
        "object_shape": np.full((e, n_max), -1, dtype=np.int8),
        "object_size": np.full((e, n_max, 4), np.nan, dtype=np.float32),
        "object_rgba": np.full((e, n_max, 4), np.nan, dtype=np.float32),
        "object_mass": np.full((e, n_max), np.nan, dtype=np.float32),
        "object_friction": np.full((e, n_max), np.nan, dtype=np.float32),
        "object_poses": np.full((e, t + 1, n_max, 3), np.nan, dtype=np.float32),
        "object_moved": np.stack([ep["moved"] for ep in episodes]).astype(bool),
        "straight_push": np.array([ep["straight"] for ep in episodes], dtype=bool),
    }
    for i, ep in enumerate(episodes):
        for j, obj in enumerate(ep["scene"].objects):
            arrays["object_shape"][i, j] = SHAPES.index(obj.shape)
            arrays["object_size"][i, j, :obj.size.size] = obj.size
            arrays["object_rgba"][i, j] = obj.rgba
            arrays["object_mass"][i, j] = obj.mass
            arrays["object_friction"][i, j] = obj.friction
        arrays["object_poses"][i, :, :ep["object_poses"].shape[1]] = ep["object_poses"]
    scenes = [json.dumps(ep["scene"].to_dict()) for ep in episodes]
    return arrays, scenes


_WORKER_ENV: dict[tuple, Any] = {}


def collect_shard(cfg: CollectConfig, shard: int, out_dir: str) -> dict[str, float]:
    """Generate and write one shard; returns counts for the summary. Runs in a worker."""
    from vfmpc.sim import env as sim_env  # first: it sets MUJOCO_GL before MuJoCo loads

    import mujoco
    from vfmpc.sim.objects import SHAPES

    key = (cfg.image_size, cfg.lift, cfg.num_objects, cfg.family)
    if key not in _WORKER_ENV:  # one env (one EGL context) per worker process
        _WORKER_ENV[key] = make_env(cfg)
    env = _WORKER_ENV[key]
    start = time.perf_counter()
    indices = cfg.shard_episodes(shard)
    episodes = [run_episode(env, cfg, i) for i in indices]
    arrays, scenes = _pack_shard(cfg, episodes, indices)
    attrs = {"format_version": shard_io.FORMAT_VERSION, "image_size": cfg.image_size,
             "steps": cfg.steps, "family": cfg.family, "action_dim": arrays["actions"].shape[2],
             "state_dim": arrays["states"].shape[2], "lift": cfg.lift,
             "max_step": sim_env.MAX_STEP, "control_dt": sim_env.CONTROL_DT, "seed": cfg.seed,
             "shard_index": shard, "first_episode": indices.start, "episodes": len(indices),
             "shape_names": shard_io.shape_names_json(SHAPES),
             "mujoco_version": mujoco.__version__}
    shard_io.write_shard(Path(out_dir) / shard_io.shard_name(shard), arrays, scenes, attrs)
    return {"episodes": len(indices), "frames": float(arrays["images"].shape[0] * arrays["images"].shape[1]),
            "steps": float(arrays["object_moved"].size),
            "moved": float(arrays["object_moved"].sum()), "seconds": time.perf_counter() - start}


def _check_manifest(out: Path, cfg: CollectConfig) -> None:
    path = out / MANIFEST
    wanted = cfg.to_json()
    if not path.exists() and shard_io.list_shards(out):
        found = len(shard_io.list_shards(out))
        raise InputError(f"--out {out}: holds {found} shard file(s) but no {MANIFEST}, so the settings "
                         f"they were collected with are unknown; collect into a new folder (or move the "
                         f"shards out, or restore {MANIFEST})")
    if path.exists():
        try:
            existing = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: unreadable collection manifest ({exc})") from exc
        if existing != wanted:
            diff = sorted(k for k in set(existing) | set(wanted) if existing.get(k) != wanted.get(k))
            raise InputError(f"--out {out}: holds a collection made with different settings "
                             f"({', '.join(diff)}); use a new folder")
        return
    write_json_atomic(path, wanted)


def motion_share(out: Path) -> tuple[float, int]:
    """Share of steps in which an object moved, over every shard in ``out``."""
    import h5py

    moved = total = 0
    for path in shard_io.list_shards(out):
        try:
            with h5py.File(path, "r") as f:
                flags = f["object_moved"][()]
        except (OSError, KeyError) as exc:
            raise shard_io.ShardError(f"{path}: corrupt or truncated shard ({exc})") from exc
        moved += int(flags.sum())
        total += int(flags.size)
    return (moved / total if total else float("nan")), total


def collect(cfg: CollectConfig, out: Path, workers: int = 1, progress: bool = True
            ) -> dict[str, float]:
    """Collect every missing shard of ``cfg`` into ``out``; returns the run's summary."""
    from tqdm import tqdm

    cfg.validate()
    if workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers}")
    out.mkdir(parents=True, exist_ok=True)
    _check_manifest(out, cfg)
    shard_io.remove_stale_temporaries(out)
    todo = []
    for shard in range(cfg.num_shards):
        path = out / shard_io.shard_name(shard)
        if path.exists():
            header = shard_io.read_header(path)  # a broken finished shard is an error, not skipped
            if header.get("episodes") != len(cfg.shard_episodes(shard)):
                raise shard_io.ShardError(f"{path}: holds {header.get('episodes')} episodes, "
                                          f"expected {len(cfg.shard_episodes(shard))}")
            theirs = {k: header.get(k) for k in ("steps", "image_size", "family", "lift", "seed")}
            ours = {"steps": cfg.steps, "image_size": cfg.image_size, "family": cfg.family,
                    "lift": cfg.lift, "seed": cfg.seed}
            if theirs != ours:
                diff = ", ".join(f"{k} {theirs[k]!r} (manifest: {ours[k]!r})" for k in ours if theirs[k] != ours[k])
                raise shard_io.ShardError(f"{path}: collected with other settings than {MANIFEST}: {diff}")
        else:
            todo.append(shard)
    done_episodes = cfg.episodes - sum(len(cfg.shard_episodes(s)) for s in todo)
    bar = tqdm(total=cfg.episodes, initial=done_episodes, unit="ep", desc="collect",
               disable=not progress, file=sys.stderr)
    totals = {"episodes": 0.0, "frames": 0.0, "steps": 0.0, "moved": 0.0}
    start = time.perf_counter()
    try:
        if workers == 1 or len(todo) <= 1:
            for shard in todo:
                stats = collect_shard(cfg, shard, str(out))
                for k in totals:
                    totals[k] += stats[k]
                bar.update(int(stats["episodes"]))
        else:
            context = multiprocessing.get_context("spawn")  # a fresh EGL context per worker
            with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=context) as pool:
                futures = [pool.submit(collect_shard, cfg, shard, str(out)) for shard in todo]
                for future in as_completed(futures):
                    stats = future.result()
                    for k in totals:
                        totals[k] += stats[k]
                    bar.update(int(stats["episodes"]))
    finally:
        bar.close()
    totals["seconds"] = time.perf_counter() - start
    totals["frames_per_s"] = totals["frames"] / totals["seconds"] if totals["frames"] else 0.0
    totals["skipped_shards"] = float(cfg.num_shards - len(todo))
    return totals


def _num_objects(text: str) -> tuple[int, int]:
    try:
        parts = [int(p) for p in text.replace(",", "-").split("-")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected N or LO-HI, got {text!r}") from exc
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected N or LO-HI, got {text!r}")
    return parts[0], parts[1]


def _speed(text: str) -> tuple[float, float]:
    try:
        parts = [float(p) for p in text.split("-")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected LO-HI, got {text!r}") from exc
    if len(parts) != 2 or not 0.0 <= parts[0] <= parts[1] <= 1.0:
        raise argparse.ArgumentTypeError(f"expected LO-HI with 0 <= LO <= HI <= 1, got {text!r}")
    return parts[0], parts[1]


def _share(text: str) -> float:
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from exc
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder for the shards")
    parser.add_argument("--episodes", type=int, default=200, help="episodes to collect")
    parser.add_argument("--steps", type=int, default=30, help="steps (actions) per episode")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (one EGL context each)")
    parser.add_argument("--seed", type=int, default=0, help="episode i is drawn from (seed, i) alone")
    parser.add_argument("--objects", choices=["train", "novel"], default="train",
                        help="object family")
    parser.add_argument("--image-size", type=int, default=64, help="camera frames are IMAGE_SIZE x IMAGE_SIZE")
    parser.add_argument("--num-objects", type=_num_objects, default="1-3", help="objects per episode: N or LO-HI")
    parser.add_argument("--episodes-per-shard", type=int, default=25,
                        help="episodes per shard file (the train/val split is by shard)")
    parser.add_argument("--robots", type=int, default=10,
                        help="camera poses: robot ids drawn from range(ROBOTS)")
    parser.add_argument("--lift", action="store_true", help="3-D actions with a lift axis")
    parser.add_argument("--speed", type=_speed, default="-".join(f"{v:g}" for v in DEFAULT_SPEED),
                        help="LO-HI: each step's move is scaled by a factor drawn from this range")
    parser.add_argument("--through-share", type=_share, default=0.0,
                        help="share of episodes that are one straight push through the object "
                             "nearest the pusher, at one speed (0: all random pushes)")
    parser.add_argument("--preview", action="store_true",
                        help="only write OUT/preview.png, a contact sheet of sample frames "
                             "(train and novel objects, several robot ids)")
    parser.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    cfg = CollectConfig(episodes=args.episodes, steps=args.steps, seed=args.seed,
                        family=args.objects, image_size=args.image_size,
                        num_objects=tuple(args.num_objects),
                        episodes_per_shard=args.episodes_per_shard, num_robots=args.robots,
                        lift=args.lift, speed=tuple(args.speed), through_share=args.through_share)
    with user_input():
        cfg.validate()
        if args.workers < 1:
            raise ValueError(f"workers: expected an integer >= 1, got {args.workers}")
    if args.preview:
        from vfmpc.data.preview import write_contact_sheet

        path = write_contact_sheet(args.out / "preview.png", seed=args.seed,
                                   image_size=args.image_size, num_objects=args.num_objects)
        print(f"wrote {path}")
        return 0
    try:
        totals = collect(cfg, args.out, workers=args.workers, progress=not args.quiet)
    except BrokenProcessPool as exc:
        print(f"vfmpc collect: a worker died ({exc}); rerun the same command to resume",
              file=sys.stderr)
        return 1
    share, steps = motion_share(args.out)
    print(f"collected {int(totals['episodes'])} episodes ({int(totals['frames'])} frames) in "
          f"{totals['seconds']:.1f} s: {totals['frames_per_s']:.0f} frames/s with "
          f"{args.workers} worker(s); skipped {int(totals['skipped_shards'])} finished shard(s)")
    print(f"object-motion share: {share:.3f} of {steps} steps moved an object (all shards in {args.out})")
    return 0
