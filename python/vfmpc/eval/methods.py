"""The method mini-language of ``vfmpc eval --methods`` and the controller factory.

Methods: ``initial``, ``random``, ``move_to_goal``, ``servo``, ``visual_mpc``, ``oracle_mpc``.
A method may carry options in brackets to compare variants in one table, e.g.
``visual_mpc[cost=distance]``, ``visual_mpc[goal_sigma=1.0;tracker=oracle]``; options:
``tracker`` (``servo``, ``visual_mpc``), the ``VisualMPCOptions`` fields (``visual_mpc``)
and the ``CEMSchedule`` fields (``visual_mpc``, ``oracle_mpc``).

``parse_methods`` reads the text once into typed ``MethodSpec`` objects (a ``CEMSchedule``,
``VisualMPCOptions`` and the tracker); those dataclasses check their own values, so a bad
option is an error before anything runs, and ``make_controller`` only builds.
"""
from __future__ import annotations

import dataclasses
import re
import typing
from dataclasses import dataclass, field
from typing import Any, Sequence

from vfmpc.control.controller import CEMSchedule, Controller
from vfmpc.control.mpc import VisualMPCOptions
from vfmpc.control.tracking import check_tracker
from vfmpc.eval.episode import EvalConfig
from vfmpc.eval.tasks import Task

__all__ = ["METHODS", "MethodSpec", "parse_methods", "make_controller", "method_options"]

METHODS = ("initial", "random", "move_to_goal", "servo", "visual_mpc", "oracle_mpc")
_SCHEDULE_FIELDS = tuple(f.name for f in dataclasses.fields(CEMSchedule))
_VISUAL_FIELDS = tuple(f.name for f in dataclasses.fields(VisualMPCOptions))


def method_options(kind: str) -> tuple[str, ...]:
    """The options a method takes in brackets."""
    if kind == "visual_mpc":
        return ("tracker", *_VISUAL_FIELDS, *_SCHEDULE_FIELDS)
    if kind == "oracle_mpc":
        return _SCHEDULE_FIELDS
    if kind == "servo":
        return ("tracker",)
    return ()


@dataclass(frozen=True)
class MethodSpec:
    """A method and its typed settings; ``label`` (the spec as written) names it in the
    report. ``schedule`` is used by the CEM methods, ``visual`` by ``visual_mpc``,
    ``tracker`` (``flow``, ``flow_v1`` or ``oracle``) by the methods that track the designated pixels."""

    kind: str
    schedule: CEMSchedule = field(default_factory=CEMSchedule)
    visual: VisualMPCOptions = field(default_factory=VisualMPCOptions)
    tracker: str = "flow"
    label: str = ""

    def __post_init__(self) -> None:
        if self.kind not in METHODS:
            raise ValueError(f"methods: unknown method {self.kind!r}; choose from {', '.join(METHODS)}")
        check_tracker(self.tracker)
        if self.kind == "visual_mpc":
            self.visual.check_horizon(self.schedule.horizon)
        if not self.label:
            object.__setattr__(self, "label", self.kind)


def _format_option(value: Any) -> str:
    """An option value as the method spec writes it (lists ':'-separated)."""
    if isinstance(value, tuple):
        return ":".join(f"{v:g}" for v in value)
    return str(value)


_FIELD_TYPES = {**typing.get_type_hints(CEMSchedule), **typing.get_type_hints(VisualMPCOptions), "tracker": str}


def _parse_value(kind: str, key: str, value: str) -> Any:
    """One option's text as the type its dataclass field declares."""
    allowed = method_options(kind)
    if key not in allowed:
        raise ValueError(
            f"methods: {kind} has no option {key!r}"
            + (f" (options: {', '.join(sorted(allowed))})" if allowed else " (it takes no options)")
        )
    kind_of = _FIELD_TYPES[key]
    try:
        if kind_of is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return value.lower() in ("true", "1")
        if kind_of is int:
            return int(value)
        if kind_of is float:
            return float(value)
        if kind_of is str:
            return value
        # step_weights: one weight per horizon step, ':'-separated: 0.5:0.5:1
        return tuple(float(v) for v in value.split(":"))
    except ValueError:
        raise ValueError(f"methods: {kind}[{key}={value}]: bad value") from None


def _method_spec(kind: str, options: list[tuple[str, Any]], defaults: EvalConfig) -> MethodSpec:
    label = f"{kind}[{';'.join(f'{k}={_format_option(v)}' for k, v in options)}]" if options else kind
    given = dict(options)
    visual = {"cost": defaults.cost, "goal_sigma": defaults.goal_sigma}
    visual.update({k: v for k, v in given.items() if k in _VISUAL_FIELDS})
    try:
        return MethodSpec(
            kind,
            schedule=CEMSchedule(**{k: v for k, v in given.items() if k in _SCHEDULE_FIELDS}),
            visual=VisualMPCOptions(**visual) if kind == "visual_mpc" else VisualMPCOptions(),
            tracker=given.get("tracker", defaults.tracker),
            label=label,
        )
    except ValueError as err:
        raise ValueError(f"methods: {label}: {err}") from None


def parse_methods(text: str | Sequence[str], defaults: EvalConfig | None = None) -> list[MethodSpec]:
    """``"initial,visual_mpc[cost=distance;goal_sigma=1]"`` → method specs. ``defaults``
    gives visual MPC's cost and goal_sigma and the tracker where a spec leaves them out."""
    defaults = defaults or EvalConfig()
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
            options.append((key, _parse_value(kind, key, value)))
        specs.append(_method_spec(kind, options, defaults))
    if not specs:
        raise ValueError("methods: no method given")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"methods: duplicate method in {labels}")
    return specs


def make_controller(spec: MethodSpec, task: Task, predictor: Any, seed: int, record: bool = True) -> Controller:
    """The controller of ``spec`` for ``task``; ``record`` keeps visual MPC's plan pictures
    (predicted frames, pixel distributions) for GIFs."""
    from vfmpc.control import DoNothing, MoveToGoal, OracleMPC, RandomPolicy, Servo, VisualMPC

    if spec.kind == "initial":
        return DoNothing()
    if spec.kind == "random":
        return RandomPolicy(seed=seed)
    if spec.kind == "move_to_goal":
        return MoveToGoal()
    if spec.kind == "servo":
        return Servo()
    if spec.kind == "oracle_mpc":
        return OracleMPC(task.designated, action_dim=2, schedule=spec.schedule, seed=seed)
    if predictor is None:
        raise ValueError("checkpoint: visual_mpc needs a video prediction model")
    return VisualMPC(predictor, spec.visual, spec.schedule, seed=seed, record=record)
