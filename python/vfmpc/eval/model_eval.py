"""``vfmpc model-eval``: PSNR and SSIM of open-loop H-step predictions against the ground truth,
next to the copy-last-frame baseline, on the episodes of a data directory (``--data``); or,
with ``--tasks``, where the model sends the designated pixels along scripted pushes
(``vfmpc.eval.motion``).

Each sequence gives the model its first two frames and states and all of its actions; from
then on the model only sees its own predictions. PSNR@H (SSIM@H) is the mean over predicted
steps 1…H, then over sequences. ``--gif`` writes, per sequence, frames of
[ground truth | prediction | the two strongest kernel masks].
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from vfmpc.errors import InputError, one_line, user_input
from vfmpc.files import write_json_atomic
from vfmpc.eval.model_options import add_model_arguments, check_model_arguments
from vfmpc.eval.tasks import BUILTIN_SUITES
from vfmpc.model.cdna import CDNA, CONTEXT_FRAMES
from vfmpc.model.checkpoint import load_model
from vfmpc.model.metrics import score_rollout
from vfmpc.model.predictor import choose_device, configure_threads, load_predictor

DEFAULT_HORIZONS = (3, 8)
GIF_SCALE = 3  # nearest-neighbour upscaling so 64×64 frames are visible
GIF_FPS = 2.5


def parse_horizons(text: str) -> tuple[int, ...]:
    try:
        hs = tuple(sorted({int(x) for x in text.split(",") if x.strip()}))
    except ValueError:
        raise InputError(f"--horizons must be comma-separated positive integers, got {text!r}") from None
    if not hs or hs[0] < 1:
        raise InputError(f"--horizons must be comma-separated positive integers, got {text!r}")
    return hs


def evaluate_model(model: CDNA, dataset: Any, horizons: tuple[int, ...], batch: int = 32,
                   device: torch.device | None = None, max_sequences: int | None = None,
                   progress: bool = False) -> dict[str, Any]:
    """Scores of `model` and copy-last on `dataset` (PushDataset layout, ≥ 2 + max(horizons) frames)."""
    from tqdm import tqdm

    device = device or torch.device("cpu")
    n = len(dataset) if max_sequences is None else min(max_sequences, len(dataset))
    if n == 0:
        raise ValueError("no sequences to evaluate")
    loader = DataLoader(Subset(dataset, range(n)), batch_size=batch, shuffle=False)
    parts: dict[str, list[torch.Tensor]] = {"model_psnr": [], "model_ssim": [], "copy_psnr": [], "copy_ssim": []}
    model.eval()
    for sample in tqdm(loader, desc="model-eval", unit="batch", disable=not progress, file=sys.stderr,
                       dynamic_ncols=True):
        images = torch.as_tensor(sample["images"], dtype=torch.float32, device=device)
        states = torch.as_tensor(sample["states"], dtype=torch.float32, device=device)
        actions = torch.as_tensor(sample["actions"], dtype=torch.float32, device=device)
        if images.shape[1] < CONTEXT_FRAMES + max(horizons):
            raise ValueError(f"sequences have {images.shape[1]} frames; horizon {max(horizons)} needs {CONTEXT_FRAMES + max(horizons)}")
        s = score_rollout(model, images, states, actions)
        for key in parts:
            parts[key].append(getattr(s, key).cpu())
    per_step = {k: torch.cat(v) for k, v in parts.items()}  # [N, steps]

    def summarise(prefix: str) -> dict[str, Any]:
        psnr, ssim = per_step[f"{prefix}_psnr"], per_step[f"{prefix}_ssim"]
        return {
            "psnr": {str(h): float(psnr[:, :h].mean()) for h in horizons},
            "ssim": {str(h): float(ssim[:, :h].mean()) for h in horizons},
            "psnr_per_step": [float(x) for x in psnr.mean(dim=0)],
            "ssim_per_step": [float(x) for x in ssim.mean(dim=0)],
        }

    return {"model": summarise("model"), "copy_last": summarise("copy"), "sequences": n,
            "horizons": list(horizons), "metric": "mean over predicted steps 1..H, then over sequences"}


def format_table(result: dict[str, Any]) -> str:
    hs = [str(h) for h in result["horizons"]]
    header = f"{'':<12}" + "".join(f"{'PSNR@' + h:>10}" for h in hs) + "".join(f"{'SSIM@' + h:>10}" for h in hs)
    lines = [header]
    for name, key in (("model", "model"), ("copy-last", "copy_last")):
        r = result[key]
        lines.append(f"{name:<12}" + "".join(f"{r['psnr'][h]:>10.2f}" for h in hs) + "".join(f"{r['ssim'][h]:>10.4f}" for h in hs))
    m, c = result["model"], result["copy_last"]
    lines.append(f"{'gain':<12}" + "".join(f"{m['psnr'][h] - c['psnr'][h]:>+10.2f}" for h in hs)
                 + "".join(f"{m['ssim'][h] - c['ssim'][h]:>+10.4f}" for h in hs))
    lines.append(f"({result['sequences']} sequences; {result['metric']})")
    return "\n".join(lines)


def write_gifs(model: CDNA, dataset: Any, out_dir: Path, count: int, device: torch.device) -> list[Path]:
    """GIFs of [ground truth | prediction | two strongest kernel masks] for `count` sequences."""
    from vfmpc.viz import enlarge, grey_to_rgb, to_uint8, write_gif

    paths = []
    model.eval()
    for i in range(min(count, len(dataset))):
        item = dataset[i]
        images = torch.as_tensor(np.asarray(item["images"]), dtype=torch.float32, device=device)[None]
        states = torch.as_tensor(np.asarray(item["states"]), dtype=torch.float32, device=device)[None]
        actions = torch.as_tensor(np.asarray(item["actions"]), dtype=torch.float32, device=device)[None]
        with torch.no_grad():
            outputs = model.rollout(images, states, actions)
        truth = images[0].cpu().numpy()
        h, w = truth.shape[2:]
        if outputs[0].masks is not None:
            masks = torch.stack([o.masks[0] for o in outputs]).cpu().numpy()  # [steps, C+1, h, w]
            strongest = np.argsort(-masks[:, 1:].sum(axis=(0, 2, 3)))[:2] + 1
        else:
            masks, strongest = None, np.array([], dtype=int)
        frames = []
        for t in range(truth.shape[0]):
            pred = truth[t] if t < CONTEXT_FRAMES else outputs[t - CONTEXT_FRAMES].image[0].cpu().numpy()
            tiles = [to_uint8(truth[t].transpose(1, 2, 0)), to_uint8(pred.transpose(1, 2, 0))]
            for c in strongest:
                tiles.append(grey_to_rgb(masks[t - CONTEXT_FRAMES, c]) if t >= CONTEXT_FRAMES and masks is not None
                             else np.zeros((h, w, 3), np.uint8))
            frames.append(enlarge(np.concatenate(tiles, axis=1), GIF_SCALE))
        path = out_dir / f"sequence-{i:03d}.gif"
        write_gif(path, frames, fps=GIF_FPS)
        paths.append(path)
    return paths


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default="default", help="checkpoint path, or 'default' for the shipped one "
                        "(with --tasks: a comma-separated list, scored on the same rollouts)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", help="directory of collected HDF5 shards: image scores (PSNR, SSIM)")
    source.add_argument("--tasks", help=f"task file or built-in suite ({', '.join(BUILTIN_SUITES)}): designated-pixel "
                        "motion scores along scripted pushes (vfmpc.eval.motion)")
    parser.add_argument("--json", required=True, help="where to write the scores as JSON")
    parser.add_argument("--gif", default=None, help="directory for prediction GIFs (with --tasks: motion.png, "
                        "the designated-pixel distributions of the largest pushes)")
    parser.add_argument("--gif-count", type=int, default=4, help="sequences to draw with --gif")
    parser.add_argument("--horizons", default=",".join(map(str, DEFAULT_HORIZONS)),
                        help="comma-separated prediction horizons; with --tasks the first (smallest) is the horizon")
    parser.add_argument("--rollout-speed", type=float, default=1.0,
                        help="with --tasks: scale of the scripted pushes' actions (0.5: the planner's bound)")
    parser.add_argument("--rank-actions", type=int, default=0, metavar="N",
                        help="with --tasks: also roll out N x N tied action sequences in the planner's box from "
                             "every step and score how well each model chooses among them (regret, rank correlation)")
    parser.add_argument("--split", choices=("all", "train", "val"), default="all",
                        help="which shards of --data to score (train's split, 10%% of the shards held out)")
    parser.add_argument("--max-sequences", type=int, default=None, help="score only the first N sequences")
    parser.add_argument("--batch", type=int, default=32, help="sequences per forward pass")
    add_model_arguments(parser)  # --backend: the predictor of --tasks (--data scores the training rollout)
    parser.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")


def _run_motion(args: argparse.Namespace, horizon: int) -> int:
    # The simulator side (servo rollouts) is imported only when --tasks asks for it.
    from vfmpc.eval.motion import (format_motion_table, format_ranking_table, motion_sheet, record_rollouts,
                                   score_motion, score_ranking)
    from vfmpc.eval.tasks import load_tasks

    checkpoints = [c.strip() for c in str(args.checkpoint).split(",") if c.strip()]
    if not checkpoints:
        raise InputError("--checkpoint: expected at least one checkpoint")
    if len(set(checkpoints)) != len(checkpoints):
        raise InputError(f"--checkpoint: a checkpoint is listed twice ({args.checkpoint})")
    if not (np.isfinite(args.rollout_speed) and 0.0 < args.rollout_speed <= 1.0):
        raise InputError(f"--rollout-speed: expected a share in (0, 1], got {args.rollout_speed!r}")
    if args.gif and args.gif_count < 1:
        raise InputError(f"--gif-count: expected a positive number, got {args.gif_count}")
    if args.rank_actions != 0 and args.rank_actions < 2:
        raise InputError(f"--rank-actions: expected 0 (off) or at least 2 points per axis, got {args.rank_actions}")
    suite = load_tasks(args.tasks)
    predictors = {c: load_predictor(c, device=args.device, backend=args.backend) for c in checkpoints}
    progress = not args.quiet
    windows = record_rollouts(suite, horizon=horizon, speed=args.rollout_speed, action_grid=args.rank_actions,
                              progress=progress)
    results = {c: score_motion(p, windows, progress=progress) for c, p in predictors.items()}
    print(format_motion_table(results))
    if args.rank_actions:
        for c, p in predictors.items():
            results[c]["ranking"] = score_ranking(p, windows, progress=progress)
        print()
        print(format_ranking_table({c: r["ranking"] for c, r in results.items()}))
    write_json_atomic(args.json, {"tasks": str(args.tasks), "rollout_speed": args.rollout_speed,
                            "rank_actions": args.rank_actions, "checkpoints": results})
    if args.gif:
        from vfmpc.viz import write_png

        path = write_png(Path(args.gif) / "motion.png", motion_sheet(predictors, windows, count=args.gif_count))
        print(f"wrote {path}", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    from vfmpc.data import PushDataset
    from vfmpc.data.dataset import frames_per_episode

    configure_threads()
    horizons = parse_horizons(args.horizons)
    if args.batch < 1:
        raise InputError(f"--batch must be positive, got {args.batch}")
    if args.max_sequences is not None and args.max_sequences < 1:
        raise InputError(f"--max-sequences must be positive, got {args.max_sequences}")
    if args.tasks is not None:
        try:
            check_model_arguments(args)
        except ValueError as exc:
            print(f"vfmpc model-eval: error: {one_line(exc)}", file=sys.stderr)
            return 2
        return _run_motion(args, horizons[0])
    seq_len = CONTEXT_FRAMES + max(horizons)
    frames = frames_per_episode(args.data, "--data")
    if seq_len > frames:
        raise InputError(f"--horizons {args.horizons}: horizon {max(horizons)} needs {seq_len} frames per sequence "
                         f"({CONTEXT_FRAMES} context + {max(horizons)}), the episodes in {args.data} have {frames}; "
                         f"use horizons up to {frames - CONTEXT_FRAMES}")
    device = choose_device(args.device)
    model, _ = load_model(args.checkpoint, device=device)
    # Non-overlapping windows: each scored frame appears once.
    with user_input():  # the split may hold out more shards than there are
        dataset = PushDataset(args.data, seq_len, split=args.split, stride=seq_len)
    if dataset.image_size != model.config.image_size:
        raise InputError(f"--checkpoint {args.checkpoint}: the model predicts {model.config.image_size}x"
                         f"{model.config.image_size} frames, the episodes in {args.data} are "
                         f"{dataset.image_size}x{dataset.image_size}")
    result = evaluate_model(model, dataset, horizons, batch=args.batch, device=device,
                            max_sequences=args.max_sequences, progress=not args.quiet)
    result["checkpoint"] = str(args.checkpoint)
    result["data"] = str(args.data)
    print(format_table(result))
    write_json_atomic(args.json, result)
    if args.gif:
        paths = write_gifs(model, dataset, Path(args.gif), args.gif_count, device)
        print(f"wrote {len(paths)} GIFs to {args.gif}", file=sys.stderr)
    return 0
