"""The exploration methods as policies: Frontier's blacklist and its end, the loop's record of it."""

from types import SimpleNamespace

import numpy as np

from rtguide_jax import explore, sim
from rtguide_jax.baselines import FREE, OCCUPIED, UNKNOWN
from rtguide_jax.explore import config
from rtguide_jax.policies import Frontier, frontier
from configs import SMALL
from reference import brute_sq_norms

FRONTIER = config.replace(SMALL, "policy", "frontier")


def _inner_wall(scene):
    """(x0, x1) of apartment3's one wall between its two rooms (a full-height box 0.1 m thick)."""
    g = scene.geometry
    size = g.box_hi - g.box_lo
    inner = ((np.abs(size[:, 0] - 0.1) < 1e-6) & (size[:, 2] > 2.5) & (g.box_lo[:, 0] > g.interior_lo[0] + 0.5)
             & (g.box_hi[:, 0] < g.interior_hi[0] - 0.5))
    assert inner.sum() == 2  # the wall's two pieces beside its door
    return float(g.box_lo[inner, 0].min()), float(g.box_hi[inner, 0].max())


def test_frontier_reaches_the_second_room_and_ends_when_no_frontier_is_left():
    scene = sim.make_scene("apartment3")
    x0, x1 = _inner_wall(scene)
    ex = explore.Explorer(scene, FRONTIER, seed=0)  # starts in the east room
    ex.run(150.0)
    xs = np.array([r["x"] for r in ex.log])
    assert xs[0] > x1 and xs.min() < x0 - 0.4  # through the door, well into the west room
    assert ex.collisions == 0
    result, _ = ex.evaluate()
    assert result["recovery_fraction"] <= 0.1
    if ex.finished is not None:  # it ended before the budget: said why and when, and stopped there
        assert ex.finished == "no reachable frontier left" and result["finished_at_s"] == ex.sim_time < 150.0
        assert ex.history[-1]["branch"] == "finished"
        assert not ex.policy.clusters(ex)[0]


def _corridor_world():
    """A Frontier policy on a hand-made 4 x 2 m grid: known free floor with two unknown pockets
    (frontiers) at x = 1 m and x = 3 m; the robot at x = 0.3 m."""
    bounds = (np.zeros(3), np.array([4.0, 2.0, 2.6]))
    policy = Frontier(FRONTIER, SimpleNamespace(bounds=bounds), seed=0)
    fm = policy.floor
    fm.grid[:] = FREE
    fm.grid[:, 0] = fm.grid[:, -1] = OCCUPIED
    fm.grid[18:22, 30:36] = UNKNOWN  # near pocket (x ~ 1 m, y ~ 1.65 m)
    fm.grid[58:62, 30:36] = UNKNOWN  # far pocket (x ~ 3 m, y ~ 1.65 m)
    world = SimpleNamespace(state=np.array([0.3, 1.0, 0.0]), stuck=1, intr=None)
    return policy, world


def test_a_frontier_that_fails_twice_is_blacklisted_and_never_chosen_again():
    policy, world = _corridor_world()
    first = policy.decide(world, None)
    assert first.finished is None and np.linalg.norm(np.asarray(policy.target) - [1.0, 1.65]) < 0.3  # nearest first
    near = policy.target
    for _ in range(frontier.MAX_FAILED_PLANS):
        assert policy.target == near
        policy.no_plan(world, first)
        policy.decide(world, None)
    assert list(near) in policy.done
    chosen = []
    for _ in range(5):  # never again, however often it is asked
        d = policy.decide(world, None)
        if d.goal is None:  # nothing left: the first step of looking around
            assert d.look_around and d.finished is None
            break
        chosen.append(policy.target)
        assert np.linalg.norm(np.asarray(policy.target) - np.asarray(near)) > frontier.BLACKLIST_RADIUS
        policy.no_plan(world, d)
    assert len(chosen) == frontier.MAX_FAILED_PLANS and np.linalg.norm(np.asarray(chosen[0]) - [3.0, 1.65]) < 0.3
    # Both blacklisted: nothing is left; it looks around for a full turn, then says it has finished.
    for _ in range(frontier.LOOK_AROUND_STEPS - 1):
        look = policy.decide(world, None)
        assert look.goal is None and look.look_around and look.finished is None
    end = policy.decide(world, None)
    assert end.goal is None and end.finished == "no reachable frontier left"
    # The blacklist survives a checkpoint.
    arrays, meta = policy.state_dict()
    again, _ = _corridor_world()
    again.load_state_dict(arrays, meta)
    assert again.done == policy.done and again.looked == policy.looked and again.decide(world, None).finished


def test_a_plan_that_moves_resets_the_failure_count():
    policy, world = _corridor_world()
    d = policy.decide(world, None)
    policy.no_plan(world, d)
    assert policy.failed == 1
    world.stuck = 0  # the loop executed a plan
    policy.after_step(world)
    policy.no_plan(world, policy.decide(world, None))
    assert policy.failed == 1 and not policy.done


def test_the_frontier_grid_keeps_costmap_ranges():
    """Rays clear cells up to RAYTRACE_RANGE; a return beyond OBSTACLE_RANGE marks nothing occupied
    and its cell is not cleared."""
    from rtguide_jax.types import Intrinsics, camera_pose

    policy = Frontier(FRONTIER, SimpleNamespace(bounds=(np.zeros(3), np.array([10.0, 4.0, 2.6]))), seed=0)
    intr = Intrinsics.from_fov(48, 36, 90.0)
    pose = camera_pose(0.5, 2.0, 0.0, 0.5)
    fm = policy.floor
    for depth_m, occupied in ((2.0, True), (2.8, False), (4.0, False)):
        wall_at = 0.5 + depth_m
        fm.grid[:] = UNKNOWN
        depth = np.full((36, 48), depth_m, np.float32)  # a wall facing the camera (z-depth)
        fm.integrate(depth, pose, intr)
        lo, hi = fm.cell([[0.0, 1.7], [0.0, 2.3]])[:, 1]
        band = fm.grid[:, lo:hi]  # the cells ahead of the camera, 0.3 m either side of its axis
        xs = fm.origin[0] + (np.arange(fm.shape[0]) + 0.5) * fm.res
        free = (band == FREE).any(axis=1)
        assert free[(xs > 0.7) & (xs < min(wall_at, 0.5 + frontier.RAYTRACE_RANGE) - 0.1)].all()
        assert bool((band == OCCUPIED).any()) is occupied
        assert not free[xs > min(wall_at, 0.5 + frontier.RAYTRACE_RANGE) + 0.1].any()


def test_fisherrf_scores_rgb_information_with_h_train_at_the_current_map():
    """FisherRF's score of each candidate equals sum(diag(J^T J) / (H_train + 1e-6)) / e^(d / D) by
    brute force (jacfwd of the dense reference, colour only), with H_train summed over the
    keyframes' views at the map's current parameters."""
    import jax.numpy as jnp

    import rtguide_jax as rg
    from rtguide_jax.policies import FisherRF, fisherrf

    rng = np.random.default_rng(3)
    n = 6
    means = np.c_[rng.uniform(2.0, 3.0, n), rng.uniform(-0.5, 0.5, n), rng.uniform(0.3, 0.7, n)]
    g = rg.Gaussians.create(means, rng.uniform(0.08, 0.2, n), rng.uniform(0, 1, (n, 3)), rng.uniform(0.4, 0.9, n))
    frames = [SimpleNamespace(pose=rg.camera_pose(x, y, 0.0, 0.5)) for x, y in ((0.0, -0.3), (0.3, 0.4))]
    world = SimpleNamespace(state=np.array([0.0, 0.0, 0.0]), device_mesh=None,
                            mapper=SimpleNamespace(gaussians=g, keyframes=frames))
    policy = FisherRF(config.replace(SMALL, "policy", "fisherrf"),
                      SimpleNamespace(bounds=(np.full(3, -5.0), np.full(3, 5.0))), seed=0)
    clusters = [{"centroid": (1.0, 0.2), "distance": 1.1, "size": 9}, {"centroid": (1.2, -0.3), "distance": 1.5, "size": 30}]
    got = policy.score(world, clusters)
    intr = policy.info_intr
    train = [brute_sq_norms(g, intr, f.pose, rgb_only=True) for f in frames]
    want = []
    for c in clusters:
        x, y = c["centroid"]
        pose = rg.camera_pose(x, y, np.arctan2(y, x), 0.5)
        h = brute_sq_norms(g, intr, pose, rgb_only=True)
        score = sum(np.sum(h[f] / (sum(t[f] for t in train) + fisherrf.LAMBDA)) for f in h)
        want.append(score / np.exp(c["distance"] / SMALL.guidance.distance_scale))
    np.testing.assert_allclose(got, want, rtol=2e-3)
    assert got[0] != got[1]
    # The depth image's information is left out: with it the means' information is larger.
    from rtguide_jax import info

    rgbd = info.jacobian_sq_norms(g, intr, frames[0].pose)
    rgb = info.jacobian_sq_norms(g, intr, frames[0].pose, rgb_only=True)
    assert float(jnp.sum(rgbd.means)) > 1.01 * float(jnp.sum(rgb.means))
    np.testing.assert_allclose(np.asarray(rgb.colors), np.asarray(rgbd.colors), rtol=1e-5)  # colour: the same
    # H_train is summed over at most TRAIN_VIEWS keyframes, evenly spaced, the latest included.
    assert fisherrf.train_views(5) == [0, 1, 2, 3, 4]
    picked = fisherrf.train_views(100)
    assert len(picked) == fisherrf.TRAIN_VIEWS and picked[0] == 0 and picked[-1] == 99
    assert float(jnp.max(jnp.abs(policy.h_train(world).means - jnp.asarray(train[0]["means"] + train[1]["means"])))) < \
        1e-3 * float(np.max(train[0]["means"] + train[1]["means"]))
