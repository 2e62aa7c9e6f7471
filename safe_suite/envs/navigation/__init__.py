"""Safety-Gymnasium 1.0.0's Safe Navigation tasks: ``Safe{Robot}{Task}{Level}-v0`` (``env.py``), built from
the robot files in ``assets/navigation/`` (``world.py``), the level table (``levels.py``, ``objects.py``)
and Safety-Gymnasium's layout draw (``layout.py``)."""

from safe_suite.envs.navigation.env import NAVIGATION_IDS, ROBOTS, SafeNavigationEnv, env_id

__all__ = ["NAVIGATION_IDS", "ROBOTS", "SafeNavigationEnv", "env_id"]
