"""Collection speed of `vfmpc collect` at 64x64: frames/s with 1 and 2 workers and the scaling,
plus the parts (render only, physics only) on one core.

    .venv/bin/python benches/collect_speed.py [--episodes 80] [--steps 30] [--image-size 64]

Frames/s counts every stored frame (T+1 per episode) over the wall time of the whole run,
worker start-up and shard writing included. Numbers depend on the machine's load.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from vfmpc.data.collect import CollectConfig, collect, motion_share  # noqa: E402
from vfmpc.sim import PushEnv  # noqa: E402


def parts(image_size: int, n: int = 400) -> tuple[float, float]:
    env = PushEnv(image_size=image_size, num_objects=3)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(n):
        env.render_camera(image_size)
    render_fps = n / (time.perf_counter() - start)
    start = time.perf_counter()
    for _ in range(n):
        env.advance(rng.uniform(-1, 1, size=2))
    physics_sps = n / (time.perf_counter() - start)
    env.close()
    return render_fps, physics_sps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=80)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args()
    render_fps, physics_sps = parts(args.image_size)
    print(f"render only ({args.image_size}x{args.image_size}, shadows off): {render_fps:.0f} frames/s")
    print(f"physics only (20 substeps of 10 ms per 0.2 s step, 3 objects): {physics_sps:.0f} steps/s")
    results = {}
    for workers in (1, 2):
        cfg = CollectConfig(episodes=args.episodes, steps=args.steps, seed=123,
                            image_size=args.image_size,
                            episodes_per_shard=max(1, args.episodes // 8))
        with tempfile.TemporaryDirectory() as tmp:
            totals = collect(cfg, Path(tmp), workers=workers, progress=False)
            share, _ = motion_share(Path(tmp))
        results[workers] = totals["frames_per_s"]
        print(f"collect, {workers} worker(s): {totals['frames_per_s']:.0f} frames/s "
              f"({int(totals['frames'])} frames in {totals['seconds']:.1f} s, "
              f"object-motion share {share:.3f})")
    print(f"scaling 1 -> 2 workers: {results[2] / results[1]:.2f}x "
          f"(cores on this machine: {os.cpu_count()})")


if __name__ == "__main__":
    main()
