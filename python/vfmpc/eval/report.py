"""The evaluation report: per-method statistics (Table I), the timing breakdown, and their
text rendering."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["summarize", "summarize_timing", "merge_summaries", "format_report", "format_table", "format_timing"]

_TIMING_KEYS = ("model_s", "scoring_s", "cem_s", "flow_s", "flow_wait_s", "total_s")


def _stats(values: Sequence[float]) -> dict[str, float]:
    arr = np.asarray(values, np.float64)
    if arr.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(arr.mean()), "std": float(arr.std()), "n": int(arr.size)}


def summarize_timing(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean seconds per planning step, split into the first plan and the replans, and the
    replan wall time relative to the model forward time of the same samples."""
    rows = [t for r in records for t in r.get("timings", [])]
    out: dict[str, Any] = {}
    for phase, keep in (("first_plan", 1.0), ("replan", 0.0)):
        chosen = [t for t in rows if t.get("first", 0.0) == keep]
        if not chosen:
            continue
        phase_out: dict[str, Any] = {"count": len(chosen)}
        for key in _TIMING_KEYS:
            values = [t[key] for t in chosen if key in t]
            if values:
                phase_out[key.replace("_s", "_ms")] = 1e3 * float(np.mean(values))
        if "samples" in chosen[0]:
            phase_out["samples"] = int(chosen[0]["samples"])
            phase_out["iterations"] = int(chosen[0]["iterations"])
        if phase_out.get("model_ms", 0.0) > 0.0:
            phase_out["total_over_model"] = phase_out["total_ms"] / phase_out["model_ms"]
        out[phase] = phase_out
    return out


def summarize(
    results: Mapping[str, Sequence[Mapping[str, Any]]],
    suite: str = "",
    config: Mapping[str, Any] | None = None,
    checkpoint: str = "",
) -> dict[str, Any]:
    """The results JSON: ``{"methods": {m: {"final_distance": {"mean", "std"}, ...,
    "per_task": [...]}}, "timing": {m: {...}}}``."""
    methods: dict[str, Any] = {}
    timing: dict[str, Any] = {}
    for label, records in results.items():
        per_task = [{k: v for k, v in r.items() if k != "timings"} for r in records]
        initial = [r["initial"] for r in records]
        final = [r["final"] for r in records]
        entry: dict[str, Any] = {
            "final_distance": _stats(final),
            "final_distance_flow": _stats([r["final_flow"] for r in records]),
            "initial_distance": _stats(initial),
            "final_over_initial": float(np.mean(final) / np.mean(initial)) if records else float("nan"),
            "tracking_error_final": _stats([r["tracking_error_final"] for r in records]),
            "tracking_error_max": float(max((r["tracking_error_max"] for r in records), default=float("nan"))),
            "truncated": int(sum(bool(r.get("truncated")) for r in records)),
        }
        if records and all("final_along" in r for r in records):
            # Per episode the mean |error| over its pixels: on two-pixel tasks signed errors
            # of the two ends would cancel.
            entry["final_error_along"] = _stats([float(np.mean(np.abs(r["final_along"]))) for r in records])
            entry["final_error_across"] = _stats([float(np.mean(np.abs(r["final_across"]))) for r in records])
        rotation = [r for r in records if "angle_error_final_deg" in r]
        if rotation:
            entry["angle_error_final_deg"] = _stats([r["angle_error_final_deg"] for r in rotation])
            entry["angle_error_initial_deg"] = _stats([r["angle_error_initial_deg"] for r in rotation])
            entry["right_way"] = {"count": int(sum(r["right_way"] for r in rotation)), "of": len(rotation)}
        entry["per_task"] = per_task
        methods[label] = entry
        t = summarize_timing(records)
        if t:
            timing[label] = t
    return {"suite": suite, "checkpoint": checkpoint, "config": dict(config or {}), "methods": methods, "timing": timing}


def _pm(stats: Mapping[str, float]) -> str:
    return f"{stats['mean']:5.2f} ± {stats['std']:4.2f}"


def format_table(summary: Mapping[str, Any]) -> str:
    methods = summary["methods"]
    rotation = any("angle_error_final_deg" in m for m in methods.values())
    header = ["method", "final dist (px, truth)", "tracker estimate", "final/initial", "along / across",
              "track err (px)"]
    if rotation:
        header += ["angle err (deg)", "right way"]
    rows = []
    for label, m in methods.items():
        row = [
            label,
            _pm(m["final_distance"]),
            _pm(m["final_distance_flow"]),
            f"{m['final_over_initial']:.2f}",
            (f"{m['final_error_along']['mean']:.2f} / {m['final_error_across']['mean']:.2f}"
             if "final_error_along" in m else "-"),
            f"{m['tracking_error_final']['mean']:.2f} (max {m['tracking_error_max']:.2f})",
        ]
        if rotation:
            if "angle_error_final_deg" in m:
                row += [
                    f"{m['angle_error_final_deg']['mean']:5.1f} ± {m['angle_error_final_deg']['std']:4.1f}",
                    f"{m['right_way']['count']}/{m['right_way']['of']}",
                ]
            else:
                row += ["-", "-"]
        rows.append(row)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    first = next(iter(methods.values()), None)
    if first is not None:
        n = first["final_distance"]["n"]
        lines.append(
            f"initial distance {_pm(first['initial_distance'])} px over {n} episodes; "
            "along / across: mean |final error| along the start-to-goal line and across it; "
            "tracker estimate / track err: the independent FlowTracker's (face registration to the first frame) "
            "final distance, and its error against the ground truth at the last step (max over all steps)"
        )
    return "\n".join(lines)


def format_timing(summary: Mapping[str, Any]) -> str:
    timing = summary.get("timing", {})
    rows = []
    for label, phases in timing.items():
        for phase, t in phases.items():
            if "model_ms" not in t:
                continue
            rows.append(
                [
                    label,
                    phase,
                    f"{t.get('iterations', '-')}x{t.get('samples', '-')}",
                    f"{t['model_ms']:.1f}",
                    f"{t.get('scoring_ms', 0.0):.2f}",
                    f"{t.get('cem_ms', 0.0):.2f}",
                    f"{t.get('flow_ms', 0.0):.1f}",
                    f"{t.get('flow_wait_ms', 0.0):.2f}",
                    f"{t['total_ms']:.1f}",
                    f"{t.get('total_over_model', float('nan')):.3f}",
                ]
            )
    if not rows:
        return ""
    header = ["method", "phase", "JxM", "model", "scoring", "CEM", "flow", "flow wait", "total", "total/model"]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["per planning step (ms; flow runs beside the model, 'flow wait' is what it added)"]
    lines.append("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def format_report(summary: Mapping[str, Any]) -> str:
    title = f"suite {summary.get('suite', '')}  checkpoint {summary.get('checkpoint', '')}"
    parts = [title, format_table(summary)]
    timing = format_timing(summary)
    if timing:
        parts.append(timing)
    return "\n\n".join(parts)


def merge_summaries(summaries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One report from several results JSONs of the same suite (e.g. the baselines and the
    model's variants run separately); a method present twice keeps the later one."""
    if not summaries:
        raise ValueError("summaries: need at least one results JSON")
    suites = {s.get("suite") for s in summaries}
    if len(suites) != 1:
        raise ValueError(f"summaries: results of different suites cannot be merged: {sorted(map(str, suites))}")
    merged: dict[str, Any] = {"suite": summaries[0].get("suite"), "methods": {}, "timing": {}, "parts": []}
    for summary in summaries:
        merged["methods"].update(summary["methods"])
        merged["timing"].update(summary.get("timing", {}))
        merged["parts"].append({k: summary.get(k) for k in ("checkpoint", "config", "seed", "repeats")})
    checkpoints = sorted({str(p["checkpoint"]) for p in merged["parts"]})
    merged["checkpoint"] = ", ".join(checkpoints)
    return merged
