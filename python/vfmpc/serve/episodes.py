"""Episodes the server runs: the request's checks, the queue and its worker thread, and what a
running episode shows (its state, frames, plans, GIF).

One ``EpisodeRunner`` serves one model: a worker thread runs its episodes one at a time, with
at most ``queue_size`` waiting (``QueueFull`` beyond). The episode itself is the evaluation's
``run_episode``; the server watches it through what that loop already records as it goes (the
trace's frames and pixels, the controller's plans and timings) and through the environment it
is handed, which notes each action and its time. A stop ends the episode at the next
environment step, model call (between CEM iterations of ``visual_mpc``) or simulated action
(``oracle_mpc``'s rollouts), whichever comes first. Reads of a running episode come from other threads: they copy lists the
worker only appends to, so they never wait for the planner.
"""
from __future__ import annotations

import secrets
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from vfmpc.control import CEMSchedule
from vfmpc.eval.episode import CachedCameraEnv, EpisodeTrace, EvalConfig, run_episode
from vfmpc.eval.methods import METHODS, MethodSpec, make_controller, parse_methods
from vfmpc.eval.tasks import Task, TaskSuite
from vfmpc.serve.errors import BadInput, json_type, shown
from vfmpc.serve.scenes import MAX_STEPS, check_pixels

__all__ = [
    "EpisodeRequest",
    "parse_request",
    "check_controller",
    "Episode",
    "EpisodeRunner",
    "QueueFull",
    "STATUSES",
    "MAX_STEPS",
    "SCHEDULE_LIMITS",
    "PLAN_BUDGET",
]

STATUSES = ("queued", "running", "done", "failed", "stopped")
FINISHED = ("done", "failed", "stopped")
# Ceilings on the CEM schedule a request may ask for: a planning step costs about
# iterations x samples x horizon model (or simulator) steps, and one episode holds the only
# worker, so an unbounded request could keep every other visitor waiting for hours. Per option
# they allow about 3x the paper's horizon (H=3), 2.5x its iterations (J=4), 5x its samples (M=40).
SCHEDULE_LIMITS = {
    "horizon": 10,
    "first_iterations": 10,
    "replan_iterations": 10,
    "first_samples": 200,
    "replan_samples": 200,
}
# ... and on their product, iterations x samples x horizon of one planning step: 2.5x the paper's
# first plan (4 x 40 x 3 = 480). At the per-option ceilings alone a step of oracle_mpc would
# simulate 20000 actions (~40 s on one core).
PLAN_BUDGET = 1200
_FIELDS = ("scene", "pixels", "goals", "method", "steps", "options", "seed")
_OPTION_KEY = set("abcdefghijklmnopqrstuvwxyz_")


class QueueFull(RuntimeError):
    """More episodes wait than the queue holds (HTTP 429)."""


class EpisodeStopped(Exception):
    """Raised inside the episode loop at the step after a stop was asked for."""


@dataclass(frozen=True)
class EpisodeRequest:
    """A checked ``POST /api/episodes`` body (the scene is resolved on the scene thread)."""

    scene: str | Mapping[str, Any]
    pixels: np.ndarray | None
    goals: np.ndarray | None
    spec: MethodSpec
    steps: int | None
    seed: int


def _option_text(key: Any, value: Any) -> str:
    """One option in the method language of ``vfmpc eval`` (``key=value``)."""
    if not isinstance(key, str) or not key or not set(key) <= _OPTION_KEY:
        raise BadInput(f"options: {shown(key)} is not an option name")
    if isinstance(value, bool):
        return f"{key}={'true' if value else 'false'}"
    if isinstance(value, (int, float)):
        return f"{key}={value!r}"
    if isinstance(value, list) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return f"{key}={':'.join(repr(v) for v in value)}"
    if isinstance(value, str) and value and not set(value) & set(";=[],"):
        return f"{key}={value}"
    raise BadInput(f"options.{key}: expected a number, true/false, a word or a list of numbers, got {shown(value)}")


def _method_spec(method: Any, options: Any) -> MethodSpec:
    if not isinstance(method, str) or method not in METHODS:
        raise BadInput(f"method: unknown method {shown(method)}; choose from {', '.join(METHODS)}")
    if options is None:
        options = {}
    if not isinstance(options, Mapping):
        raise BadInput(f"options: expected an object of option: value (or null), got {shown(options)}")
    items = [_option_text(k, v) for k, v in options.items()]
    text = f"{method}[{';'.join(items)}]" if items else method
    try:
        (spec,) = parse_methods([text])
    except ValueError as exc:
        raise BadInput("options: " + str(exc).removeprefix("methods: ")) from None
    if spec.kind in ("visual_mpc", "oracle_mpc"):
        _check_schedule(spec.schedule)
    return spec


def _check_schedule(schedule: CEMSchedule) -> None:
    for name, ceiling in SCHEDULE_LIMITS.items():
        value = getattr(schedule, name)
        if value > ceiling:
            raise BadInput(f"options.{name}: at most {ceiling} on this server, got {value}")
    for phase in ("first", "replan"):
        iterations, samples = getattr(schedule, f"{phase}_iterations"), getattr(schedule, f"{phase}_samples")
        work = iterations * samples * schedule.horizon
        if work > PLAN_BUDGET:
            raise BadInput(
                f"options: {phase}_iterations x {phase}_samples x horizon = {iterations} x {samples} x "
                f"{schedule.horizon} = {work}, more than this server's {PLAN_BUDGET} per planning step"
            )


def _int_field(body: Mapping[str, Any], field: str, low: int, high: int) -> int | None:
    value = body.get(field)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise BadInput(f"{field}: expected an integer in [{low}, {high}], got {shown(value)}")
    return value


def parse_request(body: Any, image_size: int) -> EpisodeRequest:
    """The checks of a ``POST /api/episodes`` body that need no scene: fields, types, the
    pixels' count and bounds, the method and its options."""
    if not isinstance(body, Mapping):
        raise BadInput(f"body: expected a JSON object, got {json_type(body)}")
    unknown = sorted(set(body) - set(_FIELDS))
    if unknown:
        raise BadInput(f"{unknown[0]}: unknown field (allowed: {', '.join(_FIELDS)})")
    if "scene" not in body:
        raise BadInput("scene: missing required field")
    scene = body["scene"]
    if not isinstance(scene, (str, Mapping)):
        raise BadInput(f"scene: expected a scene name or a task dict, got {shown(scene)}")
    if "method" not in body:
        raise BadInput(f"method: missing required field (choose from {', '.join(METHODS)})")
    pixels = goals = None
    if body.get("pixels") is not None or body.get("goals") is not None:
        if body.get("pixels") is None:
            raise BadInput("pixels: missing; goals need their designated pixels")
        pixels = check_pixels(body["pixels"], "pixels", image_size)
        if body.get("goals") is None:
            raise BadInput(f"goals: missing; expected {len(pixels)} (one per designated pixel)")
        goals = check_pixels(body["goals"], "goals", image_size, count=len(pixels))
    spec = _method_spec(body["method"], body.get("options"))
    steps = _int_field(body, "steps", 1, MAX_STEPS)
    seed = _int_field(body, "seed", 0, 2**31 - 1) or 0
    return EpisodeRequest(scene, pixels, goals, spec, steps, seed)


def check_controller(spec: MethodSpec, task: Task, predictor: Any) -> None:
    """Build the method's controller once, so options that only the controller checks
    (``step_weights`` of the wrong length, ``goal_sigma`` with ``cost=distance``) are a 400."""
    try:
        make_controller(spec, task, predictor, 0, record=False).close()
    except (ValueError, TypeError) as exc:
        raise BadInput(f"options: {spec.label}: {exc}") from None


class _WatchedEnv:
    """The environment as the episode loop sees it: it notes every action and the wall time
    from frame to frame, and ends the episode at the next step once a stop is asked for.
    ``oracle_mpc`` rolls its samples out on this environment (``advance``), so there a stop
    also acts between two simulated actions of the plan being searched."""

    def __init__(self, env: Any, episode: "Episode"):
        self._env = env
        self._episode = episode
        self._last = time.perf_counter()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        out = self._env.reset(*args, **kwargs)
        self._last = time.perf_counter()
        return out

    def step(self, action: Any) -> Any:
        if self._episode.stop_requested.is_set():
            raise EpisodeStopped
        out = self._env.step(action)
        now = time.perf_counter()
        self._episode.step_s.append(now - self._last)
        self._episode.actions.append([round(float(a), 6) for a in np.asarray(action).ravel()])
        self._last = now
        return out

    def advance(self, action: Any) -> Any:
        if self._episode.stop_requested.is_set():
            raise EpisodeStopped
        return self._env.advance(action)


class _StoppablePredictor:
    """The video model as one episode's controller sees it: a stop asked for during a
    planning step ends the episode at the next model call, that is between two CEM
    iterations, instead of after the whole step's J iterations."""

    def __init__(self, predictor: Any, stop: threading.Event):
        self._predictor = predictor
        self._stop = stop

    def __getattr__(self, name: str) -> Any:
        return getattr(self._predictor, name)

    def predict_flows(self, *args: Any, **kwargs: Any) -> Any:
        if self._stop.is_set():
            raise EpisodeStopped
        return self._predictor.predict_flows(*args, **kwargs)


def _rows(arrays: list[np.ndarray]) -> list[list[list[float]]]:
    return [np.round(np.asarray(a, np.float64), 3).tolist() for a in arrays]


def _drawable(points: np.ndarray) -> np.ndarray:
    """The points that can be drawn: a tracker that lost its pixel may report NaN."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    return points[np.isfinite(points).all(axis=1)]


class Episode:
    """One episode: its task and method, its state, and what its loop has recorded so far."""

    def __init__(self, task: Task, spec: MethodSpec, seed: int, image_size: int):
        self.id = secrets.token_hex(6)
        self.task = task
        self.spec = spec
        self.seed = seed
        self.image_size = image_size
        self.status = "queued"
        self.error: str | None = None
        self.record: dict[str, Any] | None = None
        self.trace = EpisodeTrace()
        self.controller: Any = None
        self.actions: list[list[float]] = []
        self.step_s: list[float] = []
        self.stop_requested = threading.Event()

    @property
    def finished(self) -> bool:
        return self.status in FINISHED

    def frames_seen(self) -> int:
        """Frames recorded so far (the first frame and one per finished step)."""
        trace = self.trace
        return min(len(trace.frames), len(trace.truth), len(trace.tracked))

    def plans(self) -> list[Any]:
        return list(self.controller.plans) if self.controller is not None else []

    def plan_at(self, t: int) -> Any:
        return next((p for p in self.plans() if p.step == t), None)

    def state(self) -> dict[str, Any]:
        """``GET /api/episodes/{id}``: pixels are (row, col) at the task resolution."""
        n = self.frames_seen()
        trace = self.trace
        steps = max(n - 1, 0)
        truth, tracked = trace.truth[:n], trace.tracked[:n]
        goals = trace.goals
        distances = [float(np.linalg.norm(p - goals, axis=1).mean()) for p in truth] if goals is not None else []
        controller_timings = list(self.controller.timings) if self.controller is not None else []
        timings = []
        for t in range(steps):
            entry = {k: round(float(v), 6) for k, v in (controller_timings[t] if t < len(controller_timings) else {}).items()}
            entry["step_wall_s"] = round(self.step_s[t], 6)
            timings.append(entry)
        return {
            "id": self.id,
            "status": self.status,
            "scene": self.task.name,
            "method": self.spec.label,
            "steps": self.task.steps,
            "step": steps,
            "image_size": self.image_size,
            "goals": [] if goals is None else _rows([goals])[0],
            "truth": _rows(truth),
            "tracked": _rows(tracked),
            "distance_per_step": [round(d, 4) for d in distances],
            "actions": self.actions[:steps],
            "timings": timings,
            "predicted": [p.step for p in self.plans() if p.predicted_images is not None and p.step < n],
            "error": self.error,
        }

    def snapshot_trace(self) -> EpisodeTrace:
        """The trace so far as the GIF draws it (a copy that the worker no longer changes;
        non-finite pixels left out)."""
        n = self.frames_seen()
        t = self.trace
        plans = [p for p in self.plans() if p.step < n]
        truth = [_drawable(p) for p in t.truth[:n]]
        tracked = [_drawable(p) for p in t.tracked[:n]]
        return EpisodeTrace(list(t.frames[:n]), truth, tracked, plans, t.goals)

    def to_json(self) -> dict[str, Any]:
        """The download: the task, the live state and, once done, the evaluation's record."""
        return {**self.state(), "task": self.task.to_dict(), "record": self.record}


class EpisodeRunner:
    """The episodes of one model: a bounded queue and the worker thread that runs them.

    ``load_predictor()`` returns the video model (loaded once, on first use); ``keep``
    finished episodes stay readable, the oldest are forgotten beyond that."""

    def __init__(
        self,
        image_size: int,
        load_predictor: Callable[[], Any],
        queue_size: int = 4,
        keep: int = 20,
        config: EvalConfig | None = None,
    ):
        if queue_size < 1:
            raise ValueError(f"queue_size: expected >= 1, got {queue_size}")
        self.image_size = image_size
        self.queue_size = queue_size
        self.keep = keep
        # Frames at the task resolution: what the model sees and where the person clicked.
        self.config = config or EvalConfig(gif_size=image_size)
        self._load_predictor = load_predictor
        self._predictor: Any = None
        self._model_lock = threading.Lock()
        self._cond = threading.Condition()
        self._waiting: deque[Episode] = deque()
        self._episodes: OrderedDict[str, Episode] = OrderedDict()
        self._running: Episode | None = None
        self._thread: threading.Thread | None = None
        self._closing = False
        self._env: Any = None

    # -- the model ----------------------------------------------------------------------------
    def predictor(self) -> Any:
        with self._model_lock:
            if self._predictor is None:
                predictor = self._load_predictor()
                if int(predictor.image_size) != self.image_size:
                    raise ValueError(
                        f"checkpoint: the model predicts {predictor.image_size}x{predictor.image_size} "
                        f"frames but the scenes are {self.image_size}x{self.image_size}"
                    )
                self._predictor = predictor
            return self._predictor

    # -- the queue ----------------------------------------------------------------------------
    def submit(self, task: Task, spec: MethodSpec, seed: int = 0) -> Episode:
        with self._cond:
            if len(self._waiting) >= self.queue_size:
                raise QueueFull(
                    f"queue: {len(self._waiting)} episodes already wait for the model (at most "
                    f"{self.queue_size}); try again when one has run"
                )
            episode = Episode(task, spec, seed, self.image_size)
            self._episodes[episode.id] = episode
            self._waiting.append(episode)
            self._forget_old()
            self._cond.notify_all()
        return episode

    def _forget_old(self) -> None:
        finished = [e for e in self._episodes.values() if e.finished]
        for episode in finished[: max(0, len(finished) - self.keep)]:
            del self._episodes[episode.id]

    def episodes(self) -> list[Episode]:
        """The episodes kept, oldest first."""
        with self._cond:
            return list(self._episodes.values())

    def get(self, episode_id: str) -> Episode | None:
        return self._episodes.get(episode_id)

    def stop(self, episode_id: str) -> Episode | None:
        """Stop an episode: a waiting one leaves the queue at once, a running one at its next
        step; a finished one stays as it is."""
        with self._cond:
            episode = self._episodes.get(episode_id)
            if episode is None:
                return None
            episode.stop_requested.set()
            if episode.status == "queued":
                self._waiting.remove(episode)
                episode.status = "stopped"
        return episode

    def position(self, episode: Episode) -> int | None:
        """0-based place in the queue of a waiting episode."""
        with self._cond:
            return self._waiting.index(episode) if episode in self._waiting else None

    # -- the worker ---------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._closing = False
            self._thread = threading.Thread(target=self._work, name="vfmpc-episodes", daemon=True)
            self._thread.start()

    def shutdown(self, timeout: float = 30.0) -> None:
        with self._cond:
            self._closing = True
            for episode in list(self._waiting):
                episode.status = "stopped"
            self._waiting.clear()
            if self._running is not None:
                self._running.stop_requested.set()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._waiting and not self._closing:
                    self._cond.wait()
                if self._closing:
                    break
                episode = self._waiting.popleft()
                episode.status = "running"
                self._running = episode
            try:
                self._run(episode)
            finally:
                with self._cond:
                    self._running = None
        if self._env is not None:
            self._env.close()  # on this thread: it owns the camera's GL context
            self._env = None

    def _run(self, episode: Episode) -> None:
        try:
            predictor = None
            if episode.spec.kind == "visual_mpc":
                predictor = _StoppablePredictor(self.predictor(), episode.stop_requested)
            episode.controller = make_controller(episode.spec, episode.task, predictor, episode.seed)
            if self._env is None:
                from vfmpc.sim import PushEnv

                self._env = PushEnv(image_size=self.image_size)
            env = _WatchedEnv(CachedCameraEnv(self._env), episode)
            suite = TaskSuite("serve", self.image_size, (episode.task,))
            tracker = episode.spec.tracker
            record = run_episode(env, suite, episode.task, episode.controller, self.config, tracker, episode.trace)
            record["method"] = episode.spec.label
            episode.record = record
            episode.status = "done"
        except EpisodeStopped:
            episode.status = "stopped"
        except Exception as exc:  # the episode fails, the server and its worker go on
            episode.error = f"{type(exc).__name__}: {exc}"
            episode.status = "failed"


# -- pictures ---------------------------------------------------------------------------------
def frame_image(episode: Episode, t: int, scale: int) -> np.ndarray:
    """Camera frame ``t`` enlarged ``scale`` times (nearest), with the true pixel (red), the
    tracked one (yellow ring) and the goal (green), as in the GIFs."""
    from vfmpc.viz import draw_markers, upscale

    trace = episode.trace
    size = episode.image_size
    return draw_markers(upscale(trace.frames[t], size * scale), size, _drawable(trace.truth[t]), trace.goals,
                        _drawable(trace.tracked[t]))


def predicted_image(episode: Episode, t: int, panel: int) -> np.ndarray | None:
    """The plan chosen at frame ``t``: its predicted frames and the probability map of the
    pixels after H steps, as in the GIFs; None when that step made no prediction."""
    from vfmpc.viz import plan_panels

    plan = episode.plan_at(t)
    if plan is None or plan.predicted_images is None:
        return None
    panels = plan_panels(plan, episode.trace.frames[t], episode.image_size, episode.trace.goals, panel)
    return np.hstack(panels)


def gif_bytes(episode: Episode, fps: float = 4.0) -> bytes:
    """The episode so far as the evaluation's GIF."""
    from vfmpc.viz import encode_gif, episode_frames

    trace = episode.snapshot_trace()
    frames = episode_frames(trace, episode.image_size, trace.goals, method=episode.spec.label, task=episode.task.name)
    return encode_gif(frames, fps)
