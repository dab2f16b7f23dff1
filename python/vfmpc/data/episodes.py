"""One random-push episode from its seed, and the settings of a collection (``CollectConfig``).

Episode ``i`` is generated from ``numpy.random.SeedSequence([seed, i, attempt])`` only, so the
data do not depend on the number of workers or on interruptions; a rare episode in which an
object leaves the table is redrawn with the next ``attempt``. ``vfmpc.data.collect`` writes
these episodes into shards; ``vfmpc.data.preview`` draws a few of them.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["CollectConfig", "episode_seed", "make_env", "run_episode", "DEFAULT_SPEED"]

MAX_ATTEMPTS = 20
PUSHER_NEAR_OBJECT_PROB = 0.7
DEFAULT_SPEED = (0.6, 1.0)


@dataclass(frozen=True)
class CollectConfig:
    episodes: int
    steps: int
    seed: int
    family: str = "train"
    image_size: int = 64
    num_objects: tuple[int, int] = (1, 3)
    episodes_per_shard: int = 25
    num_robots: int = 10
    lift: bool = False
    speed: tuple[float, float] = DEFAULT_SPEED  # RandomPusher's per-step speed range
    # Share of episodes that are one straight push through an object (StraightPusher).
    through_share: float = 0.0

    def validate(self) -> None:
        from vfmpc.sim.objects import FAMILIES
        from vfmpc.sim.scene import MAX_OBJECTS_PER_SCENE

        from vfmpc.sim.env import MAX_IMAGE_SIZE

        checks = [("episodes", self.episodes >= 1, "an integer >= 1"),
                  ("steps", self.steps >= 1, "an integer >= 1"),
                  ("seed", self.seed >= 0, "an integer >= 0"),
                  ("image_size", 8 <= self.image_size <= MAX_IMAGE_SIZE, f"an integer in [8, {MAX_IMAGE_SIZE}]"),
                  ("episodes_per_shard", self.episodes_per_shard >= 1, "an integer >= 1"),
                  ("num_robots", self.num_robots >= 1, "an integer >= 1"),
                  ("num_objects", 1 <= self.num_objects[0] <= self.num_objects[1] <= MAX_OBJECTS_PER_SCENE,
                   f"LO-HI with 1 <= LO <= HI <= {MAX_OBJECTS_PER_SCENE}"),
                  ("speed", len(self.speed) == 2 and 0.0 <= self.speed[0] <= self.speed[1] <= 1.0,
                   "LO-HI with 0 <= LO <= HI <= 1"),
                  ("through_share", 0.0 <= self.through_share <= 1.0, "a share in [0, 1]")]
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)!r}")
        if self.family not in FAMILIES:
            raise ValueError(f"objects: must be one of {FAMILIES}, got {self.family!r}")

    @property
    def num_shards(self) -> int:
        return -(-self.episodes // self.episodes_per_shard)

    def shard_episodes(self, shard: int) -> range:
        start = shard * self.episodes_per_shard
        return range(start, min(start + self.episodes_per_shard, self.episodes))

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["num_objects"] = list(self.num_objects)
        d["speed"] = [float(v) for v in self.speed]
        if tuple(d["speed"]) == DEFAULT_SPEED:
            del d["speed"]  # manifests written before the setting existed stay valid
        if d["through_share"] == 0.0:
            del d["through_share"]
        return d


def episode_seed(seed: int, index: int, attempt: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), int(index), int(attempt)])


def make_env(cfg: CollectConfig):
    from vfmpc.sim import PushEnv

    return PushEnv(image_size=cfg.image_size, num_objects=cfg.num_objects,
                   object_family=cfg.family, lift=cfg.lift)


def run_episode(env, cfg: CollectConfig, index: int, robot: int | None = None
                ) -> dict[str, Any]:
    """One random-push episode, identical for a given (seed, index) wherever it runs;
    ``robot`` overrides the seeded camera id (previews only)."""
    from vfmpc.data.pushes import RandomPusher, StraightPusher, moved_objects
    from vfmpc.sim.scene import sample_scene

    for attempt in range(MAX_ATTEMPTS):
        seq = episode_seed(cfg.seed, index, attempt)
        seed_value = int(seq.generate_state(1, np.uint64)[0] >> np.uint64(1))
        rng = np.random.default_rng(seq)
        drawn_robot = int(rng.integers(cfg.num_robots))
        robot = drawn_robot if robot is None else robot
        n = int(rng.integers(cfg.num_objects[0], cfg.num_objects[1] + 1))
        # Drawn only when asked for, so that collections without straight pushes stay the same.
        straight = cfg.through_share > 0 and bool(rng.random() < cfg.through_share)
        scene = sample_scene(rng, cfg.family, n, robot,
                             pusher_near_object_prob=1.0 if straight else PUSHER_NEAR_OBJECT_PROB)
        obs, info = env.reset(seed=seed_value, options={"scene": scene})
        policy = StraightPusher(rng) if straight else RandomPusher(rng, speed=cfg.speed)
        images = [obs["image"]]
        states = [obs["state"]]
        poses = [info["object_poses"]]
        actions = []
        ok = True
        for _ in range(cfg.steps):
            action = policy.action(env)
            obs, _, _, truncated, info = env.step(action)
            if truncated:
                ok = False
                break
            actions.append(action)
            images.append(obs["image"])
            states.append(obs["state"])
            poses.append(info["object_poses"])
        if ok:
            poses_arr = np.stack(poses)
            moved = np.array([moved_objects(poses_arr[t], poses_arr[t + 1]).any()
                              for t in range(cfg.steps)])
            return {"images": np.stack(images), "actions": np.stack(actions),
                    "states": np.stack(states), "robot": robot, "seed": seed_value,
                    "object_poses": poses_arr, "moved": moved, "scene": scene,
                    "straight": straight}
    raise RuntimeError(f"episode {index}: an object left the table in {MAX_ATTEMPTS} attempts")
