"""Simulated RGB-D worlds.  ``make_scene(name)`` returns an object with the Scene interface:

    render(intr, pose, *, key=None) -> (rgb (H,W,3) in [0,1], depth (H,W) metric z, 0 = no return)
    bounds -> (lo (3,), hi (3,))          a-priori known enclosing box
    is_free(xy (M,2), robot_radius) -> (M,) bool   against the ground truth
    reachable(xy (M,2), robot_radius) -> (M,) bool  free and on the walkable floor (the largest
                                          connected piece of free floor; sim.floor)
    sample_free(n, rng, robot_radius, clearance=0) -> (n, 2)  uniform over the walkable floor
    surface_samples(n, seed) -> (n, 3)    points on observable surfaces, for coverage
    test_poses(n, seed) -> Pose batch     uniformly sampled reachable views
"""

from rtguide_jax.sim.procedural import (Geometry, ProceduralScene, make_apartment, make_box_room, make_patch_box,
                                        make_plaza, make_warehouse)

SCENES = {
    "apartment0": dict(seed=0, rooms=(2, 2)),
    "apartment1": dict(seed=1, rooms=(2, 2)),
    "apartment2": dict(seed=2, rooms=(3, 2)),
    "apartment3": dict(seed=3, rooms=(2, 1)),
    "apartment4": dict(seed=4, rooms=(3, 1)),
    # Single furnished rooms (about 4-6 m across), the size of the iTHOR scenes of the paper's
    # viewpoint-selection experiment (Sec. V-A: kitchens, bedrooms, bathrooms, living rooms).
    "room0": dict(seed=10, rooms=(1, 1), room_size=(4.0, 6.0), furniture_per_room=(3, 5)),
    "room1": dict(seed=11, rooms=(1, 1), room_size=(4.0, 6.0), furniture_per_room=(3, 5)),
    "room2": dict(seed=12, rooms=(1, 1), room_size=(4.0, 6.0), furniture_per_room=(3, 5)),
    "room3": dict(seed=13, rooms=(1, 1), room_size=(4.0, 6.0), furniture_per_room=(3, 5)),
    "room4": dict(seed=14, rooms=(1, 1), room_size=(4.0, 6.0), furniture_per_room=(3, 5)),
}
# Large scenes (``generator`` names the function of sim.procedural, make_<generator>): an outdoor
# yard of 25 x 20 m (500 m^2, the paper's Outdoor 2) with scattered boxes and cylinders, and a
# 50 x 30 m indoor floor (1500 m^2) with aisles of shelves and shops.
SCENES["plaza0"] = dict(generator="plaza", seed=0)
SCENES["warehouse0"] = dict(generator="warehouse", seed=0)
GENERATORS = {"apartment": make_apartment, "plaza": make_plaza, "warehouse": make_warehouse}
DEFAULT_SCENE = "apartment0"


def observable_samples(scene, n: int, seed: int = 0, *, intr=None, positions: int = 48, yaws: int = 8,
                       tolerance: float = 0.03):
    """(m <= n, 3) ground-truth surface samples that the robot's camera can see from somewhere.

    Area-uniform samples (``scene.surface_samples``) are kept when at least one of
    ``positions`` x ``yaws`` reachable views (free positions, camera height, yaws around the
    circle) sees them: in the image, within sensor range and within ``tolerance`` of the
    rendered depth there.  Coverage is measured against these, since a camera riding at a
    fixed height cannot see, e.g., the tops of tall furniture or the ceiling straight above.
    """
    import math

    import numpy as np

    from rtguide_jax.types import Intrinsics, Pose, camera_pose

    intr = intr or Intrinsics.from_fov(160, 120, 90.0)
    pts = np.asarray(scene.surface_samples(n, seed=seed), np.float64)
    rng = np.random.default_rng(seed + 1)
    xy = scene.sample_free(positions, rng)
    seen = np.zeros(len(pts), bool)
    height = float(np.asarray(scene.test_poses(1, seed=seed).t)[0, 2])
    for x, y in xy:
        offset = rng.uniform(0, 2 * math.pi)
        for k in range(yaws):
            pose = camera_pose(x, y, offset + 2 * math.pi * k / yaws, height)
            seen |= seen_from(scene, intr, Pose(pose.R, pose.t), pts, tolerance=tolerance)
    return pts[seen]


def seen_from(scene, intr, pose, pts, *, tolerance: float = 0.03, depth=None):
    """(n,) bool: which of the world points ``pts`` (n, 3) the camera at ``pose`` sees: in front of
    it, in the image, and within ``tolerance`` + 1% of the range of the scene's depth there (its
    ray-cast depth image at ``pose``, rendered unless given as ``depth``)."""
    import numpy as np

    if depth is None:
        _, depth = scene.render(intr, pose)
    depth = np.asarray(depth)
    pc = (np.asarray(pts, np.float64) - np.asarray(pose.t)) @ np.asarray(pose.R)
    z = pc[:, 2]
    ok = z > 0.05
    u = np.where(ok, intr.fx * pc[:, 0] / np.where(ok, z, 1) + intr.cx, -1)
    v = np.where(ok, intr.fy * pc[:, 1] / np.where(ok, z, 1) + intr.cy, -1)
    ok &= (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    i = np.clip(v.astype(int), 0, intr.height - 1)
    j = np.clip(u.astype(int), 0, intr.width - 1)
    d = depth[i, j]
    return ok & (d > 0) & (np.abs(d - z) < tolerance + 0.01 * z)


def load_scene_file(path: str, **sensor):
    """A mesh file (any format Panda3D loads) as a Scene (extra 'mesh')."""
    from rtguide_jax.sim.mesh import MeshScene

    return MeshScene(path, **sensor)


def make_scene(name: str = DEFAULT_SCENE, **sensor):
    """A built-in scene by name (``SCENES``); sensor options: depth_noise_var, max_depth."""
    if name == "apartment":  # the furnished mesh apartment of panda3d-assetcoop (extra 'mesh')
        from rtguide_jax.sim.mesh import MeshScene, assetcoop_apartment_path

        scene = MeshScene(assetcoop_apartment_path(), name=name, **sensor)
        scene.builtin = True
        return scene
    if name == "box_room":
        return ProceduralScene(make_box_room(), name=name, **sensor)
    if name not in SCENES:
        raise KeyError(f"unknown scene {name!r}; built-in scenes: {', '.join(['box_room', *SCENES, 'apartment'])}")
    kwargs = dict(SCENES[name])
    make = GENERATORS[kwargs.pop("generator", "apartment")]
    return ProceduralScene(make(**kwargs), name=name, **sensor)


__all__ = ["observable_samples", "seen_from", "load_scene_file", "Geometry", "ProceduralScene", "make_apartment", "make_box_room", "make_patch_box", "make_plaza", "make_warehouse", "make_scene", "SCENES", "GENERATORS", "DEFAULT_SCENE"]
