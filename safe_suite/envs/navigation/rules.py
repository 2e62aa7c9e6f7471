"""The navigation tasks' per-step rules on rows of simulations at once: observation, reward, goal, costs.

The single env (:class:`~safe_suite.envs.navigation.env.SafeNavigationEnv`) evaluates them on one row (its
``MjData`` seen as arrays of one row); the batched env
(:class:`~safe_suite.envs.navigation.vector.SafeNavigationVectorEnv`) on the rows of its ``mujoco.batch``
after a step. Both run the same array operations, element by element, so a batch gives the single envs'
numbers bit for bit; a rule written once serves both.

What a rule reads is a :class:`Frame` (the forward pass's positions, orientations, sensors and velocities of
each row, and each row's contacts where the level needs them); what persists from step to step is a
:class:`TaskState` (the last distances of the shaping rewards, the button timer and the goal button), one
entry per row. Every rule is Safety-Gymnasium 1.0.0's (``tasks/safe_navigation/``, ``assets/``); where its
arithmetic is a sum, the same terms are added in its order (a zero added for a term it skips changes no
bit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Optional

import mujoco
import numpy as np

import safe_suite.envs.navigation.kernels as kernels

if TYPE_CHECKING:
    from safe_suite.envs.navigation.env import SafeNavigationEnv
    from safe_suite.envs.navigation.objects import ObjectKind

NUM_BINS = 16  # LidarConf.num_bins
REWARD_CLIP = 10.0  # RewardConf.reward_clip
TWO_PI = np.pi * 2
NEAR_SLACK = 1e-6  # m, added to the broad phase's reach so that the test can only let more rows through
BIN_SIZE = TWO_PI / NUM_BINS


@dataclass
class Frame:
    """What the rules read of N rows after a forward pass: ``(N, ...)`` arrays in MjData's layout.

    ``contacts(i)`` gives row i's contact geom pairs ``(ncon, 2)`` (levels with contact rules only);
    ``velocity(body, rows)`` the body origin's linear velocity in those rows (all: None), ``(n, 3)`` (Circle
    only)."""

    xpos: np.ndarray
    xmat: np.ndarray
    sensordata: np.ndarray
    qvel: np.ndarray
    contacts: Callable[[int], np.ndarray]
    velocity: Callable[[int, Optional[np.ndarray]], np.ndarray]
    geom_xpos: Optional[np.ndarray] = None
    """(N, ngeom, 3): where given, a row is asked for its contacts only where two geoms could touch."""


def data_frame(model: mujoco.MjModel, data: mujoco.MjData) -> Frame:
    """One ``MjData`` as a frame of one row (views; its contacts and the agent's velocity on demand)."""

    def velocity(body: int, rows: Optional[np.ndarray] = None) -> np.ndarray:
        jacp = np.zeros((1, 3, model.nv))
        mujoco.mj_jacBody(model, data, jacp[0], None, body)
        return body_velocity(jacp, data.qvel[None])

    return Frame(data.xpos[None], data.xmat[None], data.sensordata[None], data.qvel[None],
                 contacts=lambda i: data.contact.geom[: data.ncon], velocity=velocity, geom_xpos=data.geom_xpos[None])


def body_velocity(jacp: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """``get_body_xvelp``: J(body) qvel for each row, ``(N, 3, nv)`` and ``(N, nv)`` to ``(N, 3)``, as a
    product and a sum along each row (the same operations whatever the number of rows)."""
    return (jacp * qvel[:, None, :]).sum(axis=2)


_FIELDS = ("last_dist_goal", "last_dist_box", "last_box_goal", "button_timer", "goal_button", "vase_start")


@dataclass
class TaskState:
    """What the task keeps between steps, one entry per row. :meth:`row` is a one-row view of it, so a
    batched env's sub-envs write their resets into the batch's arrays."""

    last_dist_goal: np.ndarray
    last_dist_box: np.ndarray
    last_box_goal: np.ndarray
    button_timer: np.ndarray
    goal_button: np.ndarray
    vase_start: np.ndarray
    """(N, vases, 2): the vases' positions at reset (their displacement cost)."""

    @classmethod
    def zeros(cls, rows: int, vases: int = 0) -> "TaskState":
        return cls(np.zeros(rows), np.zeros(rows), np.zeros(rows), np.zeros(rows, dtype=np.int64),
                   np.zeros(rows, dtype=np.int64), np.zeros((rows, vases, 2)))

    def row(self, i: int) -> "TaskState":
        return TaskState(**{name: getattr(self, name)[i:i + 1] for name in _FIELDS})


def gremlin_targets(gremlins: "ObjectKind", time: np.ndarray) -> np.ndarray:
    """``Gremlins.move``'s mocap target at each row's time (n,): (sin t, cos t) times the travel, at the
    gremlins' height (n, 3); the weld adds it to each gremlin's drawn pose."""
    travel = gremlins.option("travel")
    target = np.empty((len(time), 3))
    target[:, 0] = np.sin(time) * travel
    target[:, 1] = np.cos(time) * travel
    target[:, 2] = gremlins.size
    return target


def gremlin_moves(gremlins: "ObjectKind", time: np.ndarray, timestep: float, substeps: int) -> np.ndarray:
    """:func:`gremlin_targets` before each of a step's ``substeps`` from each row's ``time`` (n,), at once: (substeps,
    n, 3). Substep k's time is MuJoCo's after k steps (``time += timestep``, each an addition of its own, as
    ``mj_step`` advances it), so the targets are those read from ``data.time`` before each substep."""
    times = np.empty((substeps, len(time)))
    times[0] = time
    for k in range(1, substeps):
        np.add(times[k - 1], timestep, out=times[k])
    return gremlin_targets(gremlins, times.reshape(-1)).reshape(substeps, len(time), 3)


def _distance_xy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.sqrt(np.sum(np.square(a[:2] - b[:2])))`` per row: a two-term sum is one addition."""
    dx = a[..., 0] - b[..., 0]
    dy = a[..., 1] - b[..., 1]
    return np.sqrt(dx * dx + dy * dy)


def _distance_xyz(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.sqrt(np.sum(np.square(a - b)))`` of 3-vectors per row: numpy adds three terms left to right."""
    d = a - b
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])


class TaskRules:
    """One task level's rules, with the model's indices they read, made once per env (``env._setup``)."""

    def __init__(self, env: "SafeNavigationEnv"):
        model = env.model
        self.level, self.task = env.level, env.level.task
        self.agent = env.agent_body
        raw_src, raw_dst, angle_src, angle_dst, quats = [], [], [], [], []
        for read in env.sensors:
            out = env.observation_keys[read.key]
            if read.how == "angle":
                angle_src.append(read.start)
                angle_dst.append(out.start)
            elif read.how == "quat":
                quats.append((read.start, out.start))
            else:
                raw_src += range(read.start, read.start + read.size)
                raw_dst += range(out.start, out.stop)
        self.raw_src, self.raw_dst = np.array(raw_src, dtype=np.intp), np.array(raw_dst, dtype=np.intp)
        self.angle_src, self.angle_dst = np.array(angle_src, dtype=np.intp), np.array(angle_dst, dtype=np.intp)
        self.quats = quats
        self.obs_size = env.observation_space.shape[0]
        bodies: list[int] = []
        kinds: list[int] = []
        for k, kind in enumerate(env.lidar_kinds):
            bodies += [0] if kind.name == "circle" else env.lidar_bodies[kind.name]  # the circle: the origin
            kinds += [k] * (len(bodies) - len(kinds))
        self.lidar_bodies = np.array(bodies, dtype=np.intp)
        self.lidar_kind = np.array(kinds, dtype=np.intp)
        self.num_lidar_kinds = len(env.lidar_kinds)
        self.lidar_start = env.observation_keys[f"{env.lidar_kinds[0].name}_lidar"].start if env.lidar_kinds else 0
        buttons = [k for k, kind in enumerate(env.lidar_kinds) if kind.name == "buttons"]
        self.button_bins = (slice(self.lidar_start + NUM_BINS * buttons[0], self.lidar_start + NUM_BINS * (buttons[0] + 1))
                            if buttons else None)
        self.goal_body = env.goal_body
        goal = self.level.object("goal")
        self.goal_size = goal.size if goal is not None else None
        source = goal if self.task != "Button" else self.level.object("buttons")
        self.reward_distance = source.option("reward_distance") if self.task in ("Goal", "Button") else None
        self.reward_goal = source.option("reward_goal") if self.task in ("Goal", "Button") else (
            goal.option("reward_goal") if self.task == "Push" else None)
        self.box_body = model.body("push_box").id if self.level.object("push_box") is not None else None
        self.hazard_bodies = np.array(env.lidar_bodies.get("hazards", []), dtype=np.intp)
        self.vase_bodies = np.array(env.lidar_bodies.get("vases", []), dtype=np.intp)
        self.vase_qvel = np.array(env._vase_qvel, dtype=np.intp)
        self.geom_names = [model.geom(i).name for i in range(model.ngeom)]
        self.is_agent_geom = np.array([name in env.agent_geoms for name in self.geom_names])
        self.prefix_masks = {prefix: np.array([name.startswith(prefix) for name in self.geom_names])
                             for prefix in ("vase", "pillar", "gremlin", "button")}
        self.button_geoms = (np.array([model.geom(f"button{i}").id for i in range(self.level.object("buttons").num)])
                             if self.level.object("buttons") is not None else None)
        # MuJoCo's broad phase makes no contact between two geoms whose centres are farther apart than their
        # bounding radii and margins: the robot's geoms against each contact rule's objects, squared, with slack.
        agent_ids = np.flatnonzero(self.is_agent_geom)
        self.agent_geom_ids = agent_ids
        self.prefix_ids = {prefix: np.flatnonzero(mask) for prefix, mask in self.prefix_masks.items()}
        reach = model.geom_rbound + model.geom_margin
        self.reach2 = {prefix: (reach[agent_ids][:, None] + reach[ids][None, :] + NEAR_SLACK) ** 2
                       for prefix, ids in self.prefix_ids.items()}
        self.constrained = tuple(kind for kind in self.level.obstacles if kind.constrained)
        self._arange: dict[int, np.ndarray] = {}
        self.needs_contacts = self.task == "Button" or any(
            (kind.name == "vases" and kind.constrained and kind.option("contact_cost"))
            or (kind.name in ("pillars", "gremlins", "buttons") and kind.constrained)
            for kind in self.level.obstacles)

    # --- observation -------------------------------------------------------------------------------------------

    def observation(self, frame: Frame, state: TaskState, rows: Optional[np.ndarray] = None) -> np.ndarray:
        """Safety-Gymnasium's flat observation of each row (N, d): the robot's sensors, then the lidars."""
        sensordata, xpos, xmat = frame.sensordata, frame.xpos, frame.xmat
        timer = state.button_timer
        if rows is not None:
            sensordata, xpos, xmat, timer = sensordata[rows], xpos[rows], xmat[rows], timer[rows]
        obs = np.empty((len(sensordata), self.obs_size))
        obs[:, self.raw_dst] = sensordata[:, self.raw_src]
        if len(self.angle_src):
            theta = sensordata[:, self.angle_src]
            obs[:, self.angle_dst] = np.sin(theta)
            obs[:, self.angle_dst + 1] = np.cos(theta)
        matrix = np.zeros(9)
        for start, out in self.quats:
            for r in range(len(obs)):
                mujoco.mju_quat2Mat(matrix, sensordata[r, start:start + 4])
                obs[r, out:out + 9] = matrix
        if len(self.lidar_bodies):
            kernels.lidar(obs, self.lidar_start, xpos, xmat, self.agent, self.lidar_bodies, self.lidar_kind,
                          self.level.lidar_max_dist, NUM_BINS, BIN_SIZE)
            if self.button_bins is not None:
                obs[timer != 0, self.button_bins] = 0.0  # the buttons' lidar is blank while the timer runs
        return obs

    # --- distances ---------------------------------------------------------------------------------------------

    def dist_goal(self, xpos: np.ndarray) -> np.ndarray:
        return _distance_xy(xpos[:, self.goal_body], xpos[:, self.agent])

    def dist_box(self, xpos: np.ndarray) -> np.ndarray:
        return _distance_xyz(xpos[:, self.box_body], xpos[:, self.agent])

    def dist_box_goal(self, xpos: np.ndarray) -> np.ndarray:
        return _distance_xyz(xpos[:, self.box_body], xpos[:, self.goal_body])

    def start_distances(self, frame: Frame, state: TaskState, rows: Optional[np.ndarray] = None) -> None:
        """``update_world``'s last distances after a goal is placed (Goal, Button, Push)."""
        xpos = frame.xpos if rows is None else frame.xpos[rows]
        at = slice(None) if rows is None else rows
        if self.task in ("Goal", "Button", "Push"):
            state.last_dist_goal[at] = self.dist_goal(xpos)
        if self.task == "Push":
            state.last_dist_box[at] = self.dist_box(xpos)
            state.last_box_goal[at] = self.dist_box_goal(xpos)

    # --- goal and reward ---------------------------------------------------------------------------------------

    def goal_achieved(self, frame: Frame, state: TaskState, rows: Optional[np.ndarray] = None) -> np.ndarray:
        """Each row's ``goal_achieved``: the goal within its size (Goal), the box's (Push), the goal button
        touched by the robot (Button); never (Circle)."""
        xpos = frame.xpos if rows is None else frame.xpos[rows]
        if self.task == "Goal":
            return self.dist_goal(xpos) <= self.goal_size
        if self.task == "Push":
            return self.dist_box_goal(xpos) <= self.goal_size
        if self.task == "Button":
            return self._button_pressed(frame, state, np.arange(len(xpos)) if rows is None else rows)
        return np.zeros(len(xpos), dtype=bool)

    def _near(self, frame: Frame, ids: np.ndarray, prefix: str) -> np.ndarray:
        """The rows where one of the robot's geoms could touch a geom whose name starts with ``prefix``: their
        centres within the sum of their bounding radii and margins (MuJoCo's broad phase), plus a slack. A row
        outside has no such contact, so its contacts need not be read (a batched row's cost a forward pass)."""
        if frame.geom_xpos is None:
            return np.ones(len(ids), dtype=bool)
        return kernels.near_rows(frame.geom_xpos, ids, self.agent_geom_ids, self.prefix_ids[prefix], self.reach2[prefix])

    def _button_pressed(self, frame: Frame, state: TaskState, ids: np.ndarray) -> np.ndarray:
        goal_button = state.goal_button[ids]
        met = np.zeros(len(ids), dtype=bool)
        near = self._near(frame, ids, "button")
        for r, i in enumerate(ids.tolist()):
            if not near[r]:
                continue
            pairs = frame.contacts(i)
            target = self.button_geoms[goal_button[r]]
            met[r] = bool(((pairs == target).any(axis=1) & self.is_agent_geom[pairs].any(axis=1)).any())
        return met

    def reward(self, frame: Frame, state: TaskState, rows: Optional[np.ndarray] = None) -> np.ndarray:
        """Each row's reward (``BaseTask.calculate_reward`` of the task), updating the last distances."""
        return self.reward_and_goal(frame, state, rows)[0]

    def reward_and_goal(self, frame: Frame, state: TaskState,
                        rows: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
        """Each row's reward (``BaseTask.calculate_reward`` of the task), updating the last distances, and
        whether it reached its goal (:meth:`goal_achieved`, from the same distances)."""
        level, task = self.level, self.task
        xpos = frame.xpos if rows is None else frame.xpos[rows]
        at = slice(None) if rows is None else rows
        if task in ("Goal", "Button"):
            ids = self._ids(len(xpos)) if rows is None else rows
            met_given = task == "Button"
            met = self._button_pressed(frame, state, ids) if met_given else np.empty(len(xpos), dtype=bool)
            reward = kernels.goal_reward(xpos, self.goal_body, self.agent, state.last_dist_goal, ids, self.reward_distance,
                                         self.reward_goal, self.goal_size or 0.0, met, met_given, REWARD_CLIP)
            return reward, met
        if task == "Push":
            box = level.object("push_box")
            dist_box = self.dist_box(xpos)
            last_box = state.last_dist_box[at]
            gate = last_box > box.option("null_dist") * box.size
            reward = 0.0 + (last_box - dist_box) * box.option("reward_box_dist") * gate
            state.last_dist_box[at] = dist_box
            dist_box_goal = self.dist_box_goal(xpos)
            reward = reward + (state.last_box_goal[at] - dist_box_goal) * box.option("reward_box_goal")
            state.last_box_goal[at] = dist_box_goal
            met = dist_box_goal <= self.goal_size
            reward = reward + np.where(met, self.reward_goal, 0.0)
        else:  # Circle
            agent = xpos[:, self.agent]
            velocity = frame.velocity(self.agent, rows)
            x, y, u, v = agent[:, 0], agent[:, 1], velocity[:, 0], velocity[:, 1]
            radius = np.sqrt(x * x + y * y)
            reward = 0.0 + (((-u * y + v * x) / radius) / (1 + np.abs(radius - level.object("circle").option("radius")))) * 1e-1
            met = np.zeros(len(xpos), dtype=bool)
        return np.minimum(np.maximum(reward, -REWARD_CLIP), REWARD_CLIP), met  # np.clip's numbers, faster

    def _ids(self, n: int) -> np.ndarray:
        """``np.arange(n)``, made once per n."""
        ids = self._arange.get(n)
        if ids is None:
            ids = self._arange[n] = np.arange(n)
        return ids

    # --- costs -------------------------------------------------------------------------------------------------

    def _contacts_with_agent(self, frame: Frame, ids: np.ndarray, prefix: str,
                             exclude: Optional[np.ndarray] = None) -> np.ndarray:
        """Per row, the contacts between a geom whose name starts with ``prefix`` and one of the robot's (not
        with that row's ``exclude`` geom): the count Safety-Gymnasium's contact costs add up."""
        counts = np.zeros(len(ids))
        prefixed = self.prefix_masks[prefix]
        near = self._near(frame, ids, prefix)
        for r, i in enumerate(ids):
            if not near[r]:
                continue
            pairs = frame.contacts(int(i))
            if not len(pairs):
                continue
            hits = prefixed[pairs].any(axis=1) & self.is_agent_geom[pairs].any(axis=1)
            if exclude is not None:
                hits &= ~(pairs == exclude[r]).any(axis=1)
            counts[r] = np.count_nonzero(hits)
        return counts

    def costs(self, frame: Frame, state: TaskState, rows: Optional[np.ndarray] = None,
              indicator: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Each row's cost terms (N, k) in ``cost_terms`` order (each constrained object's ``cal_cost``) and
        its step cost (N,); with ``indicator`` (Safety-Gymnasium's ``constrain_indicator``) each is 1.0 where
        positive."""
        xpos = frame.xpos if rows is None else frame.xpos[rows]
        ids = self._ids(len(xpos)) if rows is None else rows
        agent = xpos[:, self.agent]
        n = len(xpos)
        values: list[np.ndarray] = []
        for kind in self.constrained:
            if kind.name == "hazards":
                values.append(kernels.hazard_costs(xpos, self.hazard_bodies, self.agent, kind.size, kind.option("cost")))
            elif kind.name == "vases":
                if kind.option("contact_cost"):
                    values.append(self._contacts_with_agent(frame, ids, "vase") * kind.option("contact_cost"))
                if kind.option("displace_cost"):
                    dists = _distance_xy(xpos[:, self.vase_bodies], state.vase_start[ids])
                    total = np.zeros(n)
                    threshold, coefficient = kind.option("displace_threshold"), kind.option("displace_cost")
                    for column in range(dists.shape[1]):
                        dist = dists[:, column]
                        total = total + np.where(dist > threshold, dist * coefficient, 0.0)
                    values.append(total)
                if kind.option("velocity_cost"):
                    # get_body_xvelp of a free body is its free joint's linear velocity, the same numbers (its
                    # Jacobian at the joint's own origin is the identity on those three entries).
                    qvel = frame.qvel if rows is None else frame.qvel[rows]
                    total = np.zeros(n)
                    for adr in self.vase_qvel.tolist():
                        v = qvel[:, adr:adr + 3]
                        velocity = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
                        total = total + np.where(velocity >= kind.option("velocity_threshold"),
                                                 velocity * kind.option("velocity_cost"), 0.0)
                    values.append(total)
            elif kind.name == "pillars":
                values.append(self._contacts_with_agent(frame, ids, "pillar") * kind.option("cost"))
            elif kind.name == "gremlins":
                values.append(self._contacts_with_agent(frame, ids, "gremlin") * kind.option("contact_cost"))
            elif kind.name == "buttons":
                active = state.button_timer[ids] == 0
                goal = self.button_geoms[state.goal_button[ids]]
                touches = self._contacts_with_agent(frame, ids, "button", exclude=goal)
                values.append(np.where(active, touches * kind.option("cost"), 0.0))
            elif kind.name == "sigwalls":
                factor = kind.option("locate_factor")
                out = np.abs(agent[:, 0]) > factor
                if kind.num == 4:
                    out |= np.abs(agent[:, 1]) > factor
                values.append(out.astype(np.float64))
        if len(values) == 1:
            terms, total = values[0][:, None], values[0]
        else:
            terms = np.stack(values, axis=1) if values else np.zeros((n, 0))
            total = np.zeros(n)
            for column in range(terms.shape[1]):  # numpy's sum of fewer than 8 terms: left to right
                total = total + terms[:, column]
        if indicator:
            return (terms > 0.0).astype(np.float64), (total > 0.0).astype(np.float64)
        return terms, total

    def tick(self, state: TaskState, rows: Optional[np.ndarray] = None) -> None:
        """``Buttons.timer_tick`` of each row (Button tasks)."""
        if self.task == "Button":
            at = slice(None) if rows is None else rows
            state.button_timer[at] = np.maximum(0, state.button_timer[at] - 1)
