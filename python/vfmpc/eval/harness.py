"""``vfmpc eval``: closed-loop evaluation of visual MPC and the baselines on task files — the
paper's Table I, measured from the simulator's ground truth (with the tracker's estimate beside
it, as the paper reported its optical-flow one).

Every episode of every method is also tracked by an independent ``FlowTracker`` (the
"measurement" tracker), so the table shows the tracker-estimated final distance and the tracking
error against ground truth for all methods, whatever the controller itself uses.

The methods and their options are ``vfmpc.eval.methods``; one episode and its metrics are
``vfmpc.eval.episode``. This module runs every (method, task, repeat) episode
(``evaluate``), resumes an interrupted run from its partial file, and holds the CLI.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from vfmpc.control.tracking import TRACKERS
from vfmpc.errors import InputError, one_line
from vfmpc.eval.episode import CachedCameraEnv, EpisodeTrace, EvalConfig, run_episode
from vfmpc.eval.methods import METHODS, MethodSpec, make_controller, parse_methods
from vfmpc.eval.model_options import add_model_arguments, check_model_arguments
from vfmpc.eval.tasks import BUILTIN_SUITES, TaskSuite, first_tasks, load_tasks
from vfmpc.files import read_resume_rows, write_json_atomic

__all__ = ["evaluate", "evaluate_suite", "add_arguments", "run"]


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def _config_key(suite: TaskSuite, config: EvalConfig, checkpoint: str, seed: int) -> str:
    blob = json.dumps(
        {"suite": suite.to_dict(), "config": config.__dict__, "checkpoint": checkpoint, "seed": seed},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _load_partial(path: Path, key: str) -> dict[tuple[str, str, int], dict]:
    """Episodes finished by an earlier run of the same evaluation (resume after a kill)."""
    return {(row["method"], row["record"]["task"], row["record"]["repeat"]): row["record"]
            for row in read_resume_rows(path, key)}


def evaluate(
    suite: TaskSuite,
    methods: Sequence[MethodSpec],
    predictor: Any = None,
    repeats: int = 1,
    seed: int = 0,
    config: EvalConfig | None = None,
    gif_dir: str | Path | None = None,
    partial_path: str | Path | None = None,
    checkpoint_name: str = "",
    progress: bool = True,
    on_episode: Callable[[str, dict, EpisodeTrace | None], None] | None = None,
) -> dict[str, list[dict]]:
    """Run every (method, task, repeat) episode; returns per-method lists of episode records.

    With ``partial_path``, each finished episode is appended there and a rerun of the same
    evaluation skips it (resumable). ``on_episode(label, record, trace)`` is called after
    every episode run here (``trace`` is None unless GIFs are written)."""
    from tqdm import tqdm

    from vfmpc.sim import PushEnv

    config = config or EvalConfig()
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    if predictor is not None and int(predictor.image_size) != suite.image_size:
        raise InputError(
            f"checkpoint: the model predicts {predictor.image_size}x{predictor.image_size} frames "
            f"but the tasks are at {suite.image_size}x{suite.image_size}"
        )
    # The specs checked their settings when they were made; build every method once before
    # any episode runs, so one that cannot be built (visual_mpc without a model) fails now,
    # not after other methods' episodes.
    for spec in methods if suite.tasks else ():
        try:
            make_controller(spec, suite.tasks[0], predictor, 0).close()
        except (ValueError, TypeError) as err:
            raise type(err)(f"methods: {spec.label}: {err}") from err
    key = _config_key(suite, config, checkpoint_name, seed)
    partial = Path(partial_path) if partial_path else None
    done = _load_partial(partial, key) if partial else {}
    env = CachedCameraEnv(PushEnv(image_size=suite.image_size))
    results: dict[str, list[dict]] = {m.label: [] for m in methods}
    jobs = [(mi, m, ti, t, r) for mi, m in enumerate(methods) for ti, t in enumerate(suite.tasks) for r in range(repeats)]
    bar = tqdm(jobs, desc="eval", unit="episode", disable=not progress, dynamic_ncols=True)
    try:
        for mi, spec, ti, task, repeat in bar:
            bar.set_postfix_str(f"{spec.label} {task.name} r{repeat}")
            cached = done.get((spec.label, task.name, repeat))
            if cached is not None:
                results[spec.label].append(cached)
                continue
            method_seed = _seed(seed, ti, repeat, METHODS.index(spec.kind))
            controller = make_controller(spec, task, predictor, method_seed, record=bool(gif_dir))
            trace = EpisodeTrace() if gif_dir else None
            record = run_episode(env, suite, task, controller, config, spec.tracker, trace)
            record["repeat"] = repeat
            results[spec.label].append(record)
            if trace is not None:
                from vfmpc.viz import write_episode_gif

                out = Path(gif_dir) / _safe_name(spec.label) / f"{task.name}_r{repeat}.gif"
                write_episode_gif(out, trace, suite.image_size, method=spec.label, task=f"{task.name} r{repeat}")
            if partial is not None:
                partial.parent.mkdir(parents=True, exist_ok=True)
                with partial.open("a") as fh:
                    fh.write(json.dumps({"key": key, "method": spec.label, "record": record}) + "\n")
            if on_episode is not None:
                on_episode(spec.label, record, trace)
    finally:
        bar.close()
        env.close()
    return results


def evaluate_suite(
    suite: TaskSuite,
    methods: Sequence[MethodSpec],
    checkpoint: str = "default",
    *,
    repeats: int = 1,
    seed: int = 0,
    config: EvalConfig | None = None,
    gif_dir: str | Path | None = None,
    json_path: str | Path | None = None,
    resume: bool = True,
    progress: bool = True,
    on_episode: Callable[[str, dict, EpisodeTrace | None], None] | None = None,
    backend: str = "auto",
    device: str | None = None,
) -> dict[str, Any]:
    """The run behind ``vfmpc eval`` and ``vfmpc demo``: loads ``checkpoint`` if a method needs
    the model (on `device` with inference `backend`, built before the first episode for each
    visual-MPC horizon), runs ``evaluate`` and returns the report's summary. With ``json_path`` the
    episodes go to ``<json_path minus suffix>.partial.jsonl`` as they finish (a rerun resumes
    from them unless ``resume`` is false), and the summary is written to ``json_path``."""
    from vfmpc.eval.report import summarize

    config = config or EvalConfig()
    predictor = None
    if any(m.kind == "visual_mpc" for m in methods):
        from vfmpc.model import load_predictor

        predictor = load_predictor(checkpoint, device=device, backend=backend)
        for spec in methods:
            if spec.kind == "visual_mpc":
                schedule = spec.schedule
                predictor.prepare(schedule.horizon, (schedule.first_samples, schedule.replan_samples))
    partial = Path(json_path).with_suffix(".partial.jsonl") if json_path else None
    if partial is not None and not resume:
        partial.unlink(missing_ok=True)
    start = time.perf_counter()
    results = evaluate(
        suite,
        methods,
        predictor,
        repeats=repeats,
        seed=seed,
        config=config,
        gif_dir=gif_dir,
        partial_path=partial,
        checkpoint_name=str(checkpoint),
        progress=progress,
        on_episode=on_episode,
    )
    summary = summarize(results, suite=suite.name, config=config.__dict__, checkpoint=str(checkpoint))
    summary["seed"], summary["repeats"] = seed, repeats
    summary["wall_s"] = time.perf_counter() - start
    if json_path:
        write_json_atomic(json_path, summary)
        partial.unlink(missing_ok=True)
    return summary


def _safe_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", label).strip("_")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", default="default", help=f"task file, or a built-in suite: {', '.join(BUILTIN_SUITES)}")
    parser.add_argument(
        "--methods",
        default=",".join(METHODS),
        help="comma-separated methods (options in brackets, e.g. visual_mpc[cost=distance])",
    )
    parser.add_argument("--checkpoint", default="default", help="model checkpoint path, or 'default'")
    add_model_arguments(parser)
    parser.add_argument("--repeats", type=int, default=1, help="episodes per task and method")
    parser.add_argument("--seed", type=int, default=0, help="seed of the controllers' sampling (with --compare: of the bootstrap)")
    parser.add_argument("--json", default=None, help="write the results JSON here")
    parser.add_argument("--gif", default=None, help="write one GIF per episode into this folder")
    parser.add_argument("--plot", default=None, metavar="PNG",
                        help="write the distance to the goal per step (per method: the mean and the band of the middle "
                             "half of the episodes) as a PNG; with --report: of those results")
    parser.add_argument("--cost", choices=("logprob", "distance"), default="logprob",
                        help="visual_mpc's cost: log-probability of the pixel at its goal, or expected distance")
    parser.add_argument("--goal-sigma", type=float, default=0.0,
                        help="> 0: score a Gaussian neighbourhood of the goal (px) instead of its pixel (logprob)")
    parser.add_argument("--tracker", choices=TRACKERS, default="flow",
                        help="how the controllers follow the designated pixels: the default tracker (flow), the "
                             "previous one (flow_v1), or the simulator (oracle)")
    parser.add_argument("--track-size", type=int, default=256, help="camera resolution of the flow tracker")
    parser.add_argument("--steps", type=int, default=None, help="override every task's episode length")
    parser.add_argument("--limit", type=int, default=None, help="only the first N tasks")
    parser.add_argument("--no-resume", action="store_true", help="ignore episodes finished by an earlier run")
    parser.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--report", nargs="+", default=None, metavar="JSON",
        help="run nothing: print one table from results JSONs of the same suite (and write it with --json)",
    )
    parser.add_argument(
        "--compare", nargs=2, default=None, metavar=("A", "B"),
        help="run nothing: compare final distances of results JSON B against A task by task, with "
             "bootstrap 95%% intervals (and write them with --json)",
    )
    parser.add_argument(
        "--compare-methods", default=None, metavar="LABEL[,LABEL]",
        help="with --compare: the method label to compare (one for both files, or A's,B's); "
             "default: every label the two files share",
    )
    parser.add_argument("--resamples", type=int, default=None, help="with --compare: bootstrap resamples (unset: 10000)")


def _read_json(path: str, flag: str) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{flag}: cannot read {path}: {exc}") from None


def _report_only(args: argparse.Namespace) -> int:
    from vfmpc.eval.report import format_report, merge_summaries

    try:
        merged = merge_summaries([_read_json(path, "report") for path in args.report])
    except ValueError as exc:
        print(f"vfmpc eval: error: {one_line(exc)}", file=sys.stderr)
        return 2
    print(format_report(merged))
    if args.json:
        write_json_atomic(args.json, merged)
    if args.plot:
        _write_plot(args.plot, merged)
    return 0


def _write_plot(path: str, summary: dict) -> None:
    """``--plot``: every method's ``distance_per_step`` curves as ``viz.distance_plot``."""
    from vfmpc.viz import distance_plot, write_png

    curves = {label: [r["distance_per_step"] for r in entry.get("per_task", []) if r.get("distance_per_step")]
              for label, entry in summary["methods"].items()}
    curves = {label: episodes for label, episodes in curves.items() if episodes}
    if not curves:
        raise InputError("--plot: the results hold no distance_per_step to draw")
    title = f"suite {summary.get('suite')}, checkpoint {summary.get('checkpoint')}"
    print(f"plot: {write_png(path, distance_plot(curves, title))}")


def _read_results(path: str, flag: str) -> dict:
    from vfmpc.eval.compare import method_labels

    data = _read_json(path, flag)
    method_labels(data, path)  # a results JSON, or an error naming the file
    return data


def _compare_only(args: argparse.Namespace) -> int:
    from vfmpc.eval.compare import compare_methods, format_comparison

    path_a, path_b = args.compare
    try:
        a, b = _read_results(path_a, "compare"), _read_results(path_b, "compare")
        if args.compare_methods is None:
            shared = [m for m in a["methods"] if m in b["methods"]]
            if not shared:
                raise ValueError(f"compare: {path_a} and {path_b} share no method label; "
                                 "name them with --compare-methods A_LABEL,B_LABEL")
            pairs = [(m, m) for m in shared]
        else:
            labels = [m.strip() for m in args.compare_methods.split(",")]
            if len(labels) not in (1, 2) or not all(labels):
                raise ValueError(f"compare-methods: expected LABEL or A_LABEL,B_LABEL, got {args.compare_methods!r}")
            pairs = [(labels[0], labels[-1])]
        bootstrap = {"seed": args.seed} if args.resamples is None else {"seed": args.seed, "resamples": args.resamples}
        results = [compare_methods(a, b, la, lb, a_name=path_a, b_name=path_b, **bootstrap) for la, lb in pairs]
    except ValueError as exc:
        print(f"vfmpc eval: error: {one_line(exc)}", file=sys.stderr)
        return 2
    print("\n\n".join(format_comparison(r) for r in results))
    if args.json:
        write_json_atomic(args.json, {"comparisons": results})
    return 0


def check_run_arguments(args: argparse.Namespace, suite: TaskSuite, methods: Sequence[MethodSpec]) -> TaskSuite:
    """The checks ``vfmpc eval`` and ``vfmpc demo`` share: ``--repeats``, ``--limit`` (the
    suite cut to its first tasks, which is returned) and, when a method uses the model,
    ``--backend``/``--device``. A bad value is a ``ValueError`` naming the option."""
    suite = first_tasks(suite, args.repeats, args.limit)
    if any(m.kind == "visual_mpc" for m in methods):
        check_model_arguments(args)
    return suite


def run(args: argparse.Namespace) -> int:
    from vfmpc.eval.report import format_report

    if args.report and args.compare:
        print("vfmpc eval: error: --report and --compare cannot be combined", file=sys.stderr)
        return 2
    if args.plot and (args.compare or not args.plot.lower().endswith(".png")):
        raise InputError(f"--plot {args.plot}: expected a .png path, for an evaluation or --report")
    if not args.compare and (args.compare_methods is not None or args.resamples is not None):
        print("vfmpc eval: error: --compare-methods and --resamples only apply with --compare", file=sys.stderr)
        return 2
    if args.report:
        return _report_only(args)
    if args.compare:
        return _compare_only(args)
    try:
        suite = load_tasks(args.tasks)
        config = EvalConfig(cost=args.cost, goal_sigma=args.goal_sigma, tracker=args.tracker,
                            track_size=args.track_size, steps=args.steps)
        methods = parse_methods(args.methods, config)
        suite = check_run_arguments(args, suite, methods)
    except ValueError as exc:
        print(f"vfmpc eval: error: {one_line(exc)}", file=sys.stderr)
        return 2
    summary = evaluate_suite(
        suite,
        methods,
        args.checkpoint,
        repeats=args.repeats,
        seed=args.seed,
        config=config,
        gif_dir=args.gif,
        json_path=args.json,
        resume=not args.no_resume,
        progress=not args.quiet,
        backend=args.backend,
        device=args.device,
    )
    print(format_report(summary))
    if args.json:
        print(f"results: {args.json}")
    if args.gif:
        print(f"GIFs: {args.gif}/<method>/<task>_r<repeat>.gif")
    if args.plot:
        _write_plot(args.plot, summary)
    return 0
