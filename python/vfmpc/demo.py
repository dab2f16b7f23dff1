"""``vfmpc demo`` (what ``make demo`` runs): the ``default`` suite — ten pushes of objects the
model never saw — with the shipped checkpoint and every method, then the paper's Table I
analogue, the planner's timing, one GIF per episode and the JSON, all under ``results/``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from vfmpc.errors import one_line
from vfmpc.eval.harness import check_run_arguments, evaluate_suite
from vfmpc.eval.model_options import add_model_arguments
from vfmpc.eval.methods import METHODS, parse_methods
from vfmpc.eval.report import format_report
from vfmpc.eval.tasks import load_tasks

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="results", help="folder for demo.json, gifs/ and summary.png")
    parser.add_argument("--tasks", default="default", help="suite or task file")
    parser.add_argument("--checkpoint", default="default", help="model checkpoint ('default': the shipped one)")
    add_model_arguments(parser)
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods (see vfmpc eval --help)")
    parser.add_argument("--repeats", type=int, default=1, help="episodes per task and method")
    parser.add_argument("--seed", type=int, default=0, help="seed of the controllers' sampling")
    parser.add_argument("--limit", type=int, default=None, help="only the first N tasks (a quick look)")
    parser.add_argument("--no-gif", action="store_true", help="skip the GIFs (faster)")
    parser.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")


class _LastFrames:
    """Collects each episode's last camera frame, with its markers, for the summary sheet."""

    def __init__(self, image_size: int):
        self.image_size = image_size
        self.tiles: list[np.ndarray] = []
        self.labels: list[str] = []

    def __call__(self, label: str, record: dict, trace) -> None:
        from vfmpc.viz import draw_markers

        if trace is None or not trace.frames:
            return
        frame = draw_markers(trace.frames[-1], self.image_size, trace.truth[-1], trace.goals, trace.tracked[-1])
        self.tiles.append(frame)
        self.labels.append(f"{label} {record['task']}: {record['final']:.1f} px")

    def write(self, path: Path, columns: int) -> Path | None:
        from vfmpc.viz import contact_sheet, write_png

        if not self.tiles:
            return None
        return write_png(path, contact_sheet(self.tiles, columns, self.labels, panel=self.tiles[0].shape[0]))


def run(args: argparse.Namespace) -> int:
    try:
        suite = load_tasks(args.tasks)
        methods = parse_methods(args.methods)
        suite = check_run_arguments(args, suite, methods)
    except ValueError as exc:
        print(f"vfmpc demo: error: {one_line(exc)}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = len(methods) * len(suite.tasks) * args.repeats
    print(
        f"vfmpc demo: {len(suite.tasks)} tasks of suite '{suite.name}' x {len(methods)} methods "
        f"x {args.repeats} repeat(s) = {episodes} episodes; checkpoint '{args.checkpoint}'"
    )
    last_frames = _LastFrames(suite.image_size)
    summary = evaluate_suite(
        suite,
        methods,
        str(args.checkpoint),
        repeats=args.repeats,
        seed=args.seed,
        gif_dir=None if args.no_gif else out / "gifs",
        json_path=out / "demo.json",
        on_episode=last_frames,
        progress=not args.quiet,
        backend=args.backend,
        device=args.device,
    )
    print()
    print(format_report(summary))
    print(f"\nresults: {out / 'demo.json'}")
    if not args.no_gif:
        sheet = last_frames.write(out / "summary.png", columns=len(suite.tasks))
        print(f"GIFs:    {out / 'gifs'}/<method>/<task>_r<repeat>.gif" + (f"\nsummary: {sheet}" if sheet else ""))
    print(f"wall time {summary['wall_s']:.0f} s")
    return 0
