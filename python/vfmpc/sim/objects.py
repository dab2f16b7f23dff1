"""The procedural object library: shape kinds, their geometry as MuJoCo primitive parts, mass
properties, and the two disjoint object families ("train" and "novel").

Sizes follow MuJoCo's half-extent convention (metres); every object stands on the table with
its body frame at the centre of its bounding box, so an object of half-height ``hz`` rests with
its body origin at ``z = hz``.

============  =======================  ================================================
shape         size                     geometry (body frame)
============  =======================  ================================================
``box``       ``[hx, hy, hz]``         one box
``cylinder``  ``[r, hz]``              an upright cylinder
``capsule``   ``[r, hl]``              a capsule lying along body x (length 2*(hl+r),
                                       half-height r)
``L``         ``[a, b, t, hz]``        bounding box [-a, a] x [-b, b]; a bar of
                                       half-thickness t along the -y edge and one along
                                       the -x edge
``T``         ``[a, b, t, hz]``        bounding box [-a, a] x [-b, b]; a bar along the
                                       +y edge and a stem of half-width t down the middle
============  =======================  ================================================

Families (disjoint by construction, checked by :func:`classify_object`):

* ``train``: boxes with footprint aspect hx/hy in [1, 2.2] (flat to tall), cylinders, L shapes
  of varied arm thickness; three colour kinds: warm (hue in [0.00, 0.42], any saturation and
  brightness), grey (saturation <= 0.3, dark or light but never the table's grey) and dark
  (any hue, brightness <= 0.45); masses 0.04-0.45 kg, frictions 0.25-1.05, so that the
  ``mixed`` suites' ranges (0.05-0.4 kg, 0.3-1.0) lie inside.
* ``novel``: elongated boxes (aspect >= 2.5), capsules, T shapes; bright saturated colours with
  hues in [0.50, 0.90] (cyan, blue, violet, magenta): saturation >= 0.55 and brightness >= 0.55.

A colour is the train family's when its hue is warm, or it is grey (saturation <= 0.32), or
dark (brightness <= 0.47); it is the novel family's when its hue is in the novel interval with
saturation >= 0.55 and brightness >= 0.55. Those sets do not meet, so no object is both, and
the novel family's sampler is unchanged (the committed ``default``/``tune`` suites are drawn
from it).
"""
from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

SHAPES: tuple[str, ...] = ("box", "cylinder", "capsule", "L", "T")
SIZE_LENGTHS: dict[str, int] = {"box": 3, "cylinder": 2, "capsule": 2, "L": 4, "T": 4}
FAMILIES: tuple[str, ...] = ("train", "novel")

# Hue intervals (HSV hue in [0, 1)) of each family; the gaps keep them apart under rounding.
FAMILY_HUES: dict[str, tuple[float, float]] = {"train": (0.0, 0.42), "novel": (0.50, 0.90)}
FAMILY_SHAPES: dict[str, tuple[str, ...]] = {"train": ("box", "cylinder", "L"),
                                             "novel": ("box", "capsule", "T")}
TRAIN_BOX_MAX_ASPECT = 2.2
NOVEL_BOX_MIN_ASPECT = 2.5
MIN_SATURATION = 0.55  # novel objects are saturated colours
MIN_VALUE = 0.55  # ... and bright ones
# Train colours outside the warm hues: grey (low saturation) or dark (low brightness). The
# classifier's bounds sit a little outside the sampler's so that rounded colours stay inside.
GREY_MAX_SATURATION = 0.32
DARK_MAX_VALUE = 0.47
# Grey train objects avoid the table's grey (value 0.42) and the pusher's white (0.93).
GREY_VALUE_BANDS = ((0.12, 0.30), (0.58, 0.85))
TRAIN_COLOUR_KINDS = ("warm", "grey", "dark")
TRAIN_COLOUR_PROBS = (0.5, 0.25, 0.25)
# Mass (kg) and friction ranges the train family samples; they contain the evaluation ranges.
TRAIN_MASS = (0.04, 0.45)
TRAIN_FRICTION = (0.25, 1.05)

# Rotation taking the capsule's local z axis onto the body x axis (90 degrees about y).
CAPSULE_QUAT = np.array([np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0])
IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True)
class Part:
    """One MuJoCo primitive of an object, in the object's body frame."""

    kind: str            # "box" | "cylinder" | "capsule"
    size: np.ndarray     # MuJoCo geom size (3,)
    pos: np.ndarray      # (3,)
    quat: np.ndarray     # (4,) w, x, y, z


def size_problem(shape: str, size: np.ndarray) -> str | None:
    """Why ``size`` is not a valid size for ``shape`` (None when it is)."""
    if shape not in SIZE_LENGTHS:
        return f"unknown shape {shape!r}; choose from {', '.join(SHAPES)}"
    if size.shape != (SIZE_LENGTHS[shape],):
        return f"a {shape} needs {SIZE_LENGTHS[shape]} numbers, got {size.size}"
    if not np.all(np.isfinite(size)) or np.any(size <= 0):
        return f"sizes must be positive and finite, got {size.tolist()}"
    if np.any(size > 0.2):
        return f"sizes are half-extents in metres and at most 0.2, got {size.tolist()}"
    if shape in ("L", "T"):
        a, b, t, _ = size
        if not (t < a and t < b):
            return f"the bar half-thickness t must be below a and b, got {size.tolist()}"
    return None


def parts(shape: str, size: np.ndarray) -> list[Part]:
    """The primitive parts of an object (size already validated)."""
    s = np.asarray(size, dtype=np.float64)
    if shape == "box":
        return [Part("box", s.copy(), np.zeros(3), IDENTITY_QUAT)]
    if shape == "cylinder":
        return [Part("cylinder", np.array([s[0], s[1], 0.0]), np.zeros(3), IDENTITY_QUAT)]
    if shape == "capsule":
        return [Part("capsule", np.array([s[0], s[1], 0.0]), np.zeros(3), CAPSULE_QUAT)]
    a, b, t, hz = s
    if shape == "L":
        return [Part("box", np.array([a, t, hz]), np.array([0.0, -b + t, 0.0]), IDENTITY_QUAT),
                Part("box", np.array([t, b - t, hz]), np.array([-a + t, t, 0.0]), IDENTITY_QUAT)]
    if shape == "T":
        return [Part("box", np.array([a, t, hz]), np.array([0.0, b - t, 0.0]), IDENTITY_QUAT),
                Part("box", np.array([t, b - t, hz]), np.array([0.0, -t, 0.0]), IDENTITY_QUAT)]
    raise ValueError(f"shape: unknown shape {shape!r}; choose from {', '.join(SHAPES)}")


def half_height(shape: str, size: np.ndarray) -> float:
    """Height of the body origin above the table when the object rests upright."""
    return float(size[0] if shape == "capsule" else size[-1])


def footprint_half_extents(shape: str, size: np.ndarray) -> tuple[float, float]:
    """Half-extents (x, y) of the object's footprint in its body frame."""
    if shape == "box":
        return float(size[0]), float(size[1])
    if shape == "cylinder":
        return float(size[0]), float(size[0])
    if shape == "capsule":
        return float(size[0] + size[1]), float(size[0])
    return float(size[0]), float(size[1])


def footprint_radius(shape: str, size: np.ndarray) -> float:
    """Radius of a circle about the body origin that contains the footprint."""
    if shape == "cylinder":
        return float(size[0])
    hx, hy = footprint_half_extents(shape, size)
    return float(np.hypot(hx, hy))


def part_volume(part: Part) -> float:
    r, h = part.size[0], part.size[1]
    if part.kind == "box":
        return float(8.0 * np.prod(part.size))
    if part.kind == "cylinder":
        return float(np.pi * r * r * 2.0 * h)
    return float(np.pi * r * r * 2.0 * h + 4.0 / 3.0 * np.pi * r ** 3)


def _part_inertia(part: Part, mass: float) -> np.ndarray:
    """Inertia tensor (3x3) of a uniform part about its own centre, in the body frame."""
    if part.kind == "box":
        hx, hy, hz = part.size
        return np.diag(mass / 3.0 * np.array([hy * hy + hz * hz, hx * hx + hz * hz,
                                              hx * hx + hy * hy]))
    r, h = part.size[0], part.size[1]
    if part.kind == "cylinder":
        transverse = mass * (3.0 * r * r + 4.0 * h * h) / 12.0
        return np.diag([transverse, transverse, 0.5 * mass * r * r])
    # capsule: cylinder of half-length h plus two hemispherical caps, axis along local z
    v_cyl = np.pi * r * r * 2.0 * h
    v_caps = 4.0 / 3.0 * np.pi * r ** 3
    m_cyl = mass * v_cyl / (v_cyl + v_caps)
    m_caps = mass - m_cyl
    axial = 0.5 * m_cyl * r * r + 0.4 * m_caps * r * r
    transverse = (m_cyl * (h * h / 3.0 + r * r / 4.0)
                  + m_caps * (0.4 * r * r + h * h + 0.75 * h * r))
    local = np.diag([transverse, transverse, axial])
    rot = _quat_to_mat(part.quat)
    return rot @ local @ rot.T


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a proper rotation matrix (Shepperd's method)."""
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def mass_properties(shape: str, size: np.ndarray, mass: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre of mass (3,), principal inertia (3,), principal-axes quaternion (4,)) of a
    uniform-density object of total ``mass``, in the body frame."""
    object_parts = parts(shape, size)
    volumes = np.array([part_volume(p) for p in object_parts])
    masses = mass * volumes / volumes.sum()
    centre = sum(m * p.pos for m, p in zip(masses, object_parts)) / mass
    inertia = np.zeros((3, 3))
    for m, p in zip(masses, object_parts):
        d = p.pos - centre
        inertia += _part_inertia(p, m) + m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
    principal, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    return centre, principal, mat_to_quat(axes)


def rgb_hue_saturation(rgb: np.ndarray) -> tuple[float, float]:
    h, s, _ = colorsys.rgb_to_hsv(*[float(c) for c in rgb[:3]])
    return h, s


def colour_family(rgb: np.ndarray) -> str | None:
    """The family ("train" / "novel") whose colour set holds ``rgb``, or None."""
    h, s, v = colorsys.rgb_to_hsv(*[float(c) for c in rgb[:3]])
    lo, hi = FAMILY_HUES["novel"]
    if lo - 1e-6 <= h <= hi + 1e-6 and s >= MIN_SATURATION - 1e-6 and v >= MIN_VALUE - 1e-6:
        return "novel"
    lo, hi = FAMILY_HUES["train"]
    if lo - 1e-6 <= h <= hi + 1e-6 or s <= GREY_MAX_SATURATION + 1e-6 or v <= DARK_MAX_VALUE + 1e-6:
        return "train"
    return None


def _box_aspect(size: np.ndarray) -> float:
    return float(max(size[0], size[1]) / min(size[0], size[1]))


def classify_object(shape: str, size: np.ndarray, rgba: np.ndarray) -> str | None:
    """The family ("train" / "novel") an object belongs to, or None if it fits neither.

    An object belongs to a family when both its shape (kind and proportions) and its colour
    (hue interval, saturation) are the family's."""
    size = np.asarray(size, dtype=np.float64)
    colours = colour_family(np.asarray(rgba))
    for family in FAMILIES:
        if colours != family or shape not in FAMILY_SHAPES[family]:
            continue
        if shape == "box":
            aspect = _box_aspect(size)
            if family == "train" and aspect > TRAIN_BOX_MAX_ASPECT + 1e-9:
                continue
            if family == "novel" and aspect < NOVEL_BOX_MIN_ASPECT - 1e-9:
                continue
        return family
    return None


@dataclass(frozen=True)
class SampledObject:
    shape: str
    size: np.ndarray
    rgba: np.ndarray
    mass: float
    friction: float


def _train_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    u = rng.uniform
    kind = TRAIN_COLOUR_KINDS[int(rng.choice(len(TRAIN_COLOUR_KINDS), p=TRAIN_COLOUR_PROBS))]
    if kind == "warm":
        lo, hi = FAMILY_HUES["train"]
        return colorsys.hsv_to_rgb(u(lo, hi), u(0.35, 1.0), u(0.5, 1.0))
    if kind == "grey":
        lo, hi = GREY_VALUE_BANDS[int(rng.integers(len(GREY_VALUE_BANDS)))]
        return colorsys.hsv_to_rgb(u(0.0, 1.0), u(0.0, 0.3), u(lo, hi))
    return colorsys.hsv_to_rgb(u(0.0, 1.0), u(0.3, 1.0), u(0.12, 0.45))


def _sample_train_object(rng: np.random.Generator) -> SampledObject:
    u = rng.uniform
    shape = str(rng.choice(FAMILY_SHAPES["train"]))
    if shape == "box":
        short = u(0.016, 0.042)
        long_ = min(short * u(1.0, TRAIN_BOX_MAX_ASPECT), 0.06)
        hx, hy = (long_, short) if rng.random() < 0.5 else (short, long_)
        size = [hx, hy, u(0.01, 0.035)]
    elif shape == "cylinder":
        size = [u(0.016, 0.042), u(0.01, 0.035)]
    else:  # L
        t = u(0.009, 0.02)
        size = [u(0.03, 0.06), u(0.03, 0.06), t, u(0.012, 0.03)]
    rgb = _train_colour(rng)
    return SampledObject(shape=shape, size=np.asarray(size, dtype=np.float64),
                         rgba=np.array([*rgb, 1.0]), mass=float(u(*TRAIN_MASS)),
                         friction=float(u(*TRAIN_FRICTION)))


def sample_object(rng: np.random.Generator, family: str) -> SampledObject:
    """One random object of ``family`` (shape kind, proportions, colour, mass, friction)."""
    if family not in FAMILIES:
        raise ValueError(f"object_family: must be one of {FAMILIES}, got {family!r}")
    if family == "train":
        return _sample_train_object(rng)
    # The novel sampler's draws are those the committed default/tune/rotate suites came from.
    shape = str(rng.choice(FAMILY_SHAPES[family]))
    u = rng.uniform
    if shape == "box":
        short = u(0.014, 0.02)
        long_ = short * u(NOVEL_BOX_MIN_ASPECT, 3.5)
        size = [long_, short, u(0.012, 0.025)]
    elif shape == "capsule":
        size = [u(0.016, 0.025), u(0.025, 0.045)]
    else:  # T
        t = u(0.011, 0.016)
        size = [u(0.035, 0.055), u(0.035, 0.052), t, u(0.015, 0.025)]
    lo, hi = FAMILY_HUES[family]
    rgb = colorsys.hsv_to_rgb(u(lo, hi), u(0.65, 1.0), u(0.6, 1.0))
    return SampledObject(shape=shape, size=np.asarray(size, dtype=np.float64),
                         rgba=np.array([*rgb, 1.0]), mass=float(u(0.05, 0.3)),
                         friction=float(u(0.4, 1.0)))
