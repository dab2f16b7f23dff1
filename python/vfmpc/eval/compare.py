"""Paired comparison of two methods' final distances on the same suite, with bootstrap
confidence intervals (``vfmpc eval --compare A.json B.json``).

Closed-loop figures are dominated by a few tasks (a runaway push on one task can move a
100-episode mean by 0.3 px), so "is B better than A" is answered per task: the difference is
the mean over tasks of ``mean_B(task) - mean_A(task)``, which removes how hard each task is.
Two 95 % intervals come with it, from a seeded bootstrap:

- ``ci95_repeats``: the suite held fixed, the episodes of each task resampled (with
  replacement, separately for A and B): the uncertainty of the difference that comes from
  the episodes' spread on these tasks (``scipy.stats.bootstrap``, percentile interval);
- ``ci95_tasks``: the tasks resampled too, then the episodes of each drawn task (two levels):
  the uncertainty for tasks drawn like these. It is usually the wider one, and the one to
  quote when choosing a checkpoint or a setting.

A side with one episode of a task contributes no spread there (``single_episode_tasks``
counts them): right for a deterministic method such as ``servo``, an underestimate for a
planner run with ``--repeats 1``. The means are over tasks (each task weighs the same); they
equal ``--report``'s means over episodes when every task has the same number of episodes.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

__all__ = ["compare_methods", "format_comparison", "method_labels"]


def method_labels(summary: Any, name: str) -> list[str]:
    """The method labels of a results JSON; ValueError naming ``name`` if it is not one."""
    methods = summary.get("methods") if isinstance(summary, Mapping) else None
    if not isinstance(methods, Mapping):
        raise ValueError(f"{name}: not a results JSON of vfmpc eval (no 'methods')")
    return list(methods)


def _per_task_finals(summary: Mapping[str, Any], label: str, name: str) -> dict[str, np.ndarray]:
    labels = method_labels(summary, name)
    if label not in labels:
        raise ValueError(f"{name}: no method {label!r}; it has {', '.join(labels) or 'none'}")
    finals: dict[str, list[float]] = {}
    records = summary["methods"][label].get("per_task", []) if isinstance(summary["methods"][label], Mapping) else None
    if not isinstance(records, list):
        raise ValueError(f"{name}: {label}: 'per_task' is not a list of episodes")
    for i, record in enumerate(records):
        try:
            task, value = str(record["task"]), float(record["final"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{name}: {label}: per_task[{i}] has no task name or numeric 'final'") from None
        if not np.isfinite(value):
            raise ValueError(f"{name}: {label}: task {task!r} has a non-finite final distance")
        finals.setdefault(task, []).append(value)
    if not finals:
        raise ValueError(f"{name}: {label}: no episodes")
    return {task: np.asarray(values, np.float64) for task, values in finals.items()}


def _episode_interval(fa: dict[str, np.ndarray], fb: dict[str, np.ndarray], tasks: list[str], resamples: int,
                      rng: np.random.Generator) -> list[float]:
    """The percentile 95 % interval of the mean over tasks of ``mean_B - mean_A`` with the
    suite held fixed: scipy's bootstrap with one sample per (task, side), each resampled on
    its own. A side with one episode of a task has nothing to resample (scipy needs two
    observations per sample): it enters the statistic as a constant."""
    from scipy.stats import bootstrap

    samples, signs, constant = [], [], 0.0
    for task in tasks:
        for values, sign in ((fb[task], 1.0), (fa[task], -1.0)):
            if len(values) > 1:
                samples.append(values)
                signs.append(sign)
            else:
                constant += sign * float(values[0])
    if not samples:
        difference = constant / len(tasks)
        return [difference, difference]

    def statistic(*resampled: np.ndarray, axis: int = -1) -> np.ndarray:
        return (constant + sum(s * np.mean(x, axis=axis) for s, x in zip(signs, resampled))) / len(tasks)

    result = bootstrap(samples, statistic, n_resamples=resamples, confidence_level=0.95, method="percentile",
                       vectorized=True, rng=rng)
    return [float(result.confidence_interval.low), float(result.confidence_interval.high)]


def compare_methods(
    a: Mapping[str, Any],
    b: Mapping[str, Any],
    a_label: str,
    b_label: str,
    a_name: str = "A",
    b_name: str = "B",
    resamples: int = 10_000,
    seed: int = 0,
) -> dict[str, Any]:
    """Compare ``b_label`` in results ``b`` against ``a_label`` in results ``a`` (both
    summaries as ``vfmpc eval --json`` writes them). Negative differences mean B ends
    closer to the goals. Both must cover the same tasks of the same suite."""
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 100:
        raise ValueError(f"resamples: expected an integer >= 100, got {resamples!r}")
    fa = _per_task_finals(a, a_label, a_name)
    fb = _per_task_finals(b, b_label, b_name)
    if a.get("suite") != b.get("suite"):
        raise ValueError(f"{b_name}: suite {b.get('suite')!r} differs from {a_name}'s {a.get('suite')!r}")
    if set(fa) != set(fb):
        only_a, only_b = sorted(set(fa) - set(fb)), sorted(set(fb) - set(fa))
        raise ValueError(f"tasks differ: only in {a_name}: {only_a or 'none'}; only in {b_name}: {only_b or 'none'}")
    tasks = [t for t in fa]  # A's order: the suite's
    rng = np.random.default_rng(seed)
    ci_repeats = _episode_interval(fa, fb, tasks, resamples, rng)

    def resampled_means(values: np.ndarray) -> np.ndarray:
        picks = rng.integers(0, len(values), size=(resamples, len(values)))
        return values[picks].mean(axis=1)

    # Two levels, which scipy's bootstrap does not do: the tasks resampled, and within each
    # drawn task its episodes. [R, T]: per resample, each task's difference of resampled means.
    diffs = np.stack([resampled_means(fb[t]) - resampled_means(fa[t]) for t in tasks], axis=1)
    task_picks = rng.integers(0, len(tasks), size=(resamples, len(tasks)))
    over_tasks = np.take_along_axis(diffs, task_picks, axis=1).mean(axis=1)
    per_task = [
        {"task": t, "a_mean": float(fa[t].mean()), "b_mean": float(fb[t].mean()),
         "a_n": int(len(fa[t])), "b_n": int(len(fb[t])), "difference": float(fb[t].mean() - fa[t].mean())}
        for t in tasks
    ]
    difference = float(np.mean([row["difference"] for row in per_task]))
    return {
        "suite": a.get("suite"),
        "a": {"name": a_name, "method": a_label, "checkpoint": a.get("checkpoint"),
              "mean": float(np.mean([row["a_mean"] for row in per_task]))},
        "b": {"name": b_name, "method": b_label, "checkpoint": b.get("checkpoint"),
              "mean": float(np.mean([row["b_mean"] for row in per_task]))},
        "per_task": per_task,
        "difference": {
            "mean": difference,
            "ci95_repeats": ci_repeats,
            "ci95_tasks": [float(v) for v in np.percentile(over_tasks, [2.5, 97.5])],
            "resamples": resamples,
            "seed": seed,
        },
        "single_episode_tasks": {"a": sum(len(fa[t]) == 1 for t in tasks), "b": sum(len(fb[t]) == 1 for t in tasks)},
    }


def format_comparison(result: Mapping[str, Any]) -> str:
    a, b, d = result["a"], result["b"], result["difference"]
    name_a = f"A = {a['name']} {a['method']}"
    name_b = f"B = {b['name']} {b['method']}"
    rows = [[r["task"], f"{r['a_mean']:.2f}", f"{r['b_mean']:.2f}", f"{r['difference']:+.2f}",
             f"{r['a_n']} / {r['b_n']}"] for r in result["per_task"]]
    rows.append(["mean over tasks", f"{a['mean']:.2f}", f"{b['mean']:.2f}", f"{d['mean']:+.2f}", ""])
    header = ["task", "A final px", "B final px", "B - A", "episodes"]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = [f"suite {result['suite']}: {name_a}  vs  {name_b}",
             "  ".join(h.ljust(w) for h, w in zip(header, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    lo_r, hi_r = d["ci95_repeats"]
    lo_t, hi_t = d["ci95_tasks"]
    verdict = ("B is closer" if hi_t < 0 else "A is closer" if lo_t > 0
               else "no difference shown (the task interval contains 0)")
    lines.append(
        f"B - A = {d['mean']:+.2f} px (means over tasks); 95% interval, episodes resampled: [{lo_r:+.2f}, {hi_r:+.2f}]; "
        f"tasks resampled too: [{lo_t:+.2f}, {hi_t:+.2f}] ({d['resamples']} bootstrap resamples, seed {d['seed']}): {verdict}"
    )
    single = result.get("single_episode_tasks", {})
    for side in ("a", "b"):
        if single.get(side):
            lines.append(f"{side.upper()} has one episode in {single[side]} of {len(result['per_task'])} tasks: its "
                         "run-to-run spread there is not in the intervals (right only for a deterministic method)")
    return "\n".join(lines)
