"""Every picture vfmpc draws: GIFs of episodes with designated/goal markers, the chosen plan's
predicted frames and the designated-pixel probability heatmap; contact sheets; the plot of
the distance to the goal per step; and the helpers the other pictures are made of (scaling,
labels, grey panels, atomic PNG/GIF writes).

Marker colours: red = designated pixel (ground truth), green = its goal, yellow ring = the
optical-flow track; every episode frame carries a caption (method, task, step, distance to
the goal) and this legend. Pixels are (row, col) at the task resolution, centres on integers.
GIFs play at ``fps`` frames per second (imageio's pillow writer takes milliseconds).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import io
from typing import Mapping

import cv2
import numpy as np

from vfmpc.files import atomic_write

__all__ = ["draw_markers", "heatmap", "zoomed_heatmap", "episode_frames", "plan_panels", "write_episode_gif", "contact_sheet",
           "write_gif", "write_png", "encode_gif", "upscale", "enlarge", "to_uint8", "grey_to_rgb", "label", "row_label",
           "stack_rows", "caption_bar", "legend_bar", "step_caption", "distance_bands", "distance_plot"]

RED = (230, 30, 30)
GREEN = (40, 210, 60)
YELLOW = (250, 220, 40)
_SUBPIXEL_BITS = 4  # cv2 drawing with fractional coordinates
_TEXT = (235, 235, 235)
_BAR = 24  # grey level of the title, caption and legend bars
# Narrower episode frames (a method without plan panels) are padded to this width so that the
# caption and the legend fit.
MIN_FRAME_WIDTH = 288


def to_uint8(image: np.ndarray) -> np.ndarray:
    """An image in [0, 1] (any float array) as uint8, rounded; uint8 input is returned as is."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.clip(np.asarray(image, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def grey_to_rgb(values: np.ndarray) -> np.ndarray:
    """A [h, w] map in [0, 1] (a kernel mask, say) as a grey uint8 RGB panel."""
    return np.repeat(to_uint8(values)[:, :, None], 3, axis=2)


def enlarge(image: np.ndarray, factor: int) -> np.ndarray:
    """Each pixel as a ``factor`` x ``factor`` block (nearest neighbour, any aspect ratio)."""
    return np.repeat(np.repeat(np.asarray(image), factor, axis=0), factor, axis=1)


def upscale(image: np.ndarray, size: int) -> np.ndarray:
    """A square RGB image (uint8, or float in [0, 1]) resized to ``size`` x ``size`` uint8."""
    image = to_uint8(image)
    if image.shape[0] == size:
        return image.copy()
    # Nearest neighbour keeps 64x64 pixels crisp when enlarged; area averaging avoids
    # aliasing when a large render is shrunk.
    method = cv2.INTER_NEAREST if size > image.shape[0] else cv2.INTER_AREA
    return cv2.resize(image, (size, size), interpolation=method)


def _to_panel(pixels: np.ndarray, image_size: int, panel: int) -> np.ndarray:
    return (np.asarray(pixels, np.float64) + 0.5) * (panel / image_size) - 0.5


def draw_markers(
    image: np.ndarray,
    image_size: int,
    truth: np.ndarray | None = None,
    goals: np.ndarray | None = None,
    tracked: np.ndarray | None = None,
) -> np.ndarray:
    """Markers on a (possibly upscaled) RGB frame; pixels are given at ``image_size``."""
    out = np.ascontiguousarray(image.copy())
    panel = out.shape[0]
    radius = max(2, panel // 48)
    scale = 1 << _SUBPIXEL_BITS

    def point(p: np.ndarray) -> tuple[int, int]:
        row, col = _to_panel(p, image_size, panel)
        return int(round(col * scale)), int(round(row * scale))

    if goals is not None:
        for g in np.asarray(goals).reshape(-1, 2):
            c = point(g)
            cv2.drawMarker(out, (c[0] // scale, c[1] // scale), GREEN, cv2.MARKER_CROSS, 3 * radius, 2)
            cv2.circle(out, c, radius * scale, GREEN, 1, cv2.LINE_AA, _SUBPIXEL_BITS)
    if tracked is not None:
        for p in np.asarray(tracked).reshape(-1, 2):
            cv2.circle(out, point(p), int(1.8 * radius * scale), YELLOW, 1, cv2.LINE_AA, _SUBPIXEL_BITS)
    if truth is not None:
        for p in np.asarray(truth).reshape(-1, 2):
            cv2.circle(out, point(p), radius * scale, RED, -1, cv2.LINE_AA, _SUBPIXEL_BITS)
    return out


def heatmap(probability: np.ndarray, size: int, background: np.ndarray | None = None) -> np.ndarray:
    """A ``[P, h, w]`` (or ``[h, w]``) probability map as an RGB panel (inferno colours,
    scaled to its maximum), blended over ``background`` when given."""
    prob = np.asarray(probability, np.float64)
    if prob.ndim == 3:
        prob = prob.sum(axis=0)
    peak = float(prob.max())
    norm = prob / peak if peak > 0 else prob
    grey = np.clip(np.sqrt(norm) * 255.0, 0, 255).astype(np.uint8)  # sqrt: the tails stay visible
    colours = cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
    colours = upscale(colours, size)
    if background is None:
        return colours
    back = upscale(background, size).astype(np.float32)
    alpha = cv2.resize(np.sqrt(norm).astype(np.float32), (size, size), interpolation=cv2.INTER_NEAREST)
    alpha = (0.15 + 0.85 * alpha)[..., None]
    return np.clip(alpha * colours + (1 - alpha) * back * 0.6, 0, 255).astype(np.uint8)


def zoomed_heatmap(
    probability: np.ndarray,
    background: np.ndarray,
    image_size: int,
    pixels: np.ndarray,
    goals: np.ndarray | None,
    panel: int,
    half: int = 10,
) -> np.ndarray:
    """The designated-pixel distribution over a ``2*half``-pixel window around the pixels and
    their goals (the mass of a 64x64 map sits in a few pixels), with the plan's start pixels
    (red) and goals (green)."""
    points = np.asarray(pixels, np.float64).reshape(-1, 2)
    if goals is not None:
        points = np.vstack([points, np.asarray(goals, np.float64).reshape(-1, 2)])
    centre = np.clip(np.round(points.mean(0)).astype(int), half, image_size - half)
    r0, c0 = centre - half
    window = (slice(r0, r0 + 2 * half), slice(c0, c0 + 2 * half))
    prob = np.asarray(probability)
    prob = prob[:, window[0], window[1]] if prob.ndim == 3 else prob[window]
    back = np.asarray(background)[window[0], window[1]]
    image = heatmap(prob, panel, back)
    offset = np.array([r0, c0], np.float64)
    return draw_markers(
        image, 2 * half, truth=np.asarray(pixels) - offset, goals=None if goals is None else np.asarray(goals) - offset
    )


def label(panel: np.ndarray, text: str) -> np.ndarray:
    """``panel`` with a dark title bar holding ``text`` above it."""
    bar = np.full((16, panel.shape[1], 3), 24, np.uint8)
    cv2.putText(bar, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (235, 235, 235), 1, cv2.LINE_AA)
    return np.vstack([bar, panel])


def _fit_text(text: str, width: int, scale: float = 0.4, smallest: float = 0.3) -> tuple[str, float]:
    """``text`` and a font scale at which it fits ``width`` pixels: smaller type first, then
    the end cut off ("..")."""
    def size(t: str, s: float) -> int:
        return cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, s, 1)[0][0]

    while scale > smallest and size(text, scale) > width:
        scale = round(scale - 0.02, 2)
    while len(text) > 3 and size(text, scale) > width:
        text = text[:-3] + ".."
    return text, scale


def caption_bar(width: int, lines: Sequence[str]) -> np.ndarray:
    """A dark bar ``width`` pixels wide with one line of text per entry of ``lines``."""
    bar = np.full((6 + 14 * len(lines), width, 3), _BAR, np.uint8)
    for i, line in enumerate(lines):
        text, scale = _fit_text(line, width - 6)
        cv2.putText(bar, text, (3, 15 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, scale, _TEXT, 1, cv2.LINE_AA)
    return bar


def legend_bar(width: int) -> np.ndarray:
    """The markers' key, drawn with the markers themselves: pixel (truth), flow track, goal."""
    bar = np.full((18, width, 3), _BAR, np.uint8)
    x = 8
    for name in ("pixel (truth)", "flow track", "goal"):
        centre = (x, 9)
        if name == "goal":
            cv2.drawMarker(bar, centre, GREEN, cv2.MARKER_CROSS, 9, 2)
            cv2.circle(bar, centre, 3, GREEN, 1, cv2.LINE_AA)
        elif name == "flow track":
            cv2.circle(bar, centre, 5, YELLOW, 1, cv2.LINE_AA)
        else:
            cv2.circle(bar, centre, 3, RED, -1, cv2.LINE_AA)
        cv2.putText(bar, name, (x + 9, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.35, _TEXT, 1, cv2.LINE_AA)
        x += 18 + cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)[0][0] + 12
    return bar


def step_caption(method: str, task: str, step: int, steps: int, distance: float | None) -> list[str]:
    """The caption lines of an episode frame: who and where, then the step and the mean
    distance of the designated pixels (ground truth) to their goals."""
    where = "  ".join(s for s in (method, task) if s)
    when = f"step {step}/{steps}" + (f"   distance to goal {distance:.2f} px" if distance is not None else "")
    return [where, when] if where else [when]


def episode_frames(trace: Any, image_size: int, goals: np.ndarray | None = None, panel: int = 128,
                   method: str = "", task: str = "") -> list[np.ndarray]:
    """The GIF frames of an ``EpisodeTrace``: camera with markers, and for planning methods
    the chosen plan's predicted frames and the heatmap of where the plan sends the pixels;
    above them the caption (``method``, ``task``, step, distance to the goal), below the
    legend of the markers."""
    plans = {p.step: p for p in getattr(trace, "plans", [])}
    horizon = max((len(p.predicted_images) for p in plans.values() if p.predicted_images is not None), default=0)
    has_heat = any(p.probability is not None for p in plans.values())
    steps = len(trace.frames) - 1
    frames = []
    for t, frame in enumerate(trace.frames):
        camera = draw_markers(upscale(frame, panel), image_size, trace.truth[t], goals, trace.tracked[t])
        panels = [label(camera, f"t={t}")]
        panels += plan_panels(plans.get(t), frame, image_size, goals, panel, horizon, has_heat)
        body = np.hstack(panels)
        if body.shape[1] < MIN_FRAME_WIDTH:
            pad = np.full((body.shape[0], MIN_FRAME_WIDTH - body.shape[1], 3), _BAR, np.uint8)
            body = np.hstack([body, pad])
        distance = None
        if goals is not None:
            distance = float(np.linalg.norm(np.asarray(trace.truth[t]) - np.asarray(goals), axis=1).mean())
        caption = caption_bar(body.shape[1], step_caption(method, task, t, steps, distance))
        frames.append(np.vstack([caption, body, legend_bar(body.shape[1])]))
    return frames


def plan_panels(
    plan: Any,
    frame: np.ndarray,
    image_size: int,
    goals: np.ndarray | None,
    panel: int = 128,
    horizon: int | None = None,
    heat: bool | None = None,
) -> list[np.ndarray]:
    """The labelled panels of one step's plan (a ``PlanRecord`` or None): its ``horizon``
    predicted frames with the goals, then (``heat``) the zoomed probability map of the pixels
    after H steps; black panels where the plan lacks them. ``horizon`` and ``heat`` default to
    what the plan has."""
    has_images = plan is not None and plan.predicted_images is not None
    has_map = plan is not None and plan.probability is not None
    horizon = (len(plan.predicted_images) if has_images else 0) if horizon is None else horizon
    heat = has_map if heat is None else heat
    blank = np.zeros((panel, panel, 3), np.uint8)
    panels = []
    for h in range(horizon):
        image = draw_markers(upscale(plan.predicted_images[h], panel), image_size, goals=goals) if has_images else blank
        panels.append(label(image, f"pred t+{h + 1}"))
    if heat:
        image = blank
        if has_map:
            back = plan.predicted_images[-1] if has_images else frame
            image = zoomed_heatmap(plan.probability, back, image_size, plan.pixels, goals, panel)
        panels.append(label(image, "P(pixel), t+H, zoom"))
    return panels


def row_label(text: str, height: int, width: int = 120) -> np.ndarray:
    """A white ``height`` x ``width`` tile with ``text`` in black: the name of a sheet's row."""
    tile = np.full((height, width, 3), 255, dtype=np.uint8)
    cv2.putText(tile, text, (4, height // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return tile


def stack_rows(rows: Sequence[np.ndarray], gap: int = 2) -> np.ndarray:
    """Rows of equal width one above the other, ``gap`` white pixels between them."""
    blank = np.full((gap, rows[0].shape[1], 3), 255, dtype=np.uint8)
    return np.concatenate([r for row in rows for r in (row, blank)][:-1], axis=0)


def encode_png(image: np.ndarray) -> bytes:
    """An RGB (or grey) uint8 image as PNG bytes (what the page serves and write_png writes)."""
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", np.ascontiguousarray(np.asarray(image, np.uint8)), extension=".png")


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB image as a PNG, atomically."""
    data = encode_png(image)
    with atomic_write(path) as tmp:
        Path(tmp).write_bytes(data)
    return Path(path)


def encode_gif(frames: Sequence[np.ndarray], fps: float = 4.0) -> bytes:
    """Frames as a looping GIF that shows each frame for ``1/fps`` seconds (GIFs count in
    centiseconds: 4 fps is 250 ms a frame)."""
    import imageio.v2 as imageio

    if not np.isfinite(fps) or not 0 < fps <= 50:
        raise ValueError(f"fps: expected a frame rate in (0, 50], got {fps!r}")
    out = io.BytesIO()
    # imageio's pillow writer takes the duration in milliseconds, not seconds.
    imageio.mimsave(out, [np.asarray(f, np.uint8) for f in frames], format="GIF", duration=1000.0 / fps, loop=0)
    return out.getvalue()


def write_gif(path: str | Path, frames: Sequence[np.ndarray], fps: float = 4.0) -> None:
    """Write frames as a looping GIF (``encode_gif``), atomically (temporary name, then rename)."""
    data = encode_gif(frames, fps)
    with atomic_write(path) as tmp:
        tmp.write_bytes(data)


def write_episode_gif(path: str | Path, trace: Any, image_size: int, method: str = "", task: str = "",
                      goals: np.ndarray | None = None, fps: float = 4.0) -> None:
    """An episode's GIF (``episode_frames``, captioned with ``method`` and ``task``)."""
    goals = goals if goals is not None else getattr(trace, "goals", None)
    write_gif(path, episode_frames(trace, image_size, goals, method=method, task=task), fps)


def distance_bands(curves: Sequence[Sequence[float]]) -> dict[str, np.ndarray]:
    """Per step over the episodes' distance curves (start + one value per step; episodes may
    end at different steps): the number of episodes still running, their mean, and the
    quartiles (the band holding the middle half of them)."""
    if not curves or not all(len(c) for c in curves):
        raise ValueError("curves: need at least one non-empty distance curve")
    length = max(len(c) for c in curves)
    table = np.full((len(curves), length), np.nan)
    for i, curve in enumerate(curves):
        table[i, : len(curve)] = np.asarray(curve, np.float64)
    return {"step": np.arange(length), "count": np.sum(~np.isnan(table), axis=0), "mean": np.nanmean(table, axis=0),
            "low": np.nanpercentile(table, 25, axis=0), "high": np.nanpercentile(table, 75, axis=0)}


def distance_plot(curves: Mapping[str, Sequence[Sequence[float]]], title: str = "", size: tuple[float, float] = (6.4, 3.6),
                  dpi: int = 100) -> np.ndarray:
    """A line plot (RGB uint8) of the distance of the designated pixels to their goals per
    step: for each method (key of ``curves``: its episodes' ``distance_per_step``) the mean
    over episodes, with a band from the lower to the upper quartile."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not curves:
        raise ValueError("curves: need at least one method")
    figure = Figure(figsize=size, dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    for label_text, episodes in curves.items():
        band = distance_bands(episodes)
        (line,) = axes.plot(band["step"], band["mean"], linewidth=1.8, label=f"{label_text} ({len(episodes)} episodes)")
        axes.fill_between(band["step"], band["low"], band["high"], color=line.get_color(), alpha=0.18, linewidth=0)
    axes.set_xlabel("step")
    axes.set_ylabel("distance to goal (px, truth)")
    axes.set_ylim(bottom=0)
    axes.grid(alpha=0.3)
    axes.set_title(title + ("\n" if title else "") + "mean over episodes; band: middle half (quartiles)", fontsize=9)
    axes.legend(fontsize=7, loc="best")
    figure.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def contact_sheet(images: Sequence[np.ndarray], columns: int, labels: Sequence[str] | None = None, panel: int = 128) -> np.ndarray:
    """A grid of RGB images (each upscaled to ``panel``), optionally labelled."""
    if not images:
        raise ValueError("images: need at least one image")
    tiles = [upscale(im, panel) for im in images]
    if labels is not None:
        tiles = [label(t, s) for t, s in zip(tiles, labels)]
    rows = []
    blank = np.zeros_like(tiles[0])
    for start in range(0, len(tiles), columns):
        row = tiles[start : start + columns]
        row += [blank] * (columns - len(row))
        rows.append(np.hstack(row))
    return np.vstack(rows)
