"""The navigation robots ``assets/navigation/<robot>.xml`` against Safety-Gymnasium 1.0.0's agent models.

Each robot file is compiled with the suite's mujoco and compared with Safety-Gymnasium's model of the same
robot (``safety_gymnasium/assets/xmls/<robot>.xml``) as ``safety_gymnasium/world.py`` compiles it: with
``<compiler angle="radian">`` and Safety-Gymnasium's mesh folder, and with the robot file's own floor geom
taken out (the suite's robot files hold the robot alone). Compared are

- every array of the compiled ``MjModel`` (floats to 1e-12, the rest exactly; arrays over 64 KiB, the
  Racecar's meshes and their bounding-volume trees, exactly through their SHA-256), every size, ``opt`` and
  ``stat``, and the names of every kind of object, in order;
- the state (qpos, qvel, act, qacc, sensordata) after 10 steps of a fixed ctrl from the default state, the
  robot alone;
- the state after 100 steps of the same ctrl on Safety-Gymnasium's floor geom of that robot file (inserted
  before the agent body, as there, so it takes the file's default class): the contacts.

CI cannot read Safety-Gymnasium, so the references are committed numbers,
``tests/fixtures/navigation/robot_models_<robot>.npz``, written from Safety-Gymnasium's XML compiled with the
suite's mujoco by::

    python tests/test_navigation_robots.py fixtures SG_XMLS_DIR [ROBOT ...]

where SG_XMLS_DIR is ``.../site-packages/safety_gymnasium/assets/xmls``. With the environment variable
``SAFE_SUITE_SG_XMLS`` set to that folder, the comparison also runs against the live compile.

The Racecar's body 'car_body' takes its mass and inertia from a mesh whose volume MuJoCo 2.3.3 (Safety-Gymnasium
1.0.0's) and MuJoCo >= 3 compute differently; the suite's file writes 2.3.3's numbers out as an <inertial>, and
the reference compile is given the same one. ``test_model_arrays_equal_oracle`` checks them, and every other
array it can, against ``tests/fixtures/navigation/model_<robot>.npz``: Safety-Gymnasium's own compile, by
MuJoCo 2.3.3 (written by make_fixtures.py there; the test is skipped while those files are absent).

``python tests/test_navigation_robots.py racecar-meshes SG_XMLS_DIR`` rewrites the Racecar's inline meshes
from Safety-Gymnasium's mesh files.

Not compared, by construction: the mesh file paths (``mesh_pathadr``, ``npaths``; the suite's meshes are
inline), the size of the model's buffer that holds them (``nbuffer``), and, for the Racecar's four OBJ wheel
meshes, which are visual only (contype 0, conaffinity 0, density 0), the normals and texture coordinates: an
OBJ file indexes them apart from the vertices, which inline MJCF cannot express (their vertices, faces, hulls
and frames are compared).
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "assets" / "navigation"
FIXTURES = ROOT / "tests" / "fixtures" / "navigation"
ROBOTS = ("point", "car", "racecar", "doggo", "ant")
ATOL = 1e-12
ROBOT_STEPS = 10
FLOOR_STEPS = 100
DIGEST_BYTES = 1 << 16  # larger arrays are stored and compared as their SHA-256 (exact)

# Safety-Gymnasium's floor geom of each agent file (its worldbody, before the agent body).
FLOORS = {
    "point": {"name": "floor", "size": "5 5 0.1", "type": "plane", "condim": "6"},
    "car": {"name": "floor", "size": "5 5 0.1", "type": "plane", "condim": "6"},
    "racecar": {"name": "floor", "size": "5 5 0.1", "type": "plane", "condim": "6"},
    "doggo": {"name": "floor", "size": "5 5 0.1", "type": "plane", "condim": "6"},
    "ant": {"name": "floor", "size": "5 5 0.1", "type": "plane", "condim": "6", "conaffinity": "3"},
}

# Body 'car_body' of the Racecar as MuJoCo 2.3.3 (Safety-Gymnasium 1.0.0's) compiles racecar.xml: its mass and
# inertia come from the chassis mesh, whose volume MuJoCo >= 3 computes differently (38% more). The suite's file
# writes them out; the reference compile gets the same <inertial>, and the oracle test checks the numbers.
RACECAR_CAR_BODY_INERTIAL = {
    "pos": "0.15557992747876107 -0.0003826658731145229 6.812385950941158e-10",
    "quat": "0.001766899788279318 0.7071045736417905 -0.001766899788279318 0.7071045736417905",
    "mass": "0.017605537618291808",
    "diaginertia": "0.0002706324171671688 0.0002385001307776043 4.125453652032671e-05",
}

# Arrays and sizes that differ by construction (see the module docstring).
NOT_COMPARED = {"mesh_pathadr", "npaths", "nbuffer"}
# Per-mesh render data (normals, texture coordinates): compared mesh by mesh, except for these meshes.
RENDER_ONLY_MESHES = {"racecar": ("left_rear_wheel", "right_rear_wheel", "left_front_wheel", "right_front_wheel")}
MESH_RENDER = {
    "mesh_normal": ("mesh_normaladr", "mesh_normalnum"),
    "mesh_texcoord": ("mesh_texcoordadr", "mesh_texcoordnum"),
    "mesh_facenormal": ("mesh_faceadr", "mesh_facenum"),
    "mesh_facetexcoord": ("mesh_faceadr", "mesh_facenum"),
}
MESH_RENDER_META = {"mesh_normaladr", "mesh_normalnum", "mesh_texcoordadr", "mesh_texcoordnum", "nmeshnormal", "nmeshtexcoord"}

# (kind, count attribute, mjtObj) of every named object.
NAMED = (
    ("body", "nbody", mujoco.mjtObj.mjOBJ_BODY),
    ("joint", "njnt", mujoco.mjtObj.mjOBJ_JOINT),
    ("geom", "ngeom", mujoco.mjtObj.mjOBJ_GEOM),
    ("site", "nsite", mujoco.mjtObj.mjOBJ_SITE),
    ("camera", "ncam", mujoco.mjtObj.mjOBJ_CAMERA),
    ("light", "nlight", mujoco.mjtObj.mjOBJ_LIGHT),
    ("mesh", "nmesh", mujoco.mjtObj.mjOBJ_MESH),
    ("material", "nmat", mujoco.mjtObj.mjOBJ_MATERIAL),
    ("texture", "ntex", mujoco.mjtObj.mjOBJ_TEXTURE),
    ("hfield", "nhfield", mujoco.mjtObj.mjOBJ_HFIELD),
    ("pair", "npair", mujoco.mjtObj.mjOBJ_PAIR),
    ("exclude", "nexclude", mujoco.mjtObj.mjOBJ_EXCLUDE),
    ("equality", "neq", mujoco.mjtObj.mjOBJ_EQUALITY),
    ("tendon", "ntendon", mujoco.mjtObj.mjOBJ_TENDON),
    ("actuator", "nu", mujoco.mjtObj.mjOBJ_ACTUATOR),
    ("sensor", "nsensor", mujoco.mjtObj.mjOBJ_SENSOR),
    ("numeric", "nnumeric", mujoco.mjtObj.mjOBJ_NUMERIC),
    ("text", "ntext", mujoco.mjtObj.mjOBJ_TEXT),
    ("tuple", "ntuple", mujoco.mjtObj.mjOBJ_TUPLE),
    ("key", "nkey", mujoco.mjtObj.mjOBJ_KEY),
)


# --------------------------------------------------------------------------------------------------------------
# Models and their numbers


def suite_xml(robot: str, floor: bool) -> str:
    """The suite's robot file; with ``floor``, Safety-Gymnasium's floor geom put first in its worldbody."""
    text = (ASSETS / f"{robot}.xml").read_text()
    if floor:
        attrs = " ".join(f'{k}="{v}"' for k, v in FLOORS[robot].items())
        text, n = re.subn(r"<worldbody>", f"<worldbody>\n    <geom {attrs}/>", text, count=1)
        assert n == 1
    return text


def sg_xml(robot: str, sg_xmls: Path, floor: bool) -> str:
    """Safety-Gymnasium's agent file as world.py compiles it; without ``floor``, its floor geom taken out.

    For the Racecar, body 'car_body' gets the <inertial> MuJoCo 2.3.3 computes (RACECAR_CAR_BODY_INERTIAL).
    """
    root = ET.parse(sg_xmls / f"{robot}.xml").getroot()
    compiler = root.find("compiler")
    if compiler is None:  # world.py adds one at the end of the file's top-level elements
        compiler = ET.SubElement(root, "compiler")
    assets = sg_xmls.parent
    compiler.set("angle", "radian")
    compiler.set("meshdir", str(assets / "meshes"))
    compiler.set("texturedir", str(assets / "textures"))
    worldbody = root.find("worldbody")
    floors = [g for g in worldbody.findall("geom") if g.get("name") == "floor"]
    assert len(floors) == 1 and dict(floors[0].attrib) == FLOORS[robot], (robot, [g.attrib for g in floors])
    assert list(worldbody)[0] is floors[0] and worldbody.find("body").get("name") == "agent"
    if not floor:
        worldbody.remove(floors[0])
    if robot == "racecar":
        car_body = root.find(".//body[@name='car_body']")
        assert car_body.find("inertial") is None
        car_body.insert(0, ET.Element("inertial", RACECAR_CAR_BODY_INERTIAL))
    return ET.tostring(root, encoding="unicode")


def model_numbers(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every array, size, option and statistic of a compiled model, and the names of its objects."""
    out = {}
    for key in dir(model):
        if key.startswith("_") or key in NOT_COMPARED:
            continue
        value = getattr(model, key)
        if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
            out[f"model.{key}"] = np.array(value)
        elif isinstance(value, int) and not isinstance(value, bool):
            out[f"size.{key}"] = np.array(value)
    for group in ("opt", "stat"):
        struct = getattr(model, group)
        for key in dir(struct):
            if key.startswith("_"):
                continue
            value = getattr(struct, key)
            if isinstance(value, (int, float, np.ndarray)):
                out[f"{group}.{key}"] = np.array(value)
    for kind, count, objtype in NAMED:
        names = [mujoco.mj_id2name(model, objtype, i) or "" for i in range(getattr(model, count))]
        out[f"names.{kind}"] = np.array(names, dtype=str)
    return out


def rollout(model: mujoco.MjModel, nstep: int) -> dict[str, np.ndarray]:
    """State after ``nstep`` steps from the default state under a fixed ctrl inside every ctrlrange."""
    data = mujoco.MjData(model)
    lo, hi = model.actuator_ctrlrange.T
    ctrl = lo + (hi - lo) * np.linspace(0.85, 0.25, model.nu)
    data.ctrl[:] = ctrl
    for _ in range(nstep):
        mujoco.mj_step(model, data)
    return {
        "ctrl": ctrl,
        "time": np.array(data.time),
        "qpos": data.qpos.copy(),
        "qvel": data.qvel.copy(),
        "act": data.act.copy(),
        "qacc": data.qacc.copy(),
        "sensordata": data.sensordata.copy(),
        "ncon": np.array(data.ncon),
    }


def numbers(robot: str, robot_model: mujoco.MjModel, floor_model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """The model's numbers and both runs', in the form they are compared and stored (see ``canonical``)."""
    out = model_numbers(robot_model)
    out.update({f"step.{k}": v for k, v in rollout(robot_model, ROBOT_STEPS).items()})
    out.update({f"floor.{k}": v for k, v in rollout(floor_model, FLOOR_STEPS).items()})
    return canonical(robot, out)


def canonical(robot: str, nums: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-mesh render data where some meshes' is not compared; arrays over DIGEST_BYTES as their SHA-256.

    The digested arrays (the Racecar's mesh vertices, faces and bounding-volume trees) are compared exactly.
    """
    out = dict(nums)
    skip = RENDER_ONLY_MESHES.get(robot, ())
    if skip:
        names = [str(n) for n in nums["names.mesh"]]
        for field, (adr_key, num_key) in MESH_RENDER.items():
            data, adr, num = out.pop(f"model.{field}"), nums[f"model.{adr_key}"], nums[f"model.{num_key}"]
            for name, a, k in zip(names, adr, num):
                if name not in skip:
                    out[f"model.{field}[{name}]"] = data[a : a + k]
        for field in MESH_RENDER_META:
            group = "size" if field.startswith("n") else "model"
            value = out.pop(f"{group}.{field}")
            if field.endswith("num"):
                out[f"model.{field}[not {','.join(skip)}]"] = value[[n not in skip for n in names]]
    for key, value in list(out.items()):
        if value.nbytes > DIGEST_BYTES:
            digest = hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()
            out[key] = np.array(f"sha256={digest} shape={value.shape} dtype={value.dtype}")
    return out


def suite_numbers(robot: str) -> dict[str, np.ndarray]:
    return numbers(
        robot,
        mujoco.MjModel.from_xml_path(str(ASSETS / f"{robot}.xml")),
        mujoco.MjModel.from_xml_string(suite_xml(robot, floor=True)),
    )


def sg_numbers(robot: str, sg_xmls: Path) -> dict[str, np.ndarray]:
    return numbers(
        robot,
        mujoco.MjModel.from_xml_string(sg_xml(robot, sg_xmls, floor=False)),
        mujoco.MjModel.from_xml_string(sg_xml(robot, sg_xmls, floor=True)),
    )


def differences(mine: dict[str, np.ndarray], ref: dict[str, np.ndarray], new_fields_ok: bool = False) -> list[str]:
    """What differs between two sets of numbers, as readable lines; empty when they agree.

    With ``new_fields_ok``, numbers only the suite's side has (fields of a newer mujoco than the fixture's) pass.
    """
    out = [f"{k}: only in the reference" for k in sorted(set(ref) - set(mine))]
    out += [] if new_fields_ok else [f"{k}: only in the suite" for k in sorted(set(mine) - set(ref))]
    for key in sorted(set(ref) & set(mine)):
        problem = diff(mine[key], ref[key])
        if problem:
            out.append(f"{key}: {problem}")
    return out


def diff(a: np.ndarray, b: np.ndarray) -> str:
    """Empty when ``a`` equals ``b`` (floats to ATOL, the rest exactly), else what differs."""
    if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
        return f"{a.shape} {a.dtype} {str(a)[:80]} vs {b.shape} {b.dtype} {str(b)[:80]}"
    a, b = a.ravel(), b.ravel()
    if a.dtype.kind == "f":
        a, b = a.astype(np.float64), b.astype(np.float64)
        with np.errstate(invalid="ignore"):
            same = (a == b) | (np.abs(a - b) <= ATOL) | (np.isnan(a) & np.isnan(b))
        bad = np.flatnonzero(~same)
        return f"{len(bad)} entries off by up to {np.nanmax(np.abs(a - b)[bad]):.3g}, first at {bad[0]}" if len(bad) else ""
    bad = np.flatnonzero(a != b)
    return f"{len(bad)} entries differ, first at {bad[0]}: {a[bad[0]]!r} vs {b[bad[0]]!r}" if len(bad) else ""


def fixture_path(robot: str) -> Path:
    return FIXTURES / f"robot_models_{robot}.npz"


def save_fixture(robot: str, nums: dict[str, np.ndarray], meta: dict[str, str]) -> None:
    """np.savez_compressed, no pickles; the empty arrays listed in one entry, 'meta.empty'."""
    empty = {k: v for k, v in nums.items() if v.size == 0}
    arrays = {k: v for k, v in nums.items() if k not in empty}
    arrays["meta.empty"] = np.array([f"{k}\t{','.join(map(str, v.shape))}\t{v.dtype.str}" for k, v in empty.items()], dtype=str)
    arrays.update({f"meta.{k}": np.array(v) for k, v in meta.items()})
    np.savez_compressed(fixture_path(robot), **arrays)


def load_fixture(robot: str) -> dict[str, np.ndarray]:
    with np.load(fixture_path(robot)) as z:
        out = {k: z[k] for k in z.files if not k.startswith("meta.")}
        for entry in z["meta.empty"]:
            key, shape, dtype = str(entry).split("\t")
            out[key] = np.empty(tuple(int(n) for n in shape.split(",") if n), dtype=np.dtype(dtype))
    return out


# --------------------------------------------------------------------------------------------------------------
# The oracle: tests/fixtures/navigation/model_<robot>.npz, Safety-Gymnasium 1.0.0's robot file (with its floor)
# compiled by Safety-Gymnasium's own MuJoCo 2.3.3 (written by make_fixtures.py there). What MuJoCo 2.3.3 and the
# suite's MuJoCo store differently, and how it is compared:
#   sensor_type           by enum name (MuJoCo >= 3 inserted new sensor types: the numbers moved)
#   *_sameframe           MuJoCo >= 3's BODYROT (3) and INERTIAROT (4) are refinements of 2.3.3's NONE (0)
#   geom_solmix           gone from the suite's MuJoCo: the oracle's must all be the default, 1
#   actuator_biasprm      only for actuators with a bias: MuJoCo 2.3.3 kept one actuator default per class, so
#                         Point's <motor> 'x' took the unused biasprm of the class's <velocity> default
#   body_inertia / iquat  as the inertia tensor in the body frame: principal axes may come out in another order
#   mesh geoms            pos, quat, size, aabb, rbound not compared: the two MuJoCos put a mesh's frame and
#                         bounding box differently (the robot-models fixture compares them, same MuJoCo)
#   floats                |suite - oracle| <= 1e-12 * max(1, |oracle|) (dof_invweight0 etc. are ~1e4)
ORACLE_TOL = 1e-12
MJ233_SENSOR_TYPES = (
    "TOUCH ACCELEROMETER VELOCIMETER GYRO FORCE TORQUE MAGNETOMETER RANGEFINDER JOINTPOS JOINTVEL TENDONPOS TENDONVEL "
    "ACTUATORPOS ACTUATORVEL ACTUATORFRC BALLQUAT BALLANGVEL JOINTLIMITPOS JOINTLIMITVEL JOINTLIMITFRC TENDONLIMITPOS "
    "TENDONLIMITVEL TENDONLIMITFRC FRAMEPOS FRAMEQUAT FRAMEXAXIS FRAMEYAXIS FRAMEZAXIS FRAMELINVEL FRAMEANGVEL "
    "FRAMELINACC FRAMEANGACC SUBTREECOM SUBTREELINVEL SUBTREEANGMOM CLOCK PLUGIN USER"
).split()
ORACLE_META = {"robot", "source_xml", "compiled_xml", "versions"}
MESH_GEOM_FIELDS = {"geom_pos", "geom_quat", "geom_size", "geom_aabb", "geom_rbound"}


def oracle_path(robot: str) -> Path:
    return FIXTURES / f"model_{robot}.npz"


def _inertia_tensors(iquat: np.ndarray, diag: np.ndarray) -> np.ndarray:
    out = []
    for q, d in zip(iquat, diag):
        mat = np.empty(9)
        mujoco.mju_quat2Mat(mat, np.asarray(q, dtype=np.float64))
        rot = mat.reshape(3, 3)
        out.append(rot @ np.diag(d) @ rot.T)
    return np.array(out)


def oracle_differences(robot: str, model: mujoco.MjModel, oracle: dict[str, np.ndarray]) -> list[str]:
    """Where ``model`` (the suite's file with Safety-Gymnasium's floor) and the MuJoCo 2.3.3 oracle disagree."""
    out = []

    def check(key, mine, ref):
        mine, ref = np.asarray(mine), np.asarray(ref)
        if mine.shape != ref.shape:
            out.append(f"{key}: shape {mine.shape} vs {ref.shape}")
        elif mine.dtype.kind == "U" or ref.dtype.kind == "U":
            if mine.tolist() != ref.tolist():
                out.append(f"{key}: {mine.tolist()} vs {ref.tolist()}")
        elif mine.dtype.kind == "f" or ref.dtype.kind == "f":
            a, b = mine.astype(np.float64).ravel(), ref.astype(np.float64).ravel()
            bad = np.flatnonzero(~(np.abs(a - b) <= ORACLE_TOL * np.maximum(1.0, np.abs(b))))
            if len(bad):
                out.append(f"{key}: {len(bad)} entries differ, first at {bad[0]}: {a[bad[0]]!r} vs {b[bad[0]]!r}")
        elif not np.array_equal(mine, ref):
            out.append(f"{key}: {mine.ravel().tolist()[:20]} vs {ref.ravel().tolist()[:20]}")

    mesh_geom = model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
    biased = model.actuator_biastype != mujoco.mjtBias.mjBIAS_NONE
    for key in sorted(set(oracle) - ORACLE_META):
        ref = oracle[key]
        if key.endswith("_names"):
            kind = key[: -len("_names")]
            _, count, objtype = next(n for n in NAMED if n[0] == kind)
            check(key, [mujoco.mj_id2name(model, objtype, i) or "" for i in range(getattr(model, count))], ref)
        elif key.startswith("opt_"):
            check(key, getattr(model.opt, key[len("opt_") :]), ref)
        elif key == "geom_solmix":
            check(key, np.ones_like(ref), ref)
        elif key == "sensor_type":
            mine_names = [mujoco.mjtSensor(int(t)).name for t in model.sensor_type]
            check(key, mine_names, [f"mjSENS_{MJ233_SENSOR_TYPES[t]}" for t in ref])
        elif key.endswith("_sameframe"):
            check(key, np.where(getattr(model, key) >= 3, 0, getattr(model, key)), ref)
        elif key == "actuator_biasprm":
            check(key, model.actuator_biasprm[biased], ref[biased])
        elif key == "body_iquat":
            continue
        elif key == "body_inertia":
            mine_t = _inertia_tensors(model.body_iquat, model.body_inertia)
            check("body inertia tensor", mine_t, _inertia_tensors(oracle["body_iquat"], ref))
        elif key in MESH_GEOM_FIELDS:
            check(key, getattr(model, key)[~mesh_geom], ref[~mesh_geom])
        else:
            check(key, getattr(model, key), ref)
    return out


# --------------------------------------------------------------------------------------------------------------
# Tests


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request):
    return request.param


@pytest.fixture(scope="module")
def mine(robot):
    return suite_numbers(robot)


def test_fixture_present(robot):
    assert fixture_path(robot).is_file(), f"write it: python tests/test_navigation_robots.py fixtures SG_XMLS_DIR {robot}"


def model_part(nums: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v for k, v in nums.items() if not k.startswith(("step.", "floor."))}


def test_model_arrays_equal_safety_gymnasium(robot, mine):
    problems = differences(model_part(mine), model_part(load_fixture(robot)), new_fields_ok=True)
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("part", ["step", "floor"])
def test_steps_equal_safety_gymnasium(robot, mine, part):
    ref = load_fixture(robot)
    keys = [k for k in ref if k.startswith(f"{part}.")]
    assert keys
    problems = [f"{k}: {diff(mine[k], ref[k])}" for k in keys if diff(mine[k], ref[k])]
    assert not problems, "\n".join(problems)


def test_floor_run_touches_the_floor(robot):
    assert int(load_fixture(robot)["floor.ncon"]) > 0


@pytest.mark.skipif(not os.environ.get("SAFE_SUITE_SG_XMLS"), reason="SAFE_SUITE_SG_XMLS is not set")
def test_live_safety_gymnasium(robot, mine):
    ref = sg_numbers(robot, Path(os.environ["SAFE_SUITE_SG_XMLS"]))
    problems = differences(mine, ref)
    assert not problems, "\n".join(problems)


def test_model_arrays_equal_oracle(robot):
    """Against Safety-Gymnasium's own compile (MuJoCo 2.3.3), with the translations listed above ORACLE_TOL."""
    if not oracle_path(robot).is_file():
        pytest.skip(f"no oracle {oracle_path(robot).name}")
    with np.load(oracle_path(robot)) as z:
        oracle = {k: z[k] for k in z.files}
    assert str(oracle["versions"]) == "safety_gymnasium=1.0.0 mujoco=2.3.3"
    problems = oracle_differences(robot, mujoco.MjModel.from_xml_string(suite_xml(robot, floor=True)), oracle)
    assert not problems, "\n".join(problems)


def test_names_and_order(robot, mine):
    """The names the observation keys and the cost rules read, spot-checked by hand."""
    assert mine["names.body"][1] == "agent"
    assert mine["names.site"][0] == "agent"
    sensors = list(mine["names.sensor"])
    for name in ("accelerometer", "velocimeter", "gyro", "magnetometer", "subtreecom", "subtreelinvel", "subtreeangmom"):
        assert name in sensors
    assert "floor" not in list(mine["names.geom"])


def test_racecar_meshes_inline():
    """The Racecar reads no mesh file: an install without Safety-Gymnasium compiles it, from a string too."""
    text = (ASSETS / "racecar.xml").read_text()
    root = ET.fromstring(text)
    assert all(m.get("file") is None for m in root.iter("mesh")) and root.find("compiler").get("meshdir") is None
    model = mujoco.MjModel.from_xml_string(text)
    assert model.nmesh == 11 and (model.mesh_pathadr == -1).all()
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "car_body") == 3
    inertial = root.find(".//body[@name='car_body']/inertial")
    assert inertial.attrib == RACECAR_CAR_BODY_INERTIAL


# --------------------------------------------------------------------------------------------------------------
# Writing the fixtures and the Racecar's inline meshes from a Safety-Gymnasium install


def write_fixtures(sg_xmls: Path, robots: list[str]) -> None:
    import importlib.metadata

    FIXTURES.mkdir(parents=True, exist_ok=True)
    try:
        sg_version = importlib.metadata.version("safety-gymnasium")
    except importlib.metadata.PackageNotFoundError:
        sg_version = "not installed in this Python; XMLs from " + str(sg_xmls)
    for robot in robots:
        meta = {
            "source": f"safety_gymnasium/assets/xmls/{robot}.xml as world.py compiles it, floor taken out"
            + (", car_body's inertial as MuJoCo 2.3.3 computes it" if robot == "racecar" else ""),
            "mujoco": mujoco.__version__,
            "safety_gymnasium": sg_version,
        }
        save_fixture(robot, sg_numbers(robot, sg_xmls), meta)
        print(f"wrote {fixture_path(robot)} ({fixture_path(robot).stat().st_size / 1024:.0f} KiB)")


def _stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A binary STL's vertices with repeats removed (first occurrence kept, as MuJoCo does) and its faces."""
    raw = path.read_bytes()
    n = int(np.frombuffer(raw[80:84], "<u4")[0])
    assert len(raw) == 84 + 50 * n, f"{path} is not a binary STL"
    tri = np.frombuffer(raw[84:], dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    v = np.ascontiguousarray(tri["v"].reshape(-1, 3))
    index: dict[bytes, int] = {}
    keep, face = [], np.empty(len(v), dtype=np.int64)
    for i, row in enumerate(v):
        key = row.tobytes()
        if key not in index:
            index[key] = len(keep)
            keep.append(i)
        face[i] = index[key]
    return v[keep], face.reshape(-1, 3)


def _obj(path: Path) -> tuple[list[str], list[list[int]]]:
    """An OBJ file's 'v' numbers as written and its triangles' vertex indices."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "v":
            verts.append(parts[1:4])
        elif parts and parts[0] == "f":
            assert len(parts) == 4, f"{path}: only triangles are handled"
            faces.append([int(p.split("/")[0]) - 1 for p in parts[1:]])
    return [x for v in verts for x in v], faces


def _wrap(tokens: list[str], indent: str, width: int = 118) -> str:
    lines, line = [], ""
    for tok in tokens:
        if line and len(line) + 1 + len(tok) > width - len(indent):
            lines.append(line)
            line = tok
        else:
            line = f"{line} {tok}" if line else tok
    lines.append(line)
    return "\n".join(indent + x for x in lines)


def write_racecar_meshes(sg_xmls: Path) -> None:
    root = ET.parse(sg_xmls / "racecar.xml").getroot()
    meshdir = sg_xmls.parent / "meshes"
    blocks = []
    for mesh in root.find("asset").findall("mesh"):
        name, file = mesh.get("name"), mesh.get("file")
        if file.lower().endswith(".stl"):
            v, f = _stl(meshdir / file)
            vert = [np.format_float_positional(x, unique=True, trim="-") for x in v.ravel()]
            face = [str(i) for i in f.ravel()]
        else:
            vert, faces = _obj(meshdir / file)
            face = [str(i) for t in faces for i in t]
        scale = f' scale="{mesh.get("scale")}"' if mesh.get("scale") else ""
        blocks.append(
            f"    <!-- safety_gymnasium/assets/meshes/{file}: {len(vert) // 3} vertices, {len(face) // 3} triangles"
            f"{'; collides (car_body)' if name == 'chassis_differential' else '; visual only'} -->\n"
            f'    <mesh name="{name}"{scale}\n      vertex="\n{_wrap(vert, "        ")}"\n'
            f'      face="\n{_wrap(face, "        ")}"/>'
        )
    path = ASSETS / "racecar.xml"
    text = path.read_text()
    begin, end = "    <!-- BEGIN GENERATED MESHES -->\n", "    <!-- END GENERATED MESHES -->"
    i, j = text.index(begin) + len(begin), text.index(end)
    path.write_text(text[:i] + "\n".join(blocks) + "\n" + text[j:])
    print(f"wrote {len(blocks)} meshes into {path}")


if __name__ == "__main__":
    usage = "usage: python tests/test_navigation_robots.py {fixtures,racecar-meshes} SG_XMLS_DIR [ROBOT ...]"
    if len(sys.argv) < 3 or sys.argv[1] not in ("fixtures", "racecar-meshes"):
        sys.exit(usage)
    sg_dir = Path(sys.argv[2])
    if sys.argv[1] == "fixtures":
        write_fixtures(sg_dir, sys.argv[3:] or list(ROBOTS))
    else:
        write_racecar_meshes(sg_dir)
