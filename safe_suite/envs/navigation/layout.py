"""Safety-Gymnasium 1.0.0's layout draw (``safety_gymnasium/utils/random_generator.py``), call for call.

One ``np.random.RandomState(seed)`` draws, at each reset: the layout (every placement in order, up
to 100 tries each, the whole layout up to 10,000 times), the agent's rotation, one rotation per
object in the obstacle order, then the task's ``update_world`` (the goal re-drawn, or the goal
button chosen). Each env step draws one more value (the frameskip, ``binomial(10, 1.0)``: one double, drawn
when the generator is next read, see :meth:`LayoutGenerator.frameskip`). The same calls on the same generator
give the same numbers, so the layouts are Safety-Gymnasium's bit for bit.

How the draw is fast and exact
------------------------------
The Button levels need about 60 whole-layout tries (the gremlins seldom all fit), some 10,000 placement
tries in all: made one ``uniform`` call at a time, that took about 90 ms a reset. The loops run compiled
(:mod:`safe_suite.envs.navigation.kernels`) on blocks of doubles instead, with the same numbers and the
generator in the same state after:

- A try is two ``uniform(low, high)`` calls, and numpy's legacy ``uniform`` is ``low + (high - low) * d``
  on the generator's next double ``d`` (``random_uniform`` in ``numpy/random/src/distributions``), the
  double ``random_sample(size=k)`` gives, ``k`` at a time, from the same stream. The kernels map a double by
  the same two IEEE operations (a product, then a sum, each rounded once); :func:`uniform_is_mul_add` checks
  that this numpy's ``uniform`` does not fuse them, and the scalar calls are made where it does (or where a
  placement chooses among boxes with ``choice``).
- A try passes by the same test on the same numbers: ``sqrt(dx * dx + dy * dy) < reach + keepout``
  (``np.square(d)`` is ``d * d``), against the objects placed before it in the same order. So the tries
  used are Safety-Gymnasium's tries.
- The generator ends where Safety-Gymnasium's does (:class:`_Doubles`): its state is saved before each block
  is drawn (2,500 bytes copied, :func:`raw_state_copies`), set back at the end and advanced by exactly the
  doubles of that block used.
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

FIRST_BLOCK = 256
"""Doubles in the first block a draw reads (the Goal levels' layouts use 30-100)."""
BLOCK = 4096
"""The most doubles in a block (the blocks double in size up to it; a Button layout uses some 14,000)."""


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


MT19937_STATE_BYTES = 624 * 4 + 4
"""``sizeof(mt19937_state)`` in numpy's ``mt19937.h``: the 624 words and the position."""


@functools.lru_cache(maxsize=1)
def raw_state_copies() -> bool:
    """Whether a ``RandomState``'s stream can be set back by copying its MT19937 state's bytes (2,500 at
    ``ctypes.state_address``: about 1 us, where ``get_state`` and ``set_state`` take some 100 us); checked once:
    set back so, the generator's ``get_state()`` and its next doubles are those of the state saved."""
    random = np.random.RandomState(7)
    random.random_sample(100)
    try:
        address = random._bit_generator.ctypes.state_address
    except AttributeError:
        return False
    before = random.get_state()
    saved = ctypes.string_at(address, MT19937_STATE_BYTES)
    ahead = random.random_sample(1001)
    ctypes.memmove(address, saved, MT19937_STATE_BYTES)
    after = random.get_state()
    same = all(np.array_equal(a, b) for a, b in zip(before, after))
    return same and np.array_equal(random.random_sample(1001), ahead)


class _Doubles:
    """The doubles ``random.random_sample()`` gives next, drawn ahead of their use a block at a time.

    ``buffer`` is the block in use: doubles number ``base`` to ``base + len(buffer)`` since the stream began
    (a block is drawn when the one before it is used up; blocks grow from ``FIRST_BLOCK`` to ``BLOCK``). The
    generator's state is saved before each block, and :meth:`close` sets it back and advances it by the doubles
    of that block used (``random_sample(size=n)`` draws the same ``n`` doubles as ``n`` scalar draws).
    """

    def __init__(self, random: np.random.RandomState):
        self.random = random
        self.buffer = np.empty(0)
        self.base = 0
        self.size = FIRST_BLOCK
        self.address = random._bit_generator.ctypes.state_address if raw_state_copies() else None
        self.saved: object = None

    def next_block(self) -> np.ndarray:
        """The next block of doubles, the block in use being used up."""
        self.base += len(self.buffer)
        if self.address is not None:
            self.saved = ctypes.string_at(self.address, MT19937_STATE_BYTES)
        else:
            self.saved = self.random.get_state()
        self.buffer = self.random.random_sample(self.size)
        self.size = min(2 * self.size, BLOCK)
        return self.buffer

    def close(self, used: int) -> None:
        """Leave the generator exactly ``used`` doubles past where the stream began."""
        drawn = self.base + len(self.buffer)
        if used == drawn:
            return
        if not self.base <= used < drawn:
            raise AssertionError(f"the layout draw used {used} doubles, not within the block in use [{self.base}, {drawn})")
        if self.address is not None:
            ctypes.memmove(self.address, self.saved, MT19937_STATE_BYTES)
        else:
            self.random.set_state(self.saved)
        if used > self.base:
            self.random.random_sample(used - self.base)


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

    def __setstate__(self, state: dict) -> None:
        """Unpickled: a generator pickled by an older version has other derived fields (or only the placements,
        the generator, the layout and the keepouts); they are derived again."""
        state = dict(state)
        if "random" in state:  # pickled before the frameskips were deferred
            state["_random"] = state.pop("random")
        state.setdefault("_frameskips", 0)
        self.__dict__.update(state)
        if "_boxes" not in state:
            for stale in ("_runs", "_hard", "_reads", "_reach_column"):
                self.__dict__.pop(stale, None)
            self._derive()

    def seed(self, seed: int) -> None:
        """A new ``RandomState(seed)``, as Safety-Gymnasium's ``set_random_seed``."""
        self.random = np.random.RandomState(seed)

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
        """Whether the placements ``names`` (all by default) can be drawn from blocks of doubles (see the
        module's docstring)."""
        fast = self._all_fast if names is None else all(self._box[name] is not None for name in names)
        return fast and uniform_is_mul_add()

    # --- the layout ----------------------------------------------------------------------------------------------

    def build_layout(self) -> dict[str, np.ndarray]:
        """``build_layout``: the whole layout tried until every placement has a try clear of those before it."""
        if not self._fast():
            for _ in range(self.layout_tries):
                if self._sample_layout_scalar():
                    return self.layout
            raise ResamplingError("failed to sample a layout of the objects")
        n = len(self._names)
        stream = _Doubles(self.random)
        progress = np.zeros(4, dtype=np.int64)  # the next double, the layout tries, the placement, its tries
        placed = np.empty((n, 2))
        while (status := kernels.sample_layout(stream.buffer, progress, self._boxes, self._reach, placed,
                                               self.placement_tries, self.layout_tries)) == kernels.MORE:
            stream.next_block()  # a try takes two doubles and the blocks are even: this one is used up
            progress[0] = 0
        stream.close(stream.base + int(progress[0]))
        if status == kernels.FAILED:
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
        row = self._reach[self._index["goal"]]
        reach = np.array([row[self._index[name]] for name in names])
        others = np.array([self.layout[name] for name in names], dtype=np.float64)
        box = self._boxes[self._index["goal"]]
        stream = _Doubles(self.random)
        progress = np.zeros(2, dtype=np.int64)  # the next double, the tries made
        goal = np.empty(2)
        while (status := kernels.sample_goal(stream.buffer, progress, box, others, reach, goal,
                                             self.goal_tries)) == kernels.MORE:
            stream.next_block()
            progress[0] = 0
        stream.close(stream.base + int(progress[0]))
        if status == kernels.FAILED:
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

    def frameskip(self, n: int = 10, p: float = 1.0) -> int:
        """An env step's frameskip, ``binomial(n, p)``. At p = 1 (Safety-Gymnasium's) it is n, and numpy's
        ``binomial`` draws one double for it (:func:`binomial_is_one_double`): that draw is deferred until the
        generator is next read (:attr:`random`), where the doubles of all the steps since are drawn at once."""
        if p == 1.0 and n > 0 and binomial_is_one_double():
            self._frameskips += 1
            return n
        return int(self.random.binomial(n, p))
