"""``vfmpc eval``: closed-loop evaluation of visual MPC and the baselines on task files — the
paper's Table I, measured from the simulator's ground truth (with the optical-flow estimate
that the paper reported beside it).

Every episode of every method is also tracked by an independent DIS ``FlowTracker`` (the
"measurement" tracker), so the table shows the flow-estimated final distance and the tracking
error against ground truth for all methods, whatever the controller itself uses.

Methods: ``initial``, ``random``, ``move_to_goal``, ``servo``, ``visual_mpc``, ``oracle_mpc``.
A method may carry options in brackets to compare variants in one table, e.g.
``visual_mpc[cost=distance]``, ``visual_mpc[goal_sigma=1.0;tracker=oracle]``; options:
``cost``, ``goal_sigma``, ``tracker`` and the ``CEMSchedule`` fields.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from vfmpc.control.controller import CEMSchedule, Controller, PlanRecord
from vfmpc.control.tracking import FlowTracker, ground_truth_pixels, make_tracker
from vfmpc.eval.tasks import BUILTIN_SUITES, Task, TaskSuite, load_tasks

__all__ = [
    "METHODS",
    "MethodSpec",
    "EvalConfig",
    "parse_methods",
    "run_episode",
    "evaluate",
    "add_arguments",
    "run",
]

METHODS = ("initial", "random", "move_to_goal", "servo", "visual_mpc", "oracle_mpc")
_TRACKED = ("servo", "visual_mpc")
_INT_OPTIONS = {n for n in CEMSchedule.__dataclass_fields__ if CEMSchedule.__dataclass_fields__[n].type == "int"}
_BOOL_OPTIONS = {"tie_actions", "warm_start", "still_candidate"}
_FLOAT_OPTIONS = {"goal_sigma", "eps", "keep_elites", "action_limit", "neighbourhood"}
_METHOD_OPTIONS = {
    "visual_mpc": {"cost", "goal_sigma", "tracker", "eps", "keep_elites", "action_limit", "step_weights",
                   "neighbourhood"} | _INT_OPTIONS | _BOOL_OPTIONS,
    "oracle_mpc": {"keep_elites", "action_limit"} | _INT_OPTIONS | _BOOL_OPTIONS,
    "servo": {"tracker"},
}


@dataclass(frozen=True)
class MethodSpec:
    """A method and its options; ``label`` (the spec as written) names it in the report."""

    kind: str
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        if not self.options:
            return self.kind
        return f"{self.kind}[{';'.join(f'{k}={_format_option(v)}' for k, v in self.options)}]"


def _format_option(value: Any) -> str:
    """An option value as the method spec writes it (lists ':'-separated)."""
    if isinstance(value, tuple):
        return ":".join(f"{v:g}" for v in value)
    return str(value)


def _parse_option(kind: str, key: str, value: str) -> Any:
    allowed = _METHOD_OPTIONS.get(kind, set())
    if key not in allowed:
        raise ValueError(
            f"methods: {kind} has no option {key!r}"
            + (f" (options: {', '.join(sorted(allowed))})" if allowed else " (it takes no options)")
        )
    try:
        if key in _INT_OPTIONS:
            return int(value)
        if key in _BOOL_OPTIONS:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return value.lower() in ("true", "1")
        if key in _FLOAT_OPTIONS:
            return float(value)
        if key == "step_weights":  # one weight per horizon step, ':'-separated: 0.5:0.5:1
            return tuple(float(v) for v in value.split(":"))
    except ValueError:
        raise ValueError(f"methods: {kind}[{key}={value}]: bad value") from None
    if key == "cost" and value not in ("logprob", "distance"):
        raise ValueError(f"methods: {kind}[cost={value}]: expected logprob or distance")
    if key == "tracker" and value not in ("flow", "oracle"):
        raise ValueError(f"methods: {kind}[tracker={value}]: expected flow or oracle")
    return value


def parse_methods(text: str | Sequence[str]) -> list[MethodSpec]:
    """``"initial,visual_mpc[cost=distance;goal_sigma=1]"`` → method specs."""
    items = list(text) if not isinstance(text, str) else re.findall(r"[^,\[\]]+(?:\[[^\]]*\])?", text)
    specs: list[MethodSpec] = []
    for item in (i.strip() for i in items):
        if not item:
            continue
        match = re.fullmatch(r"([a-z_]+)(?:\[([^\]]*)\])?", item)
        if not match or match.group(1) not in METHODS:
            raise ValueError(f"methods: unknown method {item!r}; choose from {', '.join(METHODS)}")
        kind, body = match.group(1), match.group(2)
        options = []
        for pair in filter(None, (body or "").split(";")):
            if "=" not in pair:
                raise ValueError(f"methods: {item!r}: options are key=value separated by ';'")
            key, value = (s.strip() for s in pair.split("=", 1))
            options.append((key, _parse_option(kind, key, value)))
        spec = MethodSpec(kind, tuple(options))
        schedule = {k: v for k, v in options if k in CEMSchedule.__dataclass_fields__}
        if schedule:  # the schedule checks its own bounds (keep_elites=2, replan_samples=0)
            try:
                CEMSchedule(**schedule)
            except ValueError as err:
                raise ValueError(f"methods: {spec.label}: {err}") from None
        specs.append(spec)
    if not specs:
        raise ValueError("methods: no method given")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"methods: duplicate method in {labels}")
    return specs


@dataclass
class EvalConfig:
    """Settings of one evaluation (the defaults of visual MPC's options, the tracking)."""

    cost: str = "logprob"
    goal_sigma: float = 0.0
    tracker: str = "flow"
    track_size: int = 256
    gif_size: int = 192
    steps: int | None = None  # overrides every task's episode length


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def make_controller(spec: MethodSpec, task: Task, predictor: Any, config: EvalConfig, seed: int) -> Controller:
    from vfmpc.control import DoNothing, MoveToGoal, OracleMPC, RandomPolicy, Servo, VisualMPC

    options = dict(spec.options)
    schedule_fields = {k: options.pop(k) for k in list(options) if k in CEMSchedule.__dataclass_fields__}
    schedule = CEMSchedule(**schedule_fields)
    options.pop("tracker", None)
    if spec.kind == "initial":
        return DoNothing()
    if spec.kind == "random":
        return RandomPolicy(seed=seed)
    if spec.kind == "move_to_goal":
        return MoveToGoal()
    if spec.kind == "servo":
        return Servo()
    if spec.kind == "oracle_mpc":
        return OracleMPC(task.designated, action_dim=2, schedule=schedule, seed=seed)
    if spec.kind == "visual_mpc":
        if predictor is None:
            raise ValueError("checkpoint: visual_mpc needs a video prediction model")
        # Options the method spec leaves out keep VisualMPC's own defaults.
        passed = {k: options[k] for k in ("eps", "step_weights", "neighbourhood") if k in options}
        return VisualMPC(
            predictor,
            cost=options.get("cost", config.cost),
            goal_sigma=options.get("goal_sigma", config.goal_sigma),
            schedule=schedule,
            seed=seed,
            **passed,
        )
    raise ValueError(f"methods: unknown method {spec.kind!r}")


def _signed_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) that turns image vector ``a`` onto ``b`` (row, col coordinates)."""
    cross = a[1] * b[0] - a[0] * b[1]
    return float(np.degrees(np.arctan2(cross, float(a @ b))))


def _along_across(start: np.ndarray, goals: np.ndarray, final: np.ndarray) -> dict[str, list[float]]:
    """Per designated pixel, the final error split along the start-to-goal direction (+: past
    the goal) and across it (signed, px): overshoot or a sideways slide."""
    along, across = [], []
    for s, g, f in zip(start, goals, final):
        length = float(np.linalg.norm(g - s))
        if length < 1e-9:
            continue
        u = (g - s) / length
        e = f - g
        along.append(float(e @ u))
        across.append(float(e[1] * u[0] - e[0] * u[1]))
    if not along:
        return {}
    return {"final_along": along, "final_across": across}


@dataclass
class EpisodeTrace:
    """Everything recorded along one episode (kept only when GIFs are written)."""

    frames: list[np.ndarray] = field(default_factory=list)  # uint8 [gif, gif, 3]
    truth: list[np.ndarray] = field(default_factory=list)  # [P, 2] task pixels
    tracked: list[np.ndarray] = field(default_factory=list)
    plans: list[PlanRecord] = field(default_factory=list)
    goals: np.ndarray | None = None  # [P, 2]


def run_episode(
    env: Any,
    suite: TaskSuite,
    task: Task,
    spec: MethodSpec,
    controller: Controller,
    config: EvalConfig,
    trace: EpisodeTrace | None = None,
) -> dict[str, Any]:
    """One closed-loop episode; returns the per-episode record of the report."""
    size = suite.image_size
    obs, info = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, size)
    tracker_kind = dict(spec.options).get("tracker", config.tracker)
    tracker = None
    if controller.uses_tracker:
        tracker = make_tracker(tracker_kind, size, task.designated, size=config.track_size)
    measure = FlowTracker(size, size=config.track_size)
    measure.reset(env, obs, start)
    yaw0 = np.asarray(info["object_poses"], np.float64)[:, 2].copy()
    controller.reset(env, obs, start, goals, tracker)
    steps = config.steps or task.steps
    if trace is not None:
        trace.goals = goals.copy()
        trace.frames.append(env.render_camera(config.gif_size))
        trace.truth.append(start.copy())
        trace.tracked.append(start.copy())
    truth, tracked = start, start
    errors: list[float] = []
    actions: list[list[float]] = []
    distances = [float(np.linalg.norm(start - goals, axis=1).mean())]
    truncated = False
    tic = time.perf_counter()
    try:
        for _ in range(steps):
            action = controller.act(env, obs)
            actions.append([round(float(a), 6) for a in action])
            obs, _, terminated, truncated, info = env.step(action)
            truth = ground_truth_pixels(env, task.designated, size)
            tracked = measure.update(measure.capture(env, obs))
            errors.append(float(np.linalg.norm(tracked - truth, axis=1).max()))
            distances.append(float(np.linalg.norm(truth - goals, axis=1).mean()))
            if trace is not None:
                trace.frames.append(env.render_camera(config.gif_size))
                trace.truth.append(truth.copy())
                trace.tracked.append(tracked.copy())
            if terminated or truncated:
                break
    finally:
        controller.close()
    wall = time.perf_counter() - tic
    if trace is not None:
        trace.plans = list(controller.plans)
    record: dict[str, Any] = {
        "task": task.name,
        "initial": distances[0],
        "final": distances[-1],
        "final_flow": float(np.linalg.norm(tracked - goals, axis=1).mean()),
        "tracking_error_final": float(np.linalg.norm(tracked - truth, axis=1).mean()),
        "tracking_error_max": max(errors) if errors else 0.0,
        "tracking_error_per_step": errors,
        "actions": actions,
        "distance_per_step": distances,
        "steps": len(distances) - 1,
        **_along_across(start, goals, truth),
        "truncated": bool(truncated),
        "wall_s": wall,
        "timings": controller.timings,
    }
    if len(task.designated) >= 2:
        v0, vg, vt = start[1] - start[0], goals[1] - goals[0], truth[1] - truth[0]
        commanded = _signed_angle(v0, vg)
        achieved = _signed_angle(v0, vt)
        yaw = np.asarray(info["object_poses"], np.float64)[:, 2]
        obj = task.designated[0].object
        record.update(
            commanded_rotation_deg=commanded,
            achieved_rotation_deg=achieved,
            angle_error_initial_deg=abs(commanded),
            angle_error_final_deg=abs(_signed_angle(vt, vg)),
            # The commanded way: the same sign and at least 2 degrees (above tracking noise).
            right_way=bool(np.sign(achieved) == np.sign(commanded) and abs(achieved) >= 2.0),
            object_yaw_change_deg=float(np.degrees(np.angle(np.exp(1j * (yaw[obj] - yaw0[obj]))))),
        )
    return record


class CachedCameraEnv:
    """The environment with camera reads cached until the simulation changes: the
    controller's tracker and the evaluation's measurement tracker read the same frame, so it
    is rendered once."""

    def __init__(self, env: Any):
        self._env = env
        self._frames: dict[Any, np.ndarray] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def render_camera(self, size: int | None = None) -> np.ndarray:
        if size not in self._frames:
            self._frames[size] = self._env.render_camera(size)
        return self._frames[size].copy()

    def _changed(self, method: str, *args: Any, **kwargs: Any) -> Any:
        self._frames.clear()
        return getattr(self._env, method)(*args, **kwargs)

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        return self._changed("reset", *args, **kwargs)

    def step(self, action: Any) -> Any:
        return self._changed("step", action)

    def advance(self, action: Any) -> Any:
        return self._changed("advance", action)

    def set_sim_state(self, state: Any) -> None:
        self._changed("set_sim_state", state)


def _config_key(suite: TaskSuite, config: EvalConfig, checkpoint: str, seed: int) -> str:
    blob = json.dumps(
        {"suite": suite.to_dict(), "config": config.__dict__, "checkpoint": checkpoint, "seed": seed},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _load_partial(path: Path, key: str) -> dict[tuple[str, str, int], dict]:
    """Episodes finished by an earlier run of the same evaluation (resume after a kill)."""
    done: dict[tuple[str, str, int], dict] = {}
    if not path.exists():
        return done
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by the kill
        if row.get("key") == key:
            done[(row["method"], row["record"]["task"], row["record"]["repeat"])] = row["record"]
    return done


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
        raise ValueError(
            f"checkpoint: the model predicts {predictor.image_size}x{predictor.image_size} frames "
            f"but the tasks are at {suite.image_size}x{suite.image_size}"
        )
    # Build every method once before any episode runs: a bad option (a step_weights list of
    # the wrong length, a negative neighbourhood, specs not made by parse_methods) fails now,
    # not after other methods' episodes.
    for spec in methods if suite.tasks else ():
        try:
            make_controller(spec, suite.tasks[0], predictor, config, 0).close()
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
            controller = make_controller(spec, task, predictor, config, _seed(seed, ti, repeat, METHODS.index(spec.kind)))
            trace = EpisodeTrace() if gif_dir else None
            record = run_episode(env, suite, task, spec, controller, config, trace)
            record["repeat"] = repeat
            results[spec.label].append(record)
            if trace is not None:
                from vfmpc.viz import write_episode_gif

                out = Path(gif_dir) / _safe_name(spec.label) / f"{task.name}_r{repeat}.gif"
                write_episode_gif(out, trace, suite.image_size, title=f"{spec.label} {task.name}")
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


def _safe_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", label).strip("_")


def write_json_atomic(path: str | Path, data: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", default="default", help=f"task file, or a built-in suite: {', '.join(BUILTIN_SUITES)}")
    parser.add_argument(
        "--methods",
        default=",".join(METHODS),
        help="comma-separated methods (options in brackets, e.g. visual_mpc[cost=distance])",
    )
    parser.add_argument("--checkpoint", default="default", help="model checkpoint path, or 'default'")
    parser.add_argument("--repeats", type=int, default=1, help="episodes per task and method")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the results JSON here")
    parser.add_argument("--gif", default=None, help="write one GIF per episode into this folder")
    parser.add_argument("--cost", choices=("logprob", "distance"), default="logprob")
    parser.add_argument("--goal-sigma", type=float, default=0.0)
    parser.add_argument("--tracker", choices=("flow", "oracle"), default="flow")
    parser.add_argument("--track-size", type=int, default=256, help="camera resolution of the flow tracker")
    parser.add_argument("--steps", type=int, default=None, help="override every task's episode length")
    parser.add_argument("--limit", type=int, default=None, help="only the first N tasks")
    parser.add_argument("--no-resume", action="store_true", help="ignore episodes finished by an earlier run")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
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
    parser.add_argument("--resamples", type=int, default=None, help="with --compare: bootstrap resamples (default 10000)")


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
        print(f"vfmpc eval: error: {exc}", file=sys.stderr)
        return 2
    print(format_report(merged))
    if args.json:
        write_json_atomic(args.json, merged)
    return 0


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
        print(f"vfmpc eval: error: {exc}", file=sys.stderr)
        return 2
    print("\n\n".join(format_comparison(r) for r in results))
    if args.json:
        write_json_atomic(args.json, {"comparisons": results})
    return 0


def run(args: argparse.Namespace) -> int:
    from vfmpc.eval.report import format_report, summarize

    if args.report and args.compare:
        print("vfmpc eval: error: --report and --compare cannot be combined", file=sys.stderr)
        return 2
    if not args.compare and (args.compare_methods is not None or args.resamples is not None):
        print("vfmpc eval: error: --compare-methods and --resamples only apply with --compare", file=sys.stderr)
        return 2
    if args.report:
        return _report_only(args)
    if args.compare:
        return _compare_only(args)
    try:
        suite = load_tasks(args.tasks)
        methods = parse_methods(args.methods)
        if args.limit is not None:
            if args.limit < 1:
                raise ValueError(f"limit: expected >= 1, got {args.limit}")
            suite = TaskSuite(suite.name, suite.image_size, suite.tasks[: args.limit], suite.description)
        if args.steps is not None and args.steps < 1:
            raise ValueError(f"steps: expected >= 1, got {args.steps}")
        if args.goal_sigma < 0:
            raise ValueError(f"goal-sigma: expected >= 0, got {args.goal_sigma}")
        for spec in methods:
            options = dict(spec.options)
            cost, sigma = options.get("cost", args.cost), options.get("goal_sigma", args.goal_sigma)
            if spec.kind == "visual_mpc" and sigma > 0 and cost != "logprob":
                raise ValueError(f"methods: {spec.label}: goal_sigma only applies to cost=logprob")
    except ValueError as exc:
        print(f"vfmpc eval: error: {exc}", file=sys.stderr)
        return 2
    config = EvalConfig(
        cost=args.cost, goal_sigma=args.goal_sigma, tracker=args.tracker, track_size=args.track_size, steps=args.steps
    )
    predictor = None
    if any(m.kind == "visual_mpc" for m in methods):
        from vfmpc.model import load_predictor

        predictor = load_predictor(args.checkpoint)
    partial = None
    if args.json:
        partial = Path(args.json).with_suffix(".partial.jsonl")
        if args.no_resume and partial.exists():
            partial.unlink()
    results = evaluate(
        suite,
        methods,
        predictor,
        repeats=args.repeats,
        seed=args.seed,
        config=config,
        gif_dir=args.gif,
        partial_path=partial,
        checkpoint_name=str(args.checkpoint),
        progress=not args.quiet,
    )
    summary = summarize(results, suite=suite.name, config=config.__dict__, checkpoint=str(args.checkpoint))
    summary["seed"] = args.seed
    summary["repeats"] = args.repeats
    print(format_report(summary))
    if args.json:
        write_json_atomic(args.json, summary)
        if partial is not None and partial.exists():
            partial.unlink()
        print(f"results: {args.json}")
    if args.gif:
        print(f"GIFs: {args.gif}/<method>/<task>_r<repeat>.gif")
    return 0
