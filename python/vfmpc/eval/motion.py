"""How well a video model predicts where the designated pixels go: the quantity the planner
scores, measured on closed-loop pushes rather than as image error.

PSNR rewards getting the background and the pusher right; a pushed object is a few dozen of
4,096 pixels. Here each task of a suite is rolled out with a scripted push (the ``servo``
baseline with the simulator's own pixel track, so every model is measured on the same
frames and actions), and at every step the model is given the last two frames and the next
``horizon`` executed actions. The designated pixels' one-hot distributions are pushed through
the predicted flow (``propagate_cdna``, or ``propagate_dense`` for a DNA model), and their
expected positions are compared with the simulator's projection ``horizon`` steps later:

- ``error``: mean end-point error (px) of the expected position; ``stay`` is the same for a
  model that predicts no motion at all (the copy-last baseline of pixel motion);
- ``motion_ratio``: predicted motion along the true motion over the true motion (1 is right,
  0 is "nothing moves"), and ``lateral``: the mean error across it;
- over the windows where the pixel truly moved at least ``min_motion`` px (``moving``) and
  over all windows (``all``);
- ``first_step``: *why* a CDNA model under-predicts, from its first predicted step where the
  pixel truly moved at least ``min_motion`` px in that step. At the pixel's true position after
  the step, ``still_share`` is the mask weight on transforms that move content less than
  ``STILL_PX`` (the identity channel and near-identity kernels: "this pixel is background"),
  and ``best_transform_ratio`` is the motion along the true one of the transform that moves
  most that way, over the true motion. A model whose best transform ratio is near 1 but whose
  still share is high has learnt the motion (for the pusher) but not which pixels share it.

With ``action_grid = n`` (``vfmpc model-eval --rank-actions n``) every window also holds the
outcome the planner has to choose among: ``n × n`` tied action sequences spread over the
planner's default action box, each rolled out in a clone of the simulator at that step, with
the designated pixels' true end positions. :func:`score_ranking` then scores those sequences
the way ``VisualMPC`` does (``score_cdna``/``score_dense`` with its cost and pixel
neighbourhood) and asks how good the model's choice is, over the *decisive* windows (where the
choices' true final goal distances span at least ``min_spread`` px):

- ``regret``: true goal distance of the model's best-scored sequence minus the best one's
  (px; 0 is a perfect choice; equal best scores count as a random pick among them), next to
  ``random_regret``, the mean over the grid (a model that knows nothing); ``all_tied`` counts
  the decisive windows where every sequence scored the same;
- ``spearman``: rank correlation between the model's scores and the true outcomes (1: the
  model orders every choice rightly).

This is the decision the planner makes at every step, measured without closed-loop noise. The
sequences are ``horizon`` steps long (``model-eval``: the first of ``--horizons``; the planner's
default is 3).
"""
from __future__ import annotations

import sys
from typing import Any, Sequence

import numpy as np

from vfmpc.eval.tasks import TaskSuite

__all__ = ["MotionWindow", "record_rollouts", "score_motion", "format_motion_table", "motion_sheet",
           "action_grid_sequences", "score_ranking", "format_ranking_table", "transform_motions"]

DEFAULT_HORIZON = 3
MIN_MOTION_PX = 0.5
MIN_SPREAD_PX = 0.5
STILL_PX = 0.25  # a transform moving content less than this counts as "keeps the pixel still"


class MotionWindow:
    """One scored window: two context frames and states, ``horizon`` actions, the designated
    pixels at the last context frame and ``horizon`` steps later (ground truth). With an
    action grid: the goals, the grid's sequences ``choices`` [G, H, A] and the designated
    pixels' true positions after each, ``choice_ends`` [G, P, 2]."""

    __slots__ = ("task", "step", "images", "states", "actions", "start", "end", "first", "goals", "choices",
                 "choice_ends")

    def __init__(self, task: str, step: int, images: np.ndarray, states: np.ndarray, actions: np.ndarray,
                 start: np.ndarray, end: np.ndarray, goals: np.ndarray | None = None,
                 choices: np.ndarray | None = None, choice_ends: np.ndarray | None = None,
                 first: np.ndarray | None = None) -> None:
        self.task, self.step = task, step
        self.images, self.states, self.actions = images, states, actions
        self.start, self.end = start, end
        self.first = first  # [P, 2] true pixels after the first action (None: not recorded)
        self.goals, self.choices, self.choice_ends = goals, choices, choice_ends


def action_grid_sequences(n: int, horizon: int, limit: float | None = None) -> np.ndarray:
    """``n × n`` tied action sequences [n², horizon, 2] on an even grid over
    [-limit, limit]² (default: the planner's default ``action_limit``)."""
    from vfmpc.control import CEMSchedule

    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"action_grid: expected an integer >= 2 (points per axis), got {n!r}")
    limit = CEMSchedule().action_limit if limit is None else float(limit)
    axis = np.linspace(-limit, limit, int(n), dtype=np.float32)
    grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)
    return np.repeat(grid[:, None, :], horizon, axis=1)


def record_rollouts(suite: TaskSuite, horizon: int = DEFAULT_HORIZON, steps: int | None = None,
                    env: Any = None, speed: float = 1.0, action_grid: int = 0,
                    progress: bool = False) -> list[MotionWindow]:
    """Scripted pushes on every task (servo, simulator pixel track); the scored windows.
    ``speed`` scales the servo's actions (0.5: the planner's default half-range bound).
    ``action_grid`` > 0 also rolls out that many points per axis of tied action sequences
    from every window's state (see the module docstring). An env that is not given is made
    here and closed afterwards."""
    from tqdm import tqdm

    from vfmpc.sim import PushEnv

    if not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon: expected a positive int, got {horizon!r}")
    if not (np.isfinite(speed) and 0.0 < speed <= 1.0):
        raise ValueError(f"speed: expected a share in (0, 1], got {speed!r}")
    grid = action_grid_sequences(action_grid, horizon) if action_grid else None
    size = suite.image_size
    own_env = env is None
    env = PushEnv(image_size=size) if own_env else env
    try:
        if grid is not None and env.action_space.shape != (2,):
            raise ValueError(f"action_grid: ranks planar actions; this env's actions are {env.action_space.shape}")
        tasks = tqdm(suite.tasks, desc="rollouts", unit="task", disable=not progress, file=sys.stderr)
        return [w for task in tasks for w in _task_windows(env, task, size, horizon, steps, speed, grid)]
    finally:
        if own_env:
            env.close()


def _task_windows(env: Any, task: Any, size: int, horizon: int, steps: int | None,
                  speed: float, grid: np.ndarray | None = None) -> list[MotionWindow]:
    from vfmpc.control import Servo, simulated_pixels
    from vfmpc.control.tracking import ground_truth_pixels, make_tracker

    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env, size)
    policy = Servo()
    policy.reset(env, obs, start, goals, make_tracker("oracle", size, task.designated))
    images = [np.asarray(obs["image"]).copy()]
    states = [np.asarray(obs["state"], np.float32).copy()]
    truth = [start.copy()]
    actions: list[np.ndarray] = []
    choice_ends: list[np.ndarray] = []
    total = steps or task.steps
    for k in range(total):
        if grid is not None and k <= total - horizon:  # later steps start no window
            choice_ends.append(simulated_pixels(env, task.designated, size, grid))
        action = np.asarray(policy.act(obs), np.float32) * np.float32(speed)
        obs, _, terminated, truncated, _ = env.step(action)
        actions.append(action)
        images.append(np.asarray(obs["image"]).copy())
        states.append(np.asarray(obs["state"], np.float32).copy())
        truth.append(ground_truth_pixels(env, task.designated, size))
        if terminated or truncated:
            break
    policy.close()
    # Step k has frames k-1, k as context (frame 0 repeated at k = 0, as VisualMPC does).
    windows = []
    for k in range(0, len(actions) - horizon + 1):
        ctx = [images[max(k - 1, 0)], images[k]]
        st = [states[max(k - 1, 0)], states[k]]
        extra = {} if grid is None else {"goals": goals, "choices": grid, "choice_ends": choice_ends[k]}
        windows.append(MotionWindow(task.name, k, np.stack(ctx), np.stack(st),
                                    np.stack(actions[k:k + horizon]), truth[k], truth[k + horizon],
                                    first=truth[k + 1], **extra))
    return windows


def _flows(predictor: Any, images: np.ndarray, states: np.ndarray, sequences: np.ndarray,
           start: np.ndarray) -> tuple[Any, np.ndarray]:
    """The model's flow prediction (CDNA or DNA) for ``sequences`` [M, H, A] from one context,
    and the designated pixels clipped to the image as VisualMPC clips them (a point the
    simulator projects just off the image is scored at its edge)."""
    pred = predictor.predict_flows(images, states, sequences)
    size = np.asarray(pred.images).shape[2]
    return pred, np.clip(np.asarray(start, np.float64), 0.0, size - 1.0)


def _predicted_maps(predictor: Any, window: MotionWindow) -> tuple[np.ndarray, Any]:
    """The designated pixels' distributions after the window's actions, [P, h, w], and the
    model's prediction they came from."""
    from vfmpc.control.mpc import propagate_prediction

    pred, start = _flows(predictor, window.images, window.states, window.actions[None], window.start)
    return propagate_prediction(pred, start)[0], pred


def _expected(maps: np.ndarray) -> np.ndarray:
    h, w = maps.shape[1:]
    rows, cols = np.mgrid[:h, :w]
    mass = maps.sum(axis=(1, 2))
    return np.stack([(maps * rows).sum(axis=(1, 2)) / mass, (maps * cols).sum(axis=(1, 2)) / mass], axis=1)


def transform_motions(kernels: np.ndarray) -> np.ndarray:
    """How far each mask channel's transform moves image content, [C + 1, 2] (drow, dcol) px,
    for one step's kernels [C, k, k]: channel 0 is the identity. ``apply_cdna`` and the flow
    operator pull content from ``x + d`` where a kernel has mass at offset ``d``, so content
    moves by minus the kernel's centroid offset."""
    k = kernels.shape[-1]
    offsets = np.stack(np.mgrid[:k, :k], axis=-1).reshape(-1, 2) - k // 2
    flat = np.asarray(kernels, np.float64).reshape(kernels.shape[0], -1)
    moves = -(flat @ offsets) / flat.sum(axis=1, keepdims=True)
    return np.vstack([np.zeros((1, 2)), moves])


def _first_step_rows(pred: Any, window: MotionWindow, min_motion: float) -> list[tuple[float, float, float]]:
    """(true first-step motion, still share, best transform's motion along it) per designated
    pixel that truly moved at least ``min_motion`` px in the window's first step."""
    if window.first is None or getattr(pred, "kernels", None) is None:
        return []  # a DNA model has no shared transforms to split into still and moving
    kernels, masks = pred.kernels[0, 0], pred.masks[0, 0]  # [C, k, k], [C + 1, h, w]
    moves = transform_motions(kernels)
    still = np.linalg.norm(moves, axis=1) < STILL_PX
    size = masks.shape[-1]
    rows = []
    for p in range(len(window.start)):
        true_move = window.first[p] - window.start[p]
        length = float(np.linalg.norm(true_move))
        if length < min_motion:
            continue
        r, c = np.clip(np.rint(window.first[p]).astype(int), 0, size - 1)
        weights = masks[:, r, c]
        rows.append((length, float(weights[still].sum() / weights.sum()), float((moves @ (true_move / length)).max())))
    return rows


def score_motion(predictor: Any, windows: Sequence[MotionWindow], min_motion: float = MIN_MOTION_PX,
                 progress: bool = False) -> dict[str, Any]:
    """Pixel-motion scores of ``predictor`` on ``windows`` (see the module docstring)."""
    from tqdm import tqdm
    if not windows:
        raise ValueError("windows: nothing to score (no task had enough steps for the horizon)")
    rows = []
    first_rows: list[tuple[float, float, float]] = []
    for window in tqdm(windows, desc="motion", unit="window", disable=not progress, file=sys.stderr):
        maps, pred = _predicted_maps(predictor, window)
        predicted = _expected(maps)
        first_rows += _first_step_rows(pred, window, min_motion)
        for p in range(len(window.start)):
            true_move = window.end[p] - window.start[p]
            pred_move = predicted[p] - window.start[p]
            length = float(np.linalg.norm(true_move))
            along = true_move / length if length > 1e-9 else np.zeros(2)
            across = np.array([-along[1], along[0]])
            err = pred_move - true_move
            rows.append((length, float(pred_move @ along), float(np.linalg.norm(err)), abs(float(err @ across))))
    table = np.asarray(rows)

    def summary(select: np.ndarray) -> dict[str, Any]:
        part = table[select]
        if len(part) == 0:
            return {"points": 0}
        true_total = part[:, 0].sum()
        return {
            "points": int(len(part)),  # (window, designated pixel) pairs
            "true_motion": float(part[:, 0].mean()),
            "error": float(part[:, 2].mean()),
            "stay": float(part[:, 0].mean()),  # predicting no motion errs by the motion itself
            "motion_ratio": float(part[:, 1].sum() / true_total) if true_total > 0 else None,  # JSON null
            "lateral": float(part[:, 3].mean()),
        }

    first: dict[str, Any] = {"points": len(first_rows)}
    if first_rows:
        part = np.asarray(first_rows)
        first.update(true_motion=float(part[:, 0].mean()), still_share=float(part[:, 1].mean()),
                     best_transform_ratio=float(part[:, 2].sum() / part[:, 0].sum()))
    return {"moving": summary(table[:, 0] >= min_motion), "all": summary(np.ones(len(table), bool)),
            "first_step": first, "windows": len(windows), "min_motion_px": float(min_motion),
            "horizon": int(windows[0].actions.shape[0])}


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation; 0 where either side is all ties (no order to agree with)."""
    from scipy.stats import spearmanr

    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return 0.0
    return float(spearmanr(a, b).statistic)


def score_ranking(predictor: Any, windows: Sequence[MotionWindow], cost: str = "logprob",
                  goal_sigma: float = 0.0, neighbourhood: float | None = None,
                  min_spread: float = MIN_SPREAD_PX, progress: bool = False) -> dict[str, Any]:
    """How well ``predictor`` chooses among each window's action grid when its sequences are
    scored as ``VisualMPC`` scores them (default: its default cost and neighbourhood); see
    the module docstring. Windows need ``record_rollouts(..., action_grid=n)``."""
    from tqdm import tqdm

    from vfmpc.control.mpc import DEFAULT_NEIGHBOURHOOD, neighbourhood_points, score_prediction

    if neighbourhood is None:
        neighbourhood = DEFAULT_NEIGHBOURHOOD
    graded = [w for w in windows if w.choices is not None]
    if not graded:
        raise ValueError("windows: none has an action grid (record_rollouts(..., action_grid=n))")
    rows = []
    tied = nonfinite = 0
    for w in tqdm(graded, desc="ranking", unit="window", disable=not progress, file=sys.stderr):
        true = np.linalg.norm(w.choice_ends - w.goals[None], axis=2).mean(axis=1)  # [G]
        if true.max() - true.min() < min_spread:
            continue
        pred, start = _flows(predictor, w.images, w.states, w.choices, w.start)
        points, goals, weights = neighbourhood_points(start, w.goals, neighbourhood, np.asarray(pred.images).shape[2])
        scores = score_prediction(pred, points, goals, cost=cost, goal_sigma=goal_sigma, pixel_weights=weights)
        finite = np.isfinite(scores)
        if not finite.any():
            nonfinite += 1
            continue
        # VisualMPC keeps the best finite score; several equal best scores (e.g. every sample
        # at log(eps) when no predicted mass reaches the goal) are a coin toss among them.
        top = finite & (scores == np.nanmax(scores))
        tied += int(top.all())
        best = true.min()
        rows.append((true[top].mean() - best, true.mean() - best, _spearman(scores[finite], -true[finite])))
    out: dict[str, Any] = {"windows": len(graded), "decisive": len(rows), "choices": int(graded[0].choices.shape[0]),
                           "all_tied": tied, "non_finite": nonfinite,
                           "min_spread_px": float(min_spread), "cost": cost, "goal_sigma": float(goal_sigma),
                           "neighbourhood": float(neighbourhood)}
    if rows:
        table = np.asarray(rows)
        out.update(regret=float(table[:, 0].mean()), random_regret=float(table[:, 1].mean()),
                   spearman=float(table[:, 2].mean()))
    return out


def _checkpoint_table(results: dict[str, dict[str, Any]], head: str, row: Any, empty: Any, footer: str) -> str:
    """One row per checkpoint (``row(r)``, or ``empty(r)`` where nothing was scored)."""
    lines = [head, "-" * len(head)]
    for name, r in results.items():
        label = f"{name[-40:]:<40}"
        lines.append(f"{label} {row(r)}" if not empty(r) else f"{label} {0:>7}")
    lines.append(footer)
    return "\n".join(lines)


def format_ranking_table(results: dict[str, dict[str, Any]]) -> str:
    """One row per checkpoint: the regret of its choices and their rank correlation."""
    first = next(iter(results.values()))
    return _checkpoint_table(
        results,
        f"{'checkpoint':<40} {'decisive':>8} {'regret px':>9} {'random':>7} {'spearman':>8}",
        lambda r: f"{r['decisive']:>8} {r['regret']:>9.2f} {r['random_regret']:>7.2f} {r['spearman']:>8.2f}",
        lambda r: not r.get("decisive"),
        f"{first['choices']} tied action sequences per window, scored as VisualMPC does (cost "
        f"{first['cost']}, neighbourhood {first['neighbourhood']:g} px); decisive: windows whose choices' true "
        f"goal distances span >= {first['min_spread_px']:g} px (of {first['windows']}; in {first['all_tied']} of them "
        "every sequence scored the same); regret: true goal distance of the model's choice minus the best "
        "choice's (ties: a random pick; random: the grid's mean)",
    )


def format_motion_table(results: dict[str, dict[str, Any]]) -> str:
    """One row per checkpoint: the moving windows' scores, all windows' error, and the first
    predicted step's still share and best transform ratio."""
    first = next(iter(results.values()))

    def first_step(r: dict[str, Any]) -> str:
        f = r.get("first_step", {})
        if not f.get("points"):
            return f"{'-':>6} {'-':>6}"
        return f"{f['still_share']:>6.2f} {f['best_transform_ratio']:>6.2f}"

    return _checkpoint_table(
        results,
        f"{'checkpoint':<40} {'points':>7} {'true px':>8} {'error':>6} {'stay':>6} {'ratio':>6} {'lateral':>8} "
        f"{'all: error':>10} {'stay':>6} {'still':>6} {'best':>6}",
        lambda r: (f"{r['moving']['points']:>7} {r['moving']['true_motion']:>8.2f} {r['moving']['error']:>6.2f} "
                   f"{r['moving']['stay']:>6.2f} {r['moving']['motion_ratio']:>6.2f} {r['moving']['lateral']:>8.2f} "
                   f"{r['all']['error']:>10.2f} {r['all']['stay']:>6.2f} {first_step(r)}"),
        lambda r: r["moving"].get("points", 0) == 0,
        f"{first['windows']} windows of H = {first['horizon']} steps; points: (window, designated pixel) pairs "
        f"whose true motion is >= {first['min_motion_px']:g} px; ratio: predicted motion along the true one / "
        f"true motion; still / best (first predicted step, pixels that truly moved >= {first['min_motion_px']:g} px "
        f"in it): mask weight on transforms moving content < {STILL_PX:g} px, and the best transform's motion "
        "along the true one / true motion",
    )


def motion_sheet(predictors: dict[str, Any], windows: Sequence[MotionWindow], count: int = 6,
                 panel: int = 160) -> np.ndarray:
    """A picture of the ``count`` windows with the largest true motion: per row, the last
    context frame (designated pixel red, where it truly went green), then for each predictor
    its predicted distribution (zoomed) with the same two markers."""
    from vfmpc.viz import contact_sheet, draw_markers, upscale, zoomed_heatmap

    if not windows:
        raise ValueError("windows: nothing to draw")
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count: expected a positive int, got {count!r}")
    order = sorted(windows, key=lambda w: -float(np.linalg.norm(w.end - w.start, axis=1).mean()))[:count]
    tiles, labels = [], []
    for w in order:
        frame = w.images[1]
        size = frame.shape[0]
        tiles.append(draw_markers(upscale(frame, panel), size, truth=w.start, goals=w.end))
        labels.append(f"{w.task} step {w.step}: {np.linalg.norm(w.end - w.start, axis=1).mean():.1f} px")
        for name, predictor in predictors.items():
            tiles.append(zoomed_heatmap(_predicted_maps(predictor, w)[0], frame, size, w.start, w.end, panel))
            labels.append(name[-24:])
    return contact_sheet(tiles, 1 + len(predictors), labels, panel)
