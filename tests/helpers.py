"""Brute-force reference computations (plain numpy float64 loops) used as
independent oracles by the tests."""

import numpy as np

FLOOR_BASES = ((0.0, 0.0, 0.0), (700.0, 0.0, 0.0))  # the paper's floor bodies' base positions (SPEC 7)


def brute_principles(pos, dirs, alive, speed, radius, centres, avoidance="drones"):
    """SPEC 3.3 by explicit loops: returns [N, 5, 3]. ``avoidance``: which bodies
    the avoidance vector steers from: obstacles; and the other alive drones
    ("drones", the default since 2026-12-20); and the two floor bodies ("bodies")."""
    n = len(pos)
    out = np.zeros((n, 5, 3))
    vel = speed * np.asarray(dirs, float)
    for i in range(1, n):
        if not alive[i]:
            continue
        nb = [j for j in range(n) if j != i and alive[j] and np.linalg.norm(pos[j] - pos[i]) < radius]
        if nb:
            out[i, 0] = np.mean([vel[j] for j in nb], axis=0) - vel[i]
            out[i, 1] = np.mean([pos[j] for j in nb], axis=0) - pos[i]
            out[i, 2] = np.sum([pos[i] - pos[j] for j in nb], axis=0)
        out[i, 3] = pos[0] - pos[i]
        a = np.zeros(3)
        bodies = list(centres)
        if avoidance in ("drones", "bodies"):
            bodies += [pos[j] for j in range(n) if j != i and alive[j]]
        if avoidance == "bodies":
            bodies += [np.asarray(b) for b in FLOOR_BASES]
        for c in bodies:
            d = np.linalg.norm(pos[i] - c)
            if 0 < d < radius:
                a += (pos[i] - c) / d * (radius - d) / radius
        na = np.linalg.norm(a)
        out[i, 4] = a / na if na > 1e-12 else 0.0
    return out


def brute_obstacle_hits(points, centres, radii, drone_radius):
    """[P] bool: the point's drone sphere overlaps some obstacle."""
    if len(centres) == 0:
        return np.zeros(len(points), bool)
    d = np.linalg.norm(points[:, None, :] - centres[None, :, :], axis=-1)
    return np.any(d < radii[None, :] + drone_radius, axis=1)


def brute_nearest_obstacles(point, centres, radius, k=5):
    """(distance, unit(c - p)) of the k nearest centres within R, zero-padded, [k, 4]."""
    out = np.zeros((k, 4))
    if len(centres) == 0:
        return out
    d = np.linalg.norm(centres - point, axis=1)
    order = [j for j in np.argsort(d, kind="stable") if 0 < d[j] < radius][:k]
    for slot, j in enumerate(order):
        out[slot, 0] = d[j]
        out[slot, 1:] = (centres[j] - point) / d[j]
    return out


def near_threshold(values, threshold, tol=1e-4):
    return np.abs(np.asarray(values) - threshold) < tol


def user_approach(**changes):
    """A user's approach: vector2's observation and steering under the name "mine"."""
    from jaxflock.task import approaches

    v2 = approaches.VECTOR2
    fields = dict(
        name="mine",
        description="a test approach",
        features=v2.features,
        action_size=3,
        action_low=-1.0,
        action_high=1.0,
        observe=v2.observe,
        steer=v2.steer,
    )
    return approaches.Approach(**dict(fields, **changes))
