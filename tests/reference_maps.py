"""Start maps shared by the float64 references of the flow tests (numpy only, so the fuzz
child process need not import torch)."""
from __future__ import annotations

import numpy as np


def initial_maps(pixels: np.ndarray, h: int, w: int) -> np.ndarray:
    """float64 [P, h, w]: one-hot at integer pixels, bilinear split at fractional ones."""
    maps = np.zeros((len(pixels), h, w))
    for p, (row, col) in enumerate(np.asarray(pixels, dtype=np.float64)):
        y0, x0 = int(np.floor(row)), int(np.floor(col))
        fy, fx = row - y0, col - x0
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                if wy * wx > 0:
                    maps[p, y0 + dy, x0 + dx] += wy * wx
    return maps
