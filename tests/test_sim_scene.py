"""Scene schema validation, round trips, random scenes and the disjoint object families."""
import copy
import json

import numpy as np
import pytest

from vfmpc.sim import objects as lib
from vfmpc.sim.scene import BIN_HALF, ObjectSpec, Scene, sample_scene

GOOD = {"robot": 2, "pusher": [0.05, -0.1],
        "objects": [{"shape": "box", "size": [0.03, 0.02, 0.015], "pos": [0.0, 0.05], "yaw": 0.3,
                     "rgba": [0.9, 0.3, 0.1, 1.0], "mass": 0.12, "friction": 0.7},
                    {"shape": "T", "size": [0.04, 0.035, 0.012, 0.02], "pos": [-0.08, -0.05]}]}


def with_change(path, value):
    scene = copy.deepcopy(GOOD)
    target = scene
    for key in path[:-1]:
        target = target[key]
    if value is KeyError:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return scene


@pytest.mark.parametrize("path,value,field", [
    (("objects", 0, "shape"), "cone", r"objects\[0\]\.shape"),
    (("objects", 0, "size"), [0.03, -0.02, 0.015], r"objects\[0\]\.size"),
    (("objects", 0, "size"), [0.03, 0.02], r"objects\[0\]\.size"),
    (("objects", 1, "size"), [0.04, 0.035, 0.05, 0.02], r"objects\[1\]\.size"),
    (("objects", 0, "pos"), [0.17, 0.0], r"objects\[0\]\.pos"),
    (("objects", 0, "pos"), [0.0, 0.5], r"objects\[0\]\.pos"),
    (("objects", 0, "pos"), [0.0], r"objects\[0\]\.pos"),
    (("objects", 0, "pos"), [np.nan, 0.0], r"objects\[0\]\.pos"),
    (("objects", 0, "colour"), [1, 0, 0, 1], r"objects\[0\]\.colour"),
    (("objects", 0, "rgba"), [1.5, 0, 0, 1], r"objects\[0\]\.rgba"),
    (("objects", 0, "rgba"), [1, 0, 0], r"objects\[0\]\.rgba"),
    (("objects", 0, "mass"), -0.1, r"objects\[0\]\.mass"),
    (("objects", 0, "friction"), 0.0, r"objects\[0\]\.friction"),
    (("objects", 0, "yaw"), "left", r"objects\[0\]\.yaw"),
    (("objects", 1, "pos"), KeyError, r"objects\[1\]\.pos"),
    (("camera",), 3, "camera"),
    (("robot",), -1, "robot"),
    (("robot",), 1.5, "robot"),
    (("pusher",), [0.3, 0.0], "pusher"),
    (("pusher",), [0.0, 0.0, 0.0], "pusher"),
    (("objects",), [], "objects"),
    (("objects",), "box", "objects"),
])
def test_invalid_scene_names_the_field(path, value, field):
    with pytest.raises(ValueError, match=field):
        Scene.from_dict(with_change(path, value))


def test_round_trip_through_json():
    scene = Scene.from_dict(GOOD)
    again = Scene.from_dict(json.loads(json.dumps(scene.to_dict())))
    assert again.to_dict() == scene.to_dict()
    assert scene.objects[1].yaw == 0.0 and scene.objects[1].mass == 0.1  # defaults
    assert Scene.coerce(scene) is scene


def test_dataclass_construction_validates():
    with pytest.raises(ValueError, match=r"object\.size"):
        ObjectSpec(shape="cylinder", size=[0.02, 0.0], pos=[0, 0])
    spec = ObjectSpec(shape="capsule", size=[0.02, 0.03], pos=[0.1, 0.1], yaw=np.pi / 2)
    with pytest.raises(ValueError, match="robot"):
        Scene(objects=[spec], robot=-3)


def test_yaw_is_part_of_the_outside_check():
    # a long box fits along y near the wall only when it is not turned towards the wall
    base = {"shape": "box", "size": [0.06, 0.015, 0.02], "pos": [0.15, 0.0]}
    Scene.from_dict({"objects": [{**base, "yaw": np.pi / 2}]})
    with pytest.raises(ValueError, match=r"objects\[0\]\.pos"):
        Scene.from_dict({"objects": [{**base, "yaw": 0.0}]})


@pytest.mark.parametrize("family", lib.FAMILIES)
def test_random_scenes_fit_and_do_not_overlap(family):
    rng = np.random.default_rng(4)
    for n in (1, 3, 6):
        scene = sample_scene(rng, family, n, robot=1, pusher_near_object_prob=0.5)
        assert len(scene.objects) == n
        for i, a in enumerate(scene.objects):
            hx, hy = a.footprint_extent()
            assert abs(a.pos[0]) + hx <= BIN_HALF and abs(a.pos[1]) + hy <= BIN_HALF
            ra = lib.footprint_radius(a.shape, a.size)
            for b in scene.objects[i + 1:]:
                rb = lib.footprint_radius(b.shape, b.size)
                assert np.linalg.norm(a.pos - b.pos) > ra + rb


def test_families_never_share_a_shape_colour_combination():
    import colorsys

    rng = np.random.default_rng(0)
    samples = {f: [lib.sample_object(rng, f) for _ in range(1000)] for f in lib.FAMILIES}
    for family, objs in samples.items():
        for o in objs:
            assert lib.classify_object(o.shape, o.size, o.rgba) == family
    # an independent look at the two generated sets, in HSV: novel colours are bright,
    # saturated and cyan-to-magenta; train colours are warm, grey or dark
    hsv = {f: np.array([colorsys.rgb_to_hsv(*o.rgba[:3]) for o in objs]) for f, objs in samples.items()}
    h, s, v = hsv["novel"].T
    assert h.min() >= 0.5 and h.max() <= 0.9 and s.min() >= 0.55 and v.min() >= 0.55
    h, s, v = hsv["train"].T
    assert np.all((h <= 0.42) | (s <= 0.3) | (v <= 0.45))
    # the broadened train colours: grey and dark ones, and every hue among them
    assert (s <= 0.3).mean() > 0.15 and (v <= 0.45).mean() > 0.15
    assert np.histogram(h[(s <= 0.3) | (v <= 0.45)], bins=10, range=(0, 1))[0].min() > 0

    def shape_class(o):
        if o.shape == "box":
            aspect = max(o.size[:2]) / min(o.size[:2])
            return "box<=2.2" if aspect <= 2.2 else ("box>=2.5" if aspect >= 2.5 else "box-gap")
        return o.shape

    kinds = {f: {shape_class(o) for o in objs} for f, objs in samples.items()}
    assert kinds["train"] == {"box<=2.2", "cylinder", "L"}
    assert kinds["novel"] == {"box>=2.5", "capsule", "T"}
    aspects = [max(o.size[:2]) / min(o.size[:2]) for o in samples["train"] if o.shape == "box"]
    assert min(aspects) < 1.1 and max(aspects) > 1.9  # square to long boxes
    # masses and frictions of train objects span the mixed suites' ranges
    from vfmpc.eval.make_suites import MIXED_FRICTION, MIXED_MASS

    mass = np.array([o.mass for o in samples["train"]])
    friction = np.array([o.friction for o in samples["train"]])
    assert mass.min() < MIXED_MASS[0] and mass.max() > MIXED_MASS[1]
    assert friction.min() < MIXED_FRICTION[0] and friction.max() > MIXED_FRICTION[1]
    assert lib.classify_object("box", np.array([0.03, 0.03, 0.02]), np.array([0.1, 0.3, 0.9, 1])) is None
    # a novel shape in a train colour, and a bright colour in neither family's hues
    assert lib.classify_object("T", np.array([0.04, 0.04, 0.012, 0.02]), np.array([0.3, 0.3, 0.3, 1])) is None
    assert lib.colour_family(np.array([0.1, 0.9, 0.8])) is None  # bright green-cyan, hue 0.48
