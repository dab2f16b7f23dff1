"""``vfmpc collect --preview``: a contact sheet of sample random-push episodes (train and
novel objects, several robot ids) to eyeball the world before collecting."""
from __future__ import annotations

from pathlib import Path

import numpy as np

ROBOTS = (0, 1, 2, 3)
FRAMES = (0, 3, 6, 9, 12, 15)
LABEL_WIDTH = 120
SCALE = 2


def _label(text: str, height: int) -> np.ndarray:
    import cv2

    tile = np.full((height, LABEL_WIDTH, 3), 255, dtype=np.uint8)
    cv2.putText(tile, text, (4, height // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    return tile


def contact_sheet(seed: int = 0, image_size: int = 64, num_objects: tuple[int, int] = (1, 3),
                  robots: tuple[int, ...] = ROBOTS, frames: tuple[int, ...] = FRAMES
                  ) -> np.ndarray:
    """uint8 [H, W, 3]: one row per (family, robot); the columns are frames of one episode."""
    from vfmpc.data.episodes import CollectConfig, make_env, run_episode

    rows = []
    for family in ("train", "novel"):
        cfg = CollectConfig(episodes=len(robots), steps=max(frames), seed=seed, family=family,
                            image_size=image_size, num_objects=num_objects)
        env = make_env(cfg)
        try:
            for index, robot in enumerate(robots):
                episode = run_episode(env, cfg, index, robot=robot)
                strip = np.concatenate([episode["images"][t] for t in frames], axis=1)
                strip = np.kron(strip, np.ones((SCALE, SCALE, 1), dtype=np.uint8))
                rows.append(np.concatenate([_label(f"{family} robot {robot}", strip.shape[0]),
                                            strip], axis=1))
        finally:
            env.close()
    gap = np.full((2, rows[0].shape[1], 3), 255, dtype=np.uint8)
    return np.concatenate([r for row in rows for r in (row, gap)][:-1], axis=0)


def write_contact_sheet(path: Path, seed: int = 0, image_size: int = 64,
                        num_objects: tuple[int, int] = (1, 3)) -> Path:
    """Render the contact sheet and write it atomically as a PNG at ``path``."""
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet = contact_sheet(seed=seed, image_size=image_size, num_objects=tuple(num_objects))
    tmp = path.with_name(path.name + ".tmp.png")
    iio.imwrite(tmp, sheet)
    tmp.replace(path)
    return path
