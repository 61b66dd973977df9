"""The walkable floor: the largest connected piece of free floor, where the robot can go.

A scene's free floor (``is_free``) may fall apart into pieces that no path joins: the mesh
apartment of panda3d-assetcoop has two closed rooms (a quarter of its surface) that no doorway
reaches, and furniture can wall off a pocket of a procedural room.  A robot never reaches them,
so the views we evaluate on ("uniformly sampled reachable views"), the start and the surfaces
coverage counts are drawn from the largest piece only (``Scene.reachable``).
"""

from __future__ import annotations

import math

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


# Room segmentation of the floor after the morphological method of Bormann et al. (2016, "Room
# segmentation: survey, implementation, and analysis", ICRA; ipa_room_segmentation's
# morphological_segmentation.cpp): erode the free floor until the doorways close, take the pieces
# left as the rooms' cores, and give every floor cell the core whose wavefront reaches it first.
# ipa_room_segmentation erodes cell by cell and keeps a piece once its area falls between 0.8 and
# 47 m^2; on our small floors that upper limit takes a whole 2 x 2 apartment (46 m^2) for one
# room, so the erosion here has a fixed depth instead: a disc of ``DOOR_HALF_WIDTH``, which closes
# every opening narrower than twice that (the procedural doors are 1 m wide; the mesh apartment's
# two openings between its living and dining parts about 1.5 m), and a core must keep the lower
# limit's 0.8 m^2.
DOOR_HALF_WIDTH = 0.8  # metres
MIN_CORE_AREA = 0.8  # square metres of eroded floor (ipa_room_segmentation's lower limit)


def rooms(scene, robot_radius: float, *, door_half_width: float = DOOR_HALF_WIDTH,
          min_core_area: float = MIN_CORE_AREA):
    """(origin (2,), resolution, labels (nx, ny) int32, count): the floor the robot can reach,
    split into rooms, labels 1..count; 0 on obstacles and on floor the walkable piece does not
    reach.  Cached on the scene.

    The floor is the free floor (cells whose centre lies half a cell from every solid,
    ``is_free`` at radius res / 2: the robot's body left out, as an occupancy map draws it) in the 4-connected pieces that hold a cell of the walkable piece of a
    robot of ``robot_radius`` (``walkable_grid``): the two closed rooms of the mesh apartment
    are no rooms of its walkable floor.  Cores: the 4-connected pieces of that floor eroded by a
    disc of ``door_half_width`` with at least ``min_core_area``; each grows back to its piece at
    the shallowest erosion (in steps of one cell) where that piece holds no other core; then a
    breadth-first wavefront over the floor's cells (4-connected) from every room at once.  A niche smaller than a core
    joins the room it opens onto; a floor with no core is one room."""
    from collections import deque

    from scipy import ndimage

    cache = scene.__dict__.setdefault("_rooms_cache", {})
    key = (round(float(robot_radius), 6), float(door_half_width), float(min_core_area))
    if key in cache:
        return cache[key]
    origin, res, walk = walkable_grid(scene, robot_radius)
    centres = origin + (np.indices(walk.shape).reshape(2, -1).T + 0.5) * res
    free = np.asarray(scene.is_free(centres, res / 2), bool).reshape(walk.shape) | walk
    pieces, _ = ndimage.label(free)
    floor = np.isin(pieces, np.unique(pieces[walk & (pieces > 0)]))
    # Depth of each floor cell: its distance to the nearest cell off the floor (the erosion by a
    # disc of radius d keeps the cells deeper than d).
    depth = ndimage.distance_transform_edt(floor) * res
    parts, n = ndimage.label(depth > door_half_width)
    area = np.bincount(parts.reshape(-1), minlength=n + 1) * res * res
    labels = np.zeros(walk.shape, np.int32)
    big = [p for p in range(1, n + 1) if area[p] >= min_core_area]
    for lab, p in enumerate(big, start=1):
        labels[parts == p] = lab
    count = len(big)
    if count == 0:
        labels[floor] = count = int(floor.any())
    # Each core grows back to the piece it had at the shallowest erosion that still kept it apart
    # from every other core (ipa_room_segmentation keeps a room's contour at the erosion that
    # first separates it): a room's floor up to its doorways, so the wavefront below only has the
    # doorways and narrow passages left to share out.
    for d in np.arange(door_half_width - res, 0.0, -res):
        comp, m = ndimage.label(depth > d)
        held = (comp > 0) & (labels > 0)
        pairs = np.unique(np.stack([comp[held], labels[held]]), axis=1)
        per = np.bincount(pairs[0], minlength=m + 1)
        owner = np.zeros(m + 1, np.int32)
        alone = per[pairs[0]] == 1
        owner[pairs[0][alone]] = pairs[1][alone]
        grow = (labels == 0) & (owner[comp] > 0)
        labels[grow] = owner[comp[grow]]
    queue = deque(zip(*np.nonzero(labels)))
    nx, ny = floor.shape
    while queue:
        a, b = queue.popleft()
        lab = labels[a, b]
        for c, d in ((a + 1, b), (a - 1, b), (a, b + 1), (a, b - 1)):
            if 0 <= c < nx and 0 <= d < ny and floor[c, d] and labels[c, d] == 0:
                labels[c, d] = lab
                queue.append((c, d))
    cache[key] = (origin, res, labels, int(count))
    return cache[key]


def room_of(scene, xy, robot_radius: float, **kwargs) -> np.ndarray:
    """(M, 2) floor positions -> (M,) int: the room (``rooms``) of each position's cell, 0 off the
    reachable floor."""
    xy = np.atleast_2d(np.asarray(xy, np.float64))
    origin, res, labels, _ = rooms(scene, robot_radius, **kwargs)
    idx = np.floor((xy - origin) / res).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(labels.shape)), axis=1)
    out = np.zeros(len(xy), np.int64)
    out[ok] = labels[idx[ok, 0], idx[ok, 1]]
    return out


def rooms_visited(scene, xy, robot_radius: float, **kwargs) -> dict:
    """Which rooms a trajectory ((M, 2) robot positions) entered: {"rooms": count, "visited":
    how many, "visited_rooms": their labels, sorted}."""
    count = rooms(scene, robot_radius, **kwargs)[3]
    hit = sorted(int(r) for r in set(room_of(scene, xy, robot_radius, **kwargs).tolist()) if r > 0)
    return {"rooms": int(count), "visited": len(hit), "visited_rooms": hit}
