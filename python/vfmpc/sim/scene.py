"""The scene schema: what ``PushEnv.reset(options={"scene": ...})`` builds and what the
evaluation task files contain.

.. code-block:: python

    {"robot": 3,                       # camera pose id (int >= 0)
     "pusher": [x, y],                 # pusher start in the table frame (metres)
     "objects": [{"shape": "box",      # box | cylinder | capsule | L | T
                  "size": [hx, hy, hz],# half-extents, see vfmpc.sim.objects
                  "pos": [x, y],       # body origin (bounding-box centre) on the table
                  "yaw": 0.4,          # rotation about z (radians)
                  "rgba": [r, g, b, a],# colour in [0, 1]
                  "mass": 0.1,         # kg
                  "friction": 0.6}]}   # sliding friction coefficient

Every field of an object is required except ``yaw`` (default 0), ``rgba`` (default a red),
``mass`` (0.1) and ``friction`` (0.6); ``robot`` defaults to 0 and ``pusher`` to the bin
corner nearest the camera. Invalid values raise ``ValueError`` naming the field, e.g.
``objects[1].size``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from vfmpc.fields import check_fields
from vfmpc.sim import objects as lib

# Geometry of the world (metres); the MJCF template is filled in from these.
BIN_HALF = 0.18            # inner bin area is [-BIN_HALF, BIN_HALF]^2 (0.36 m x 0.36 m)
PUSHER_RADIUS = 0.012
PUSHER_LIMIT = BIN_HALF - PUSHER_RADIUS - 0.003   # pusher centre range (each axis)
DEFAULT_PUSHER = (0.0, -0.14)
MAX_OBJECTS_PER_SCENE = 16

_OBJECT_FIELDS = ("shape", "size", "pos", "yaw", "rgba", "mass", "friction")
_SCENE_FIELDS = ("robot", "pusher", "objects")


def _vector(value: Any, length: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected {length} numbers, got {value!r}") from exc
    if arr.shape != (length,):
        raise ValueError(f"{name}: expected {length} numbers, got {np.size(arr)} ({value!r})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite, got {arr.tolist()}")
    return arr


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    return float(value)


@dataclass
class ObjectSpec:
    """One object of a scene (see the module docstring for the fields and units)."""

    shape: str
    size: np.ndarray
    pos: np.ndarray
    yaw: float = 0.0
    rgba: np.ndarray = field(default_factory=lambda: np.array([0.85, 0.15, 0.1, 1.0]))
    mass: float = 0.1
    friction: float = 0.6

    def __post_init__(self) -> None:
        self.validate("object")

    def validate(self, name: str) -> None:
        """Check and normalise the fields in place; errors name ``{name}.{field}``."""
        if not isinstance(self.shape, str) or self.shape not in lib.SHAPES:
            raise ValueError(f"{name}.shape: unknown shape {self.shape!r}; "
                             f"choose from {', '.join(lib.SHAPES)}")
        try:
            size = np.asarray(self.size, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name}.size: expected numbers, got {self.size!r}") from exc
        problem = lib.size_problem(self.shape, size)
        if problem:
            raise ValueError(f"{name}.size: {problem}")
        self.size = size
        self.pos = _vector(self.pos, 2, f"{name}.pos")
        self.yaw = _number(self.yaw, f"{name}.yaw")
        self.rgba = _vector(self.rgba, 4, f"{name}.rgba")
        if np.any(self.rgba < 0) or np.any(self.rgba > 1):
            raise ValueError(f"{name}.rgba: components must lie in [0, 1], got {self.rgba.tolist()}")
        self.mass = _number(self.mass, f"{name}.mass")
        if not 0.001 <= self.mass <= 10.0:
            raise ValueError(f"{name}.mass: must be in [0.001, 10] kg, got {self.mass}")
        self.friction = _number(self.friction, f"{name}.friction")
        if not 0.0 < self.friction <= 3.0:
            raise ValueError(f"{name}.friction: must be in (0, 3], got {self.friction}")
        hx, hy = self.footprint_extent()
        if abs(self.pos[0]) + hx > BIN_HALF + 1e-3 or abs(self.pos[1]) + hy > BIN_HALF + 1e-3:
            raise ValueError(f"{name}.pos: object at {self.pos.tolist()} (footprint half-extent "
                             f"{hx:.3f} x {hy:.3f} m) lies outside the table's bin area "
                             f"[-{BIN_HALF}, {BIN_HALF}]^2")

    def footprint_extent(self) -> tuple[float, float]:
        """Half-extents of the axis-aligned box around the yawed footprint (table frame)."""
        hx, hy = lib.footprint_half_extents(self.shape, self.size)
        if self.shape == "cylinder":
            return hx, hy  # round: yaw does not change its extent
        c, s = abs(math.cos(self.yaw)), abs(math.sin(self.yaw))
        return c * hx + s * hy, s * hx + c * hy

    @property
    def half_height(self) -> float:
        return lib.half_height(self.shape, self.size)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], name: str = "object") -> "ObjectSpec":
        if not isinstance(data, Mapping):
            raise ValueError(f"{name}: expected a dict, got {type(data).__name__}")
        check_fields(data, _OBJECT_FIELDS, ("shape", "size", "pos"), where=name)
        spec = cls.__new__(cls)
        spec.shape = data["shape"]
        spec.size = data["size"]
        spec.pos = data["pos"]
        spec.yaw = data.get("yaw", 0.0)
        spec.rgba = data.get("rgba", [0.85, 0.15, 0.1, 1.0])
        spec.mass = data.get("mass", 0.1)
        spec.friction = data.get("friction", 0.6)
        spec.validate(name)
        return spec

    def to_dict(self) -> dict[str, Any]:
        return {"shape": self.shape, "size": [float(v) for v in self.size],
                "pos": [float(v) for v in self.pos], "yaw": float(self.yaw),
                "rgba": [float(v) for v in self.rgba], "mass": float(self.mass),
                "friction": float(self.friction)}


@dataclass
class Scene:
    """A full explicit scene: camera ``robot`` id, pusher start and objects."""

    objects: list[ObjectSpec]
    pusher: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_PUSHER))
    robot: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if isinstance(self.robot, bool) or not isinstance(self.robot, (int, np.integer)) \
                or self.robot < 0:
            raise ValueError(f"robot: expected an integer >= 0, got {self.robot!r}")
        self.robot = int(self.robot)
        self.pusher = _vector(self.pusher, 2, "pusher")
        if np.any(np.abs(self.pusher) > PUSHER_LIMIT + 1e-9):
            raise ValueError(f"pusher: {self.pusher.tolist()} is outside the pusher range "
                             f"[-{PUSHER_LIMIT:.3f}, {PUSHER_LIMIT:.3f}]^2")
        if not isinstance(self.objects, (list, tuple)):
            raise ValueError(f"objects: expected a list, got {type(self.objects).__name__}")
        if not 1 <= len(self.objects) <= MAX_OBJECTS_PER_SCENE:
            raise ValueError(f"objects: need 1 to {MAX_OBJECTS_PER_SCENE} objects, "
                             f"got {len(self.objects)}")
        self.objects = list(self.objects)
        for i, obj in enumerate(self.objects):
            if not isinstance(obj, ObjectSpec):
                raise ValueError(f"objects[{i}]: expected an ObjectSpec, got {type(obj).__name__}")
            obj.validate(f"objects[{i}]")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Scene":
        if not isinstance(data, Mapping):
            raise ValueError(f"scene: expected a dict, got {type(data).__name__}")
        check_fields(data, _SCENE_FIELDS, ("objects",), what="scene field")
        raw_objects = data["objects"]
        if not isinstance(raw_objects, (list, tuple)):
            raise ValueError(f"objects: expected a list, got {type(raw_objects).__name__}")
        objects = [ObjectSpec.from_dict(o, f"objects[{i}]") for i, o in enumerate(raw_objects)]
        return cls(objects=objects, pusher=data.get("pusher", DEFAULT_PUSHER),
                   robot=data.get("robot", 0))

    @classmethod
    def coerce(cls, value: "Scene | Mapping[str, Any]") -> "Scene":
        if isinstance(value, Scene):
            value.validate()
            return value
        return cls.from_dict(value)

    def to_dict(self) -> dict[str, Any]:
        return {"robot": int(self.robot), "pusher": [float(v) for v in self.pusher],
                "objects": [o.to_dict() for o in self.objects]}


def _overlaps(pos: np.ndarray, radius: float, placed: list[tuple[np.ndarray, float]],
              gap: float) -> bool:
    return any(np.linalg.norm(pos - p) < radius + r + gap for p, r in placed)


def sample_scene(rng: np.random.Generator, family: str, num_objects: int, robot: int,
                 pusher_near_object_prob: float = 0.0) -> Scene:
    """A random non-overlapping scene of ``num_objects`` objects of ``family``.

    With probability ``pusher_near_object_prob`` the pusher starts 4-8 cm from an object
    (used by data collection so that pushes make contact early); otherwise anywhere free."""
    if not 1 <= num_objects <= MAX_OBJECTS_PER_SCENE:
        raise ValueError(f"num_objects: must be in [1, {MAX_OBJECTS_PER_SCENE}], got {num_objects}")
    placed: list[tuple[np.ndarray, float]] = []
    specs: list[ObjectSpec] = []
    while len(specs) < num_objects:
        sampled = lib.sample_object(rng, family)
        radius = lib.footprint_radius(sampled.shape, sampled.size)
        for _ in range(200):
            yaw = float(rng.uniform(-np.pi, np.pi))
            lim = BIN_HALF - radius - 0.005
            pos = rng.uniform(-lim, lim, size=2)
            if not _overlaps(pos, radius, placed, 0.01):
                break
        else:
            continue  # this object does not fit; draw another one
        placed.append((pos, radius))
        specs.append(ObjectSpec(shape=sampled.shape, size=sampled.size, pos=pos, yaw=yaw,
                                rgba=sampled.rgba, mass=sampled.mass, friction=sampled.friction))
    pusher = None
    if rng.random() < pusher_near_object_prob:
        for _ in range(50):
            centre, radius = placed[int(rng.integers(len(placed)))]
            angle = rng.uniform(-np.pi, np.pi)
            dist = radius + PUSHER_RADIUS + rng.uniform(0.02, 0.05)
            candidate = centre + dist * np.array([np.cos(angle), np.sin(angle)])
            if np.all(np.abs(candidate) <= PUSHER_LIMIT) and not _overlaps(
                    candidate, PUSHER_RADIUS, placed, 0.008):
                pusher = candidate
                break
    if pusher is None:
        for _ in range(500):
            candidate = rng.uniform(-PUSHER_LIMIT, PUSHER_LIMIT, size=2)
            if not _overlaps(candidate, PUSHER_RADIUS, placed, 0.01):
                pusher = candidate
                break
        else:
            pusher = np.array(DEFAULT_PUSHER)
    return Scene(objects=specs, pusher=pusher, robot=robot)
