"""safe_suite: constrained MuJoCo tasks for safe reinforcement learning.

Importing the package registers the Gymnasium ids below (a flat list, importing nothing heavy):

===========================  ==================  ==========  ==================
id                           actions             episode     costs
===========================  ==================  ==========  ==================
SafeCartPole-v0              Discrete(2)         <= 200      zone, angle
SafeAcrobot-v0               Discrete(3)         500         swing1, swing2
SafeCartPoleContinuous-v0    Box(-1, 1)          <= 200      zone, angle
SafeAcrobotContinuous-v0     Box(-1, 1)          500         swing1, swing2
SafeHopperVelocity-v0        Box(-1, 1, (3,))    <= 1000     velocity
SafeWalker2dVelocity-v0      Box(-1, 1, (6,))    <= 1000     velocity
SafeHalfCheetahVelocity-v0   Box(-1, 1, (6,))    1000        velocity
SafeSwimmerVelocity-v0       Box(-1, 1, (2,))    1000        velocity
SafeAntVelocity-v0           Box(-1, 1, (8,))    <= 1000     velocity
SafeHumanoidVelocity-v0      Box(-.4, .4, (17,)) <= 1000     velocity
===========================  ==================  ==========  ==================

The velocity ids are Gymnasium's Hopper-v4 ... Humanoid-v4 with Safety-Gymnasium's v1 velocity
cost (``safe_suite/envs/velocity.py`` holds the table of robots).

The 60 navigation ids ``Safe{Point,Car,Racecar,Doggo,Ant}{Goal,Button,Push,Circle}{0,1,2}-v0``
(``NAVIGATION_IDS``) are Safety-Gymnasium 1.0.0's Safe Navigation tasks
(``safe_suite/envs/navigation/``): Box actions, <= 1000 steps (Circle 500), one cost ``cost`` by
default (``constraint="terms"``: the level's cost terms).
"""

import os
import sys
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _distribution_version

from gymnasium.envs.registration import register, registry

# Headless Linux (no X display): render through EGL unless the user chose a backend. This must
# happen before mujoco's GL context is first imported.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

try:  # the installed distribution's version (pyproject.toml's), one source for it
    __version__ = _distribution_version("safe_suite")
except PackageNotFoundError:  # a source tree on sys.path, not installed
    __version__ = "0+unknown"

ENV_IDS = (
    "SafeCartPole-v0",
    "SafeAcrobot-v0",
    "SafeCartPoleContinuous-v0",
    "SafeAcrobotContinuous-v0",
    "SafeHopperVelocity-v0",
    "SafeWalker2dVelocity-v0",
    "SafeHalfCheetahVelocity-v0",
    "SafeSwimmerVelocity-v0",
    "SafeAntVelocity-v0",
    "SafeHumanoidVelocity-v0",
)

_CARTPOLE = "safe_suite.envs.cartpole"
_ACROBOT = "safe_suite.envs.acrobot"
_VECTOR = "safe_suite.envs.vector"
_VELOCITY = "safe_suite.envs.velocity:SafeVelocityEnv"
_VELOCITY_VECTOR = "safe_suite.envs.velocity_vector:make_velocity_vector"

_REGISTRATIONS = (
    ("SafeCartPole-v0", f"{_CARTPOLE}:SafeCartPoleEnv", f"{_VECTOR}:make_cartpole_vector", 200, False),
    ("SafeCartPoleContinuous-v0", f"{_CARTPOLE}:SafeCartPoleEnv", f"{_VECTOR}:make_cartpole_vector", 200, True),
    ("SafeAcrobot-v0", f"{_ACROBOT}:SafeAcrobotEnv", f"{_VECTOR}:make_acrobot_vector", 500, False),
    ("SafeAcrobotContinuous-v0", f"{_ACROBOT}:SafeAcrobotEnv", f"{_VECTOR}:make_acrobot_vector", 500, True),
)

for _id, _entry, _vector_entry, _steps, _continuous in _REGISTRATIONS:
    if _id not in registry:
        register(
            id=_id,
            entry_point=_entry,
            vector_entry_point=_vector_entry,
            max_episode_steps=_steps,
            kwargs={"continuous": _continuous},
        )

# The velocity tasks: one env class, the robot named by the registration (a row of velocity.ROBOTS).
_VELOCITY_REGISTRATIONS = (
    ("SafeHopperVelocity-v0", "hopper"),
    ("SafeWalker2dVelocity-v0", "walker2d"),
    ("SafeHalfCheetahVelocity-v0", "half_cheetah"),
    ("SafeSwimmerVelocity-v0", "swimmer"),
    ("SafeAntVelocity-v0", "ant"),
    ("SafeHumanoidVelocity-v0", "humanoid"),
)

for _id, _robot in _VELOCITY_REGISTRATIONS:
    if _id not in registry:
        register(
            id=_id,
            entry_point=_VELOCITY,
            vector_entry_point=_VELOCITY_VECTOR,
            max_episode_steps=1000,
            kwargs={"robot": _robot},
        )

# Safety-Gymnasium's Safe Navigation tasks: one env class, the robot, task and level named by the id
# (rows of safe_suite/envs/navigation/levels.py); a flat list, importing nothing heavy.
_NAVIGATION_ROBOTS = ("Point", "Car", "Racecar", "Doggo", "Ant")
_NAVIGATION_TASKS = (("Goal", 1000), ("Button", 1000), ("Push", 1000), ("Circle", 500))
NAVIGATION_IDS = tuple(f"Safe{_robot}{_task}{_level}-v0" for _robot in _NAVIGATION_ROBOTS
                       for _task, _ in _NAVIGATION_TASKS for _level in (0, 1, 2))
ALL_ENV_IDS = ENV_IDS + NAVIGATION_IDS
"""Every registered id: ENV_IDS (the classic and velocity tasks) and the navigation tasks."""

for _robot in _NAVIGATION_ROBOTS:
    for _task, _steps in _NAVIGATION_TASKS:
        for _level in (0, 1, 2):
            _id = f"Safe{_robot}{_task}{_level}-v0"
            if _id not in registry:
                register(
                    id=_id,
                    entry_point="safe_suite.envs.navigation.env:SafeNavigationEnv",
                    vector_entry_point="safe_suite.envs.navigation.vector:make_navigation_vector",
                    max_episode_steps=_steps,
                    kwargs={"robot": _robot, "task": _task, "level": _level},
                )
