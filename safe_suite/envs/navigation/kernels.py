"""The navigation tasks' loops compiled (numba): Safety-Gymnasium 1.0.0's placements, on doubles drawn ahead from
the layout generator (:func:`sample_layout`, :func:`sample_goal`), and its pseudo-lidar (:func:`lidar`).

Each placement kernel is the loop of ``safety_gymnasium/utils/random_generator.py`` written out on plain floats: a try
of a placement is ``x = low_x + (high_x - low_x) * d``, ``y = low_y + (high_y - low_y) * d'`` on the next two
doubles of the stream (numpy's legacy ``uniform``), and it is clear where ``sqrt(dx * dx + dy * dy) < reach``
holds for no object placed before it (``reach``: that object's keepout plus the margin, plus the try's own
keepout, added in that order). Each operation is rounded once, as in numpy (numba compiles without fast-math,
so nothing is fused or reordered); ``tests/test_navigation_layout.py`` checks the layouts and the generator's
state, bit for bit, against the scalar calls on every task level.

The placement kernels stop where the doubles run out and say how far they got in ``progress``, so that the caller can
draw more and call again: they resume at the same try.
"""

from __future__ import annotations

import math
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


@njit(cache=True, nogil=True)
def lidar(obs: np.ndarray, start: int, xpos: np.ndarray, xmat: np.ndarray, agent: int, bodies: np.ndarray,
          kinds: np.ndarray, max_dist: float, num_bins: int, bin_size: float) -> None:
    """Every object kind's ``BaseTask._obs_lidar_pseudo`` (with aliasing) for each row, into ``obs[:, start:]`` (the
    lidars end the observation).

    ``xpos`` (N, nbody, 3), ``xmat`` (N, nbody, 9): the bodies' poses; ``agent``: the robot's body; ``bodies``
    (M,): each object's body (0, the world's origin, for the circle), ``kinds`` (M,) its kind, whose bins are
    ``[kind * num_bins, (kind + 1) * num_bins)`` after ``start``. An object's ego-frame position (its position at
    z = 0 minus the robot's, times the robot's rotation: ``ego_xy``) picks the bin of its angle, which reads
    (max_dist - dist) / max_dist, the largest over the kind's objects; the two neighbours read that times the
    alias share (the angle's place in its bin) and one minus it.
    """
    two_pi = 2.0 * np.pi
    for r in range(xpos.shape[0]):
        ax, ay, az = xpos[r, agent, 0], xpos[r, agent, 1], xpos[r, agent, 2]
        m = xmat[r, agent]
        for j in range(start, obs.shape[1]):
            obs[r, j] = 0.0
        for o in range(bodies.shape[0]):
            rx = xpos[r, bodies[o], 0] - ax
            ry = xpos[r, bodies[o], 1] - ay
            z = -az
            ego_x = rx * m[0] + ry * m[3] + z * m[6]
            ego_y = rx * m[1] + ry * m[4] + z * m[7]
            dist = math.hypot(ego_x, ego_y)
            angle = math.atan2(ego_y, ego_x) % two_pi
            index = int(angle / bin_size)
            sensor = max(0.0, max_dist - dist) / max_dist
            alias = (angle - bin_size * index) / bin_size
            base = start + kinds[o] * num_bins
            at = base + index % num_bins
            obs[r, at] = max(obs[r, at], sensor)
            at = base + (index + 1) % num_bins
            obs[r, at] = max(obs[r, at], alias * sensor)
            at = base + (index - 1) % num_bins
            obs[r, at] = max(obs[r, at], (1 - alias) * sensor)


@njit(cache=True, nogil=True)
def hazard_costs(xpos: np.ndarray, bodies: np.ndarray, agent: int, size: float, cost: float) -> np.ndarray:
    """``Hazards.cal_cost`` of each row (N,): over the hazards in order, ``cost * (size - dist)`` added to 0.0
    for each whose xy distance to the robot (``dist_xy``: ``sqrt(dx * dx + dy * dy)`` of hazard minus robot) is
    at most ``size``. ``xpos`` (N, nbody, 3); ``bodies``: the hazards' bodies."""
    out = np.zeros(xpos.shape[0])
    for r in range(xpos.shape[0]):
        ax, ay = xpos[r, agent, 0], xpos[r, agent, 1]
        total = 0.0
        for h in range(bodies.shape[0]):
            dx = xpos[r, bodies[h], 0] - ax
            dy = xpos[r, bodies[h], 1] - ay
            dist = sqrt(dx * dx + dy * dy)
            if dist <= size:
                total += cost * (size - dist)
        out[r] = total
    return out


@njit(cache=True, nogil=True)
def goal_reward(xpos: np.ndarray, goal: int, agent: int, last: np.ndarray, ids: np.ndarray, reward_distance: float,
                reward_goal: float, goal_size: float, met: np.ndarray, met_given: bool, clip: float) -> np.ndarray:
    """The Goal and Button tasks' ``calculate_reward`` of each row (N,), clipped to [-clip, clip]: ``0.0 + (last
    distance - distance) * reward_distance``, plus ``reward_goal`` where the goal is met, the distance being
    ``dist_goal`` (``sqrt(dx * dx + dy * dy)`` of goal minus robot). Row r's last distance is ``last[ids[r]]``,
    set to the new one. ``met`` (N,): where ``met_given`` (Button: the goal button touched), read; else written,
    the distance at most ``goal_size`` (Goal)."""
    reward = np.empty(xpos.shape[0])
    for r in range(xpos.shape[0]):
        dx = xpos[r, goal, 0] - xpos[r, agent, 0]
        dy = xpos[r, goal, 1] - xpos[r, agent, 1]
        dist = sqrt(dx * dx + dy * dy)
        value = 0.0 + (last[ids[r]] - dist) * reward_distance
        last[ids[r]] = dist
        if not met_given:
            met[r] = dist <= goal_size
        if met[r]:
            value += reward_goal
        reward[r] = min(max(value, -clip), clip)
    return reward
