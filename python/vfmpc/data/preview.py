"""``vfmpc collect --preview``: a contact sheet of sample random-push episodes (train and
novel objects, several robot ids) to eyeball the world before collecting."""
from __future__ import annotations

from pathlib import Path

import numpy as np

ROBOTS = (0, 1, 2, 3)
FRAMES = (0, 3, 6, 9, 12, 15)
SCALE = 2


def contact_sheet(seed: int = 0, image_size: int = 64, num_objects: tuple[int, int] = (1, 3),
                  robots: tuple[int, ...] = ROBOTS, frames: tuple[int, ...] = FRAMES
                  ) -> np.ndarray:
    """uint8 [H, W, 3]: one row per (family, robot); the columns are frames of one episode."""
    from vfmpc.data.episodes import CollectConfig, make_env, run_episode
    from vfmpc.viz import enlarge, row_label, stack_rows

    rows = []
    for family in ("train", "novel"):
        cfg = CollectConfig(episodes=len(robots), steps=max(frames), seed=seed, family=family,
                            image_size=image_size, num_objects=num_objects)
        env = make_env(cfg)
        try:
            for index, robot in enumerate(robots):
                episode = run_episode(env, cfg, index, robot=robot)
                strip = enlarge(np.concatenate([episode["images"][t] for t in frames], axis=1), SCALE)
                rows.append(np.concatenate([row_label(f"{family} robot {robot}", strip.shape[0]), strip], axis=1))
        finally:
            env.close()
    return stack_rows(rows)


def write_contact_sheet(path: Path, seed: int = 0, image_size: int = 64,
                        num_objects: tuple[int, int] = (1, 3)) -> Path:
    """Render the contact sheet and write it atomically as a PNG at ``path``."""
    from vfmpc.viz import write_png

    return write_png(path, contact_sheet(seed=seed, image_size=image_size, num_objects=tuple(num_objects)))
