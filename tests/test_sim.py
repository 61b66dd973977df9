"""The procedural simulator against analytic geometry."""

import numpy as np
import pytest

import rtguide_jax as rg
from rtguide_jax import sim


@pytest.fixture(scope="module")
def room():
    return sim.ProceduralScene(sim.make_box_room(size=(4.0, 3.0), height=2.5))


def test_wall_at_known_distance(room):
    # Camera at (1, 1.5, 0.5) looking along +x: the wall's inner face is at x = 3.95.
    intr = rg.Intrinsics.from_fov(64, 48, 60.0)
    rgb, depth = room.render(intr, rg.camera_pose(1.0, 1.5, 0.0, 0.5))
    depth = np.asarray(depth)
    # Central pixels see the wall; z-depth is constant on a fronto-parallel plane.
    np.testing.assert_allclose(depth[20:28, 28:36], 2.95, atol=1e-4)
    assert np.all((np.asarray(rgb) >= 0) & (np.asarray(rgb) <= 1))


def test_floor_depth_is_analytic(room):
    intr = rg.Intrinsics.from_fov(64, 48, 60.0)
    _, depth = room.render(intr, rg.camera_pose(1.0, 1.5, 0.0, 0.5))
    depth = np.asarray(depth)
    # Bottom row, centre column: ray (0, (v - cy)/fy, 1) in the camera hits z = 0 at z-depth h * fy / (v - cy).
    v = 47.5
    expected = 0.5 * intr.fy / (v - intr.cy)
    assert depth[47, 32] == pytest.approx(expected, abs=1e-4)


def test_box_edge_is_where_geometry_says():
    geo = sim.make_box_room(size=(6.0, 6.0), height=2.5)
    # A box from y = 2.5 to 3.5, x = 3 to 4, 1 m tall, in front of the camera.
    geo = sim.Geometry(**{**geo.__dict__, "box_lo": np.vstack([geo.box_lo, [3.0, 2.5, 0.0]]),
                          "box_hi": np.vstack([geo.box_hi, [4.0, 3.5, 1.0]]),
                          "box_color": np.vstack([geo.box_color, [0.2, 0.3, 0.4]])})
    scene = sim.ProceduralScene(geo)
    intr = rg.Intrinsics(50.0, 50.0, 50.0, 25.0, 100, 50)
    _, depth = scene.render(intr, rg.camera_pose(1.0, 3.0, 0.0, 0.5))
    depth = np.asarray(depth)
    row = depth[25]  # the horizon row, at camera height (below the box top)
    # Box face at x = 3 (depth 2) spans lateral offsets |y - 3| <= 0.5: |u - cx| <= fx * 0.5 / 2.
    u = np.arange(100) + 0.5
    on_box = np.abs(u - 50.0) < 50.0 * 0.5 / 2.0 - 0.5
    off_box = np.abs(u - 50.0) > 50.0 * 0.5 / 2.0 + 0.5
    np.testing.assert_allclose(row[on_box], 2.0, atol=1e-4)
    assert np.all(row[off_box] > 2.5)


def test_truncation_and_noise():
    scene = sim.make_scene("box_room", max_depth=2.0)
    intr = rg.Intrinsics.from_fov(32, 24, 60.0)
    _, depth = scene.render(intr, rg.camera_pose(0.5, 1.5, 0.0, 0.5))
    assert np.all(np.asarray(depth) <= 2.0)
    assert np.any(np.asarray(depth) == 0.0)
    import jax
    noisy = sim.make_scene("box_room", depth_noise_var=0.1)
    _, d0 = sim.make_scene("box_room").render(intr, rg.camera_pose(0.5, 1.5, 0.0, 0.5))
    _, d1 = noisy.render(intr, rg.camera_pose(0.5, 1.5, 0.0, 0.5), key=jax.random.PRNGKey(0))
    resid = np.asarray(d1 - d0)[np.asarray(d0) > 0]
    assert abs(resid.var() - 0.1) < 0.03


def test_free_space_and_samples_are_consistent():
    scene = sim.make_scene("apartment0")
    lo, hi = scene.bounds
    poses = scene.test_poses(20, seed=1)
    xy = np.asarray(poses.t)[:, :2]
    assert np.all(scene.is_free(xy, 0.25))
    assert np.all(np.asarray(poses.t)[:, 2] == pytest.approx(0.5))
    assert not scene.is_free(np.array([[lo[0] - 1.0, lo[1]]]), 0.25)[0]
    pts = scene.surface_samples(2000, seed=0)
    assert pts.shape == (2000, 3)
    assert np.all(pts >= lo - 1e-3) and np.all(pts <= hi + 1e-3)
    # Each sample lies on a visible surface: from 2 cm off it along one of the six axis
    # directions (the face normal, for box faces, floor and ceiling), the ray caster sees it at 2 cm.
    intr = rg.Intrinsics(10.0, 10.0, 0.5, 0.5, 1, 1)
    rng = np.random.default_rng(0)
    axes = [np.eye(3)[i] * s for i in range(3) for s in (1.0, -1.0)]
    seen = 0
    picks = pts[rng.choice(len(pts), 24, replace=False)]
    for p in picks:
        for d in axes:
            x = np.cross(d, [0.3, 0.5, 0.7]); x /= np.linalg.norm(x)
            R = np.stack([x, np.cross(d, x), d], 1)
            _, depth = scene.render(intr, rg.Pose(R, p - 0.02 * d))
            if abs(float(depth[0, 0]) - 0.02) < 1e-3:
                seen += 1
                break
    n_cyl_side = 0 if not len(scene.geometry.cyl) else 2  # curved sides need not face an axis
    assert seen >= len(picks) - n_cyl_side - 1


def test_unknown_scene_fails_clearly():
    with pytest.raises(KeyError, match="unknown scene"):
        sim.make_scene("nope")


def _free_pieces(scene, radius=0.25):
    """Connected pieces of the free space of a robot of ``radius`` (flood fill of is_free, 2.5 cm grid)."""
    from scipy import ndimage

    lo, hi = scene.bounds
    xs, ys = np.arange(lo[0], hi[0], 0.025), np.arange(lo[1], hi[1], 0.025)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    free = np.asarray(scene.is_free(np.c_[X.ravel(), Y.ravel()], radius)).reshape(X.shape)
    return ndimage.label(free)[1]


@pytest.mark.parametrize("name", [n for n in sim.SCENES if n.startswith("apartment")])
def test_every_room_of_an_apartment_is_reachable(name):
    """The free space of a robot of radius 0.25 m is one connected piece: no furniture seals a
    doorway, so an explorer can reach every room."""
    assert _free_pieces(sim.make_scene(name)) == 1


def test_without_the_doorway_rule_a_room_is_sealed_off():
    """apartment0 as generated before the doorway clearance rule: a cabinet in front of the start
    room's only door cuts the free space into three pieces (what the rule prevents)."""
    geo = sim.procedural.make_apartment(**sim.SCENES["apartment0"], door_clearance=(-10.0, -10.0))
    assert _free_pieces(sim.ProceduralScene(geo)) == 3


def _split_room():
    """A 4 x 3 m box room cut by a full-height wall at x = 2.5-2.6: two pieces of free floor,
    2.5 m and 1.4 m wide, that no path joins."""
    geo = sim.make_box_room(size=(4.0, 3.0))
    return sim.Geometry(**{**geo.__dict__, "box_lo": np.vstack([geo.box_lo, [[2.5, -0.05, 0.0]]]),
                           "box_hi": np.vstack([geo.box_hi, [[2.6, 3.05, 2.5]]]),
                           "box_color": np.vstack([geo.box_color, [[0.5, 0.5, 0.5]]])})


def test_sampling_stays_on_the_walkable_floor():
    """Starts and test views come from the largest connected piece of free floor only: the
    other piece is free (is_free) but not reachable, so nothing samples it."""
    scene = sim.ProceduralScene(_split_room())
    assert _free_pieces(scene) == 2  # the reference flood fill sees the two pieces
    big, small = np.array([[1.2, 1.5], [0.6, 0.5]]), np.array([[3.3, 1.5], [3.1, 0.6]])
    assert scene.is_free(small, 0.25).all() and not scene.reachable(small, 0.25).any()
    assert scene.reachable(big, 0.25).all()
    assert not scene.reachable(np.array([[2.55, 1.5], [9.0, 1.0]]), 0.25).any()  # in the wall, outside
    xy = scene.sample_free(300, np.random.default_rng(0), 0.25)
    assert xy.shape == (300, 2) and np.all(xy[:, 0] < 2.5 - 0.25) and scene.is_free(xy, 0.25).all()
    # Both sides were drawn before the filter: the small piece gets a third of free draws.
    assert xy[:, 0].max() > 2.0 and xy[:, 0].min() < 0.5
    assert np.all(np.asarray(scene.test_poses(50, seed=3).t)[:, 0] < 2.25)
    roomy = scene.sample_free(100, np.random.default_rng(1), 0.2, clearance=0.3)
    assert scene.is_free(roomy, 0.5).all() and np.all(roomy[:, 0] < 2.5)


@pytest.mark.parametrize("name", [n for n in sim.SCENES if n.startswith("apartment")])
def test_rooms_of_a_procedural_apartment_are_its_generated_rooms(name):
    """``floor.rooms`` finds as many rooms as the generator laid out, one label per generated room:
    every walkable cell 0.5 m or more inside a room's walls carries that room's label (the doorways'
    cells may go either way), each room's label is its own, and the labels cover the reachable
    floor exactly.  A path through every room's centre visits them all; one that stays in the
    first room visits one."""
    from rtguide_jax.sim import floor

    scene = sim.make_scene(name)
    origin, res, labels, count = floor.rooms(scene, 0.2)
    rects = scene.geometry.rooms
    assert count == len(rects) > 1
    centres = origin + (np.indices(labels.shape).reshape(2, -1).T + 0.5) * res
    lab = labels.reshape(-1)
    walk = floor.walkable_grid(scene, 0.2)[2].reshape(-1)
    seen = []
    for x0, y0, x1, y1 in rects:
        deep = (centres[:, 0] > x0 + 0.5) & (centres[:, 0] < x1 - 0.5) & (centres[:, 1] > y0 + 0.5) & (centres[:, 1] < y1 - 0.5)
        deep &= walk
        own = np.unique(lab[deep])
        assert len(own) == 1 and own[0] > 0
        seen.append(int(own[0]))
    assert sorted(seen) == list(range(1, count + 1))
    # Exactly the reachable floor is labelled: every walkable cell, no solid's cell.
    assert np.all(lab[walk] > 0)
    assert not np.any(lab[~np.asarray(scene.is_free(centres, res / 2), bool) & ~walk])
    # Visits: the walkable cell nearest each room's centre.
    stops = []
    for x0, y0, x1, y1 in rects:
        inside = walk & (centres[:, 0] > x0) & (centres[:, 0] < x1) & (centres[:, 1] > y0) & (centres[:, 1] < y1)
        pts = centres[inside]
        stops.append(pts[np.argmin(np.linalg.norm(pts - [(x0 + x1) / 2, (y0 + y1) / 2], axis=1))])
    tour = floor.rooms_visited(scene, np.array(stops), 0.2)
    assert tour == {"rooms": count, "visited": count, "visited_rooms": list(range(1, count + 1))}
    assert floor.rooms_visited(scene, np.array(stops[:1] * 3), 0.2)["visited"] == 1


def test_a_single_room_and_a_sealed_piece_are_one_room():
    """room0 (one furnished room) is one room; the split box room's small piece, free but out of
    the walkable piece's reach, is no room, and a position in it is in none."""
    from rtguide_jax.sim import floor

    assert floor.rooms(sim.make_scene("room0"), 0.2)[3] == 1
    scene = sim.ProceduralScene(_split_room())
    assert floor.rooms(scene, 0.25)[3] == 1
    assert floor.room_of(scene, np.array([[1.2, 1.5], [3.3, 1.5], [2.55, 1.5], [9.0, 1.0]]), 0.25).tolist() == [1, 0, 0, 0]


# ------------------------------------------------------------------ the large scenes

def _pieces_at(scene, step, radius=0.25):
    """Connected pieces (4-connected cells of ``step`` metres) of a robot's free floor."""
    from scipy import ndimage

    lo, hi = scene.bounds
    X, Y = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step), indexing="ij")
    free = np.asarray(scene.is_free(np.c_[X.ravel(), Y.ravel()], radius)).reshape(X.shape)
    return ndimage.label(free)[1], free.sum() * step * step


@pytest.mark.parametrize("name, area", [("plaza0", (400, 500)), ("warehouse0", (1100, 1500))])
def test_large_scenes_free_floor_is_one_piece(name, area):
    """The robot's free floor (radius 0.25 m, 10 cm cells: every passage is wider) is one piece,
    of the advertised size (free area in m^2, obstacles taken out)."""
    n, free_area = _pieces_at(sim.make_scene(name), 0.1)
    assert n == 1 and area[0] <= free_area <= area[1]


def _clear_shot(scene, start, end):
    """Whether the straight segment start -> end (2-D) touches no solid (2 cm probe)."""
    ts = np.linspace(0, 1, 200)[:, None]
    return bool(np.all(scene.is_free(np.asarray(start) + ts * (np.asarray(end) - start), 0.02)))


@pytest.mark.parametrize("name", ["plaza0", "warehouse0"])
def test_large_scenes_depth_hits_boxes_and_cylinders_where_geometry_says(name):
    """A camera 2 m in front of a box face (or a cylinder's nearest point) along +x reads z-depth
    2 m at the image centre (both rays of the central columns straddle the face's centre), and
    the plaza's sky (its ceiling, 7.5 m above the camera) never returns within 5 m."""
    scene = sim.make_scene(name)
    g = scene.geometry
    intr = rg.Intrinsics.from_fov(64, 48, 60.0)
    checked = 0
    targets = [(lo[0], 0.5 * (lo[1] + hi[1]), hi[2]) for lo, hi in zip(g.box_lo, g.box_hi) if hi[1] - lo[1] > 0.4]
    targets += [(c[0] - c[2], c[1], c[3]) for c in g.cyl]
    for x, y, top in targets:
        cam = np.array([x - 2.0, y])
        if top < 0.9 or not scene.is_free(cam[None], 0.05)[0] or not _clear_shot(scene, cam, [x - 0.05, y]):
            continue
        _, depth = scene.render(intr, rg.camera_pose(cam[0], cam[1], 0.0, 0.5))
        np.testing.assert_allclose(np.asarray(depth)[23:25, 31:33], 2.0, atol=2e-3)
        checked += 1
    assert checked >= 3
    if name == "plaza0":
        wide = rg.Intrinsics.from_fov(64, 48, 90.0)
        sky = 0
        for x, y in scene.sample_free(4, np.random.default_rng(0)):
            pose = rg.camera_pose(x, y, 0.3, 0.5)
            _, depth = scene.render(wide, pose)
            d = np.asarray(depth)
            jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
            z = 0.5 - d * (ii - wide.cy) / wide.fy  # camera y points down: height of each return
            assert np.all(z[d > 0] <= max(g.box_hi[:, 2].max(), g.cyl[:, 3].max()) + 1e-3)
            sky += int(np.sum(d[:5] == 0))  # rows looking up: no return where no solid stands in front
        assert sky > 0
