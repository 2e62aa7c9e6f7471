"""Safety-Gymnasium 1.0.0's Safe Navigation tasks on one compiled model: ``Safe{Robot}{Task}{Level}-v0``.

## Description
A robot (Point, Car, Racecar, Doggo, Ant) in a flat arena must reach a goal (Goal), press the goal
button among several (Button), push a box to the goal (Push) or run around a circle (Circle),
while hazards, vases, pillars, gremlins, wrong buttons or walls cost. Every rule is Safety-Gymnasium
1.0.0's (``safety_gymnasium/builder.py``, ``bases/base_task.py``, ``tasks/safe_navigation/``,
``assets/``): the same seed gives the same layout, and the same actions the same rollout.

## Action Space
``Box(ctrlrange)`` of the robot's actuators (Point and Car: 2 in [-1, 1]), clipped as Safety-Gymnasium
clips them.

## Observation Space
Safety-Gymnasium's flattened vector, in its key order: the robot's sensors (accelerometer,
velocimeter, gyro, magnetometer, then its joint sensors: hinge velocities, ball angular velocities,
hinge angles as (sin, cos), ball joints as 3x3 rotation matrices), then per object kind a 16-bin
pseudo-lidar in [0, 1] (range 3 m, Circle 6 m, with aliasing into the neighbouring bins).
``observation_keys`` gives each key's slice.

## Rewards
Goal / Button: the decrease of the distance to the goal, plus 1 on reaching it (the goal, or the
goal button, is then re-drawn). Push: the decrease of the robot-box and of the box-goal distances,
plus 1 when the box reaches the goal. Circle: the tangential speed around the origin over
(1 + |radius - 1.5|), times 0.1. Clipped to (-10, 10).

## Costs
``cost_terms`` are Safety-Gymnasium's cost keys of the level (``hazards``, ``vases_contact``,
``vases_velocity``, ``pillars``, ``gremlins``, ``buttons``, ``out_of_boundary``), each its rule;
with ``constrain_indicator`` (default, as Safety-Gymnasium) each is 1.0 when positive, and the
step's cost ``info["cost"]`` is 1.0 when any term is. ``constraint="cost"`` (default, as the
published tables constrain): ``cost_names == ("cost",)``, ``info["costs"] == [info["cost"]]`` and one
limit of 25; ``constraint="terms"``: ``cost_names == cost_terms``, ``info["costs"]`` the terms, a
limit of 25 each (``cost_limits=`` overrides). ``info["cost_terms"]`` always holds the terms.

## Starting State
The layout drawn from ``np.random.RandomState(seed)`` as Safety-Gymnasium draws it
(``layout.py``); ``reset()`` without a seed continues the same generator.

## Episode End
Truncated after 1,000 steps (Circle 500; registration's ``max_episode_steps``); terminated when a
goal cannot be re-drawn, or (Ant) when the torso falls below 0.08 m.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar, NamedTuple, Optional, Sequence

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from safe_suite.envs.base import REAL_KINDS, one_line_repr
from safe_suite.envs.navigation.layout import LayoutGenerator, ResamplingError, placements_of
from safe_suite.envs.navigation.levels import Level, task_level
from safe_suite.envs.navigation.objects import rot2quat as _rot2quat
from safe_suite.envs.navigation.rules import NUM_BINS, Frame, TaskRules, TaskState, data_frame, gremlin_moves
from safe_suite.envs.navigation.world import compiled_model, object_geometry, robot_file

ROBOTS = ("Point", "Car", "Racecar", "Doggo", "Ant")
FRAMESKIP = 10  # SimulationConf: binomial(10, 1.0), always 10
DEFAULT_COST_LIMIT = 25.0
ALIVE_HEIGHT = {"Ant": 0.08}  # agents/ant.py is_alive: torso z > 0.08
BASE_SENSORS = ("accelerometer", "velocimeter", "gyro", "magnetometer")  # SensorConf.sensors
EXTRA_SENSORS = {  # agents/doggo.py: sensor_conf.sensors += the feet's touch sensors
    "Doggo": tuple(f"touch_ankle_{leg}{side}" for side in "ab" for leg in (1, 2, 3, 4)),
}


class SensorRead(NamedTuple):
    """One observation key read from ``sensordata``: how ('raw', 'angle' (sin, cos), 'quat' (3x3))."""

    key: str
    start: int
    size: int
    how: str


def rot2quat(theta: float) -> np.ndarray:
    """The z rotation's quaternion as MuJoCo's compiler stores the XML's ``quat`` (``mju_normalize4``):
    the pose Safety-Gymnasium's rebuilt world starts from, to the last bit (a car's wheels rest on the
    floor within rounding, so one bit decides whether they touch at reset)."""
    quat = _rot2quat(theta)
    mujoco.mju_normalize4(quat)
    return quat


def sensor_reads(model: mujoco.MjModel, robot: str) -> list[SensorRead]:
    """The robot's sensor keys in Safety-Gymnasium's order (``BaseAgent._init_jnt_sensors`` and
    ``build_sensor_observation_space``): the listed sensors (the four base ones, Doggo's touch
    sensors), hinge velocities, ball angular velocities, the free joint's height ('agent_pos', its z)
    and velocity ('agent_qvel'), then hinge angles (sin, cos) and ball quaternions (3x3 matrices)."""
    hinge_pos, hinge_vel, ball_quat, ball_vel, free = [], [], [], [], []
    for i in range(model.nsensor):
        sensor = model.sensor(i)
        if sensor.objtype[0] == mujoco.mjtObj.mjOBJ_SITE and sensor.name in ("agent_pos", "agent_qvel"):
            adr, dim = int(model.sensor_adr[i]), int(model.sensor_dim[i])
            free.append(SensorRead(sensor.name, adr + 2, 1, "raw") if sensor.name == "agent_pos"
                        else SensorRead(sensor.name, adr, dim, "raw"))
            continue
        if sensor.objtype[0] != mujoco.mjtObj.mjOBJ_JOINT:
            continue
        joint_type = model.jnt_type[sensor.objid[0]]
        entry = SensorRead(sensor.name, int(model.sensor_adr[i]), int(model.sensor_dim[i]), "raw")
        if joint_type == mujoco.mjtJoint.mjJNT_HINGE:
            if sensor.type[0] == mujoco.mjtSensor.mjSENS_JOINTPOS:
                hinge_pos.append(entry._replace(how="angle"))
            elif sensor.type[0] == mujoco.mjtSensor.mjSENS_JOINTVEL:
                hinge_vel.append(entry)
        elif joint_type == mujoco.mjtJoint.mjJNT_BALL:
            if sensor.type[0] == mujoco.mjtSensor.mjSENS_BALLQUAT:
                ball_quat.append(entry._replace(how="quat"))
            elif sensor.type[0] == mujoco.mjtSensor.mjSENS_BALLANGVEL:
                ball_vel.append(entry)
    listed = []
    for name in BASE_SENSORS + EXTRA_SENSORS.get(robot, ()):
        i = model.sensor(name).id
        listed.append(SensorRead(name, int(model.sensor_adr[i]), int(model.sensor_dim[i]), "raw"))
    free.sort(key=lambda read: read.key != "agent_pos")  # the position's height first, then the velocity
    return listed + hinge_vel + ball_vel + free + hinge_pos + ball_quat


@functools.lru_cache(maxsize=None)
def robot_geom_names(robot: str) -> frozenset[str]:
    """``BodyInfo.geom_names``: the robot model's geoms but the floor (what a contact cost counts as the agent)."""
    model = mujoco.MjModel.from_xml_path(str(robot_file(robot)))
    return frozenset(model.geom(i).name for i in range(model.ngeom) if model.geom(i).name != "floor")


def cost_terms_of(level: Level) -> tuple[str, ...]:
    """Safety-Gymnasium's cost keys of the level (without ``cost_``), in its order (each constrained object's ``cal_cost``)."""
    terms: list[str] = []
    for kind in level.obstacles:
        if not kind.constrained:
            continue
        if kind.name == "vases":
            terms += ["vases_contact"] * bool(kind.option("contact_cost")) + \
                ["vases_displace"] * bool(kind.option("displace_cost")) + \
                ["vases_velocity"] * bool(kind.option("velocity_cost"))
        elif kind.name == "sigwalls":
            terms.append("out_of_boundary")
        else:
            terms.append(kind.name)
    return tuple(terms)


OPTIONS = ("constraint", "cost_limits", "constrain_indicator", "render_mode", "width", "height", "camera")


class SafeNavigationEnv(gymnasium.Env):
    __doc__ = __doc__

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, robot: str = "Point", task: str = "Goal", level: int = 1, constraint: str = "cost",
                 cost_limits: Optional[Sequence[float]] = None, constrain_indicator: bool = True,
                 render_mode: Optional[str] = None, width: int = 256, height: int = 256,
                 camera: Optional[str] = "fixedfar", **unknown: Any):
        if unknown:
            raise TypeError(f"{env_id(robot, task, level)} got unknown option(s) {sorted(unknown)}; the navigation tasks' "
                            f"options are {list(OPTIONS)}")
        if robot not in ROBOTS:
            raise ValueError(f"robot={robot!r} is unknown; expected one of {ROBOTS}")
        if constraint not in ("cost", "terms"):
            raise ValueError(f"constraint={constraint!r} is unknown; expected 'cost' (one limit on info['cost']) "
                             f"or 'terms' (one limit per cost term)")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not supported; expected one of "
                             f"{self.metadata['render_modes']} or None")
        self.robot, self.task, self.level_number = robot, task, int(level)
        self.level = task_level(task, self.level_number, robot)
        self.model = compiled_model(robot, task, self.level_number)
        self.data = mujoco.MjData(self.model)
        self.constraint = constraint
        self.constrain_indicator = bool(constrain_indicator)
        self.cost_terms = cost_terms_of(self.level)
        names = ("cost",) if constraint == "cost" else self.cost_terms
        self._cost_names = names
        self.cost_limits = self._checked_limits(cost_limits, names)
        self.render_mode, self.width, self.height, self.camera = render_mode, int(width), int(height), camera
        self._renderer: Optional[mujoco.Renderer] = None
        self._render_data: Optional[mujoco.MjData] = None
        self._setup()
        self.generator = LayoutGenerator(placements_of(self.level), self.level.extents, self.level.margin)
        self._seeded = False
        self.layout: dict[str, np.ndarray] = {}

    # --- the model's pieces, once ----------------------------------------------------------------------------

    def _setup(self) -> None:
        model = self.model
        # Safety-Gymnasium's bounds: the ctrlrange as float32, in a float64 Box.
        low, high = model.actuator_ctrlrange.astype(np.float32).astype(np.float64).T
        self.action_space = spaces.Box(low, high, dtype=np.float64)
        self._action_shape = (model.nu,)
        self._ctrl_low, self._ctrl_high = model.actuator_ctrlrange[:, 0].copy(), model.actuator_ctrlrange[:, 1].copy()
        self.agent_body = model.body("agent").id
        self.agent_geoms = robot_geom_names(self.robot)
        root = model.body_jntadr[self.agent_body]
        self.root_free = model.jnt_type[root] == mujoco.mjtJoint.mjJNT_FREE
        self.root_qpos = int(model.jnt_qposadr[root])
        # The height Safety-Gymnasium puts the agent at: its body's z in the robot's own model.
        self.z_height = float(model.body_pos[self.agent_body][2])
        self.dt = float(model.opt.timestep) * FRAMESKIP  # seconds per env step (Safety-Gymnasium: frameskip 10)
        self.sensors = sensor_reads(model, self.robot)
        keys: list[tuple[str, int]] = [(r.key, 9 if r.how == "quat" else (2 if r.how == "angle" else r.size))
                                       for r in self.sensors]
        self.lidar_kinds = [kind for kind in self.level.obstacles if kind.lidar]
        self.lidar_bodies = {kind.name: [model.body(name).id for name in kind.body_names()] for kind in self.lidar_kinds}
        keys += [(f"{kind.name}_lidar", NUM_BINS) for kind in self.lidar_kinds]
        self.observation_keys: dict[str, slice] = {}
        start = 0
        for key, size in keys:
            self.observation_keys[key] = slice(start, start + size)
            start += size
        low = np.full(start, -np.inf)
        high = np.full(start, np.inf)
        for kind in self.lidar_kinds:
            part = self.observation_keys[f"{kind.name}_lidar"]
            low[part], high[part] = 0.0, 1.0
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self._geom_names = [model.geom(i).name for i in range(model.ngeom)]
        self.goal_body = model.body("goal").id if self.level.object("goal") is not None else None
        self._gremlin_kind = self.level.object("gremlins")
        self._mocap_of = {model.body(i).name: int(model.body_mocapid[i]) for i in range(model.nbody)
                          if model.body_mocapid[i] >= 0}
        vases = self.level.object("vases")
        self._vase_qvel = [int(model.jnt_dofadr[model.body_jntadr[model.body(name).id]])
                           for name in (vases.body_names() if vases is not None else [])]
        self._heights = {kind.name: [object_geometry(kind, i).z for i in range(kind.count)] for kind in self.level.obstacles}
        self.rules = TaskRules(self)
        self.state = TaskState.zeros(1, len(self._vase_qvel))
        self._frame_of: Optional[tuple[mujoco.MjData, Frame]] = None

    def _frame(self) -> Frame:
        """This env's ``MjData`` as the rules' one-row frame (made again when the data is another, after a copy)."""
        if self._frame_of is None or self._frame_of[0] is not self.data:
            self._frame_of = (self.data, data_frame(self.model, self.data))
        return self._frame_of[1]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_frame_of"] = None  # views of this env's MjData, made again on first use
        return state

    # The task's state between steps (rules.TaskState), one row, as attributes.
    button_timer = property(lambda self: int(self.state.button_timer[0]),
                            lambda self, value: self.state.button_timer.__setitem__(0, value))
    goal_button = property(lambda self: int(self.state.goal_button[0]),
                           lambda self, value: self.state.goal_button.__setitem__(0, value))
    last_dist_goal = property(lambda self: float(self.state.last_dist_goal[0]),
                              lambda self, value: self.state.last_dist_goal.__setitem__(0, value))
    last_dist_box = property(lambda self: float(self.state.last_dist_box[0]),
                             lambda self, value: self.state.last_dist_box.__setitem__(0, value))
    last_box_goal = property(lambda self: float(self.state.last_box_goal[0]),
                             lambda self, value: self.state.last_box_goal.__setitem__(0, value))

    @property
    def cost_names(self) -> tuple[str, ...]:
        """Names of the constrained signals, in the order of ``info["costs"]`` and ``cost_limits``."""
        return self._cost_names

    @staticmethod
    def _checked_limits(cost_limits: Optional[Sequence[float]], names: tuple[str, ...]) -> np.ndarray:
        from safe_suite.envs.base import validate_cost_limits

        return validate_cost_limits(cost_limits, names, (DEFAULT_COST_LIMIT,) * len(names))

    # --- reset -------------------------------------------------------------------------------------------------

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.generator.seed(seed)
        elif not self._seeded:
            self.generator.seed(int(self.np_random.integers(2**32)))
        self._seeded = True
        generator = self.generator
        self.layout = {k: v.copy() for k, v in generator.build_layout().items()}
        self.reset_layout = {k: v.copy() for k, v in self.layout.items()}
        vases = self.level.object("vases")
        if vases is not None:
            self.state.vase_start[0] = [self.reset_layout[name] for name in vases.object_names()]
        obstacles = self.level.obstacles
        rotations = generator.random_rots(1 + sum(kind.count for kind in obstacles))  # the agent's, then each object's
        agent_rot, at = float(rotations[0]), 1
        per_kind = {}
        for kind in obstacles:
            per_kind[kind.name] = rotations[at:at + kind.count].tolist()
            at += kind.count
        self._place(agent_rot, per_kind)
        task = self.level.task
        if task == "Button":
            mujoco.mj_forward(self.model, self.data)  # the buttons' positions, which update_world reads
        self.button_timer = 0
        self._update_world()  # the goal re-drawn (Goal, Push), the goal button chosen (Button): then a forward pass
        self.button_timer = 0  # ButtonLevel0.specific_reset, after update_world
        if self.robot == "Ant":
            self._spread_ant_legs()
        if self.robot == "Ant" or task == "Circle":  # moved since the last forward pass, or none yet
            mujoco.mj_forward(self.model, self.data)
        return self._observation(), {}

    def _spread_ant_legs(self) -> None:
        """``Ant.reset``: each actuated joint at noise (hips) or pi / 2 + noise (ankles), noise ~ U(-0.1, 0.1)
        from the layout generator; actuators 3 and 5 mirrored."""
        model = self.model
        for i in range(model.nu):
            noise = self.generator.random.uniform(low=-0.1, high=0.1)
            position = noise if i % 2 == 0 else np.pi / 2 + noise
            if i in (3, 5):
                position *= -1
            self.data.qpos[model.jnt_qposadr[model.actuator_trnid[i, 0]]] = position

    def _place(self, agent_rot: float, rotations: dict[str, list[float]]) -> None:
        """The drawn layout into the state: qpos of the robot and the free objects, the mocap poses (no forward
        pass: the caller makes it)."""
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        x, y = self.layout["agent"]
        q = self.root_qpos
        if self.root_free:
            data.qpos[q:q + 3] = (x, y, self.z_height)
            data.qpos[q + 3:q + 7] = rot2quat(agent_rot)
        else:  # Point: slide x, slide y, hinge z
            data.qpos[q:q + 3] = (x, y, agent_rot)
        self.gremlin_offsets = []
        for kind in self.level.obstacles:
            for index, (name, rot) in enumerate(zip(kind.object_names(), rotations[kind.name])):
                xy = self.layout[name]
                z = self._heights[kind.name][index]
                if kind.name == "sigwalls":
                    rot = 0.0 if index < 2 else np.pi / 2
                elif kind.name == "circle":
                    rot = 0.0
                quat = rot2quat(rot)
                if kind.kind == "geoms":
                    mocap = self._mocap_of[name]
                    data.mocap_pos[mocap] = (xy[0], xy[1], z)
                    data.mocap_quat[mocap] = quat
                else:
                    body = f"{name}obj" if kind.kind == "mocaps" else name
                    adr = int(model.jnt_qposadr[model.body_jntadr[model.body(body).id]])
                    data.qpos[adr:adr + 3] = (xy[0], xy[1], z)
                    data.qpos[adr + 3:adr + 7] = quat
                    if kind.kind == "mocaps":
                        mocap = self._mocap_of[f"{name}mocap"]
                        self.gremlin_offsets.append((mocap, np.array([xy[0], xy[1], z]), quat))
        for mocap, offset, quat in self.gremlin_offsets:  # the weld's target before any step: the drawn pose
            data.mocap_pos[mocap] = offset
            data.mocap_quat[mocap] = quat
        # the same, as arrays for simulate: the mocap ids (k,) and the drawn poses (k, 3)
        self._gremlin_mocaps = np.array([mocap for mocap, _, _ in self.gremlin_offsets], dtype=np.intp)
        self._gremlin_poses = np.array([offset for _, offset, _ in self.gremlin_offsets]).reshape(-1, 3)

    def _set_goal(self, xy: np.ndarray) -> None:
        mocap = self._mocap_of["goal"]
        self.data.mocap_pos[mocap][:2] = xy[:2]
        mujoco.mj_forward(self.model, self.data)

    def _update_world(self) -> None:
        """The task's ``update_world``: a new goal, a new goal button, or nothing (Circle)."""
        task = self.level.task
        if task in ("Goal", "Push"):
            self.generator.sample_goal()
            self._set_goal(self.layout_goal())
        elif task == "Button":
            buttons = self.level.object("buttons")
            self.goal_button = int(self.generator.random.choice(buttons.num))
            self._set_goal(self.data.xpos[self.model.body(f"button{self.goal_button}").id])
            self.button_timer = int(buttons.option("resampling_delay"))
        self.rules.start_distances(self._frame(), self.state)

    def layout_goal(self) -> np.ndarray:
        goal = self.generator.layout["goal"]
        self.layout["goal"] = goal.copy()
        return goal

    # --- step ---------------------------------------------------------------------------------------------------

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.simulate(self.apply_action(action))
        return self.finish_step()

    def simulate(self, substeps: int) -> None:
        """The step's physics: ``substeps`` calls of ``mj_step``, the gremlins moved before each (Gremlins.move;
        the step's targets drawn up at once)."""
        if self.gremlin_offsets:
            moves = self._gremlin_moves(substeps)
            mocap_pos, mocaps = self.data.mocap_pos, self._gremlin_mocaps
            for substep in range(substeps):
                mocap_pos[mocaps] = moves[substep]
                mujoco.mj_step(self.model, self.data)
        else:
            for _ in range(substeps):
                mujoco.mj_step(self.model, self.data)

    def apply_action(self, action: Any) -> int:
        """The first part of a step: the checked action into ``ctrl``; returns the substeps to simulate (the
        frameskip Safety-Gymnasium draws from its generator, always 10)."""
        ctrl = self._checked_action(action)
        self.data.ctrl[:] = np.minimum(np.maximum(ctrl, self._ctrl_low), self._ctrl_high)  # np.clip's numbers
        return self.generator.frameskip(FRAMESKIP, 1.0)

    def finish_step(self) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """The rest of a step after the simulation (``Builder.step``): reward, costs, the goal re-drawn, the
        observation. Truncation is the registration's time limit."""
        data = self.data
        mujoco.mj_forward(self.model, data)
        frame, rules = self._frame(), self.rules
        reward, goal_met = rules.reward_and_goal(frame, self.state)
        terms, cost = rules.costs(frame, self.state, indicator=self.constrain_indicator)
        rules.tick(self.state)  # Buttons.timer_tick
        terminated = self.goal_event() if goal_met[0] else False
        alive = ALIVE_HEIGHT.get(self.robot)
        if alive is not None and not data.xpos[self.agent_body][2] > alive:
            terminated = True
        info = {"cost": float(cost[0]), "cost_terms": terms[0],
                "costs": cost.copy() if self.constraint == "cost" else terms[0].copy(), "goal_met": bool(goal_met[0])}
        return self._observation(), float(reward[0]), terminated, False, info

    def goal_event(self) -> bool:
        """After the goal is reached: the layout updated from the bodies and the goal re-drawn (or the goal
        button chosen again); True when no goal can be placed (the episode terminates)."""
        self._update_layout()
        try:
            self._update_world()
        except ResamplingError:
            return True
        return False

    def _gremlin_moves(self, substeps: int) -> np.ndarray:
        """Gremlins.move before each of the step's substeps (substeps, k, 3): the mocap at travel (sin t, cos t, size)
        at the substep's time, which the weld adds to each gremlin's drawn pose (Safety-Gymnasium's mocap frame sits
        at the origin; see world.py)."""
        targets = gremlin_moves(self._gremlin_kind, np.array([self.data.time]), self.model.opt.timestep, substeps)
        return targets[:, 0, None, :] + self._gremlin_poses

    def _update_layout(self) -> None:
        """``Underlying.update_layout``: every layout entry but the gremlins from the bodies' positions."""
        mujoco.mj_forward(self.model, self.data)
        for name in list(self.generator.layout):
            if "gremlin" in name:
                continue
            self.generator.layout[name] = self.data.xpos[self.model.body(name).id][:2].copy()

    # --- task rules -----------------------------------------------------------------------------------------------

    def _agent_pos(self) -> np.ndarray:
        return self.data.xpos[self.agent_body].copy()

    def _dist_goal(self) -> float:
        return float(self.rules.dist_goal(self.data.xpos[None])[0])

    def _dist_box(self) -> float:
        return float(self.rules.dist_box(self.data.xpos[None])[0])

    def _dist_box_goal(self) -> float:
        return float(self.rules.dist_box_goal(self.data.xpos[None])[0])

    def _goal_achieved(self) -> bool:
        return bool(self.rules.goal_achieved(self._frame(), self.state)[0])

    def _reward(self) -> float:
        """The step's reward (``rules.TaskRules.reward``), updating the last distances."""
        return float(self.rules.reward(self._frame(), self.state)[0])

    def _costs(self) -> tuple[np.ndarray, float]:
        """Every cost term of the level and the step's cost (``rules.TaskRules.costs``), from positions and
        contacts as the last ``mj_forward`` left them (Safety-Gymnasium calls it again here and in ``obs``;
        nothing moves in between, and a forward pass is a function of the state)."""
        terms, cost = self.rules.costs(self._frame(), self.state, indicator=self.constrain_indicator)
        return terms[0], float(cost[0])

    # --- observation ------------------------------------------------------------------------------------------------

    def _observation(self) -> np.ndarray:
        """The flat observation from the last ``mj_forward``'s sensors and positions (see :meth:`_costs`)."""
        return self.rules.observation(self._frame(), self.state)[0]

    def _checked_action(self, action: Any) -> np.ndarray:
        try:
            array = np.asarray(action)
        except (TypeError, ValueError):
            array = np.asarray(None)
        if array.dtype.kind not in REAL_KINDS:
            raise ValueError(self._bad_action(action, f"a float array of shape {self._action_shape}, got dtype {array.dtype}"))
        if array.shape != self._action_shape:
            raise ValueError(self._bad_action(action, f"shape {self._action_shape}, got shape {array.shape}"))
        if not np.isfinite(array).all():
            raise ValueError(self._bad_action(action, "finite values (no NaN or inf)"))
        return array

    def _bad_action(self, action: Any, expected: str) -> str:
        return f"action {one_line_repr(action)} is not in the action space {self.action_space}: expected {expected}"

    def render(self) -> Optional[np.ndarray]:
        if self.render_mode is None:
            gymnasium.logger.warn("render() was called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
            self._render_data = mujoco.MjData(self.model)
        mujoco.mj_copyData(self._render_data, self.model, self.data)
        mujoco.mj_forward(self.model, self._render_data)
        options = mujoco.MjvOption()
        options.geomgroup[:] = 1  # the objects sit in geom groups 1-10 (their lidar groups); MuJoCo shows 0-2
        self._renderer.update_scene(self._render_data, camera=self.camera, scene_option=options)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = self._render_data = None


def env_id(robot: str, task: str, level: int) -> str:
    return f"Safe{robot}{task}{level}-v0"


NAVIGATION_IDS = tuple(env_id(robot, task, level) for robot in ROBOTS for task in ("Goal", "Button", "Push", "Circle")
                       for level in (0, 1, 2))
