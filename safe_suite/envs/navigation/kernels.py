"""The navigation tasks' loops compiled (numba): Safety-Gymnasium 1.0.0's placements drawn from the layout
generator's own MT19937 state (:func:`draw_layout`, :func:`draw_goal`), its pseudo-lidar (:func:`lidar`), the hazard
costs and the Goal and Button rewards.

Each placement kernel is the loop of ``safety_gymnasium/utils/random_generator.py`` written out on plain floats: a try
of a placement is ``x = low_x + (high_x - low_x) * d``, ``y = low_y + (high_y - low_y) * d'`` on the generator's next
two doubles (numpy's legacy ``uniform``), and it is clear where ``sqrt(dx * dx + dy * dy) < reach`` holds for no
object placed before it (``reach``: that object's keepout plus the margin, plus the try's own keepout, added in that
order). Each operation is rounded once, as in numpy (numba compiles without fast-math, so nothing is fused or
reordered). The doubles are numpy's ``random_sample`` ones, made here from the generator's 624 words and position
(``key`` and ``pos``, views of its ``mt19937_state``: :func:`_next_double` is ``mt19937_next_double`` of numpy's
``mt19937.h``), which the kernels advance in place: the generator ends where Safety-Gymnasium's calls leave it.
``tests/test_navigation_layout.py`` checks the layouts and the generator's state, bit for bit, against the scalar
calls on every task level.
"""

from __future__ import annotations

import math
from math import sqrt

import numpy as np
from numba import njit

MT_N = 624
MT_M = 397
MATRIX_A = 0x9908B0DF
UPPER_MASK = 0x80000000
LOWER_MASK = 0x7FFFFFFF


@njit(cache=True, nogil=True)
def mt19937_twist(key: np.ndarray) -> None:
    """``mt19937_gen``: the next 624 words of the state, in place (its three loops; ``-(y & 1) & MATRIX_A``)."""
    for i in range(MT_N - MT_M):
        y = (np.int64(key[i]) & UPPER_MASK) | (np.int64(key[i + 1]) & LOWER_MASK)
        key[i] = np.int64(key[i + MT_M]) ^ (y >> 1) ^ (-(y & 1) & MATRIX_A)
    for i in range(MT_N - MT_M, MT_N - 1):
        y = (np.int64(key[i]) & UPPER_MASK) | (np.int64(key[i + 1]) & LOWER_MASK)
        key[i] = np.int64(key[i + MT_M - MT_N]) ^ (y >> 1) ^ (-(y & 1) & MATRIX_A)
    y = (np.int64(key[MT_N - 1]) & UPPER_MASK) | (np.int64(key[0]) & LOWER_MASK)
    key[MT_N - 1] = np.int64(key[MT_M - 1]) ^ (y >> 1) ^ (-(y & 1) & MATRIX_A)


@njit(inline="always")
def _next32(key: np.ndarray, p: int) -> tuple[int, int]:
    """``mt19937_next``: the word at position ``p``, tempered, and the next position (the state twisted first where
    its 624 words are used). The position is kept by the caller, in a local, and stored back at its end."""
    if p == MT_N:
        mt19937_twist(key)
        p = 0
    y = np.int64(key[p])
    y ^= y >> 11
    y ^= (y << 7) & 0x9D2C5680
    y ^= (y << 15) & 0xEFC60000
    y ^= y >> 18
    return y, p + 1


@njit(inline="always")
def _next_double(key: np.ndarray, p: int) -> tuple[float, int]:
    """``mt19937_next_double``: 53 random bits of two words, in [0, 1) (what ``random_sample`` gives)."""
    a, p = _next32(key, p)
    b, p = _next32(key, p)
    return ((a >> 5) * 67108864.0 + (b >> 6)) / 9007199254740992.0, p


@njit(cache=True, nogil=True)
def mt19937_doubles(key: np.ndarray, pos: np.ndarray, count: int) -> np.ndarray:
    """The next ``count`` doubles (checked against ``random_sample`` before the kernels are used)."""
    out = np.empty(count)
    p = np.int64(pos[0])
    for i in range(count):
        out[i], p = _next_double(key, p)
    pos[0] = p
    return out


def squared_bounds(reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squares that decide ``sqrt(d2) < reach`` without the square root for all but a sliver of ``d2``: below
    ``near`` = (reach (1 - 1e-9))^2 it holds, from ``far`` = (reach (1 + 1e-9))^2 on it does not (the margins are
    some 10^7 times the rounding of the squares and of the root), and in between the root is taken. Where reach <= 0
    it never holds: both -1."""
    positive = reach > 0
    near = np.where(positive, (reach * (1 - 1e-9)) ** 2, -1.0)
    far = np.where(positive, (reach * (1 + 1e-9)) ** 2, -1.0)
    return near, far


@njit(inline="always")
def _first_clear(key: np.ndarray, p: int, box: np.ndarray, points: np.ndarray, count: int, reach: np.ndarray,
                 near: np.ndarray, far: np.ndarray, tries: int) -> tuple[bool, float, float, int]:
    """One placement's tries: whether one of ``tries`` is clear of ``points[:count]``, that try's x and y, and the
    generator's position after it. ``box``: ``(low x, high x - low x, low y, high y - low y)``; ``reach[j]``: the
    distance kept from point j, ``near`` and ``far`` its :func:`squared_bounds`."""
    ax, bx, ay, by = box[0], box[1], box[2], box[3]
    x = y = 0.0
    for _ in range(tries):
        u, p = _next_double(key, p)
        v, p = _next_double(key, p)
        x = ax + bx * u
        y = ay + by * v
        clear = True
        for j in range(count):
            dx = x - points[j, 0]
            dy = y - points[j, 1]
            d2 = dx * dx + dy * dy
            if d2 < near[j] or (d2 < far[j] and sqrt(d2) < reach[j]):
                clear = False
                break
        if clear:
            return True, x, y, p
    return False, x, y, p


@njit(cache=True, nogil=True)
def draw_layout(key: np.ndarray, pos: np.ndarray, boxes: np.ndarray, reach: np.ndarray, near: np.ndarray,
                far: np.ndarray, placed: np.ndarray, placement_tries: int, layout_tries: int) -> bool:
    """``build_layout`` / ``sample_layout``: the whole layout tried until each placement, in order, has a try within
    ``placement_tries`` clear of every placement before it; whether one was found in ``layout_tries``.

    ``key``, ``pos``: the generator's state (advanced); ``boxes[i]``: placement i's ``(low x, high x - low x, low y,
    high y - low y)``; ``reach[i, j]``: the distance placement i keeps from placement j, ``near`` and ``far`` its
    :func:`squared_bounds`; ``placed`` (n, 2): written.
    """
    p = np.int64(pos[0])
    for _ in range(layout_tries):
        complete = True
        for i in range(boxes.shape[0]):
            clear, x, y, p = _first_clear(key, p, boxes[i], placed, i, reach[i], near[i], far[i], placement_tries)
            if not clear:
                complete = False
                break
            placed[i, 0] = x
            placed[i, 1] = y
        if complete:
            pos[0] = p
            return True
    pos[0] = p
    return False


@njit(cache=True, nogil=True)
def draw_goal(key: np.ndarray, pos: np.ndarray, box: np.ndarray, others: np.ndarray, reach: np.ndarray,
              near: np.ndarray, far: np.ndarray, goal: np.ndarray, tries: int) -> bool:
    """``build_goal_position``: the goal tried until a try is clear of every object of the layout; whether one was
    found in ``tries``. ``box``: the goal's ``(low x, high x - low x, low y, high y - low y)``; ``others`` (m, 2): the
    layout's objects; ``reach[j]``: the distance the goal keeps from object j, ``near`` and ``far`` its
    :func:`squared_bounds`; ``goal`` (2,): written."""
    clear, x, y, p = _first_clear(key, np.int64(pos[0]), box, others, others.shape[0], reach, near, far, tries)
    pos[0] = p
    if clear:
        goal[0] = x
        goal[1] = y
    return clear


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


@njit(cache=True, nogil=True)
def near_rows(geom_xpos: np.ndarray, ids: np.ndarray, agent_geoms: np.ndarray, other_geoms: np.ndarray,
              reach2: np.ndarray) -> np.ndarray:
    """``TaskRules._near`` of each row ``ids[r]`` of ``geom_xpos`` (N, ngeom, 3): whether some robot geom and some
    geom of ``other_geoms`` have centres within ``sqrt(reach2[a, o])`` (their squared distance, ``dx * dx + dy *
    dy + dz * dz`` added left to right as numpy's sum, at most ``reach2``)."""
    out = np.zeros(ids.shape[0], dtype=np.bool_)
    for r in range(ids.shape[0]):
        row = ids[r]
        for a in range(agent_geoms.shape[0]):
            ga = agent_geoms[a]
            for o in range(other_geoms.shape[0]):
                go = other_geoms[o]
                dx = geom_xpos[row, ga, 0] - geom_xpos[row, go, 0]
                dy = geom_xpos[row, ga, 1] - geom_xpos[row, go, 1]
                dz = geom_xpos[row, ga, 2] - geom_xpos[row, go, 2]
                if dx * dx + dy * dy + dz * dz <= reach2[a, o]:
                    out[r] = True
                    break
            if out[r]:
                break
    return out
