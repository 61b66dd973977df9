"""Panda3D mesh scenes (extra 'mesh'; CI installs it, so these run there)."""

import os

import numpy as np
import pytest

import rtguide_jax as rg
from rtguide_jax import sim

pytest.importorskip("panda3d")
from rtguide_jax.sim import mesh  # noqa: E402


@pytest.fixture(scope="module")
def box_pair(tmp_path_factory):
    geo = sim.make_box_room(size=(4.0, 3.0), height=2.5)
    # Floor and ceiling slabs as boxes too, so the mesh is the same solid geometry.
    lo = np.vstack([geo.box_lo, [[-0.05, -0.05, -0.1], [-0.05, -0.05, 2.5]], [[2.5, 1.0, 0.0]]])
    hi = np.vstack([geo.box_hi, [[4.05, 3.05, 0.0], [4.05, 3.05, 2.6]], [[3.2, 1.8, 0.9]]])
    path = str(tmp_path_factory.mktemp("mesh") / "box_room.egg")
    mesh.write_egg(path, lo, hi)
    ray = sim.ProceduralScene(sim.Geometry(**{**geo.__dict__, "box_lo": np.vstack([geo.box_lo, [[2.5, 1.0, 0.0]]]),
                                                "box_hi": np.vstack([geo.box_hi, [[3.2, 1.8, 0.9]]]),
                                                "box_color": np.vstack([geo.box_color, [[0.5, 0.5, 0.5]]])}))
    return mesh.MeshScene(path), ray


@pytest.mark.parametrize("intr", [rg.Intrinsics.from_fov(64, 48, 80.0), rg.Intrinsics(40.0, 44.0, 30.0, 20.0, 64, 48)])
def test_mesh_depth_matches_ray_caster(box_pair, intr):
    m, ray = box_pair
    for x, y, th in [(0.7, 1.5, 0.2), (1.5, 0.6, 1.9), (3.3, 2.4, -2.5)]:
        pose = rg.camera_pose(x, y, th, 0.5)
        _, d_mesh = m.render(intr, pose)
        _, d_ray = ray.render(intr, pose)
        d_mesh, d_ray = np.asarray(d_mesh), np.asarray(d_ray)
        both = (d_mesh > 0) & (d_ray > 0)
        assert both.mean() > 0.9
        err = np.abs(d_mesh - d_ray)[both]
        # Depth-buffer precision and edge pixels: nearly every pixel agrees to a millimetre or so.
        assert np.median(err) < 2e-3 and np.mean(err < 1e-2) > 0.97


def test_mesh_free_space_bounds_and_samples(box_pair):
    m, _ = box_pair
    lo, hi = m.bounds
    # The floor slab's top (z = 0) is the walking surface; bounds are its extent (5 cm cells).
    assert np.allclose(lo, [-0.05, -0.05, 0.0], atol=0.051) and np.allclose(hi, [4.05, 3.05, 2.6], atol=0.051)
    assert m.floor_z == 0.0
    assert m.is_free(np.array([[1.0, 1.5]]), 0.25)[0]
    assert not m.is_free(np.array([[2.8, 1.4]]), 0.25)[0]  # inside the box
    assert not m.is_free(np.array([[0.1, 1.5]]), 0.25)[0]  # against the wall
    pts = m.surface_samples(500)
    assert pts.shape == (500, 3) and np.all(pts >= lo - 1e-6) and np.all(pts <= hi + 1e-6)
    poses = m.test_poses(5, seed=0)
    assert np.all(m.is_free(np.asarray(poses.t)[:, :2], 0.25))


def test_bad_scene_files_fail_clearly(tmp_path):
    with pytest.raises(FileNotFoundError):
        mesh.MeshScene(str(tmp_path / "missing.bam"))
    bad = tmp_path / "bad.egg"
    bad.write_text("this is not an egg file {{{")
    with pytest.raises(ValueError):
        mesh.MeshScene(str(bad))


def test_named_apartment_loads():
    pytest.importorskip("assetcoop")
    scene = sim.make_scene("apartment")
    intr = rg.Intrinsics.from_fov(64, 48, 90.0)
    poses = scene.test_poses(2, seed=0)
    rgb, depth = scene.render(intr, rg.Pose(poses.R[0], poses.t[0]))
    assert rgb.shape == (48, 64, 3) and float(np.asarray(depth).max()) > 0
    assert os.path.basename(scene.path) == "appartment.bam"
    # A run names the built-in scene, not the package's file (which need not exist where the run
    # is evaluated); a scene loaded from a file keeps its path.
    from rtguide_jax import report

    assert scene.builtin and report.scene_file(scene) is None


def test_every_point_of_the_apartment_floor_is_floor():
    """Points drawn uniformly on the walking surface's triangles are all on the floor grid (the
    grid once had 5 cm holes under long thin triangles, which the robot met as obstacles)."""
    pytest.importorskip("assetcoop")
    scene = sim.make_scene("apartment")
    tri = scene.triangles
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    floor = (n[:, 2] > 0.95 * np.maximum(norm, 1e-12)) & (np.abs(tri[:, :, 2].mean(1) - scene.floor_z) < 0.02)
    ft, area = tri[floor], 0.5 * norm[floor]
    rng = np.random.default_rng(0)
    pick = rng.choice(len(ft), 20000, p=area / area.sum())
    a, b = rng.uniform(size=(2, len(pick), 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = ft[pick]
    pts = t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])
    assert scene.on_floor(pts[:, :2]).all()
    assert scene.on_floor(np.array([[0.5, 6.02], [0.54, 7.65], [0.52, 6.46]])).all()  # former holes


def test_mesh_sampling_stays_on_the_walkable_floor(tmp_path):
    """A mesh of a room cut in two by a full wall (as the assetcoop apartment's closed western
    rooms): test views and starts come from the larger piece only."""
    geo = sim.make_box_room(size=(4.0, 3.0), height=2.5)
    lo = np.vstack([geo.box_lo, [[-0.05, -0.05, -0.1], [-0.05, -0.05, 2.5]], [[2.5, -0.05, 0.0]]])
    hi = np.vstack([geo.box_hi, [[4.05, 3.05, 0.0], [4.05, 3.05, 2.6]], [[2.6, 3.05, 2.5]]])
    path = str(tmp_path / "split_room.egg")
    mesh.write_egg(path, lo, hi)
    m = mesh.MeshScene(path)
    small = np.array([[3.3, 1.5], [3.1, 0.6]])
    assert m.is_free(small, 0.25).all() and not m.reachable(small, 0.25).any()
    assert m.reachable(np.array([[1.2, 1.5]]), 0.25).all()
    xy = np.asarray(m.test_poses(40, seed=0).t)[:, :2]
    assert np.all(xy[:, 0] < 2.25) and m.is_free(xy, 0.25).all()


def test_apartment_views_and_start_are_in_the_reachable_wing():
    """The assetcoop apartment's two western rooms (x < -4.5 m) are free floor that no doorway
    joins to the rest: no test view and no start lies there."""
    pytest.importorskip("assetcoop")
    scene = sim.make_scene("apartment")
    xy = np.asarray(scene.test_poses(100, seed=10_000).t)[:, :2]
    assert np.all(xy[:, 0] > -4.5)
    west = scene.sample_free(5, np.random.default_rng(2), 0.2, clearance=0.3)
    assert np.all(west[:, 0] > -4.5)
    assert scene.is_free(np.array([[-8.0, 4.0]]), 0.25).all() and not scene.reachable(np.array([[-8.0, 4.0]]), 0.25).any()


def test_a_run_records_the_file_of_a_loaded_scene_only(box_pair):
    """metrics.json's scene_file: a mesh loaded from a file keeps its path (rtguide evaluate loads
    it again); a procedural scene has none (the built-in mesh apartment: test_named_apartment_loads)."""
    from rtguide_jax import report

    m, ray = box_pair
    assert not m.builtin and report.scene_file(m) == m.path and os.path.isfile(m.path)
    assert report.scene_file(ray) is None
