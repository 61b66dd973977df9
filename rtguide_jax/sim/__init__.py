"""Simulated RGB-D worlds.  ``make_scene(name)`` returns an object with the Scene interface:

    render(intr, pose, *, key=None) -> (rgb (H,W,3) in [0,1], depth (H,W) metric z, 0 = no return)
    bounds -> (lo (3,), hi (3,))          a-priori known enclosing box
    is_free(xy (M,2), robot_radius) -> (M,) bool   against the ground truth
    surface_samples(n, seed) -> (n, 3)    points on observable surfaces, for coverage
    test_poses(n, seed) -> Pose batch     uniformly sampled reachable views
"""

from rtguide_jax.sim.procedural import Geometry, ProceduralScene, make_apartment, make_box_room

SCENES = {
    "apartment0": dict(seed=0, rooms=(2, 2)),
    "apartment1": dict(seed=1, rooms=(2, 2)),
    "apartment2": dict(seed=2, rooms=(3, 2)),
    "apartment3": dict(seed=3, rooms=(2, 1)),
    "apartment4": dict(seed=4, rooms=(3, 1)),
}
DEFAULT_SCENE = "apartment0"


def load_scene_file(path: str, **sensor):
    """A mesh file (any format Panda3D loads) as a Scene (extra 'mesh')."""
    from rtguide_jax.sim.mesh import MeshScene

    return MeshScene(path, **sensor)


def make_scene(name: str = DEFAULT_SCENE, **sensor):
    """A built-in scene by name (``SCENES``); sensor options: depth_noise_var, max_depth."""
    if name == "apartment":  # the furnished mesh apartment of panda3d-assetcoop (extra 'mesh')
        from rtguide_jax.sim.mesh import MeshScene, assetcoop_apartment_path

        return MeshScene(assetcoop_apartment_path(), name=name, **sensor)
    if name == "box_room":
        return ProceduralScene(make_box_room(), name=name, **sensor)
    if name not in SCENES:
        raise KeyError(f"unknown scene {name!r}; built-in scenes: {', '.join(['box_room', *SCENES, 'apartment'])}")
    return ProceduralScene(make_apartment(**SCENES[name]), name=name, **sensor)


__all__ = ["load_scene_file", "Geometry", "ProceduralScene", "make_apartment", "make_box_room", "make_scene", "SCENES", "DEFAULT_SCENE"]
