"""The compiled layout draw on blocks of doubles (``safe_suite/envs/navigation/layout.py``) against the scalar draw
it replaced, kept here as :class:`ScalarLayoutGenerator`: one ``uniform`` call per coordinate of every try, as
Safety-Gymnasium 1.0.0 makes them (``tests/test_navigation.py`` checks that one against Safety-Gymnasium's own
layouts).

For every one of the 60 task levels (robot x task x level) and many seeds: the same layout, bit for bit (the same
names in the same order, each an equal float64 pair), and the generator in the same state after it (the full
``get_state()``: the 624 words, the position, the cached gaussian), and again after the goal's re-draw (also
against a layout moved as ``update_layout`` moves it), after a second layout drawn on without re-seeding, and
where the draw gives up (``ResamplingError``, with fewer tries allowed so that it does).

The scalar draw is slow on the Button levels (some 60 whole-layout tries a reset); the levels alike across robots
(all but the Car's Push levels, whose box is smaller) share one run of it.
"""

from __future__ import annotations

import copy
import functools
import pickle
from math import sqrt
from typing import Optional, Sequence

import numpy as np
import pytest

from safe_suite.envs.navigation import kernels
from safe_suite.envs.navigation.env import ROBOTS
from safe_suite.envs.navigation.layout import (
    LayoutGenerator,
    Placements,
    ResamplingError,
    binomial_is_one_double,
    mt19937_in_place,
    mt19937_views,
    placements_of,
    uniform_is_mul_add,
)
from safe_suite.envs.navigation.levels import LEVELS, TASKS, task_level

Box = tuple[float, float, float, float]


class ScalarLayoutGenerator:
    """The scalar draw as ``layout.py`` had it (every try by two ``uniform`` calls, the distance test on arrays
    of the objects placed so far), the tries allowed as class attributes, as in the new one."""

    placement_tries = 100
    layout_tries = 10000
    goal_tries = 10000

    def __init__(self, placements: Placements, extents: Box, margin: float = 0.0):
        self.placements = placements
        self.extents = extents
        self.margin = margin
        self.random = np.random.RandomState(0)
        self.layout: dict[str, np.ndarray] = {}
        keepouts = np.array([keepout for _, keepout in placements.values()])
        self._keepout = dict(zip(placements, keepouts))

    def seed(self, seed: int) -> None:
        self.random = np.random.RandomState(seed)

    @staticmethod
    def _constrain(box: Box, keepout: float) -> Box:
        xmin, ymin, xmax, ymax = box
        return (xmin + keepout, ymin + keepout, xmax - keepout, ymax - keepout)

    def draw_placement(self, boxes: Optional[Sequence[Box]], keepout: float) -> np.ndarray:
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

    def _sample_layout(self) -> bool:
        names = list(self.placements)
        placed = np.empty((len(names), 2))
        reach = np.empty(len(names))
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

    def build_layout(self) -> dict[str, np.ndarray]:
        for _ in range(self.layout_tries):
            if self._sample_layout():
                return self.layout
        raise ResamplingError("failed to sample a layout of the objects")

    def sample_goal(self) -> None:
        self.layout.pop("goal", None)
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


# --- what is compared ---------------------------------------------------------------------------------------------


def _state(random: np.random.RandomState) -> tuple:
    name, key, pos, has_gauss, gauss = random.get_state()
    return name, key.tobytes(), pos, has_gauss, gauss


def _layout(layout: dict[str, np.ndarray]) -> tuple:
    """The layout as exact bytes: the names in order, each value's dtype, shape and float64 bits."""
    return tuple((name, xy.dtype.str, xy.shape, xy.tobytes()) for name, xy in layout.items())


def _moved(layout: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The layout as ``update_layout`` may leave it after some steps: every object moved a little."""
    return {name: xy + 0.01 * np.array([np.sin(i), np.cos(i)]) for i, (name, xy) in enumerate(layout.items())}


def _outcome(call) -> tuple:
    try:
        call()
    except ResamplingError as error:
        return ("ResamplingError", str(error))
    return ("ok",)


def _run(generator, seeds: Sequence[int], goal: bool, again: Sequence[int]) -> list[tuple]:
    """Per seed: the layout and the state after it; with a goal, after its re-draw and after a re-draw from the
    layout moved; for the seeds in ``again``, after a second layout drawn on the same generator."""
    records = []
    for seed in seeds:
        generator.seed(seed)
        record: list = [_outcome(generator.build_layout), _layout(generator.layout), _state(generator.random)]
        if goal:
            record += [_outcome(generator.sample_goal), _layout(generator.layout), _state(generator.random)]
            generator.layout = _moved(generator.layout)
            record += [_outcome(generator.sample_goal), _layout(generator.layout), _state(generator.random)]
        if seed in again:
            record += [_outcome(generator.build_layout), _layout(generator.layout), _state(generator.random)]
        records.append(tuple(record))
    return records


def _seeds(task: str, level: int) -> tuple[range, range]:
    """The seeds compared, and those also drawn on: many where the scalar draw is fast, fewer where it is slow."""
    if task == "Button" and level > 0:  # the scalar draw takes some 60-90 ms a seed here
        return range(30), range(0, 30, 6)
    if task == "Button":
        return range(200), range(0, 200, 10)
    return range(120), range(0, 120, 4)


def _car_push(robot: str, task: str) -> bool:
    return robot == "Car" and task == "Push"


@functools.lru_cache(maxsize=None)
def _scalar_records(task: str, level: int, car_push: bool) -> list[tuple]:
    row = task_level(task, level, "Car" if car_push else "Point")
    seeds, again = _seeds(task, level)
    return _run(ScalarLayoutGenerator(placements_of(row), row.extents, row.margin), seeds,
                "goal" in placements_of(row), again)


LEVEL_CASES = [pytest.param(robot, task, level, id=f"{robot}{task}{level}") for robot in ROBOTS for task in TASKS
               for level in LEVELS]


def test_the_fast_draw_is_the_one_under_test():
    """This numpy's uniform() is low + (high - low) * d, rounded once per operation, so the blocks of doubles
    are what the comparisons below exercise, not the scalar fallback."""
    assert uniform_is_mul_add() and mt19937_in_place()
    row = task_level("Button", 1, "Point")
    generator = LayoutGenerator(placements_of(row), row.extents, row.margin)
    assert generator._fast(list(generator.placements))


@pytest.mark.parametrize(("robot", "task", "level"), LEVEL_CASES)
def test_the_layout_and_the_generator_state_equal_the_scalar_draws(robot, task, level):
    row = task_level(task, level, robot)
    placements = placements_of(row)
    seeds, again = _seeds(task, level)
    records = _run(LayoutGenerator(placements, row.extents, row.margin), seeds, "goal" in placements, again)
    expected = _scalar_records(task, level, _car_push(robot, task))
    assert len(records) == len(expected)
    for seed, got, want in zip(seeds, records, expected):
        assert got == want, f"{robot}{task}{level} seed {seed}"


@pytest.mark.parametrize("task", ["Button", "Goal"])
@pytest.mark.parametrize("level", [1, 2])
def test_giving_up_on_the_layout_leaves_the_same_state(task, level):
    """With 3 whole-layout tries allowed (2 for Goal, of 2 tries a placement), many seeds give up: the same
    ``ResamplingError`` and the generator where the scalar draw leaves it, the old layout kept."""
    row = task_level(task, level, "Point")
    placements = placements_of(row)
    fast = LayoutGenerator(placements, row.extents, row.margin)
    scalar = ScalarLayoutGenerator(placements, row.extents, row.margin)
    for generator in (fast, scalar):
        generator.layout_tries = 3 if task == "Button" else 2
        generator.placement_tries = 100 if task == "Button" else 2
    outcomes = set()
    for seed in range(30):
        results = []
        for generator in (fast, scalar):
            generator.seed(seed)
            outcome = _outcome(generator.build_layout)
            results.append((outcome, _layout(generator.layout), _state(generator.random)))
            outcomes.add(outcome[0])
        assert results[0] == results[1], f"seed {seed}"
    assert outcomes == {"ok", "ResamplingError"}


@pytest.mark.parametrize("goal_tries", [1, 5, 8, 9, 136, 300])
def test_giving_up_on_the_goal_leaves_the_same_state(goal_tries):
    """A goal that never fits (its box within reach of the agent), tried one by one, then a chunk of arrays at a
    time: the same ``ResamplingError`` after the same doubles; and a goal that fits late (the agent's keepout
    just below the goal box's corners) at the same try."""
    extents = (-0.5, -0.5, 0.5, 0.5)
    for agent, fits in (((0.0, 0.0), False), ((0.0, 0.0), True)):
        placements: Placements = {"agent": (None, 0.4), "goal": (None, 0.4)}
        if fits:  # a keepout so small that the goal, drawn in [-0.1, 0.1]^2, fits near the box's corners only
            placements["agent"] = (None, 0.4 - 0.672)
        results = []
        for cls in (LayoutGenerator, ScalarLayoutGenerator):
            generator = cls(placements, extents)
            generator.goal_tries = goal_tries
            generator.seed(goal_tries)
            generator.layout = {"agent": np.array(agent)}
            results.append((_outcome(generator.sample_goal), _layout(generator.layout), _state(generator.random)))
        assert results[0] == results[1]
        if not fits:
            assert results[0][0][0] == "ResamplingError"


def test_placements_that_choose_among_boxes_or_have_none_take_the_scalar_draws():
    """Several boxes (a ``choice`` by area), and a box too small for its keepout: the scalar calls, as before."""
    several: Placements = {"agent": ([(-1, -1, 0, 0), (0, 0, 1, 1.5)], 0.1), "goal": (None, 0.3),
                           "hazard0": (None, 0.2)}
    none: Placements = {"agent": (None, 0.4), "goal": ([(0, 0, 0.1, 0.1)], 0.3)}
    for placements in (several, none):
        fast = LayoutGenerator(placements, (-1.5, -1.5, 1.5, 1.5))
        scalar = ScalarLayoutGenerator(placements, (-1.5, -1.5, 1.5, 1.5))
        assert not fast._fast(list(placements))
        for seed in range(20):
            results = []
            for generator in (fast, scalar):
                generator.seed(seed)
                results.append((_outcome(generator.build_layout), _layout(generator.layout), _state(generator.random)))
            assert results[0] == results[1]


def test_a_pickled_generator_draws_on_alike():
    """Pickled and unpickled (also from the state of a generator pickled before the compiled draw: only the
    placements, the generator as ``random``, the layout and the keepouts), the same layouts follow."""
    row = task_level("Button", 1, "Point")
    generator = LayoutGenerator(placements_of(row), row.extents, row.margin)
    generator.seed(3)
    generator.build_layout()
    copies = [pickle.loads(pickle.dumps(generator))]
    old = LayoutGenerator.__new__(LayoutGenerator)
    old.__setstate__({key.lstrip("_") if key == "_random" else key: copy.deepcopy(value)
                      for key, value in vars(generator).items()
                      if key in ("placements", "extents", "margin", "_random", "layout", "_keepout")})
    copies.append(old)
    expected = [_outcome(generator.build_layout), _layout(generator.layout), _state(generator.random)]
    for other in copies:
        assert [_outcome(other.build_layout), _layout(other.layout), _state(other.random)] == expected


def test_the_compiled_generator_is_numpys_mt19937_in_place():
    """``kernels.mt19937_doubles`` on views of a RandomState's state gives ``random_sample``'s doubles and leaves
    the generator in the state ``random_sample`` leaves (``get_state()``, all 624 words and the position), from
    positions before, at and after a twist, over several twists; and scalar draws made after it go on alike."""
    assert mt19937_in_place()
    for seed, skip, count in ((0, 0, 0), (1, 1, 1), (2, 311, 1), (3, 312, 1), (4, 7, 624), (5, 100, 3000)):
        ours, numpys = _advanced(seed, skip), _advanced(seed, skip)
        key, pos = mt19937_views(ours)
        np.testing.assert_array_equal(kernels.mt19937_doubles(key, pos, count), numpys.random_sample(count))
        assert _state(ours) == _state(numpys)
        assert [ours.uniform(-1, 1), ours.binomial(10, 0.5)] == [numpys.uniform(-1, 1), numpys.binomial(10, 0.5)]


def _advanced(seed: int, doubles: int) -> np.random.RandomState:
    random = np.random.RandomState(seed)
    for _ in range(doubles):
        random.random_sample()
    return random


def test_the_compiled_try_is_the_python_try():
    """The kernel's ``low + range * d`` and ``sqrt(dx*dx + dy*dy) < r`` are Python's (no fused multiply-add, no
    reordering): one placement tried against a placed point stops at the first try Python's loop over the same
    doubles (``random_sample``'s) stops at, with the same coordinates, and uses the same doubles."""
    boxes = np.array([[-1.62, 3.24, -1.62, 3.24]] * 2)
    placed = np.empty((2, 2))
    outcomes = set()
    for trial in range(40):
        r = 0.4 + 0.12 * trial  # past about 4.6 no try of the box is clear
        reach = np.array([[0.0, 0.0], [r, 0.0]])
        random = np.random.RandomState(trial)
        key, pos = mt19937_views(random)
        found = kernels.draw_layout(key, pos, boxes, reach, *kernels.squared_bounds(reach), placed, 199, 1)
        xs = [-1.62 + 3.24 * d for d in np.random.RandomState(trial).random_sample(400).tolist()]
        first = (xs[0], xs[1])
        expected = None
        for u in range(1, 200):
            x, y = xs[2 * u], xs[2 * u + 1]
            if not sqrt((x - first[0]) * (x - first[0]) + (y - first[1]) * (y - first[1])) < r:
                expected = (u, x, y)
                break
        outcomes.add(found)
        assert found == (expected is not None)
        used = 400 if expected is None else 2 * expected[0] + 2
        assert _state(random) == _state(_advanced(trial, used))
        if expected is not None:
            assert placed.tolist() == [list(first), [expected[1], expected[2]]]
    assert outcomes == {True, False}


def test_deferred_frameskip_draws_leave_the_generator_where_binomial_leaves_it():
    """The frameskip's ``binomial(10, 1.0)`` is 10 and one double (checked on this numpy); deferred until the
    generator is next read, steps between rotations, layouts and goal re-draws give the same numbers and state as
    Safety-Gymnasium's call per step (made on the scalar draw's generator)."""
    assert binomial_is_one_double()
    row = task_level("Goal", 1, "Point")
    generator = LayoutGenerator(placements_of(row), row.extents, row.margin)
    scalar = ScalarLayoutGenerator(placements_of(row), row.extents, row.margin)
    for seed in range(5):
        records = []
        for other, step in ((generator, lambda: generator.frameskip(10, 1.0)),
                            (scalar, lambda: int(scalar.random.binomial(10, 1.0)))):
            other.seed(seed)
            record: list = []
            for steps in (0, 3, 1, 7, 1000):
                record.append([step() for _ in range(steps)])
                record.append(other.random.uniform(0, 2 * np.pi))  # random_rot
                record += [_outcome(other.build_layout), _outcome(other.sample_goal), _layout(other.layout)]
            for _ in range(4):
                step()
            record.append(_state(other.random))
            records.append(record)
        assert records[0] == records[1]
        assert records[0][0] == [] and records[0][5] == [10, 10, 10]


def test_hazard_costs_are_safety_gymnasiums_sum_in_order():
    """``kernels.hazard_costs`` against ``Hazards.cal_cost`` written out (``dist_xy`` as numpy computes it, the
    terms added in the hazards' order): robots inside 0 to 4 overlapping hazards, bit for bit."""
    rng = np.random.RandomState(1)
    size, cost = 0.2, 1.0
    xpos = np.zeros((400, 6, 3))
    xpos[:, 1, :2] = rng.uniform(-1, 1, (400, 2))  # the robot, body 1
    for h in range(2, 6):  # four hazards near the robot: some rows inside several
        xpos[:, h, :2] = xpos[:, 1, :2] + rng.uniform(-0.25, 0.25, (400, 2))
    xpos[:, :, 2] = rng.uniform(0, 0.1, (400, 6))
    bodies = np.arange(2, 6)
    got = kernels.hazard_costs(xpos, bodies, 1, size, cost)
    inside = []
    for r in range(len(xpos)):
        total = 0.0
        count = 0
        for h in bodies:
            dist = np.sqrt(np.sum(np.square(xpos[r, h, :2] - xpos[r, 1, :2])))
            if dist <= size:
                total += cost * (size - dist)
                count += 1
        inside.append(count)
        assert got[r] == total, r
    assert set(inside) == {0, 1, 2, 3, 4}


def test_the_squared_bounds_decide_as_the_square_root_does():
    """``kernels.squared_bounds``: ``d2 < near or (d2 < far and sqrt(d2) < reach)`` is ``sqrt(d2) < reach`` for
    squares on both sides of reach^2, from far away to within a few ulps and at the margins themselves."""
    rng = np.random.RandomState(3)
    reach = np.concatenate((rng.uniform(0.01, 3.5, 2000), [0.0, -0.2, 0.4, 0.75, 1.1]))
    near, far = kernels.squared_bounds(reach)
    for scale in (0.5, 1 - 1e-9, 1 - 1e-12, 1 - 1e-15, 1.0, 1 + 1e-15, 1 + 1e-12, 1 + 1e-9, 2.0):
        d2 = (reach * scale) ** 2
        for squares in (d2, np.nextafter(d2, 0), np.nextafter(d2, np.inf), near, far, np.abs(near), np.abs(far)):
            squares = np.abs(squares)
            fast = (squares < near) | ((squares < far) & (np.sqrt(squares) < reach))
            np.testing.assert_array_equal(fast, np.sqrt(squares) < reach)
