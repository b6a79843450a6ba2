"""Shortest curve-straight-curve (Dubins CSC) paths for the car's rear axle, in NumPy.

A rear-axle bicycle drives arcs of curvature |kappa| <= 1 / radius and straight lines, so a CSC word
is a feasible car path. Motion primitives use it to reach lattice cells exactly (offline, host side).
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def _mod2pi(a: float) -> float:
    return a % TWO_PI


def _centre(pose, radius: float, side: int):
    """Centre of the turning circle on ``side`` (+1 left, -1 right) of ``pose`` (x, y, theta)."""
    x, y, th = pose
    return np.array([x - side * radius * math.sin(th), y + side * radius * math.cos(th)])


def csc_words(start, end, radius: float):
    """All feasible CSC words from ``start`` to ``end`` poses (x m, y m, theta rad).

    Returns a list of ``[(kappa 1/m, length m), ...]`` segment lists (three segments each).
    """
    words = []
    for s1, s2 in ((1, 1), (-1, -1), (1, -1), (-1, 1)):
        c1, c2 = _centre(start, radius, s1), _centre(end, radius, s2)
        v = c2 - c1
        dist = float(np.hypot(*v))
        if s1 == s2:
            straight = dist
            alpha = math.atan2(v[1], v[0]) if dist > 1e-12 else start[2]
        else:
            if dist < 2.0 * radius:
                continue
            straight = math.sqrt(max(dist * dist - 4.0 * radius * radius, 0.0))
            # the tangent is tilted from the centre line by atan(2R / l), towards the second circle
            alpha = math.atan2(v[1], v[0]) + s1 * math.atan2(2.0 * radius, straight)
        arc1 = _mod2pi(s1 * (alpha - start[2]))
        arc2 = _mod2pi(s2 * (end[2] - alpha))
        words.append([(s1 / radius, radius * arc1), (0.0, straight), (s2 / radius, radius * arc2)])
    return words


def shortest_csc(start, end, radius: float):
    """The shortest CSC word (see :func:`csc_words`), or None when none exists."""
    words = csc_words(start, end, radius)
    if not words:
        return None
    return min(words, key=lambda w: sum(seg[1] for seg in w))


def arc_step(pose, kappa: float, length: float):
    """Pose (x, y, theta) after driving ``length`` m at curvature ``kappa`` from ``pose`` (exact arc)."""
    x, y, th = pose
    if abs(kappa) < 1e-12:
        return np.array([x + length * math.cos(th), y + length * math.sin(th), th])
    dth = kappa * length
    return np.array(
        [x + (math.sin(th + dth) - math.sin(th)) / kappa, y - (math.cos(th + dth) - math.cos(th)) / kappa, th + dth]
    )


def sample(start, segments, spacing: float) -> np.ndarray:
    """Poses ``(N, 3)`` along ``segments`` from ``start`` at most ``spacing`` m apart.

    Segment ends are always included, so every sub-interval lies on one true arc.
    """
    poses = [np.asarray(start, dtype=float)]
    pose = poses[0]
    for kappa, length in segments:
        if length <= 1e-12:
            continue
        n = max(1, math.ceil(length / spacing - 1e-9))
        for k in range(1, n + 1):
            poses.append(arc_step(pose, kappa, length * k / n))
        pose = poses[-1]
    return np.stack(poses)
