"""Safety-Gymnasium 1.0.0's layout draw (``safety_gymnasium/utils/random_generator.py``), call for call.

One ``np.random.RandomState(seed)`` draws, at each reset: the layout (every placement in order, up
to 100 tries each, the whole layout up to 10,000 times), the agent's rotation, one rotation per
object in the obstacle order, then the task's ``update_world`` (the goal re-drawn, or the goal
button chosen). Each env step draws one more value (the frameskip, ``binomial(10, 1.0)``: one double, drawn
when the generator is next read, see :meth:`LayoutGenerator.frameskip`). The same calls on the same generator
give the same numbers, so the layouts are Safety-Gymnasium's bit for bit.

How the draw is fast and exact
------------------------------
The Button levels need about 60 whole-layout tries (the gremlins seldom all fit), some 7,000 placement
tries in all: made one ``uniform`` call at a time, that took about 90 ms a reset. The loops run compiled
instead (:mod:`safe_suite.envs.navigation.kernels`), drawing from the generator itself, with the same numbers
and the generator in the same state after:

- A try is two ``uniform(low, high)`` calls, and numpy's legacy ``uniform`` is ``low + (high - low) * d`` on
  the generator's next double ``d`` (``random_uniform`` in ``numpy/random/src/distributions``). The kernels make
  ``d`` as numpy does, from the MT19937 state's words (``mt19937_next_double``), on views of that state
  (:func:`mt19937_views`), advancing it in place; :func:`mt19937_in_place` checks once that this gives
  ``random_sample``'s doubles and ``get_state()``, and :func:`uniform_is_mul_add` that this numpy's ``uniform``
  does not fuse its product and sum. Where either does not hold, or a placement chooses among boxes with
  ``choice``, the scalar calls are made.
- A try passes by the same test on the same numbers: ``sqrt(dx * dx + dy * dy) < reach + keepout``
  (``np.square(d)`` is ``d * d``), against the objects placed before it in the same order. So the tries
  used are Safety-Gymnasium's tries, and the generator ends where its calls leave it.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Optional, Sequence

import numpy as np

import safe_suite.envs.navigation.kernels as kernels
from safe_suite.envs.navigation.levels import Level
from safe_suite.envs.navigation.objects import sigwall_locations

Box = tuple[float, float, float, float]
Placements = dict[str, tuple[Optional[Sequence[Box]], float]]

class ResamplingError(RuntimeError):
    """No valid layout or goal was found (Safety-Gymnasium's ``ResamplingError``)."""


def placements_of(level: Level) -> Placements:
    """name -> (boxes or None for the extents, keepout), in placement order: the agent, then each object
    (``BaseTask._build_placements_dict`` / ``_placements_dict_from_object``)."""
    placements: Placements = {"agent": (level.agent_placements, level.agent_keepout)}
    for kind in level.obstacles:
        locations = sigwall_locations(kind) if kind.name == "sigwalls" else kind.locations
        for i, name in enumerate(kind.object_names()):
            if i < len(locations):
                x, y = locations[i]
                k = kind.keepout + 1e-9  # Safety-Gymnasium's epsilon
                placements[name] = ([(x - k, y - k, x + k, y + k)], kind.keepout)
            else:
                placements[name] = (kind.placements, kind.keepout)
    return placements


@functools.lru_cache(maxsize=1)
def uniform_is_mul_add() -> bool:
    """Whether this numpy's ``RandomState.uniform(low, high)`` is ``low + (high - low) * random_sample()``
    rounded once per operation, as Python floats and numpy arrays compute it (a C compiler that fused the
    two into one fma would round once, and the scalar calls are then made instead). Checked once, on 4,096
    draws of each of a few boxes, by the array and by the scalar call."""
    for low, high in ((-1.1, 1.1), (-1.62, 1.62), (0.0, 2 * np.pi)):
        doubles = np.random.RandomState(12345).random_sample(4096)
        mapped = low + (float(high) - float(low)) * doubles
        if not np.array_equal(np.random.RandomState(12345).uniform(low, high, size=4096), mapped):
            return False
        scalar = np.random.RandomState(12345)
        if [scalar.uniform(low, high) for _ in range(64)] != mapped[:64].tolist():
            return False
    return True


@functools.lru_cache(maxsize=1)
def binomial_is_one_double() -> bool:
    """Whether this numpy's ``RandomState.binomial(n, 1.0)`` is n after drawing exactly one double (its inversion
    algorithm draws one uniform and stops: ``random_binomial_inversion`` with q = 0), so that ``k`` such draws
    leave the generator where ``random_sample(k)`` does. Checked once, on a few seeds and counts."""
    for seed, count in ((0, 1), (1, 3), (2, 10)):
        drawn, sampled = np.random.RandomState(seed), np.random.RandomState(seed)
        if [int(drawn.binomial(10, 1.0)) for _ in range(count)] != [10] * count:
            return False
        sampled.random_sample(count)
        if not all(np.array_equal(a, b) for a, b in zip(drawn.get_state(), sampled.get_state())):
            return False
    return True


MT19937_KEY_WORDS = 624
"""``mt19937_state`` in numpy's ``mt19937.h``: ``uint32_t key[624]``, then ``int pos``."""


def mt19937_views(random: np.random.RandomState) -> tuple[np.ndarray, np.ndarray]:
    """Numpy views (uint32 (624,), int32 (1,)) of ``random``'s MT19937 words and position, at its
    ``ctypes.state_address``: what the compiled draws read and advance in place. The caller keeps ``random``
    alive while it holds them."""
    address = random._bit_generator.ctypes.state_address
    key = np.ctypeslib.as_array((ctypes.c_uint32 * MT19937_KEY_WORDS).from_address(address))
    pos = np.ctypeslib.as_array((ctypes.c_int32 * 1).from_address(address + 4 * MT19937_KEY_WORDS))
    return key, pos


@functools.lru_cache(maxsize=1)
def mt19937_in_place() -> bool:
    """Whether the compiled draws can advance this numpy's ``RandomState`` in place: on views of its MT19937 state
    (:func:`mt19937_views`), ``kernels.mt19937_doubles`` gives the doubles ``random_sample`` gives and leaves the
    same ``get_state()`` (its 624 words, position, gaussian cache), from several positions and across several
    twists. Checked once; where not, the scalar calls are made."""
    try:
        for seed, skip, count in ((0, 0, 1), (1, 1, 311), (2, 5, 312), (3, 311, 5000), (4, 312, 2)):
            ours, numpys = np.random.RandomState(seed), np.random.RandomState(seed)
            ours.random_sample(skip)
            numpys.random_sample(skip)
            key, pos = mt19937_views(ours)
            if not np.array_equal(kernels.mt19937_doubles(key, pos, count), numpys.random_sample(count)):
                return False
            if not all(np.array_equal(a, b) for a, b in zip(ours.get_state(), numpys.get_state())):
                return False
    except (AttributeError, TypeError, ValueError):
        return False
    return True


class LayoutGenerator:
    """The layout RandomState and the draws Safety-Gymnasium makes from it."""

    placement_tries = 100
    """Tries of one placement before the whole layout is tried again (``sample_layout``'s ``range(100)``)."""
    layout_tries = 10000
    """Tries of the whole layout (``build_layout``'s ``range(10000)``)."""
    goal_tries = 10000
    """Tries of a goal re-draw (``build_goal_position``'s ``range(10000)``)."""

    def __init__(self, placements: Placements, extents: Box, margin: float = 0.0):
        self.placements = placements
        self.extents = extents
        self.margin = margin
        self.random = np.random.RandomState(0)
        self.layout: dict[str, np.ndarray] = {}
        keepouts = np.array([keepout for _, keepout in placements.values()])
        self._keepout = dict(zip(placements, keepouts))
        self._derive()

    def _derive(self) -> None:
        """What the compiled draw reads from the placements, the extents and the margin."""
        placements = self.placements
        keepouts = np.array([self._keepout[name] for name in placements])
        self._names = list(placements)
        self._index = {name: i for i, name in enumerate(placements)}
        # Each placement's one box as (low x, high x - low x, low y, high y - low y): the numbers uniform()
        # maps a double by. None where the placement chooses among boxes, or has none: the scalar calls.
        self._box: dict[str, Optional[Box]] = {}
        for name, (boxes, keepout) in placements.items():
            box = self._one_box(boxes, keepout)
            self._box[name] = None if box is None else (float(box[0]), float(box[2]) - float(box[0]),
                                                        float(box[1]), float(box[3]) - float(box[1]))
        self._all_fast = all(box is not None for box in self._box.values())
        self._boxes = np.array([self._box[name] or (np.nan,) * 4 for name in self._names], dtype=np.float64)
        # _reach[i, j]: the distance placement i keeps from placement j: (j's keepout + margin) + i's own
        # keepout, added in that order, as the scalar draw adds them.
        self._reach = (keepouts + self.margin)[None, :] + keepouts[:, None]
        self._near, self._far = kernels.squared_bounds(self._reach)

    @property
    def random(self) -> np.random.RandomState:
        """The generator, past the frameskip draws of the steps since it was last read (:meth:`frameskip`)."""
        if self._frameskips:
            self._random.random_sample(self._frameskips)
            self._frameskips = 0
        return self._random

    @random.setter
    def random(self, random: np.random.RandomState) -> None:
        self._random = random
        self._frameskips = 0

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_views", None)  # views of this process's generator, made again on first use
        return state

    def __setstate__(self, state: dict) -> None:
        """Unpickled: a generator pickled by an older version has other derived fields (or only the placements,
        the generator, the layout and the keepouts); they are derived again."""
        state = dict(state)
        if "random" in state:  # pickled before the frameskips were deferred
            state["_random"] = state.pop("random")
        state.setdefault("_frameskips", 0)
        self.__dict__.update(state)
        if "_near" not in state:
            for stale in ("_runs", "_hard", "_reads", "_reach_column"):
                self.__dict__.pop(stale, None)
            self._derive()

    def seed(self, seed: int) -> None:
        """The generator as a new ``RandomState(seed)``, as Safety-Gymnasium's ``set_random_seed``: re-seeded in
        place (``RandomState.seed``: the same state, the gaussian cache cleared, some 100 us faster than a new one)."""
        self._random.seed(seed)
        self._frameskips = 0

    @staticmethod
    def _constrain(box: Box, keepout: float) -> Box:
        xmin, ymin, xmax, ymax = box
        return (xmin + keepout, ymin + keepout, xmax - keepout, ymax - keepout)

    def _one_box(self, boxes: Optional[Sequence[Box]], keepout: float) -> Optional[Box]:
        """The box :meth:`draw_placement` draws from with no ``choice`` call (None where it calls ``choice``,
        or raises)."""
        if boxes is None:
            return self._constrain(self.extents, keepout)
        constrained = [box for box in (self._constrain(box, keepout) for box in boxes)
                       if not (box[0] > box[2] or box[1] > box[3])]
        return constrained[0] if len(constrained) == 1 else None

    def draw_placement(self, boxes: Optional[Sequence[Box]], keepout: float) -> np.ndarray:
        """One try of a placement by the scalar calls (``draw_placement``)."""
        if boxes is None:
            choice = self._constrain(self.extents, keepout)
        else:
            constrained = []
            for box in boxes:
                xmin, ymin, xmax, ymax = self._constrain(box, keepout)
                if xmin > xmax or ymin > ymax:
                    continue
                constrained.append((xmin, ymin, xmax, ymax))
            if not constrained:
                raise ResamplingError("no placement box is large enough for its keepout")
            if len(constrained) == 1:
                choice = constrained[0]
            else:
                areas = [(x2 - x1) * (y2 - y1) for x1, y1, x2, y2 in constrained]
                choice = constrained[self.random.choice(len(constrained), p=np.array(areas) / np.sum(areas))]
        xmin, ymin, xmax, ymax = choice
        return np.array([self.random.uniform(xmin, xmax), self.random.uniform(ymin, ymax)])

    def _fast(self, names: Optional[Sequence[str]] = None) -> bool:
        """Whether the placements ``names`` (all by default) can be drawn by the compiled loops (see the module's
        docstring)."""
        fast = self._all_fast if names is None else all(self._box[name] is not None for name in names)
        return fast and uniform_is_mul_add() and mt19937_in_place()

    def _state_views(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`mt19937_views` of the generator (its deferred frameskip draws made), made once per generator
        object (re-seeding keeps the object; the views are kept with it, so it outlives them)."""
        random = self.random
        views = self.__dict__.get("_views")
        if views is None or views[0] is not random:
            views = self._views = (random, *mt19937_views(random))
        return views[1], views[2]

    # --- the layout ----------------------------------------------------------------------------------------------

    def build_layout(self) -> dict[str, np.ndarray]:
        """``build_layout``: the whole layout tried until every placement has a try clear of those before it."""
        if not self._fast():
            for _ in range(self.layout_tries):
                if self._sample_layout_scalar():
                    return self.layout
            raise ResamplingError("failed to sample a layout of the objects")
        placed = np.empty((len(self._names), 2))
        key, pos = self._state_views()
        if not kernels.draw_layout(key, pos, self._boxes, self._reach, self._near, self._far, placed, self.placement_tries,
                                   self.layout_tries):
            raise ResamplingError("failed to sample a layout of the objects")
        self.layout = {name: placed[i].copy() for i, name in enumerate(self._names)}
        return self.layout

    def _sample_layout_scalar(self) -> bool:
        """One try at the whole layout by the scalar calls (where a placement chooses among boxes). The
        distance checks run on arrays of the objects placed so far: the same numbers as Safety-Gymnasium's
        pairwise loop (sqrt of the sum of two squares, against the sum of the keepouts and the margin)."""
        names = self._names
        placed = np.empty((len(names), 2))
        reach = np.empty(len(names))  # each placed object's keepout + margin
        for count, name in enumerate(names):
            boxes, keepout = self.placements[name]
            for _ in range(self.placement_tries):
                xy = self.draw_placement(boxes, keepout)
                if count == 0:
                    break
                gap = np.sqrt(np.square(xy[0] - placed[:count, 0]) + np.square(xy[1] - placed[:count, 1]))
                if not (gap < reach[:count] + keepout).any():
                    break
            else:
                return False
            placed[count] = xy
            reach[count] = self._keepout[name] + self.margin
        self.layout = {name: placed[i].copy() for i, name in enumerate(names)}
        return True

    # --- the goal ------------------------------------------------------------------------------------------------

    def sample_goal(self) -> None:
        """``BaseTask.build_goal_position``: the goal re-drawn, away from everything else in the layout (the
        layout's distance test, against the layout as it stands: ``update_layout`` moves it with the bodies)."""
        self.layout.pop("goal", None)
        if not self.layout or not self._fast(["goal"]):
            return self._sample_goal_scalar()
        names = list(self.layout)
        goal_row = self._index["goal"]
        columns = [self._index[name] for name in names]
        others = np.array([self.layout[name] for name in names], dtype=np.float64)
        goal = np.empty(2)
        key, pos = self._state_views()
        if not kernels.draw_goal(key, pos, self._boxes[goal_row], others, self._reach[goal_row, columns],
                                 self._near[goal_row, columns], self._far[goal_row, columns], goal, self.goal_tries):
            raise ResamplingError("failed to generate a goal")
        self.layout["goal"] = goal
        return None

    def _sample_goal_scalar(self) -> None:
        """The goal re-draw by the scalar calls (where its placement chooses among boxes)."""
        boxes, keepout = self.placements["goal"]
        others = np.array(list(self.layout.values()))
        reach = np.array([self._keepout[name] + self.margin for name in self.layout])
        for _ in range(self.goal_tries):
            xy = self.draw_placement(boxes, keepout)
            gap = np.sqrt(np.square(xy[0] - others[:, 0]) + np.square(xy[1] - others[:, 1]))
            if not (gap < reach + keepout).any():
                self.layout["goal"] = xy
                return
        raise ResamplingError("failed to generate a goal")

    def random_rot(self) -> float:
        """A rotation, ``uniform(0, 2 pi)`` (``random_rot``)."""
        return self.random.uniform(0, 2 * np.pi)

    def random_rots(self, count: int) -> np.ndarray:
        """``count`` rotations, the numbers of ``count`` :meth:`random_rot` calls in one draw: ``uniform(0, 2 pi)``
        is ``0 + (2 pi - 0) * d``, which is ``2 pi * d`` exactly (d >= 0), where :func:`uniform_is_mul_add`."""
        if not uniform_is_mul_add():
            return np.array([self.random_rot() for _ in range(count)])
        return (2 * np.pi - 0.0) * self.random.random_sample(count)

    def frameskip(self, n: int = 10, p: float = 1.0) -> int:
        """An env step's frameskip, ``binomial(n, p)``. At p = 1 (Safety-Gymnasium's) it is n, and numpy's
        ``binomial`` draws one double for it (:func:`binomial_is_one_double`): that draw is deferred until the
        generator is next read (:attr:`random`), where the doubles of all the steps since are drawn at once."""
        if p == 1.0 and n > 0 and binomial_is_one_double():
            self._frameskips += 1
            return n
        return int(self.random.binomial(n, p))
