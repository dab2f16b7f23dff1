"""``vfmpc track-eval``: the tracking benchmark — how far each pixel tracker's estimate of the
designated pixels is from the simulator's ground truth along pushes, no model needed.

Every (task, push method, repeat) episode is pushed once, by a controller that never looks
at the trackers (``servo`` follows the ground truth, ``random`` draws actions, ``oracle_mpc``
plans with the simulator, ``straight`` holds one constant action drawn per episode that drives
the pusher into the object off its centre and keeps turning it, ``still`` does nothing: the
static-drift test), and its camera
frames are recorded at every resolution a tracker asks for. Every tracker then replays the
same frames from the same first-frame pixels, so trackers are compared on identical input.
``servo`` and ``still`` are deterministic: they are recorded once whatever ``--repeats``.

A step's error is the largest distance, over the task's designated points, between a
tracker's estimate and the true pixel (task resolution, 64x64 for the built-in suites). Per
tracker and push method the report gives the error at the last step (mean, median, 95th
percentile and max over episodes), the worst step of any episode, the "lost" steps (error
> 3 px), the error while the pusher (or another object) hides a point and in the three steps
after it is seen again, and the time per update (wall clock and the thread's CPU time).

Trackers are named like ``vfmpc eval``'s methods, with options in brackets:
``flow`` (the default tracker), ``flow_v1`` (the previous one), ``flow[size=128]``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from vfmpc.control.tracking import TRACKERS, ground_truth_pixels, make_tracker
from vfmpc.eval.tasks import BUILTIN_SUITES, Task, TaskSuite, first_tasks, load_tasks
from vfmpc.files import read_resume_rows

__all__ = ["PUSHES", "LOST_PX", "TrackerSpec", "Recording", "parse_trackers", "record_push",
           "replay", "summarize", "format_table", "track_eval", "add_arguments", "run"]

# (new kinds go last: a push's seed depends on its index)
PUSHES = ("servo", "random", "oracle_mpc", "still", "straight")
DETERMINISTIC_PUSHES = ("servo", "still")
LOST_PX = 3.0  # a step with a larger error has lost the point
AFTER_HIDDEN_STEPS = 3  # "after hiding": the steps in which a hidden point is seen again, and two more
_IMAGE_TRACKERS = tuple(t for t in TRACKERS if t != "oracle")


@dataclass(frozen=True)
class TrackerSpec:
    """A tracker name and its options; ``label`` (the spec as written) names it in the report."""

    kind: str
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        if not self.options:
            return self.kind
        return f"{self.kind}[{';'.join(f'{k}={v}' for k, v in self.options)}]"

    def build(self, image_size: int) -> Any:
        try:
            return make_tracker(self.kind, image_size, **dict(self.options))
        except TypeError as err:  # an option the tracker does not take
            raise ValueError(f"trackers: {self.label}: {err}") from None
        except ValueError as err:
            raise ValueError(f"trackers: {self.label}: {err}") from None


def _option_value(text: str) -> Any:
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_trackers(text: str) -> list[TrackerSpec]:
    """``"flow,flow_v1,flow[size=128]"`` → tracker specs (each checked by building it)."""
    specs = []
    for item in (i.strip() for i in re.findall(r"[^,\[\]]+(?:\[[^\]]*\])?", text)):
        if not item:
            continue
        match = re.fullmatch(r"([a-z_0-9]+)(?:\[([^\]]*)\])?", item)
        if not match or match.group(1) not in _IMAGE_TRACKERS:
            raise ValueError(f"trackers: unknown tracker {item!r}; choose from {', '.join(_IMAGE_TRACKERS)}")
        options = []
        for pair in filter(None, (match.group(2) or "").split(";")):
            if "=" not in pair:
                raise ValueError(f"trackers: {item!r}: options are key=value separated by ';'")
            key, value = (s.strip() for s in pair.split("=", 1))
            options.append((key, _option_value(value)))
        spec = TrackerSpec(match.group(1), tuple(options))
        spec.build(64)
        specs.append(spec)
    if not specs:
        raise ValueError("trackers: no tracker given")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"trackers: duplicate tracker in {labels}")
    return specs


def parse_pushes(text: str) -> list[str]:
    pushes = [p.strip() for p in text.split(",") if p.strip()]
    for p in pushes:
        if p not in PUSHES:
            raise ValueError(f"pushes: unknown push method {p!r}; choose from {', '.join(PUSHES)}")
    if not pushes:
        raise ValueError("pushes: no push method given")
    if len(set(pushes)) != len(pushes):
        raise ValueError(f"pushes: duplicate push method in {pushes}")
    return pushes


@dataclass
class Recording:
    """One pushed episode: frames at each recorded size and the ground truth."""

    task: str
    push: str
    repeat: int
    image_size: int
    frames: dict[int, np.ndarray]  # size -> uint8 [T + 1, size, size, 3]
    states: np.ndarray  # float32 [T + 1, 3]: the observation's pusher state
    truth: np.ndarray  # float64 [T + 1, P, 2]: true pixels at image_size
    hidden: np.ndarray  # bool [T + 1, P]: something else is seen at the true pixel


def push_seed(seed: int, task_index: int, repeat: int, push: str) -> int:
    """The seed of one push (a random, oracle_mpc or straight episode), from the benchmark's seed."""
    parts = [seed, task_index, repeat, PUSHES.index(push)]
    return int(np.random.SeedSequence(parts).generate_state(1)[0])


def _pusher(push: str, task: Task, seed: int) -> Any:
    from vfmpc.control import DoNothing, OracleMPC, OracleTracker, RandomPolicy, Servo, StraightPush

    if push == "servo":
        return Servo(), OracleTracker(task.designated, 64)
    if push == "random":
        return RandomPolicy(seed=seed), None
    if push == "oracle_mpc":
        return OracleMPC(task.designated, action_dim=2, seed=seed), None
    if push == "still":
        return DoNothing(), None
    if push == "straight":
        return StraightPush(task.designated[0].object, seed=seed), None
    raise ValueError(f"pushes: unknown push method {push!r}")


def _hidden(env: Any, task: Task, size: int) -> np.ndarray:
    """Per designated point: is another object (or the pusher, or nothing) seen at its pixel?"""
    seg = env.render_segmentation(size)
    pixels = ground_truth_pixels(env, task.designated, size)
    rows, cols = np.clip(np.round(pixels).astype(int), 0, size - 1).T
    return seg[rows, cols] != np.array([p.object for p in task.designated])


def record_push(env: Any, suite: TaskSuite, task: Task, push: str, repeat: int, sizes: Sequence[int],
                seed: int) -> Recording:
    """Push ``task`` with ``push`` and record what every tracker needs."""
    size = suite.image_size
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, size)
    controller, oracle = _pusher(push, task, seed)
    if oracle is not None:
        oracle.image_size = size
    controller.reset(env, obs, start, goals, oracle)
    sizes = sorted(set(sizes) | {size})
    frames: dict[int, list[np.ndarray]] = {s: [] for s in sizes}
    states, truth, hidden = [], [], []

    def snapshot(obs: dict) -> None:
        for s in sizes:
            frames[s].append(np.asarray(obs["image"]).copy() if s == size else env.render_camera(s))
        states.append(np.asarray(obs["state"], np.float32).copy())
        truth.append(ground_truth_pixels(env, task.designated, size))
        hidden.append(_hidden(env, task, max(sizes[-1], 256)))

    snapshot(obs)
    try:
        for _ in range(task.steps):
            obs, _, terminated, truncated, _ = env.step(controller.act(env, obs))
            snapshot(obs)
            if terminated or truncated:
                break
    finally:
        controller.close()
    return Recording(task.name, push, repeat, size, {s: np.stack(f) for s, f in frames.items()},
                     np.stack(states), np.stack(truth), np.stack(hidden))


class _Replay:
    """Stands in for the environment: serves a recording's frame of the current step."""

    def __init__(self, recording: Recording):
        self.recording = recording
        self.t = 0

    @property
    def unwrapped(self) -> "_Replay":
        return self

    def render_camera(self, size: int | None = None) -> np.ndarray:
        size = self.recording.image_size if size is None else int(size)
        if size not in self.recording.frames:
            raise ValueError(f"size: {size} was not recorded (recorded: {sorted(self.recording.frames)})")
        return self.recording.frames[size][self.t].copy()

    def observation(self) -> dict[str, np.ndarray]:
        return {"image": self.recording.frames[self.recording.image_size][self.t].copy(),
                "state": self.recording.states[self.t].copy()}


def replay(tracker: Any, recording: Recording) -> dict[str, Any]:
    """Track a recording from its first-frame pixels; the per-episode record."""
    import warnings

    env = _Replay(recording)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a point on the background warns; the record says so
        tracker.reset(env, env.observation(), recording.truth[0])
    errors, wall, cpu, estimates = [], [], [], []
    for t in range(1, len(recording.truth)):
        env.t = t
        frame = tracker.capture(env, env.observation())
        tic, tic_cpu = time.perf_counter(), time.thread_time()
        estimate = tracker.update(frame)
        cpu.append(1e3 * (time.thread_time() - tic_cpu))
        wall.append(1e3 * (time.perf_counter() - tic))
        errors.append(float(np.linalg.norm(np.asarray(estimate) - recording.truth[t], axis=1).max()))
        estimates.append(np.round(np.asarray(estimate, np.float64), 4).tolist())
    return {
        "task": recording.task,
        "push": recording.push,
        "repeat": recording.repeat,
        "errors": errors,
        "final": errors[-1] if errors else 0.0,
        "hidden": [bool(h) for h in recording.hidden[1:].any(axis=1)],
        "moved_px": float(np.linalg.norm(recording.truth[-1] - recording.truth[0], axis=1).max()),
        "update_ms": wall,
        "update_cpu_ms": cpu,
        "estimates": estimates,
    }


def _after_hidden(hidden: Sequence[bool]) -> list[bool]:
    """Steps in which every point is seen and one was hidden within the last few steps."""
    out, since = [], None
    for h in hidden:
        since = 0 if h else (None if since is None else since + 1)
        out.append(bool(not h and since is not None and since <= AFTER_HIDDEN_STEPS))
    return out


def _stats(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(v.max()), "n": int(v.size)}


def summarize_records(records: Sequence[dict]) -> dict[str, Any]:
    """The figures of one tracker over some episodes."""
    steps = [e for r in records for e in r["errors"]]
    hidden = [e for r in records for e, h in zip(r["errors"], r["hidden"]) if h]
    after = [e for r in records for e, a in zip(r["errors"], _after_hidden(r["hidden"])) if a]
    wall = [t for r in records for t in r["update_ms"]]
    cpu = [t for r in records for t in r["update_cpu_ms"]]
    return {
        "episodes": len(records),
        "final": _stats([r["final"] for r in records]),
        "worst_step": float(max(steps, default=float("nan"))),
        "steps": len(steps),
        "lost_steps": int(sum(e > LOST_PX for e in steps)),
        "hidden_steps": len(hidden),
        "hidden_error_max": float(max(hidden, default=float("nan"))),
        "after_hidden_error_max": float(max(after, default=float("nan"))),
        "moved_px": _stats([r["moved_px"] for r in records]),
        "update_ms": _stats(wall),
        "update_cpu_ms": _stats(cpu),
    }


def summarize(episodes: dict[str, list[dict]], pushes: Sequence[str]) -> dict[str, Any]:
    """``{tracker: {push: figures, ..., "all": figures}}``."""
    out = {}
    for label, records in episodes.items():
        per = {p: summarize_records([r for r in records if r["push"] == p]) for p in pushes}
        per["all"] = summarize_records(records)
        out[label] = per
    return out


def _px(value: float) -> str:
    """A table cell of pixels; "-" where there is no step to measure (a point still hidden at the
    last step has no steps after it is seen again)."""
    return "-" if not np.isfinite(value) else f"{value:.2f}"


def format_table(summary: dict[str, Any], suite: str = "") -> str:
    head = ["tracker", "push", "episodes", "final mean", "median", "p95", "max", "worst step",
            f"lost (>{LOST_PX:g} px)", "hidden / after", "ms/update (cpu)"]
    rows = []
    for label, per in summary.items():
        for push, m in per.items():
            if push == "all" and len(per) == 2:
                continue  # one push method: its row is the total
            f = m["final"]
            rows.append([
                label, push, str(m["episodes"]), f"{f['mean']:.3f}", f"{f['median']:.3f}", f"{f['p95']:.3f}",
                f"{f['max']:.3f}", f"{m['worst_step']:.3f}", f"{m['lost_steps']}/{m['steps']}",
                (f"{_px(m['hidden_error_max'])} / {_px(m['after_hidden_error_max'])} ({m['hidden_steps']})"
                 if m["hidden_steps"] else "-"),
                f"{m['update_ms']['mean']:.1f} ({m['update_cpu_ms']['mean']:.1f})",
            ])
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
    out = [f"tracking error (px) on {suite}" if suite else "tracking error (px)", line(head),
           "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(r) for r in rows]
    out.append("final: error at the last step over episodes (the step's error: the worst designated point); "
               f"worst step: any step of any episode; hidden / after: worst error while a point is hidden / "
               f"in the {AFTER_HIDDEN_STEPS} steps after it is seen again (hidden steps); ms/update: wall (thread CPU)")
    return "\n".join(out)


def _gif(path: Path, recording: Recording, estimates: dict[str, list[np.ndarray]]) -> None:
    import cv2

    from vfmpc.viz import draw_markers, label, upscale, write_gif

    colours = [(250, 220, 40), (40, 200, 250), (250, 120, 250), (120, 250, 120), (255, 150, 60)]
    size = max(recording.frames)
    panel = max(256, size)
    frames = []

    def rescale(v: float) -> int:
        return int(round((v + 0.5) * panel / recording.image_size - 0.5))

    for t in range(len(recording.truth)):
        image = draw_markers(upscale(recording.frames[size][t], panel), recording.image_size, truth=recording.truth[t])
        for k, (name, track) in enumerate(estimates.items()):
            colour = colours[k % len(colours)]
            for p in track[t]:
                centre = (rescale(p[1]), rescale(p[0]))
                cv2.circle(image, centre, 6 + 2 * k, colour, 1, cv2.LINE_AA)
            cv2.putText(image, name, (4, panel - 8 - 12 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
        frames.append(label(image, f"{recording.task} {recording.push} r{recording.repeat} t={t}"))
    write_gif(path, frames)


def _key(suite: TaskSuite, specs: Sequence[TrackerSpec], pushes: Sequence[str], seed: int) -> str:
    blob = json.dumps({"suite": suite.to_dict(), "trackers": [s.label for s in specs], "pushes": list(pushes),
                       "seed": seed}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def track_eval(
    suite: TaskSuite,
    specs: Sequence[TrackerSpec],
    pushes: Sequence[str] = ("servo",),
    repeats: int = 1,
    seed: int = 0,
    gif_dir: str | Path | None = None,
    partial_path: str | Path | None = None,
    progress: bool = True,
    on_recording: Callable[[Recording], None] | None = None,
) -> dict[str, list[dict]]:
    """Push every (task, push method, repeat) once and replay it to every tracker; returns the
    per-episode records per tracker label. With ``partial_path``, finished episodes are
    appended there and a rerun of the same benchmark skips them (resumable)."""
    from tqdm import tqdm

    from vfmpc.sim import PushEnv

    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    trackers = {s.label: s.build(suite.image_size) for s in specs}
    sizes = {int(getattr(t, "size", suite.image_size) or suite.image_size) for t in trackers.values()}
    key = _key(suite, specs, pushes, seed)
    partial = Path(partial_path) if partial_path else None
    done = {(row["tracker"], row["record"]["task"], row["record"]["push"], row["record"]["repeat"]): row["record"]
            for row in read_resume_rows(partial, key)}
    jobs = [(ti, t, p, r) for p in pushes for ti, t in enumerate(suite.tasks)
            for r in range(1 if p in DETERMINISTIC_PUSHES else repeats)]
    results: dict[str, list[dict]] = {label: [] for label in trackers}
    env = PushEnv(image_size=suite.image_size)
    bar = tqdm(jobs, desc="track-eval", unit="episode", disable=not progress, dynamic_ncols=True)
    try:
        for ti, task, push, repeat in bar:
            bar.set_postfix_str(f"{push} {task.name} r{repeat}")
            cached = {label: done.get((label, task.name, push, repeat)) for label in trackers}
            if all(c is not None for c in cached.values()) and not gif_dir:
                for label, record in cached.items():
                    results[label].append(record)
                continue
            recording = record_push(env, suite, task, push, repeat, sorted(sizes),
                                    push_seed(seed, ti, repeat, push))
            if on_recording is not None:
                on_recording(recording)
            tracks = {}
            for label, tracker in trackers.items():
                record = replay(tracker, recording)
                tracks[label] = [recording.truth[0]] + [np.asarray(e) for e in record["estimates"]]
                results[label].append(record)
                if partial is not None and cached[label] is None:
                    partial.parent.mkdir(parents=True, exist_ok=True)
                    with partial.open("a") as fh:
                        fh.write(json.dumps({"key": key, "tracker": label, "record": record}) + "\n")
            if gif_dir:
                _gif(Path(gif_dir) / push / f"{task.name}_r{repeat}.gif", recording, tracks)
    finally:
        bar.close()
        env.close()
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", default="track", help=f"task file, or a built-in suite: {', '.join(BUILTIN_SUITES)}")
    parser.add_argument("--trackers", default="flow,flow_v1",
                        help=f"comma-separated trackers ({', '.join(_IMAGE_TRACKERS)}), options in brackets, "
                             "e.g. flow[size=128]")
    parser.add_argument("--pushes", default="servo,random,oracle_mpc",
                        help=f"comma-separated push methods: {', '.join(PUSHES)} (still: the static-drift test; "
                             "straight: one constant action into the object, turning it)")
    parser.add_argument("--repeats", type=int, default=1, help="episodes per task and push (servo and still: 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="only the first N tasks")
    parser.add_argument("--json", default=None, help="write the results JSON here")
    parser.add_argument("--gif", default=None, help="write one GIF per episode into this folder")
    parser.add_argument("--no-resume", action="store_true", help="ignore episodes finished by an earlier run")
    parser.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from vfmpc.files import write_json_atomic

    try:
        suite = load_tasks(args.tasks)
        specs = parse_trackers(args.trackers)
        pushes = parse_pushes(args.pushes)
        suite = first_tasks(suite, args.repeats, args.limit)
    except ValueError as exc:
        print(f"vfmpc track-eval: error: {exc}", file=sys.stderr)
        return 2
    partial = None
    if args.json:
        partial = Path(args.json).with_suffix(".partial.jsonl")
        if args.no_resume and partial.exists():
            partial.unlink()
    episodes = track_eval(suite, specs, pushes, args.repeats, args.seed, gif_dir=args.gif, partial_path=partial,
                          progress=not args.quiet)
    summary = summarize(episodes, pushes)
    print(format_table(summary, suite.name))
    if args.json:
        write_json_atomic(args.json, {
            "suite": suite.name, "image_size": suite.image_size, "pushes": pushes, "repeats": args.repeats,
            "seed": args.seed, "lost_px": LOST_PX, "trackers": summary, "episodes": episodes,
        })
        if partial is not None and partial.exists():
            partial.unlink()
        print(f"results: {args.json}")
    if args.gif:
        print(f"GIFs: {args.gif}/<push>/<task>_r<repeat>.gif")
    return 0
