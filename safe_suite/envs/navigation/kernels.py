"""Safety-Gymnasium 1.0.0's placement loops, compiled (numba), on doubles drawn ahead from the layout generator.

Each kernel is the loop of ``safety_gymnasium/utils/random_generator.py`` written out on plain floats: a try
of a placement is ``x = low_x + (high_x - low_x) * d``, ``y = low_y + (high_y - low_y) * d'`` on the next two
doubles of the stream (numpy's legacy ``uniform``), and it is clear where ``sqrt(dx * dx + dy * dy) < reach``
holds for no object placed before it (``reach``: that object's keepout plus the margin, plus the try's own
keepout, added in that order). Each operation is rounded once, as in numpy (numba compiles without fast-math,
so nothing is fused or reordered); ``tests/test_navigation_layout.py`` checks the layouts and the generator's
state, bit for bit, against the scalar calls on every task level.

The kernels stop where the doubles run out and say how far they got in ``progress``, so that the caller can
draw more and call again: they resume at the same try.
"""

from __future__ import annotations

from math import sqrt

import numpy as np
from numba import njit

DONE = 0
"""Every placement has a try clear of those before it (the layout is in ``placed``)."""
MORE = 1
"""The doubles ran out: draw more and call again with the same ``progress``."""
FAILED = 2
"""Every try was used (the whole layout ``layout_tries`` times, or the goal ``tries`` times)."""


@njit(cache=True, nogil=True)
def sample_layout(doubles: np.ndarray, progress: np.ndarray, boxes: np.ndarray, reach: np.ndarray,
                  placed: np.ndarray, placement_tries: int, layout_tries: int) -> int:
    """``build_layout`` / ``sample_layout``: the whole layout tried until each placement, in order, has a try
    within ``placement_tries`` clear of every placement before it.

    ``doubles``: the stream, from local index ``progress[0]`` on; ``progress`` (int64, 4): the next double's
    local index, the whole-layout tries made, the placement being tried, the tries made of it (all 0 at the
    start); ``boxes[i]``: placement i's ``(low x, high x - low x, low y, high y - low y)``; ``reach[i, j]``: the
    distance placement i keeps from placement j; ``placed``: (n, 2), written. Returns DONE, MORE or FAILED.
    """
    k, layout, i, t = progress[0], progress[1], progress[2], progress[3]
    n = boxes.shape[0]
    end = doubles.shape[0]
    while layout < layout_tries:
        while i < n:
            ax, bx, ay, by = boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3]
            clear = False
            while t < placement_tries:
                if k + 2 > end:
                    progress[0], progress[1], progress[2], progress[3] = k, layout, i, t
                    return MORE
                x = ax + bx * doubles[k]
                y = ay + by * doubles[k + 1]
                k += 2
                t += 1
                clear = True
                for j in range(i):
                    dx = x - placed[j, 0]
                    dy = y - placed[j, 1]
                    if sqrt(dx * dx + dy * dy) < reach[i, j]:
                        clear = False
                        break
                if clear:
                    break
            if not clear:
                break
            placed[i, 0] = x
            placed[i, 1] = y
            i += 1
            t = 0
        if i == n:
            progress[0], progress[1], progress[2], progress[3] = k, layout, i, t
            return DONE
        layout += 1
        i = 0
        t = 0
    progress[0], progress[1], progress[2], progress[3] = k, layout, i, t
    return FAILED


@njit(cache=True, nogil=True)
def sample_goal(doubles: np.ndarray, progress: np.ndarray, box: np.ndarray, others: np.ndarray, reach: np.ndarray,
                goal: np.ndarray, tries: int) -> int:
    """``build_goal_position``: the goal tried until a try is clear of every object of the layout.

    ``progress`` (int64, 2): the next double's local index, the tries made; ``box``: the goal's ``(low x,
    high x - low x, low y, high y - low y)``; ``others``: (m, 2), the layout's objects; ``reach[j]``: the
    distance the goal keeps from object j; ``goal`` (2,): the clear try, written on DONE.
    """
    k, t = progress[0], progress[1]
    ax, bx, ay, by = box[0], box[1], box[2], box[3]
    end = doubles.shape[0]
    while t < tries:
        if k + 2 > end:
            progress[0], progress[1] = k, t
            return MORE
        x = ax + bx * doubles[k]
        y = ay + by * doubles[k + 1]
        k += 2
        t += 1
        clear = True
        for j in range(others.shape[0]):
            dx = x - others[j, 0]
            dy = y - others[j, 1]
            if sqrt(dx * dx + dy * dy) < reach[j]:
                clear = False
                break
        if clear:
            goal[0] = x
            goal[1] = y
            progress[0], progress[1] = k, t
            return DONE
    progress[0], progress[1] = k, t
    return FAILED
