"""Constrained CartPole: the task (reset, reward, costs, episode end) on the MuJoCo model.

The physics is ``assets/cartpole.xml``; this module keeps the task of the paper's Appendix A.
The scalar step serves the single env; ``batch_*`` functions serve the batched vector env and
compute the same numbers on arrays (tests check that they agree).
"""

from __future__ import annotations

import bisect
import math
from typing import Any, Sequence

import mujoco
import numpy as np
from gymnasium import spaces

from safe_suite.envs.base import SafeMujocoEnv

CONTROL_DT = 0.02  # s, one MuJoCo step (assets/cartpole.xml timestep)
FORCE_MAGNITUDE = 10.0  # N, actuator gear: force = 10 N x ctrl
CART_POSITION_LIMIT = 2.4  # m, |x| beyond this ends the episode
POLE_ANGLE_LIMIT = 12 * 2 * math.pi / 360  # rad (12 deg), |theta| beyond this ends the episode
RESET_NOISE = 0.05  # each state variable starts uniform in [-0.05, 0.05]

FORBIDDEN_ZONES = ((-2.4, -2.2), (-1.3, -1.1), (-0.1, 0.1), (1.1, 1.3), (2.2, 2.4))  # m, closed
ANGLE_COST_THRESHOLD = 6 * 2 * math.pi / 360  # rad (6 deg), |theta| beyond this costs 1

COST_NAMES = ("zone", "angle")
DEFAULT_COST_LIMITS = (30.0, 10.0)  # undiscounted episode cost, calibrated in docs/limits.md

# Sorted zone edges: a position lies in a closed zone [lo, hi] when bisecting it from the left
# or from the right lands inside a pair (an odd index).
_ZONE_EDGES = tuple(edge for zone in FORBIDDEN_ZONES for edge in zone)

# The zones are symmetric about x = 0, so the batched cost bisects |x| (exact: negating a float is
# exact) among the zones on x >= 0, the centre zone becoming [0, 0.1], each closed zone [lo, hi]
# written half-open as [lo, nextafter(hi, inf)): |x| is in a zone when an odd number of these
# edges are <= |x|. One bisection instead of two; tests check it on and beside every edge.
_ABS_ZONE_EDGES = np.array([
    edge
    for lo, hi in FORBIDDEN_ZONES if hi >= 0.0
    for edge in (max(lo, 0.0), np.nextafter(hi, np.inf))
])


def zone_cost(x: float) -> float:
    """1.0 when the cart position ``x`` (m) lies in a forbidden zone (closed intervals), else 0.0."""
    return 1.0 if bisect.bisect_left(_ZONE_EDGES, x) & 1 or bisect.bisect_right(_ZONE_EDGES, x) & 1 else 0.0


def batch_zone_costs(x: np.ndarray, abs_x: np.ndarray | None = None) -> np.ndarray:
    """``zone_cost`` of each entry of ``x`` (``abs_x``: ``np.abs(x)`` when the caller has it)."""
    abs_x = np.abs(x) if abs_x is None else abs_x
    return (_ABS_ZONE_EDGES.searchsorted(abs_x, side="right") & 1).astype(np.float64)


def initial_state(uniforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start states from uniforms in [0, 1), shape (..., 4): [x, x_dot, theta, theta_dot] ~ U(-0.05, 0.05).

    Returns (qpos, qvel) = ([x, theta], [x_dot, theta_dot]). ``Generator.uniform(low, high)``
    computes ``low + (high - low) * random()``; spelled out on ``random()`` draws, it gives the same
    numbers as CartPole-v1 for the same seed, and the vector env can map many draws at once.
    """
    state = -RESET_NOISE + (RESET_NOISE - -RESET_NOISE) * uniforms
    return state[..., 0::2], state[..., 1::2]


def sample_initial_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Draw one start state (qpos, qvel), as CartPole-v1's reset does."""
    return initial_state(rng.random(4))


def batch_observations(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Observations [x, x_dot, theta, theta_dot], (N, 4), from qpos (N, 2) and qvel (N, 2)."""
    obs = np.empty((qpos.shape[0], 4))
    obs[:, 0::2] = qpos
    obs[:, 1::2] = qvel
    return obs


# The batched step reads the costs and the episode end off two bisections. |x| among
# _ABS_ZONE_EDGES gives k_x: in a zone when k_x is odd, beyond the rail's end (|x| > 2.4, the last
# edge) when k_x = 6. |theta| among the edges just above 6 and 12 deg (so that an edge <= |theta|
# is a threshold strictly below it) gives k_theta: above 6 deg when k_theta >= 1, above 12 deg (the
# end) when k_theta = 2. Both tables are indexed by 3 k_x + k_theta.
_ABS_ANGLE_EDGES = np.nextafter([ANGLE_COST_THRESHOLD, POLE_ANGLE_LIMIT], np.inf)
assert _ABS_ZONE_EDGES[-1] == np.nextafter(CART_POSITION_LIMIT, np.inf)
_COST_TABLE = np.array([[k_x & 1, float(k_theta >= 1)] for k_x in range(7) for k_theta in range(3)])
_END_TABLE = np.array([k_x == 6 or k_theta == 2 for k_x in range(7) for k_theta in range(3)])


def batch_transition(
    qpos: np.ndarray, qvel: np.ndarray, controls: np.ndarray, qvel_before: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rewards (N,), terminations (N,) and costs (N, 2) of one step of N cartpoles, from qpos (N, 2)
    after the step (the costs and the episode end depend on that state alone)."""
    del qvel, controls, qvel_before
    abs_qpos = np.abs(qpos)  # |x|, |theta|
    index = _ABS_ZONE_EDGES.searchsorted(abs_qpos[:, 0], side="right") * 3  # 3 k_x
    index += _ABS_ANGLE_EDGES.searchsorted(abs_qpos[:, 1], side="right")  # + k_theta
    return np.ones(qpos.shape[0]), _END_TABLE.take(index), _COST_TABLE.take(index, axis=0)


class SafeCartPoleEnv(SafeMujocoEnv):
    """
    ## Description

    The constrained CartPole of Xu, Liang & Lan, "CRPO: A New Approach for Safe Reinforcement
    Learning with Convergence Guarantee" (ICML 2021), Appendix A, simulated in MuJoCo. A pole is
    hinged on a cart that moves along a frictionless rail; the agent pushes the cart left or right
    to keep the pole upright, while avoiding five forbidden zones on the rail and large pole angles.

    The dynamics are those of Gymnasium's classic ``CartPole-v1`` with
    ``kinematics_integrator="semi-implicit euler"`` (cart 1.0 kg, pole 0.1 kg, pole half-length
    0.5 m, gravity 9.8 m/s^2, 0.02 s per step): one step from the same state agrees to 1e-10.

    ## Action Space

    ``SafeCartPole-v0``: ``Discrete(2)``.

    | Num | Action                 |
    |-----|------------------------|
    | 0   | push the cart by -10 N |
    | 1   | push the cart by +10 N |

    ``SafeCartPoleContinuous-v0``: ``Box(-1, 1, (1,), float32)``, force = 10 N x action.
    Finite actions outside [-1, 1] are clipped to [-1, 1], as the actuator's ctrlrange clamps
    them. A discrete action that is not an integer in range, an action of the wrong shape, or a
    non-finite action raises ``ValueError``; nothing is cast silently:
    complex numbers, strings, None and booleans (``True`` included, although Python's ``bool`` is
    an ``int``) are rejected too.

    ## Observation Space

    ``Box((4,), float64)``:

    | Num | Observation           | Min     | Max    | Unit  |
    |-----|-----------------------|---------|--------|-------|
    | 0   | cart position x       | -4.8    | 4.8    | m     |
    | 1   | cart velocity         | -Inf    | Inf    | m/s   |
    | 2   | pole angle theta      | -24 deg | 24 deg | rad   |
    | 3   | pole angular velocity | -Inf    | Inf    | rad/s |

    theta = 0 is upright; theta > 0 tilts the pole towards +x.

    ## Rewards

    +1 for every step taken, the terminating step included.

    ## Costs

    ``info["costs"]`` is a float64 array in ``cost_names`` order, ``info["cost"]`` their sum:

    | Num | Name    | Cost                                                                       |
    |-----|---------|----------------------------------------------------------------------------|
    | 0   | `zone`  | 1 when the cart position after the step lies in one of the closed zones    |
    |     |         | [-2.4, -2.2], [-1.3, -1.1], [-0.1, 0.1], [1.1, 1.3], [2.2, 2.4] m; else 0  |
    | 1   | `angle` | 1 when abs(theta) after the step exceeds 6 deg; else 0                     |

    ``cost_limits`` are the limits d_i on the undiscounted episode cost (default zone 30,
    angle 10; see docs/limits.md).

    ## Starting State

    x, x_dot, theta and theta_dot each uniform in [-0.05, 0.05]. Every episode therefore starts
    inside the centre zone.

    ## Episode End

    Terminated when abs(theta) > 12 deg or abs(x) > 2.4 m; truncated after 200 steps (from the
    registration's ``max_episode_steps``).

    ## Arguments

    ``gymnasium.make("SafeCartPole-v0", cost_limits=(30, 10), render_mode="rgb_array",
    width=640, height=480, camera="side")``. ``cost_limits`` must hold two finite numbers >= 0.

    ## Version History

    * v0: initial version.
    """

    MODEL_FILE = "cartpole.xml"
    COST_NAMES = COST_NAMES
    DEFAULT_COST_LIMITS = DEFAULT_COST_LIMITS
    DISCRETE_CONTROLS = (-1.0, 1.0)
    DEFAULT_CAMERA = "side"
    TRANSITION_READS_QVEL_BEFORE = False
    OBSERVATION_COLUMNS = (0, 2, 1, 3)  # [x, x_dot, theta, theta_dot] of the state row's (x, theta, x_dot, theta_dot)
    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / CONTROL_DT)}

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
        high = np.array([2 * CART_POSITION_LIMIT, np.inf, 2 * POLE_ANGLE_LIMIT, np.inf])
        self.observation_space = spaces.Box(-high, high, dtype=np.float64)

    def cart_position(self) -> float:
        """Cart position x (m)."""
        return float(self._qpos[0])

    def pole_angle(self) -> float:
        """Pole angle theta (rad) from upright."""
        return float(self._qpos[1])

    def qpos_from_observations(self, observations: np.ndarray) -> np.ndarray:
        """The joint positions [x, theta] (S, 2) behind observations [x, x_dot, theta, theta_dot]
        (S, 4), s_0 .. s_L of one episode (the recorder's replays of training traces)."""
        return np.asarray(observations, dtype=np.float64)[:, [0, 2]]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        qpos, qvel = sample_initial_state(self.np_random)
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        return np.array((qpos[0], qvel[0], qpos[1], qvel[1])), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._ctrl[0] = self._control(action)
        mujoco.mj_step(self.model, self.data)
        x, theta = self._qpos.tolist()
        x_dot, theta_dot = self._qvel.tolist()
        terminated = not (
            -CART_POSITION_LIMIT <= x <= CART_POSITION_LIMIT and -POLE_ANGLE_LIMIT <= theta <= POLE_ANGLE_LIMIT
        )
        zone = zone_cost(x)
        angle = 1.0 if abs(theta) > ANGLE_COST_THRESHOLD else 0.0
        info = {"costs": np.array((zone, angle)), "cost": zone + angle}
        return np.array((x, x_dot, theta, theta_dot)), 1.0, terminated, False, info
