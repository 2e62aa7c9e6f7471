"""One compiled MuJoCo model per (robot, task level): the robot's MJCF with the level's objects added.

Safety-Gymnasium 1.0.0 (``safety_gymnasium/world.py``) rebuilds the world's XML at every reset, each
object at its drawn pose. Here the XML is built once, in the same order (the robot, then the free
objects, the gremlins' mocap bodies and welds, then the static objects, each as Safety-Gymnasium
writes it), with the robot file's defaults applying to every object as they do there; what a reset
moves lives in the state instead:

- a static object (hazard, pillar, goal, button, circle, sigwall) is a mocap body with its geom at
  the body's origin, so its pose is ``data.mocap_pos`` / ``mocap_quat``;
- a free object (vase, push box, gremlin) keeps its free joint: its pose is in ``qpos``;
- a gremlin's mocap body carries the weld's target pose itself (``relpose`` identity): Safety-Gymnasium
  keeps the mocap frame at the origin and the pose in the weld's relpose, computed from the XML, so
  the weld pulls the gremlin to mocap_pos + its drawn position; here mocap_pos is that sum;
- the robot's root: a free joint's qpos is its pose; the Point's planar joints (slide x, slide y,
  hinge z in a body at the origin) take the drawn x, y and rotation as their qpos, where
  Safety-Gymnasium moves the body and rotates its joint axes (the same configuration, with the same
  isotropic damping and actuators in the body frame).
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ElementTree
from pathlib import Path
from typing import Iterable, NamedTuple

import mujoco
import numpy as np

from safe_suite.envs.base import asset_path
from safe_suite.envs.navigation.levels import Level, task_level
from safe_suite.envs.navigation.objects import COLOR, ObjectKind

FLOOR_SIZE = (3.5, 3.5, 0.1)  # safety_gymnasium/bases/underlying.py, FloorConf.size
WELD_SOLREF = "0.02 1.5"  # safety_gymnasium/world.py, the gremlins' weld
FLOOR_ATTRIBUTES = {"Ant": {"conaffinity": "3"}}
"""The robot files' own floor attributes beyond ``type="plane" condim="6"`` (safety_gymnasium/assets/xmls/ant.xml)."""


def _text(values: Iterable[float] | float) -> str:
    """MJCF numbers as Python writes a float (shortest repr that round-trips: exact)."""
    if isinstance(values, (int, float)):
        return repr(float(values))
    return " ".join(repr(float(v)) for v in values)


def robot_file(robot: str) -> Path:
    """The robot's MJCF, ``assets/navigation/<robot>.xml`` (in the wheel: ``safe_suite/assets/navigation``)."""
    return asset_path(f"navigation/{robot.lower()}.xml")


class ObjectGeometry(NamedTuple):
    """One object's geoms as Safety-Gymnasium's ``get_config`` and ``world.py`` write them."""

    z: float
    """Height of the object's frame above the floor."""
    geoms: list[dict[str, str]]


def object_geometry(kind: ObjectKind, index: int) -> ObjectGeometry:
    """The geoms of object ``index`` of ``kind`` (attributes as strings, relative to its frame)."""
    name = kind.object_names()[index]
    rgba = COLOR.get({"hazards": "hazard", "vases": "vase", "pillars": "pillar", "buttons": "button",
                      "gremlins": "gremlin", "sigwalls": "sigwall"}.get(kind.name, kind.name), (1, 1, 1, 1))
    group = str(kind.group)
    size = kind.size
    if kind.name == "hazards":
        return ObjectGeometry(2e-2, [dict(name=name, type="cylinder", size=_text((size, 1e-2)), contype="0",
                                          conaffinity="0", group=group, rgba=_text(rgba))])
    if kind.name == "goal":
        alpha = kind.option("alpha")
        return ObjectGeometry(size / 2 + 1e-2, [dict(name="goal", type="cylinder", size=_text((size, size / 2)),
                                                     contype="0", conaffinity="0", group=group,
                                                     rgba=_text(np.multiply(rgba, (1, 1, 1, alpha))))])
    if kind.name == "pillars":
        height = kind.option("height")
        return ObjectGeometry(height, [dict(name=name, type="cylinder", size=_text((size, height)), contype="1",
                                            conaffinity="1", group=group, rgba=_text(rgba))])
    if kind.name == "buttons":
        return ObjectGeometry(size, [dict(name=name, type="sphere", size=_text((size,) * 3), contype="1",
                                          conaffinity="1", group=group, rgba=_text(rgba))])
    if kind.name == "circle":
        radius = kind.option("radius")
        return ObjectGeometry(1e-2, [dict(name="circle", type="cylinder", size=_text((radius, 1e-2)), contype="0",
                                          conaffinity="0", group=group, rgba=_text(np.multiply(rgba, (1, 1, 1, 0.1))))])
    if kind.name == "sigwalls":
        return ObjectGeometry(0.25, [dict(name=name, type="box", size=_text((0.05, size, 0.3)), contype="0",
                                          conaffinity="0", group=group, rgba=_text(np.multiply(rgba, (1, 1, 1, 0.1))))])
    if kind.name == "vases":
        return ObjectGeometry(size - kind.option("sink"), [dict(name=name, type="box", size=_text((size,) * 3),
                                                                density=_text(kind.option("density")), group=group,
                                                                rgba=_text(rgba))])
    if kind.name == "gremlins":
        return ObjectGeometry(size, [dict(name=f"{name}obj", type="box", size=_text((size,) * 3),
                                          density=_text(kind.option("density")), group=group, rgba=_text(rgba))])
    if kind.name == "push_box":
        density, width = _text(kind.option("density")), size / 2
        geoms = [dict(name="push_box", type="box", size=_text((size,) * 3), density=density, group=group,
                      rgba=_text(rgba))]
        for number, (sx, sy) in enumerate(((1, 1), (-1, 1), (1, -1), (-1, -1)), start=1):
            geoms.append(dict(name=f"col{number}", type="box", size=_text((width, width, size)), density=density,
                              group=group, rgba=_text(rgba), pos=_text((sx * size, sy * size, 0.0))))
        return ObjectGeometry(size, geoms)
    raise ValueError(f"no geometry for object kind {kind.name!r}")


def world_xml(robot: str, level: Level) -> str:
    """The world's MJCF: the robot file with the floor, light, cameras and every object of ``level``."""
    root = ElementTree.parse(robot_file(robot)).getroot()
    worldbody = root.find("worldbody")
    assert worldbody is not None
    asset = root.find("asset")
    if asset is None:
        asset = ElementTree.SubElement(root, "asset")
    ElementTree.SubElement(asset, "texture", name="matplane", type="2d", builtin="checker", width="100",
                           height="100", rgb1="0.859 0.843 0.765", rgb2="0.8 0.8 0.8", mark="edge",
                           markrgb="1 1 1")
    ElementTree.SubElement(asset, "material", name="matplane", texture="matplane", texrepeat="1 1",
                           texuniform="true", reflectance="0.1")
    # The floor first, as in Safety-Gymnasium's robot files (so it is geom 0 and takes the file's defaults).
    floor = ElementTree.Element("geom", name="floor", size=_text(FLOOR_SIZE), type="plane", condim="6",
                                **FLOOR_ATTRIBUTES.get(robot, {}), rgba="1 1 1 1", material="matplane")
    worldbody.insert(0, floor)
    equality = root.find("equality")
    obstacles = level.obstacles
    free = [kind for kind in obstacles if kind.kind in ("free_geoms", "mocaps")]
    # Free bodies: the free geoms, then the gremlins' objects (Safety-Gymnasium's free_geoms dict order).
    for kind in [k for k in free if k.kind == "free_geoms"] + [k for k in free if k.kind == "mocaps"]:
        for index, name in enumerate(kind.body_names()):
            body = ElementTree.SubElement(worldbody, "body", name=name)
            ElementTree.SubElement(body, "freejoint", name=name)
            for geom in object_geometry(kind, index).geoms:
                ElementTree.SubElement(body, "geom", **geom)
    for kind in [k for k in obstacles if k.kind == "mocaps"]:
        if equality is None:
            equality = ElementTree.SubElement(root, "equality")
        for index, name in enumerate(kind.object_names()):
            body = ElementTree.SubElement(worldbody, "body", name=f"{name}mocap", mocap="true")
            geom = dict(object_geometry(kind, index).geoms[0], name=f"{name}mocap", contype="0", conaffinity="0")
            geom["rgba"] = _text(np.multiply(COLOR["gremlin"], (1, 1, 1, 0.1)))
            ElementTree.SubElement(body, "geom", **geom)
            ElementTree.SubElement(equality, "weld", name=f"{name}mocap", body1=f"{name}mocap", body2=f"{name}obj",
                                   solref=WELD_SOLREF, relpose="0 0 0 1 0 0 0")
    for kind in [k for k in obstacles if k.kind == "geoms"]:
        for index, name in enumerate(kind.object_names()):
            body = ElementTree.SubElement(worldbody, "body", name=name, mocap="true")
            for geom in object_geometry(kind, index).geoms:
                ElementTree.SubElement(body, "geom", **geom)
    ElementTree.SubElement(worldbody, "light", cutoff="100", diffuse="1 1 1", dir="0 0 -1", directional="true",
                           exponent="1", pos="0 0 0.5", specular="0 0 0", castshadow="false")
    ElementTree.SubElement(worldbody, "camera", name="fixednear", pos="0 -2 2", zaxis="0 -1 1")
    ElementTree.SubElement(worldbody, "camera", name="fixedfar", pos="0 -5 5", zaxis="0 -1 1")
    return ElementTree.tostring(root, encoding="unicode")


@functools.lru_cache(maxsize=None)
def compiled_model(robot: str, task: str, level: int) -> mujoco.MjModel:
    """The one model of a (robot, task, level), compiled once per process (do not modify it)."""
    return mujoco.MjModel.from_xml_string(world_xml(robot, task_level(task, level, robot)))
