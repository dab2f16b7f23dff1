"""Visual MPC with a learned video prediction model (paper Algorithm 1).

At every step the controller samples ``M`` action sequences from the CEM distribution, runs the
video model once on the batch to get the CDNA flow of every sample, pushes a one-hot
distribution at each designated pixel through that flow in Rust (``vfmpc.score_cdna``) and
scores how much probability lands on the goal (``cost="logprob"``, the paper) or the expected
distance to it (``cost="distance"``). After ``J`` rounds it executes the first action of the
best sample. Between steps the designated pixels are tracked (``FlowTracker``); that runs on a
worker thread while the model evaluates the first batch (the model's predictions depend on the
images and actions, not on the pixels), as the paper overlapped flow on the CPU with the GPU.
"""
from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Sequence

import numpy as np

from vfmpc.control.controller import CEMController, CEMSchedule, PlanRecord, BestSample

__all__ = ["VisualMPC", "VisualMPCOptions", "neighbourhood_points", "score_prediction", "propagate_prediction",
           "DEFAULT_NEIGHBOURHOOD", "COSTS"]

DEFAULT_NEIGHBOURHOOD = 2.0  # px; chosen on the tune suite (see VisualMPCOptions)


def neighbourhood_points(pixels: np.ndarray, goals: np.ndarray, radius: float, image_size: int,
                         pixel_weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The points VisualMPC scores: each designated pixel and, for ``radius`` > 0, the four
    points ``radius`` px above, below, left and right of it, each against its goal shifted
    alike (5 per pixel, each weighing a fifth of the pixel's weight), clipped to the image."""
    pixels, goals = np.asarray(pixels, np.float64), np.asarray(goals, np.float64)
    if radius <= 0:
        return pixels, goals, pixel_weights
    offsets = np.array([[0.0, 0.0], [radius, 0.0], [-radius, 0.0], [0.0, radius], [0.0, -radius]])
    n = len(offsets)
    points = np.clip((pixels[:, None] + offsets).reshape(-1, 2), 0.0, image_size - 1.0)
    shifted = np.clip((goals[:, None] + offsets).reshape(-1, 2), 0.0, image_size - 1.0)
    base = pixel_weights if pixel_weights is not None else np.ones(len(pixels))
    return points, shifted, np.repeat(np.asarray(base, np.float64) / n, n)

COSTS = ("logprob", "distance")


def _is_dense(prediction: Any) -> bool:
    return getattr(prediction, "kernels", None) is None and getattr(prediction, "flows", None) is not None


def score_prediction(prediction: Any, pixels: Any, goals: Any, **options: Any) -> np.ndarray:
    """Scores ``[M]`` of ``pixels`` reaching ``goals`` through a ``predict_flows`` result:
    ``score_cdna`` on its ``kernels`` and ``masks`` (CDNA), ``score_dense`` on its ``flows``
    (DNA). ``options`` are theirs (``cost``, ``eps``, ``goal_sigma``, ``pixel_weights``,
    ``step_weights``)."""
    from vfmpc import score_cdna, score_dense

    if _is_dense(prediction):
        return np.asarray(score_dense(np.ascontiguousarray(prediction.flows), pixels, goals, **options))
    return np.asarray(score_cdna(np.ascontiguousarray(prediction.kernels), np.ascontiguousarray(prediction.masks),
                                 pixels, goals, **options))


def propagate_prediction(prediction: Any, pixels: Any) -> np.ndarray:
    """The distributions of ``pixels`` after a ``predict_flows`` result's last step, float32
    ``[M, P, h, w]`` (``propagate_cdna`` or ``propagate_dense``, as ``score_prediction``)."""
    from vfmpc import propagate_cdna, propagate_dense

    if _is_dense(prediction):
        return np.asarray(propagate_dense(np.ascontiguousarray(prediction.flows), pixels))
    return np.asarray(propagate_cdna(np.ascontiguousarray(prediction.kernels),
                                     np.ascontiguousarray(prediction.masks), pixels))


@dataclass(frozen=True)
class VisualMPCOptions:
    """How visual MPC scores a sampled plan; every check of these settings is here.

    cost: ``"logprob"`` (Σ_p log(P_p,H(g_p) + eps), the paper) or ``"distance"`` (expected
        pixel distance to the goal, Ebert et al.).
    goal_sigma: > 0 scores a Gaussian neighbourhood of the goal instead of its single pixel
        (``logprob`` only).
    eps: floor inside the logarithm.
    step_weights: one weight per horizon step, passed to ``score_cdna`` (None: the last step).
    neighbourhood: > 0 also scores the four points ``neighbourhood`` pixels above, below, left
        and right of each designated pixel, each against its goal shifted by the same offset,
        and averages the five (each designated pixel keeps its total weight). Points this close
        are taken to move with the designated pixel on its object, and the mean over a small
        patch is less exposed to one pixel's prediction error; 0 scores the designated pixels
        alone (the paper). The default 2 px was chosen on the ``tune`` suite
        (docs/HISTORY.md).
    """

    cost: str = "logprob"
    goal_sigma: float = 0.0
    eps: float = 1e-12
    step_weights: tuple[float, ...] | None = None
    neighbourhood: float = DEFAULT_NEIGHBOURHOOD

    def __post_init__(self) -> None:
        if self.cost not in COSTS:
            raise ValueError(f"cost: expected {' or '.join(COSTS)}, got {self.cost!r}")
        if not np.isfinite(self.goal_sigma) or self.goal_sigma < 0:
            raise ValueError(f"goal_sigma: expected a finite value >= 0, got {self.goal_sigma!r}")
        if self.goal_sigma > 0 and self.cost != "logprob":
            raise ValueError("goal_sigma: a Gaussian goal only applies to cost=logprob")
        if not np.isfinite(self.neighbourhood) or self.neighbourhood < 0:
            raise ValueError(f"neighbourhood: expected a finite radius >= 0 in pixels, got {self.neighbourhood!r}")
        if self.step_weights is not None:
            object.__setattr__(self, "step_weights", tuple(float(w) for w in self.step_weights))

    def check_horizon(self, horizon: int) -> None:
        """``step_weights`` must hold one weight per step of the plans scored."""
        if self.step_weights is not None and len(self.step_weights) != horizon:
            raise ValueError(
                f"step_weights: expected one weight per horizon step ({horizon}), "
                f"got shape ({len(self.step_weights)},)"
            )


class VisualMPC(CEMController):
    """Visual MPC driven by ``predictor.predict_flows`` (see ``docs/ARCHITECTURE.md``).

    Parameters
    ----------
    predictor: a ``VideoPredictor`` (or any object with ``predict_flows``, ``image_size``,
        ``action_dim``).
    options: ``VisualMPCOptions`` (cost, goal neighbourhood, step weights, pixel neighbourhood).
    schedule: ``CEMSchedule`` (the paper's J, M, K, H; actions bounded to half the range).
    pixel_weights: one weight per designated pixel, passed to ``score_cdna``.
    overlap_tracking: track on a worker thread while the model runs.
    record: keep the best plan's predicted frames and pixel distribution for GIFs.
    seed: CEM sampling seed.

    ``VisualMPC.from_checkpoint("default")`` loads the shipped model and takes every option
    by name; ``reset`` without a tracker makes the default one (``FlowTracker``).
    """

    name = "visual_mpc"
    uses_tracker = True
    # The keyword arguments of __init__ besides the predictor and the two option objects.
    _OWN_OPTIONS = ("pixel_weights", "overlap_tracking", "record", "seed")

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike[str] = "default", *, device: str | None = None,
                        **options: Any) -> "VisualMPC":
        """Visual MPC planning with the video model of ``checkpoint`` (``"default"``: the one
        shipped inside the package; else a path that ``vfmpc train`` wrote). ``options`` are
        named like the fields of ``VisualMPCOptions`` (``cost``, ``goal_sigma``, ``eps``,
        ``step_weights``, ``neighbourhood``) and ``CEMSchedule`` (``horizon``,
        ``first_samples``, ``action_limit``, ...) and like ``VisualMPC``'s own
        ``pixel_weights``, ``overlap_tracking``, ``record`` (off here: the plan pictures cost
        time) and ``seed``. ``device``: where the model runs (unset: CUDA when available)."""
        from vfmpc.model import load_predictor

        visual_fields = [f.name for f in dataclasses.fields(VisualMPCOptions)]
        schedule_fields = [f.name for f in dataclasses.fields(CEMSchedule)]
        known = (*visual_fields, *schedule_fields, *cls._OWN_OPTIONS)
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise TypeError(f"from_checkpoint: unknown option {unknown[0]!r} (options: {', '.join(known)})")
        visual = VisualMPCOptions(**{k: v for k, v in options.items() if k in visual_fields})
        schedule = CEMSchedule(**{k: v for k, v in options.items() if k in schedule_fields})
        own = {"record": False, **{k: v for k, v in options.items() if k in cls._OWN_OPTIONS}}
        return cls(load_predictor(checkpoint, device=device), visual, schedule, **own)

    def __init__(
        self,
        predictor: Any,
        options: VisualMPCOptions | None = None,
        schedule: CEMSchedule | None = None,
        pixel_weights: Sequence[float] | None = None,
        overlap_tracking: bool = True,
        record: bool = True,
        seed: int = 0,
    ):
        options = options or VisualMPCOptions()
        if not isinstance(options, VisualMPCOptions):
            raise TypeError(f"options: expected VisualMPCOptions, got {type(options).__name__}")
        if not hasattr(predictor, "predict_flows"):
            raise TypeError("predictor: expected an object with predict_flows(images, states, actions)")
        base = schedule or CEMSchedule()
        options.check_horizon(base.horizon)
        super().__init__(int(predictor.action_dim), base, seed)
        self.predictor = predictor
        self.options = options
        self.image_size = int(predictor.image_size)
        self.cost = options.cost
        self.goal_sigma = float(options.goal_sigma)
        self.eps = float(options.eps)
        self.pixel_weights = None if pixel_weights is None else np.asarray(pixel_weights, np.float64)
        self.step_weights = None if options.step_weights is None else np.asarray(options.step_weights, np.float64)
        self.neighbourhood = float(options.neighbourhood)
        self.overlap_tracking = bool(overlap_tracking)
        self.record = bool(record)
        self._pool: ThreadPoolExecutor | None = None
        self._pending: Future | None = None

    # -- episode ----------------------------------------------------------------------------
    def reset(self, env, obs, pixels, goals, tracker=None) -> None:
        super().reset(env, obs, pixels, goals, tracker)
        image = np.asarray(obs["image"])
        if image.shape[:2] != (self.image_size, self.image_size):
            raise ValueError(
                f"obs['image']: the predictor expects {self.image_size}x{self.image_size} frames, "
                f"got {image.shape[:2]}"
            )
        # Before the first action there is one frame; repeating it reads as "nothing moved",
        # which is what the model saw whenever the pusher had not moved yet.
        self._images = [image.copy(), image.copy()]
        self._states = [np.asarray(obs["state"], np.float32).copy()] * 2

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    # -- CEM hooks --------------------------------------------------------------------------
    def _begin_step(self, env: Any, obs: dict) -> None:
        if self.t > 0:
            self._images = [self._images[1], np.asarray(obs["image"]).copy()]
            self._states = [self._states[1], np.asarray(obs["state"], np.float32).copy()]
            frame = self.tracker.capture(env, obs)
            if self.overlap_tracking:
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vfmpc-track")
                self._pending = self._pool.submit(self.tracker.update, frame)
            else:
                self._set_pixels(self.tracker.update(frame))
                self._timing["flow_s"] += self.tracker.last_update_s
        self._context_images = np.stack(self._images)
        self._context_states = np.stack(self._states)

    def _set_pixels(self, pixels: np.ndarray) -> None:
        # The planner's distributions live on the image; a track that left it is clamped.
        self.pixels = np.clip(np.asarray(pixels, np.float64), 0.0, self.image_size - 1.0)

    def _score(self, actions: np.ndarray, iteration: int) -> tuple[np.ndarray, dict[str, Any]]:
        tic = time.perf_counter()
        pred = self.predictor.predict_flows(self._context_images, self._context_states, actions)
        self._timing["model_s"] += time.perf_counter() - tic
        if self._pending is not None:
            tic = time.perf_counter()
            self._set_pixels(self._pending.result())
            self._pending = None
            self._timing["flow_wait_s"] += time.perf_counter() - tic
            self._timing["flow_s"] += self.tracker.last_update_s
        tic = time.perf_counter()
        pixels, goals, pixel_weights = self._scored_points()
        scores = score_prediction(
            pred,
            pixels,
            goals,
            cost=self.cost,
            eps=self.eps,
            goal_sigma=self.goal_sigma,
            pixel_weights=pixel_weights,
            step_weights=self.step_weights,
        )
        self._timing["scoring_s"] += time.perf_counter() - tic
        extra: dict[str, Any] = {}
        if self.record:
            extra = {name: getattr(pred, name, None) for name in ("images", "kernels", "masks", "flows")}
            extra = {name: value for name, value in extra.items() if value is not None}
        return scores, extra

    def _scored_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        return neighbourhood_points(self.pixels, self.goals, self.neighbourhood, self.image_size,
                                    self.pixel_weights)

    def _record(self, best: BestSample) -> PlanRecord:
        record = PlanRecord(self.t, best.actions, best.score, self.pixels.copy())
        if self.record and best.extra:
            record.predicted_images = np.asarray(best.extra["images"], np.float32).copy()
            best_flow = SimpleNamespace(**{name: value[None] for name, value in best.extra.items() if name != "images"})
            record.probability = np.asarray(propagate_prediction(best_flow, self.pixels)[0], np.float32)
        return record
