"""Safety-Gymnasium 1.0.0's layout draw (``safety_gymnasium/utils/random_generator.py``), call for call.

One ``np.random.RandomState(seed)`` draws, at each reset: the layout (every placement in order, up
to 100 tries each, the whole layout up to 10,000 times), the agent's rotation, one rotation per
object in the obstacle order, then the task's ``update_world`` (the goal re-drawn, or the goal
button chosen). Each env step draws one more value (the frameskip, ``binomial(10, 1.0)``). The same
calls on the same generator give the same numbers, so the layouts are Safety-Gymnasium's bit for bit.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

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


class LayoutGenerator:
    """The layout RandomState and the draws Safety-Gymnasium makes from it."""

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
        """One try at the whole layout. The distance checks run on arrays of the objects placed so far:
        the same numbers as Safety-Gymnasium's pairwise loop (sqrt of the sum of two squares, against
        the sum of the keepouts and the margin), so the same tries pass and the same draws follow."""
        names = list(self.placements)
        placed = np.empty((len(names), 2))
        reach = np.empty(len(names))  # each placed object's keepout + margin
        for count, name in enumerate(names):
            boxes, keepout = self.placements[name]
            for _ in range(100):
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
        for _ in range(10000):
            if self._sample_layout():
                return self.layout
        raise ResamplingError("failed to sample a layout of the objects")

    def sample_goal(self) -> None:
        """``BaseTask.build_goal_position``: the goal re-drawn, away from everything else in the layout (the
        same distance test as the layout's, on arrays of the other objects)."""
        self.layout.pop("goal", None)
        boxes, keepout = self.placements["goal"]
        others = np.array(list(self.layout.values()))
        reach = np.array([self._keepout[name] + self.margin for name in self.layout])
        for _ in range(10000):
            xy = self.draw_placement(boxes, keepout)
            gap = np.sqrt(np.square(xy[0] - others[:, 0]) + np.square(xy[1] - others[:, 1]))
            if not (gap < reach + keepout).any():
                self.layout["goal"] = xy
                return
        raise ResamplingError("failed to generate a goal")

    def random_rot(self) -> float:
        return self.random.uniform(0, 2 * np.pi)

    def frameskip(self, n: int = 10, p: float = 1.0) -> int:
        return int(self.random.binomial(n, p))
