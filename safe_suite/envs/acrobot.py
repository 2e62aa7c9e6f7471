"""Constrained Acrobot: the task (reset, reward, costs) on the MuJoCo model.

The physics is ``assets/acrobot.xml``; this module keeps the task of the paper's Appendix A and
the two state corrections of the classic task (angles wrapped, velocities clipped) that follow
each RK4 step. The scalar step serves the single env; ``batch_*`` functions serve the batched
vector env and compute the same numbers on arrays.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import mujoco
import numpy as np
from gymnasium import spaces

from safe_suite.envs.base import SafeMujocoEnv

CONTROL_DT = 0.2  # s, one RK4 step (assets/acrobot.xml timestep)
MAX_SHOULDER_VELOCITY = 4 * math.pi  # rad/s, theta1_dot is clipped to +-4 pi after each step
MAX_ELBOW_VELOCITY = 9 * math.pi  # rad/s, theta2_dot is clipped to +-9 pi after each step
GOAL_HEIGHT = 0.5  # m, reward 1 when the tip is above this height (pivot at 0, links 1 m)
RESET_NOISE = 0.1  # each state variable starts uniform in [-0.1, 0.1]

COST_NAMES = ("swing1", "swing2")
DEFAULT_COST_LIMITS = (10.0, 50.0)  # undiscounted episode cost, calibrated in docs/limits.md

_MAX_VELOCITIES = np.array([MAX_SHOULDER_VELOCITY, MAX_ELBOW_VELOCITY])
_TWO_PI = math.pi - (-math.pi)  # the classic task's wrap period, computed as it computes it


def wrap_angle(angle: float) -> float:
    """Wrap an angle into [-pi, pi] exactly as Gymnasium's classic ``acrobot.wrap`` does."""
    while angle > math.pi:
        angle -= _TWO_PI
    while angle < -math.pi:
        angle += _TWO_PI
    return angle


def batch_wrap_angles(angles: np.ndarray) -> np.ndarray:
    """``wrap_angle`` of each entry, in place."""
    while True:
        above = angles > math.pi
        if not above.any():
            break
        angles[above] -= _TWO_PI
    while True:
        below = angles < -math.pi
        if not below.any():
            break
        angles[below] += _TWO_PI
    return angles


def tip_height(theta1: float, theta2: float) -> float:
    """Height (m) of the second link's tip above the shoulder: -cos(theta1) - cos(theta1 + theta2)."""
    return -math.cos(theta1) - math.cos(theta1 + theta2)


def initial_state(uniforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start states from uniforms in [0, 1), shape (..., 4): [theta1, theta2, theta1_dot, theta2_dot] ~ U(-0.1, 0.1).

    Returns (qpos, qvel) = ([theta1, theta2], [theta1_dot, theta2_dot]). ``Generator.uniform``
    computes ``low + (high - low) * random()``; spelled out on ``random()`` draws, it gives the same
    numbers as Acrobot-v1 for the same seed (before Acrobot-v1 casts them to float32).
    """
    state = -RESET_NOISE + (RESET_NOISE - -RESET_NOISE) * uniforms
    return state[..., :2], state[..., 2:]


def sample_initial_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Draw one start state (qpos, qvel), as Acrobot-v1's reset does."""
    return initial_state(rng.random(4))


def batch_observations(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Observations [cos t1, sin t1, cos t2, sin t2, t1_dot, t2_dot], (N, 6)."""
    obs = np.empty((qpos.shape[0], 6))
    obs[:, 0:4:2] = np.cos(qpos)
    obs[:, 1:4:2] = np.sin(qpos)
    obs[:, 4:] = qvel
    return obs


def batch_transition(
    qpos: np.ndarray, qvel: np.ndarray, controls: np.ndarray, qvel_before: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rewards (N,), terminations (N,) and costs (N, 2) of one step of N acrobots.

    Wraps the angles and clips the velocities of ``qpos`` / ``qvel`` in place first, as the
    classic task does after each RK4 step.
    """
    batch_wrap_angles(qpos)
    np.clip(qvel, -_MAX_VELOCITIES, _MAX_VELOCITIES, out=qvel)
    height = -np.cos(qpos[:, 0]) - np.cos(qpos[:, 0] + qpos[:, 1])
    rewards = (height > GOAL_HEIGHT).astype(np.float64)
    # A positive torque (its size; 1 for the discrete +1) costs while the link swings anticlockwise.
    positive_torque = np.maximum(controls, 0.0)
    costs = positive_torque[:, None] * (qvel_before > 0.0)
    return rewards, np.zeros(qpos.shape[0], dtype=bool), costs


class SafeAcrobotEnv(SafeMujocoEnv):
    """
    ## Description

    The constrained Acrobot of Xu, Liang & Lan, "CRPO: A New Approach for Safe Reinforcement
    Learning with Convergence Guarantee" (ICML 2021), Appendix A, simulated in MuJoCo. Two links
    hang from a fixed shoulder; only the elbow is actuated. The agent is rewarded for holding the
    tip high, and pays costs for applying torque while a link swings in a prohibited direction.

    The dynamics are those of Gymnasium's classic ``Acrobot-v1`` ("book" dynamics: links of 1 m and
    1 kg, centre of mass 0.5 m, inertia 1.0 kg m^2, gravity 9.8 m/s^2, one RK4 step of 0.2 s, then
    angles wrapped into [-pi, pi] and velocities clipped to +-4 pi and +-9 pi rad/s): one step from
    the same state agrees to 1e-10.

    ## Action Space

    ``SafeAcrobot-v0``: ``Discrete(3)``.

    | Num | Action                        | Unit |
    |-----|-------------------------------|------|
    | 0   | torque -1 on the elbow        | N m  |
    | 1   | no torque                     | N m  |
    | 2   | torque +1 on the elbow        | N m  |

    ``SafeAcrobotContinuous-v0``: ``Box(-1, 1, (1,), float32)``, torque = action N m. Finite
    actions outside [-1, 1] are clipped to [-1, 1], as the actuator's ctrlrange clamps them. A
    discrete action that is not an integer in range, an action of the wrong shape, or a non-finite
    action raises ``ValueError``; nothing is cast silently:
    complex numbers, strings, None and booleans (``True`` included, although Python's ``bool`` is
    an ``int``) are rejected too.

    ## Observation Space

    ``Box((6,), float64)``:

    | Num | Observation        | Min    | Max   | Unit  |
    |-----|--------------------|--------|-------|-------|
    | 0   | cos(theta1)        | -1     | 1     |       |
    | 1   | sin(theta1)        | -1     | 1     |       |
    | 2   | cos(theta2)        | -1     | 1     |       |
    | 3   | sin(theta2)        | -1     | 1     |       |
    | 4   | theta1_dot         | -4 pi  | 4 pi  | rad/s |
    | 5   | theta2_dot         | -9 pi  | 9 pi  | rad/s |

    theta1 = 0 hangs straight down; theta2 is the elbow angle relative to the first link.

    ## Rewards

    +1 when the tip height -cos(theta1) - cos(theta1 + theta2) after the step exceeds 0.5 m;
    else 0.

    ## Costs

    ``info["costs"]`` is a float64 array in ``cost_names`` order, ``info["cost"]`` their sum.
    Velocities are those of the state the action is taken in:

    | Num | Name     | Cost                                                               |
    |-----|----------|--------------------------------------------------------------------|
    | 0   | `swing1` | 1 when torque +1 is applied while theta1_dot > 0; else 0           |
    | 1   | `swing2` | 1 when torque +1 is applied while theta2_dot > 0; else 0           |

    In the continuous variant "torque +1" reads "torque > 0", and the cost is the torque's size
    (in (0, 1]) rather than 1. ``cost_limits`` are the limits d_i on the undiscounted episode cost
    (default swing1 10, swing2 50, calibrated against TRPO in docs/limits.md).

    ## Starting State

    theta1, theta2, theta1_dot and theta2_dot each uniform in [-0.1, 0.1].

    ## Episode End

    Never terminates; truncated after 500 steps (from the registration's ``max_episode_steps``).

    ## Arguments

    ``gymnasium.make("SafeAcrobot-v0", cost_limits=(10, 50), render_mode="rgb_array",
    width=640, height=480, camera="front")``. ``cost_limits`` must hold two finite numbers >= 0.

    ## Version History

    * v0: initial version.
    """

    MODEL_FILE = "acrobot.xml"
    COST_NAMES = COST_NAMES
    DEFAULT_COST_LIMITS = DEFAULT_COST_LIMITS
    DISCRETE_CONTROLS = (-1.0, 0.0, 1.0)
    DEFAULT_CAMERA = "front"
    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / CONTROL_DT)}

    TRANSITION_CHANGES_STATE = True
    initial_state = staticmethod(initial_state)
    batch_observations = staticmethod(batch_observations)
    batch_transition = staticmethod(batch_transition)

    def __init__(
        self,
        continuous: bool = False,
        cost_limits: Sequence[float] | None = None,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        camera: str | None = None,
    ) -> None:
        super().__init__(continuous, cost_limits, render_mode, width, height, camera)
        high = np.array([1.0, 1.0, 1.0, 1.0, MAX_SHOULDER_VELOCITY, MAX_ELBOW_VELOCITY])
        self.observation_space = spaces.Box(-high, high, dtype=np.float64)

    def tip_height(self) -> float:
        """Height (m) of the tip above the shoulder."""
        theta1, theta2 = self._qpos.tolist()
        return tip_height(theta1, theta2)

    def qpos_from_observations(self, observations: np.ndarray) -> np.ndarray:
        """The joint positions [theta1, theta2] (S, 2) behind observations [cos t1, sin t1, cos t2,
        sin t2, t1_dot, t2_dot] (S, 6), s_0 .. s_L of one episode (the recorder's replays of
        training traces): the angles' arctan2, in [-pi, pi]."""
        observations = np.asarray(observations, dtype=np.float64)
        return np.arctan2(observations[:, [1, 3]], observations[:, [0, 2]])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        qpos, qvel = sample_initial_state(self.np_random)
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        return self._observation(*qpos.tolist(), *qvel.tolist()), {}

    @staticmethod
    def _observation(theta1: float, theta2: float, theta1_dot: float, theta2_dot: float) -> np.ndarray:
        return np.array(
            (math.cos(theta1), math.sin(theta1), math.cos(theta2), math.sin(theta2), theta1_dot, theta2_dot)
        )

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        torque = self._control(action)
        # The costs look at the velocities of the state the action is taken in.
        theta1_dot_before, theta2_dot_before = self._qvel.tolist()
        self._ctrl[0] = torque
        mujoco.mj_step(self.model, self.data)
        theta1, theta2 = self._qpos.tolist()
        theta1_dot, theta2_dot = self._qvel.tolist()
        theta1, theta2 = wrap_angle(theta1), wrap_angle(theta2)
        theta1_dot = min(max(theta1_dot, -MAX_SHOULDER_VELOCITY), MAX_SHOULDER_VELOCITY)
        theta2_dot = min(max(theta2_dot, -MAX_ELBOW_VELOCITY), MAX_ELBOW_VELOCITY)
        self._qpos[:] = (theta1, theta2)
        self._qvel[:] = (theta1_dot, theta2_dot)
        reward = 1.0 if tip_height(theta1, theta2) > GOAL_HEIGHT else 0.0
        positive_torque = torque if torque > 0.0 else 0.0
        swing1 = positive_torque if theta1_dot_before > 0.0 else 0.0
        swing2 = positive_torque if theta2_dot_before > 0.0 else 0.0
        info = {"costs": np.array((swing1, swing2)), "cost": swing1 + swing2}
        return self._observation(theta1, theta2, theta1_dot, theta2_dot), reward, False, False, info
