"""The method mini-language of ``vfmpc eval --methods`` and the controller factory.

Methods: ``initial``, ``random``, ``move_to_goal``, ``servo``, ``visual_mpc``, ``oracle_mpc``.
A method may carry options in brackets to compare variants in one table, e.g.
``visual_mpc[cost=distance]``, ``visual_mpc[goal_sigma=1.0;tracker=oracle]``; options:
``cost``, ``goal_sigma``, ``tracker`` and the ``CEMSchedule`` fields.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Sequence

from vfmpc.control.controller import CEMSchedule, Controller
from vfmpc.eval.episode import EvalConfig
from vfmpc.eval.tasks import Task

__all__ = ["METHODS", "MethodSpec", "parse_methods", "make_controller"]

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
