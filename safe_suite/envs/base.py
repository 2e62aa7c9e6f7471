"""Plumbing shared by the tasks: model loading, action checks, cost limits, state access, rendering,
copying (``copy.deepcopy`` and pickle).

The tasks themselves (constants, reward, costs, docstrings) live in ``cartpole.py`` and
``acrobot.py``; the physics lives in the MJCF models under ``assets/``. Nothing here imports torch
or ``algos``.
"""

from __future__ import annotations

import math
import operator
from pathlib import Path
from typing import Any, ClassVar, Sequence

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

# Models ship inside the wheel as ``safe_suite/assets``; a source checkout (editable install)
# keeps them in the repository's top-level ``assets/``.
_PACKAGE_ASSETS = Path(__file__).resolve().parents[1] / "assets"
_CHECKOUT_ASSETS = Path(__file__).resolve().parents[2] / "assets"


def asset_path(filename: str) -> Path:
    """Absolute path of one of the suite's MJCF models (``cartpole.xml``, ``acrobot.xml``)."""
    for folder in (_PACKAGE_ASSETS, _CHECKOUT_ASSETS):
        path = folder / filename
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"model {filename!r} not found in {_PACKAGE_ASSETS} or {_CHECKOUT_ASSETS}; "
        "reinstall safe_suite (pip install .) so that its assets are shipped"
    )


def load_model(filename: str) -> mujoco.MjModel:
    """Compile one of the suite's MJCF models."""
    return mujoco.MjModel.from_xml_path(str(asset_path(filename)))


# dtype kinds (``numpy.dtype.kind``) of real numbers: float, signed and unsigned integer. Bool ("b"),
# complex ("c"), strings ("U", "S") and objects ("O") are not actions or states.
REAL_KINDS = "fiu"
_REPR_LIMIT = 200  # characters of a bad input quoted in an error message


def one_line_repr(value: Any) -> str:
    """``repr(value)`` on one line and at most ~200 characters, for error messages.

    A 2-D array's repr spans several lines; an error message must stay one line.
    """
    text = " ".join(repr(value).split())
    return text if len(text) <= _REPR_LIMIT else text[: _REPR_LIMIT - 3] + "..."


def finite_state_array(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` with finite entries, or a one-line ValueError.

    ``name`` ("qpos", "qvel") names the input in the message. Booleans, complex numbers and
    strings are rejected rather than cast.
    """
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):  # ragged nested sequences
        array = np.asarray(None)
    if array.dtype.kind not in REAL_KINDS:
        raise ValueError(
            f"set_state got {name}={one_line_repr(value)} of dtype {array.dtype}; "
            f"expected finite real numbers of shape {shape}"
        )
    if array.shape != shape:
        raise ValueError(f"set_state got {name} of shape {array.shape}; expected shape {shape}")
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        raise ValueError(
            f"set_state got non-finite {name}={one_line_repr(value)}; expected finite values (no NaN or inf)"
        )
    return array


def validate_cost_limits(
    cost_limits: Sequence[float] | np.ndarray | None,
    cost_names: tuple[str, ...],
    default: tuple[float, ...],
) -> np.ndarray:
    """Return the cost limits d_i as a read-only float64 array, or raise a one-line ValueError.

    ``None`` gives the task's defaults. Limits bound the undiscounted episode cost, so each must be
    a finite number >= 0, one per cost in ``cost_names`` order.
    """
    expected = f"{len(cost_names)} finite numbers >= 0 for costs {list(cost_names)}"
    if cost_limits is None:
        cost_limits = default
    try:
        limits = np.array(cost_limits, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"cost_limits={cost_limits!r} is not numeric; expected {expected}") from None
    if limits.shape != (len(cost_names),):
        raise ValueError(
            f"cost_limits={cost_limits!r} has shape {limits.shape}; expected {expected}"
        )
    if not np.all(np.isfinite(limits)) or np.any(limits < 0):
        raise ValueError(f"cost_limits={cost_limits!r} is invalid; expected {expected}")
    limits.setflags(write=False)
    return limits


class SafeMujocoEnv(gymnasium.Env):
    """Base class of the suite's constrained MuJoCo tasks.

    A subclass names its model, its costs and the controls of its discrete actions, and writes
    ``reset`` / ``step`` (kept flat for speed: they run on every experiment's hot path). This class
    provides the spaces, the action checks, ``cost_limits``, ``set_state``, rendering and copying.

    Copies (``copy.deepcopy``, ``pickle``) hold their own model and MjData and the random generator's
    state, so a copy steps exactly as the original would and independently of it. The cached views
    into MjData (``_DATA_VIEWS``) are rebuilt on the copy's MjData, and a copy starts without a
    renderer (it makes its own on the first ``render()``).
    """

    MODEL_FILE: ClassVar[str]
    COST_NAMES: ClassVar[tuple[str, ...]]
    DEFAULT_COST_LIMITS: ClassVar[tuple[float, ...]]
    DISCRETE_CONTROLS: ClassVar[tuple[float, ...]]
    """Actuator control (in [-1, 1]) of each discrete action."""
    DEFAULT_CAMERA: ClassVar[str]
    TRANSITION_CHANGES_STATE: ClassVar[bool] = False
    """Whether the task's ``batch_transition`` edits qpos / qvel in place (Acrobot wraps its angles
    and clips its velocities): the batched env then writes them back into its state rows."""
    TRANSITION_READS_QVEL_BEFORE: ClassVar[bool] = True
    """Whether the task's ``batch_transition`` reads the velocities before the step (Acrobot's costs
    do); when not, the batched env skips their copy and passes None."""
    OBSERVATION_COLUMNS: ClassVar[tuple[int, ...] | None] = None
    """For a task whose observation is its qpos and qvel reordered (CartPole): the observation's
    columns among (qpos, qvel). The batched env then gathers the observation from its state rows in
    one call and hands ``batch_transition`` qpos and qvel as views of it (the task must not change
    them). None: the observation is ``batch_observations(qpos, qvel)``."""
    _DATA_VIEWS: ClassVar[tuple[str, ...]] = ("qpos", "qvel", "ctrl")
    """MjData fields cached as ``self._<field>``; a subclass that caches more lists them here."""
    observation_space: spaces.Box

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        continuous: bool = False,
        cost_limits: Sequence[float] | None = None,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        camera: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode={render_mode!r} is not supported; expected one of "
                f"{self.metadata['render_modes']} or None"
            )
        self.model = load_model(self.MODEL_FILE)
        self.data = mujoco.MjData(self.model)
        self.continuous = bool(continuous)
        self.cost_limits = validate_cost_limits(cost_limits, self.COST_NAMES, self.DEFAULT_COST_LIMITS)
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.camera = camera if camera is not None else self.DEFAULT_CAMERA
        if self.continuous:
            self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        else:
            self.action_space = spaces.Discrete(len(self.DISCRETE_CONTROLS))
        self._renderer: mujoco.Renderer | None = None
        self._render_data: mujoco.MjData | None = None
        self._bind_views()

    def _bind_views(self) -> None:
        """Cache views into MjData (``self._qpos`` ...): reading ``data.qpos`` builds a new view on every access."""
        for field in self._DATA_VIEWS:
            setattr(self, f"_{field}", getattr(self.data, field))

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        # The views would be copied as plain arrays, detached from the copy's MjData (a copy that
        # no longer moves); the renderer holds an OpenGL context. Both are rebuilt on the copy.
        for field in self._DATA_VIEWS:
            state.pop(f"_{field}", None)
        state["_renderer"] = state["_render_data"] = None
        # MjData carries its model; restoring self.model from it keeps the copy's env and MjData on
        # one model (pickled separately, they would come back as two).
        del state["model"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.model = self.data.model
        self._bind_views()

    @property
    def cost_names(self) -> tuple[str, ...]:
        """Names of the cost signals, in the order of ``info["costs"]`` and ``cost_limits``."""
        return self.COST_NAMES

    def _control(self, action: Any) -> float:
        """Check ``action`` against the action space and return the actuator control in [-1, 1].

        Raises ValueError, naming the action and the space, for a discrete action that is not an
        integer in range, a Box action that is not a real (float or integer) array of shape (1,), or
        a non-finite Box action. Nothing is cast: complex numbers, strings, None and booleans are
        rejected. Booleans are rejected although Python's ``bool`` is an ``int`` (and Gymnasium's
        ``Discrete.contains(True)`` holds): a bool action is almost always a comparison passed where
        an index was meant, and ``numpy.bool_`` is no integer either, so the single and the vector
        env treat both alike. Finite Box actions outside [-1, 1] are clipped, as MuJoCo's ctrlrange
        clamps them.
        """
        if not self.continuous:
            try:
                if action.__class__ is bool:
                    raise TypeError
                index = operator.index(action)
            except TypeError:
                raise ValueError(self._bad_action(action, "an integer (not a bool)")) from None
            if 0 <= index < len(self.DISCRETE_CONTROLS):
                return self.DISCRETE_CONTROLS[index]
            raise ValueError(self._bad_action(action, f"an integer in [0, {len(self.DISCRETE_CONTROLS) - 1}]"))
        try:
            array = np.asarray(action)
        except (TypeError, ValueError):  # ragged nested sequences
            raise ValueError(self._bad_action(action, "a float array of shape (1,)")) from None
        # A dtype-kind check, not a cast: np.asarray(..., dtype=float64) turns "1" into 1.0 and
        # drops a complex action's imaginary part.
        if array.dtype.kind not in REAL_KINDS:
            raise ValueError(self._bad_action(action, f"a float array of shape (1,), got dtype {array.dtype}"))
        if array.shape != (1,):
            raise ValueError(self._bad_action(action, f"shape (1,), got shape {array.shape}"))
        value = float(array[0])
        if not math.isfinite(value):
            raise ValueError(self._bad_action(action, "a finite value"))
        return -1.0 if value < -1.0 else (1.0 if value > 1.0 else value)

    def _bad_action(self, action: Any, expected: str) -> str:
        return f"action {one_line_repr(action)} is not in the action space {self.action_space}: expected {expected}"

    def set_state(self, qpos: Sequence[float], qvel: Sequence[float]) -> None:
        """Set the physical state (joint positions and velocities), as Gymnasium's MuJoCo envs do.

        Raises a one-line ValueError naming ``qpos`` or ``qvel`` for a wrong shape, a non-real
        dtype (bool, complex, string) or a NaN / inf entry.
        """
        qpos = finite_state_array("qpos", qpos, (self.model.nq,))
        qvel = finite_state_array("qvel", qvel, (self.model.nv,))
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)

    def render(self) -> np.ndarray | None:
        """An RGB frame (height, width, 3) uint8 from MuJoCo's renderer when render_mode="rgb_array"."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() was called without a render_mode; make the env with render_mode='rgb_array'"
            )
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
            self._render_data = mujoco.MjData(self.model)
        assert self._render_data is not None
        # Poses in MjData are stale after mj_step, and after reset the camera poses are zero (a
        # frame from inside the scene): mj_kinematics alone does not place cameras. The frame is
        # computed on a scratch copy, so rendering never changes the derived fields a step reads.
        mujoco.mj_copyData(self._render_data, self.model, self.data)
        mujoco.mj_forward(self.model, self._render_data)
        self._renderer.update_scene(self._render_data, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = self._render_data = None
