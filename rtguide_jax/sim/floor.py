"""The walkable floor: the largest connected piece of free floor, where the robot can go.

A scene's free floor (``is_free``) may fall apart into pieces that no path joins: the mesh
apartment of panda3d-assetcoop has two closed rooms (a quarter of its surface) that no doorway
reaches, and furniture can wall off a pocket of a procedural room.  A robot never reaches them,
so the views we evaluate on ("uniformly sampled reachable views"), the start and the surfaces
coverage counts are drawn from the largest piece only (``Scene.reachable``).
"""

from __future__ import annotations

import numpy as np

RESOLUTION = 0.05  # metres: the grid the pieces are found on (the frontier map's cell)


def walkable_grid(scene, robot_radius: float, resolution: float = RESOLUTION):
    """(origin (2,), resolution, (nx, ny) bool): cells of the largest 4-connected piece of the
    cells whose centre is free for a robot disc of ``robot_radius``.  Cached on the scene."""
    from scipy import ndimage

    cache = scene.__dict__.setdefault("_walkable_cache", {})
    key = (round(float(robot_radius), 6), float(resolution))
    if key not in cache:
        lo, hi = (np.asarray(b, np.float64)[:2] for b in scene.bounds)
        shape = np.maximum(np.ceil((hi - lo) / resolution).astype(int), 1)
        centres = lo + (np.indices(shape).reshape(2, -1).T + 0.5) * resolution
        free = np.asarray(scene.is_free(centres, robot_radius), bool).reshape(shape)
        labels, n = ndimage.label(free)  # 4-connectivity: no squeezing between diagonal cells
        if n == 0:
            main = free
        else:
            sizes = np.bincount(labels.reshape(-1))[1:]
            main = labels == (1 + int(np.argmax(sizes)))
        cache[key] = (lo, float(resolution), main)
    return cache[key]


def in_walkable_piece(scene, xy, robot_radius: float) -> np.ndarray:
    """(M, 2) floor positions -> (M,) bool: in a cell of the walkable piece (no free-space test)."""
    xy = np.atleast_2d(np.asarray(xy, np.float64))
    origin, res, main = walkable_grid(scene, robot_radius)
    idx = np.floor((xy - origin) / res).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(main.shape)), axis=1)
    out = np.zeros(len(xy), bool)
    out[ok] = main[idx[ok, 0], idx[ok, 1]]
    return out


def on_walkable(scene, xy, robot_radius: float) -> np.ndarray:
    """(M, 2) floor positions -> (M,) bool: free for the robot and in the walkable piece."""
    return in_walkable_piece(scene, xy, robot_radius) & np.asarray(scene.is_free(xy, robot_radius), bool)


def sample_mask(scene, xy, robot_radius: float, clearance: float) -> np.ndarray:
    """(M,) bool for ``Scene.sample_free``: in the walkable piece of a robot of ``robot_radius``
    and free for a disc ``clearance`` wider.  One free-space test: a disc free at the wider
    radius is free at the robot's (``is_free`` only grows stricter with the radius)."""
    return in_walkable_piece(scene, xy, robot_radius) & np.asarray(scene.is_free(xy, robot_radius + clearance), bool)
