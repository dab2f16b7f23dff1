"""Per-step image displacement of pushed-object pixels at 64x64 (RECIPE session 12).

Two sources:
- collected shards (``--data``): points on each object's top surface (a 5x5 grid over 0.85 of
  its footprint half-extents), projected with the episode's camera before and after every
  step in which that object moved; split by whether the step's action lies inside the
  planner's +-0.5 box;
- task suites (``--tasks``): the designated pixels of servo pushes scaled by ``--speed``
  (``vfmpc.eval.motion.record_rollouts``, the same rollouts ``vfmpc model-eval --tasks`` scores).

A k x k CDNA kernel moves content at most (k - 1) / 2 px per step, so the shares above 2 px
say what a 5x5 kernel cannot express.

    python benches/pushed_motion.py --data DATA/broad --tasks tune,mixed_tune,default --speed 0.5,1.0
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np

from vfmpc.sim.camera import project, robot_camera_pose
from vfmpc.sim.objects import footprint_half_extents, half_height

MOVING_PX = 0.25  # a point that moved less than this in a step counts as still
THRESHOLDS = (1.0, 1.5, 2.0, 2.5, 3.0)


def shard_displacements(path: Path, size: int, box: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(displacements px [M], inside-the-box flags [M]) of the moving points of one shard."""
    disp, inside = [], []
    with h5py.File(path, "r") as f:
        poses = f["object_poses"][:]
        shapes, sizes = f["object_shape"][:], f["object_size"][:]
        robots, actions, counts = f["robot"][:], f["actions"][:], f["object_count"][:]
        names = json.loads(f.attrs["shape_names"])
    u = np.linspace(-0.85, 0.85, 5)
    grid = np.stack(np.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)
    for e in range(len(robots)):
        cam = robot_camera_pose(int(robots[e]))
        box_ok = np.abs(actions[e, :, :2]).max(axis=1) <= box + 1e-6
        for o in range(int(counts[e])):
            shape = names[int(shapes[e, o])]
            hx, hy = footprint_half_extents(shape, sizes[e, o])
            local = grid * np.array([hx, hy])
            top = 2.0 * half_height(shape, sizes[e, o])
            p = poses[e, :, o]  # [T+1, 3]
            c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
            wx = p[:, None, 0] + c[:, None] * local[None, :, 0] - s[:, None] * local[None, :, 1]
            wy = p[:, None, 1] + s[:, None] * local[None, :, 0] + c[:, None] * local[None, :, 1]
            world = np.stack([wx, wy, np.full_like(wx, top)], -1)  # [T+1, 25, 3]
            px = project(world.reshape(-1, 3), cam.pos, cam.rot, cam.fovy_deg, size).reshape(world.shape[:2] + (2,))
            d = np.linalg.norm(px[1:] - px[:-1], axis=-1)  # [T, 25]
            moving = d >= MOVING_PX
            disp.append(d[moving])
            inside.append(np.broadcast_to(box_ok[:, None], d.shape)[moving])
    return np.concatenate(disp), np.concatenate(inside)


def summary(d: np.ndarray) -> dict:
    if d.size == 0:
        return {"n": 0}
    out = {"n": int(d.size), "median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
           "p99": float(np.percentile(d, 99)), "max": float(d.max())}
    out.update({f"share>{t}": float((d > t).mean()) for t in THRESHOLDS})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path)
    ap.add_argument("--shards", type=int, default=40, help="first N shards of --data")
    ap.add_argument("--tasks", default="")
    ap.add_argument("--speed", default="0.5,1.0")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    result = {}
    if args.data:
        parts = [shard_displacements(p, args.size) for p in sorted(args.data.glob("shard-*.h5"))[:args.shards]]
        d = np.concatenate([a for a, _ in parts])
        inside = np.concatenate([b for _, b in parts])
        result["data:all"] = summary(d)
        result["data:inside +-0.5"] = summary(d[inside])
        result["data:outside"] = summary(d[~inside])
    if args.tasks:
        from vfmpc.eval.motion import record_rollouts
        from vfmpc.eval.tasks import load_tasks
        for name in args.tasks.split(","):
            suite = load_tasks(name)
            for speed in (float(s) for s in args.speed.split(",")):
                windows = record_rollouts(suite, horizon=1, speed=speed)
                d = np.concatenate([np.linalg.norm(w.first - w.start, axis=-1) for w in windows])
                result[f"{name} servo x{speed}"] = summary(d[d >= MOVING_PX])
    for key, val in result.items():
        print(key, json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in val.items()}))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
