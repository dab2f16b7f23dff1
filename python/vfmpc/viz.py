"""Every picture vfmpc draws: GIFs of episodes with designated/goal markers, the chosen plan's
predicted frames and the designated-pixel probability heatmap; contact sheets; and the
helpers the other pictures are made of (scaling, labels, grey panels, atomic PNG/GIF writes).

Marker colours: red = designated pixel (ground truth), green = its goal, yellow ring = the
optical-flow track. Pixels are (row, col) at the task resolution, centres on integers.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from vfmpc.files import atomic_write

__all__ = ["draw_markers", "heatmap", "zoomed_heatmap", "episode_frames", "plan_panels", "write_episode_gif", "contact_sheet",
           "write_gif", "write_png", "upscale", "enlarge", "to_uint8", "grey_to_rgb", "label", "row_label", "stack_rows"]

RED = (230, 30, 30)
GREEN = (40, 210, 60)
YELLOW = (250, 220, 40)
_SUBPIXEL_BITS = 4  # cv2 drawing with fractional coordinates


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


def episode_frames(trace: Any, image_size: int, goals: np.ndarray | None = None, panel: int = 128) -> list[np.ndarray]:
    """The GIF frames of an ``EpisodeTrace``: camera with markers, and for planning methods
    the chosen plan's predicted frames and the heatmap of where the plan sends the pixels."""
    plans = {p.step: p for p in getattr(trace, "plans", [])}
    horizon = max((len(p.predicted_images) for p in plans.values() if p.predicted_images is not None), default=0)
    has_heat = any(p.probability is not None for p in plans.values())
    frames = []
    for t, frame in enumerate(trace.frames):
        camera = draw_markers(upscale(frame, panel), image_size, trace.truth[t], goals, trace.tracked[t])
        panels = [label(camera, f"t={t}")]
        panels += plan_panels(plans.get(t), frame, image_size, goals, panel, horizon, has_heat)
        frames.append(np.hstack(panels))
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


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB image as a PNG, atomically."""
    import imageio.v3 as iio

    with atomic_write(path) as tmp:
        iio.imwrite(tmp, np.asarray(image, np.uint8))
    return Path(path)


def write_gif(path: str | Path, frames: Sequence[np.ndarray], fps: float = 4.0) -> None:
    """Write frames as a looping GIF, atomically (temporary name, then rename)."""
    import imageio.v2 as imageio

    with atomic_write(path) as tmp:
        imageio.mimsave(tmp, [np.asarray(f, np.uint8) for f in frames], duration=1.0 / fps, loop=0)


def write_episode_gif(path: str | Path, trace: Any, image_size: int, title: str = "", goals: np.ndarray | None = None, fps: float = 4.0) -> None:
    goals = goals if goals is not None else getattr(trace, "goals", None)
    frames = episode_frames(trace, image_size, goals)
    if title:
        frames = [label(f, title) for f in frames]
    write_gif(path, frames, fps)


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
