"""The controller interface shared by visual MPC and the baselines, and the CEM loop they
share (visual MPC scores samples with the learned model, the oracle with the simulator)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vfmpc.control.tracking import FlowTracker, PixelTracker

__all__ = ["Controller", "PlanRecord", "CEMSchedule", "CEMController", "BestSample"]


@dataclass
class PlanRecord:
    """What a planning controller chose at one step (for GIFs and the report)."""

    step: int
    actions: np.ndarray  # float32 [H, A], the executed sequence's plan
    score: float
    pixels: np.ndarray  # float64 [P, 2], where the plan started the designated pixels
    predicted_images: np.ndarray | None = None  # float32 [H, h, w, 3] in [0, 1]
    probability: np.ndarray | None = None  # float32 [P, h, w], designated pixels after H steps


class Controller:
    """One closed-loop policy. ``reset`` starts an episode; ``act`` returns the next action.

    ``pixels``/``goals`` are float64 ``[P, 2]`` (row, col) at the task resolution. Controllers
    that follow the designated pixels (``uses_tracker``) take a ``PixelTracker`` in ``reset``,
    or make the default one. ``timings`` collects one dict of seconds per planning step;
    ``plans`` one ``PlanRecord``. ``close`` (or leaving a ``with`` block) ends the episode's
    worker threads; it is optional, and the controller can be reset again afterwards.

    .. code-block:: python

        with VisualMPC.from_checkpoint("default") as mpc:
            mpc.reset(env, obs, pixels, goals)     # env may be gymnasium.make("vfmpc/Push-v0")
            for _ in range(15):
                obs, *_ = env.step(mpc.act(obs))
    """

    name = "controller"
    uses_tracker = False

    def __init__(self) -> None:
        self.timings: list[dict[str, float]] = []
        self.plans: list[PlanRecord] = []
        self.tracker: PixelTracker | None = None
        self.pixels = np.zeros((0, 2))
        self.goals = np.zeros((0, 2))
        self.t = 0
        self.env: Any = None
        self._started = False

    def reset(
        self,
        env: Any,
        obs: dict,
        pixels: np.ndarray,
        goals: np.ndarray,
        tracker: PixelTracker | None = None,
    ) -> None:
        """Start an episode in ``env`` (a ``PushEnv``, or the Gymnasium wrappers that
        ``gymnasium.make`` puts around one) at its observation ``obs``: move the designated
        ``pixels`` to their ``goals`` (float ``[P, 2]``, row, col, at the observation's
        resolution). ``tracker`` follows the pixels for a controller that uses one; without
        it, ``default_tracker`` makes one."""
        from vfmpc.sim.points import push_env

        env = push_env(env)
        pixels = np.asarray(pixels, dtype=np.float64)
        goals = np.asarray(goals, dtype=np.float64)
        if pixels.ndim != 2 or pixels.shape[1] != 2 or pixels.shape != goals.shape:
            raise ValueError(
                f"pixels/goals: expected two float [P, 2] arrays, got {pixels.shape} and {goals.shape}"
            )
        if self.uses_tracker and tracker is None:
            tracker = self.default_tracker(obs)
        self.pixels = pixels.copy()
        self.goals = goals.copy()
        self.tracker = tracker
        if tracker is not None:
            tracker.reset(env, obs, pixels)
        self.env = env
        self.timings = []
        self.plans = []
        self.t = 0
        self._started = True

    def default_tracker(self, obs: dict) -> PixelTracker:
        """The project's tracker: registration to the first frame on the camera at 256x256
        (``FlowTracker``), for pixels at the resolution of the observation ``obs``."""
        return FlowTracker(int(np.asarray(obs["image"]).shape[0]))

    def act(self, *args: Any) -> np.ndarray:
        """``act(obs)``: the next action, float32 ``[A]``, for the observation ``obs`` of the
        env given to ``reset``. (``act(env, obs)`` names the env; the evaluation's older form.)"""
        from vfmpc.sim.points import push_env

        if len(args) == 1:
            env, obs = self.env, args[0]
        elif len(args) == 2:
            env, obs = push_env(args[0]), args[1]
        else:
            raise TypeError(f"act: expected (obs) or (env, obs), got {len(args)} arguments")
        if not self._started:
            raise ValueError("act: call reset(env, obs, pixels, goals) first")
        action = np.asarray(self._act(env, obs), dtype=np.float32)
        self.t += 1
        return action

    def _act(self, env: Any, obs: dict) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        """Release worker threads; the controller may be reset and used again afterwards."""

    def __enter__(self) -> "Controller":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()


@dataclass(frozen=True)
class CEMSchedule:
    """The paper's CEM schedule: J=4, M=40, K=10 for the first plan; J=1, M=20 warm-started
    (the previous distribution shifted one step) when replanning; H=3 with tied actions; and
    vfmpc's action bound (``action_limit``, half the env's range; 1.0 is the paper's)."""

    horizon: int = 3
    first_iterations: int = 4
    first_samples: int = 40
    elites: int = 10
    replan_iterations: int = 1
    replan_samples: int = 20
    tie_actions: bool = True
    warm_start: bool = True
    keep_elites: float = 0.0  # iCEM: share of elites carried into the next round/step (0: paper)
    # Also score "hold still" (the zero action) in every step's first round, outside the CEM
    # fit; once the pixel sits on its goal, the sampled pushes can all be worse (off: paper).
    still_candidate: bool = False
    # Bound of every sampled action coordinate, a share of the env's full range [-1, 1]
    # (1.0: the full range, as the paper sampled its robot's). One full-range step moves a
    # pushed object 2-4 px at 64x64, most of a task; where the model under-predicts how far,
    # full-range plans overshoot. Half-range steps let the loop correct (the measurements:
    # docs/HISTORY.md).
    action_limit: float = 0.5

    def __post_init__(self) -> None:
        for name in ("horizon", "first_iterations", "first_samples", "elites", "replan_iterations", "replan_samples"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        if not 0.0 <= self.keep_elites <= 1.0:
            raise ValueError(f"keep_elites: expected a share in [0, 1], got {self.keep_elites!r}")
        if not (np.isfinite(self.action_limit) and 0.0 < self.action_limit <= 1.0):
            raise ValueError(f"action_limit: expected a share in (0, 1], got {self.action_limit!r}")
        if self.elites > min(self.first_samples, self.replan_samples):
            raise ValueError(
                f"elites: {self.elites} exceeds the samples per iteration "
                f"({self.first_samples} first, {self.replan_samples} replanning)"
            )


@dataclass
class BestSample:
    """The best-scored sample of one planning step, with its per-sample ``extra`` entries
    (what ``CEMController._record`` turns into the step's ``PlanRecord``)."""

    score: float = -np.inf
    actions: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


class CEMController(Controller):
    """CEM over action sequences in ``[-1, 1]^A`` with the ``CEMSchedule``; subclasses score a
    batch ``actions [M, H, A]`` in ``_score`` and return ``(scores [M], extra)``, where
    ``extra`` may hold per-sample arrays used for the plan record of the best sample."""

    def __init__(self, action_dim: int, schedule: CEMSchedule | None = None, seed: int = 0):
        super().__init__()
        from vfmpc import CEMPlanner

        self.schedule = schedule or CEMSchedule()
        self.action_dim = int(action_dim)
        self.seed = int(seed)
        s = self.schedule
        self.planner = CEMPlanner(
            action_dim=self.action_dim,
            horizon=s.horizon,
            low=[-s.action_limit] * self.action_dim,
            high=[s.action_limit] * self.action_dim,
            samples=s.first_samples,
            elites=s.elites,
            iterations=s.first_iterations,
            tie_actions=s.tie_actions,
            seed=self.seed,
            keep_elites=s.keep_elites,
        )

    def reset(self, env, obs, pixels, goals, tracker=None) -> None:
        super().reset(env, obs, pixels, goals, tracker)
        self.planner.reset()

    # Subclass hooks -----------------------------------------------------------------------
    def _begin_step(self, env: Any, obs: dict) -> None:
        """Called before sampling at every step (e.g. to capture frames)."""

    def _score(self, actions: np.ndarray, iteration: int) -> tuple[np.ndarray, dict[str, Any]]:
        raise NotImplementedError

    def _record(self, best: BestSample) -> PlanRecord:
        return PlanRecord(self.t, best.actions, best.score, self.pixels.copy())

    # The loop ---------------------------------------------------------------------------
    def _act(self, env: Any, obs: dict) -> np.ndarray:
        s = self.schedule
        start = time.perf_counter()
        self._timing = {"model_s": 0.0, "scoring_s": 0.0, "cem_s": 0.0, "flow_s": 0.0, "flow_wait_s": 0.0}
        first = self.t == 0 or not s.warm_start
        iterations = s.first_iterations if first else s.replan_iterations
        samples = s.first_samples if first else s.replan_samples
        tic = time.perf_counter()
        if self.t == 0 or not s.warm_start:
            self.planner.reset()
        else:
            self.planner.shift()
        self._timing["cem_s"] += time.perf_counter() - tic
        self._begin_step(env, obs)
        best = BestSample()
        for j in range(iterations):
            tic = time.perf_counter()
            actions = np.asarray(self.planner.ask(samples))
            asked = actions.shape[0]
            if s.still_candidate and j == 0:
                actions = np.concatenate([actions, np.zeros_like(actions[:1])])
            self._timing["cem_s"] += time.perf_counter() - tic
            scores, extra = self._score(actions, j)
            scores = np.asarray(scores, dtype=np.float64)
            tic = time.perf_counter()
            self.planner.tell(scores[:asked])  # the CEM fits its own samples only
            self._timing["cem_s"] += time.perf_counter() - tic
            # NaN ranks last, as in the planner: never the executed sample while any is finite.
            i = int(np.nanargmax(scores)) if np.isfinite(scores).any() else 0
            if scores[i] > best.score or best.actions is None:
                best = BestSample(float(scores[i]), actions[i].copy(), {k: v[i] for k, v in extra.items()})
        # The plan record (GIF material) is bookkeeping, not part of the replan time.
        self._timing["total_s"] = time.perf_counter() - start
        self.plans.append(self._record(best))
        self._timing["samples"] = float(samples)
        self._timing["iterations"] = float(iterations)
        self._timing["first"] = float(first)
        self.timings.append(self._timing)
        return best.actions[0]
