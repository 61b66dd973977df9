"""The exploration methods as policies: Frontier's blacklist and its end, the loop's record of it."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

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


def test_a_finished_method_refines_its_map_for_the_rest_of_the_budget():
    """With ``after_finish`` "refine" a finished run stands and maps on over its
    keyframes until the budget: one refine step per planner.dt, no new frame, no motion, the
    recovery fraction over the exploring steps only; a checkpoint taken while refining resumes to
    the same map.  With "stop" (the default) the run ends at the finish."""
    from rtguide_jax.policies.base import Decision

    def explorer(after):
        ex = explore.Explorer(sim.make_scene("box_room"), config.replace(SMALL, "after_finish", after), seed=0)
        ex.run(2.0)
        ex.policy.decide = lambda world, pmap: Decision(None, [], finished="told to")
        return ex

    stop = explorer("stop")
    t_fin, steps = stop.sim_time, stop.step_count
    stop.run(6.0)
    assert stop.finished == "told to" and stop.sim_time == t_fin and stop.step_count == steps + 1

    ex = explorer("refine")
    frames, log, state = ex.mapper.frames_seen, len(ex.log), ex.state.copy()
    ex.step()  # the finish
    ex.step()  # one refine step
    arrays, meta = ex.state_dict()
    arrays, meta = {k: np.array(v) for k, v in arrays.items()}, json.loads(json.dumps(meta))  # as saved
    means = np.asarray(ex.mapper.gaussians.means)
    ex.run(6.0)
    branches = [h["branch"] for h in ex.history]
    assert branches[steps] == "finished" and set(branches[steps + 1:]) == {"refine"}
    assert len(branches) - steps - 1 == round((6.0 - t_fin) / SMALL.planner.dt) and ex.sim_time >= 6.0
    assert ex.mapper.frames_seen == frames and len(ex.log) == log and np.array_equal(ex.state, state)
    assert not np.array_equal(np.asarray(ex.mapper.gaussians.means), means)  # the map goes on changing
    result, _ = ex.evaluate()
    recover = [b.startswith("recover") for b in branches if b != "refine"]
    assert result["recovery_fraction"] == pytest.approx(np.mean(recover))
    assert result["finished"] == "told to" and result["finished_at_s"] == t_fin

    again = explore.Explorer(sim.make_scene("box_room"), config.replace(SMALL, "after_finish", "refine"), seed=0)
    again.load_state_dict(arrays, meta)
    again.run(6.0)
    assert [h["branch"] for h in again.history] == branches
    np.testing.assert_array_equal(np.asarray(again.mapper.gaussians.means), np.asarray(ex.mapper.gaussians.means))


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


def test_ensemble_patch_variance_and_leave_one_out_sets():
    """The Ensemble's score: the variance over the models of each 8 x 8 patch's mean colour, summed
    over the channels and averaged over the patches (NumPy loops); its training sets leave out one
    keyframe each, a different one per model."""
    from rtguide_jax.policies import ensemble

    rng = np.random.default_rng(0)
    images = rng.uniform(0, 1, (5, 20, 27, 3)).astype(np.float32)  # 2 x 3 whole patches; the rest is cut
    patches = []
    for i in range(2):
        for j in range(3):
            block = images[:, 8 * i:8 * i + 8, 8 * j:8 * j + 8].reshape(5, -1, 3).mean(axis=1)  # (K, 3)
            patches.append(sum(np.mean((block[:, c] - block[:, c].mean()) ** 2) for c in range(3)))
    np.testing.assert_allclose(float(ensemble.patch_variance(images)), np.mean(patches), rtol=1e-5)
    assert float(ensemble.patch_variance(np.repeat(images[:1], 5, axis=0))) < 1e-12  # models that agree
    sets = ensemble.leave_one_out(9)  # the latest 5 keyframes, each model without one of them
    assert [sorted(set(range(5)) - set(s)) for s in sets] == [[0], [1], [2], [3], [4]]
    assert [sorted(set(range(3)) - set(s)) for s in ensemble.leave_one_out(3)] == [[0], [1], [2], [0], [1]]
    assert ensemble.leave_one_out(1) == [[0]] * 5


def test_ensemble_models_fine_tune_copies_and_leave_the_mapper_as_it_was():
    """``OnlineMapper.fine_tuned`` optimises a copy: the mapper's map and optimiser state are
    untouched, no iterations give the map itself, and leave-one-out models differ from each other;
    the policy's scores follow the renders of its models (the patch variance of each candidate,
    divided by e^(d / D))."""
    import jax

    import rtguide_jax as rg
    from rtguide_jax import mapping
    from rtguide_jax.policies import Ensemble, ensemble

    scene = sim.make_scene("box_room")
    intr = rg.Intrinsics.from_fov(48, 36, 90.0)
    mapper = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=3), capacity=4096)
    for x, yaw in ((1.0, 0.0), (1.5, 0.8), (2.0, 1.6)):
        pose = rg.camera_pose(x, 1.5, yaw, 0.5)
        rgb, depth = scene.render(intr, pose)
        mapper.add_frame(rgb, depth, pose)
    before = jax.tree_util.tree_map(np.asarray, (mapper.gaussians, mapper.opt_state))
    same = mapper.fine_tuned(mapper.keyframes[:2], 0, seed=0)
    np.testing.assert_array_equal(np.asarray(same.means), before[0].means)
    world = SimpleNamespace(state=np.array([1.5, 1.5, 0.0]), mapper=mapper)
    policy = Ensemble(config.replace(SMALL, "policy", "ensemble"), scene, seed=0)
    models = policy.models(world)
    after = jax.tree_util.tree_map(np.asarray, (mapper.gaussians, mapper.opt_state))
    for a, b in zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(after)):
        np.testing.assert_array_equal(a, b)
    assert len(models) == ensemble.MODELS
    assert not np.array_equal(np.asarray(models[0].means), np.asarray(models[1].means))
    assert not np.array_equal(np.asarray(models[0].means), before[0].means)
    clusters = [{"centroid": (3.0, 2.0), "distance": 1.6, "size": 5}, {"centroid": (0.5, 0.6), "distance": 1.3, "size": 8}]
    policy.scorings = 0  # the same draws as the models above
    got = policy.score(world, clusters)
    want = []
    for c in clusters:
        x, y = c["centroid"]
        pose = rg.camera_pose(x, y, np.arctan2(y - 1.5, x - 1.5), SMALL.camera.height_m)
        images = np.stack([np.asarray(mapper.render_gaussians(g, pose).color) for g in models])
        pooled = images[:, :32, :48].reshape(len(models), 4, 8, 6, 8, 3).mean(axis=(2, 4))
        want.append(pooled.var(axis=0).sum(-1).mean() / np.exp(c["distance"] / SMALL.guidance.distance_scale))
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert got[0] != got[1]


# ------------------------------------------------------------------ RT-GuIDE in large scenes

def _look_around(scene, intr, xy, yaws=4):
    """(depths, poses) of ``yaws`` views around the circle from ``xy`` at the camera height."""
    import rtguide_jax as rg

    out = []
    for k in range(yaws):
        pose = rg.camera_pose(xy[0], xy[1], 2 * np.pi * k / yaws + 0.1, 0.5)
        out.append((np.asarray(scene.render(intr, pose)[1]), pose))
    return out


def test_guidance_sizes_follow_the_mapped_area_not_the_scene():
    """A 3 x 3 m closed room at the corner of a 4 m and of a 200 m box: after the same views, the
    floor grid, the regions and the collision index have the same sizes in both (the bounds-sized
    grid of the big box would hold 4000 x 4000 cells), and the grid covers every cell a ray reached."""
    import rtguide_jax as rg
    from rtguide_jax.plan import collision, regions
    from rtguide_jax.policies.rtguide import new_floor_grid

    intr = rg.Intrinsics.from_fov(48, 36, 90.0)
    sizes = []
    for box in (4.0, 200.0):
        scene = sim.ProceduralScene(sim.make_patch_box(box, 3.0, seed=1))
        fm = new_floor_grid(scene, SMALL)
        pts = []
        for depth, pose in _look_around(scene, intr, (1.5, 1.5)):
            fm.integrate(depth, pose, intr)
            ii, jj = np.nonzero(depth > 0)
            cam = np.stack([(jj + 0.5 - intr.cx) / intr.fx, (ii + 0.5 - intr.cy) / intr.fy, np.ones(len(ii))], 1)
            pts.append((cam * depth[ii, jj, None]) @ np.asarray(pose.R).T + np.asarray(pose.t))
        pts = np.concatenate(pts)
        assert np.all(fm.contains(pts[:, :2]))
        known = regions.known_box(pts, np.ones(len(pts), bool), fm.known_box())
        dims = regions.region_grid(*known)[0]
        g = rg.Gaussians.create(pts.astype(np.float32), np.full(len(pts), 0.03), np.full((len(pts), 3), 0.5),
                                np.full(len(pts), 0.9))
        index = collision.CollisionIndex.build(g, 0.2, heights=(0.3,))
        sizes.append((fm.grid.shape, dims, index.cell_start.shape, tuple(np.asarray(index.dims).ravel())))
    assert sizes[0] == sizes[1]
    assert fm.grid.size <= 192 * 192  # the room, its 1 m rim, whole 3.2 m chunks


def test_guidance_in_open_space_goes_to_the_known_space_boundary():
    """In an empty 40 x 40 m box (walls and ceiling out of the sensor's 5 m), after a look around,
    no Gaussian rises above the ground band: the regions offer no viewpoint, and the boundary
    viewpoints put the chosen one on a known-free cell within 3 cells (15 cm) of an unknown one,
    3 m or more out."""
    scene = sim.ProceduralScene(sim.make_box_room(size=(40.0, 40.0), height=20.0))
    cfg = config.replace(config.replace(SMALL, "guidance.boundary_viewpoints", True), "commitment.hysteresis", 0.0)
    ex = explore.Explorer(scene, cfg, seed=0, start=(20.0, 20.0, 0.0))
    for k in range(4):
        ex.state = np.array([20.0, 20.0, 0.1 + k * np.pi / 2])
        ex.observe()
    policy, pmap = ex.policy, ex.planning_map()
    choice = policy.choose(ex, pmap, policy.candidates(ex, pmap))
    assert choice.reason == "ok"
    x, y = choice.chosen[:2]
    fm = policy.floor
    i, j = fm.cell(np.array([[x, y]]))[0]
    grid = fm.grid
    assert grid[i, j] == FREE
    assert any(grid[i + di, j + dj] == UNKNOWN for di in range(-3, 4) for dj in range(-3, 4))  # within 15 cm
    assert 3.0 <= np.hypot(x - 20.0, y - 20.0) <= 5.5
    plain = config.replace(cfg, "guidance.boundary_viewpoints", False)
    policy.cfg = plain
    assert policy.choose(ex, pmap, policy.candidates(ex, pmap)).reason == "no_candidates"


def _open_space_explorer(hysteresis):
    """An explorer with boundary viewpoints in an empty 40 x 40 m box after a look around from its middle."""
    scene = sim.ProceduralScene(sim.make_box_room(size=(40.0, 40.0), height=20.0))
    cfg = config.replace(config.replace(SMALL, "guidance.boundary_viewpoints", True), "commitment.hysteresis",
                         hysteresis)
    ex = explore.Explorer(scene, cfg, seed=0, start=(20.0, 20.0, 0.0))
    for k in range(4):
        ex.state = np.array([20.0, 20.0, 0.1 + k * np.pi / 2])
        ex.observe()
    return ex


def test_a_boundary_viewpoint_reached_with_its_boundary_still_there_is_never_offered_again():
    """The robot put on the chosen boundary viewpoint without a new frame (its piece of boundary
    not cleared): the viewpoint joins the blacklist, no boundary candidate lies within
    BOUNDARY_DONE_RADIUS of it, and the others are still offered; a checkpoint keeps the list."""
    from rtguide_jax.policies import rtguide

    ex = _open_space_explorer(0.0)
    policy, pmap = ex.policy, ex.planning_map()
    first = policy.candidates(ex, pmap)
    assert first.boundary.all() and not policy.boundary_done  # the regions offer nothing here
    x, y = policy.choose(ex, pmap, first).chosen[:2]
    ex.state = np.array([x, y, 0.0])
    again = policy.candidates(ex, pmap)
    done = np.asarray(policy.boundary_done)
    assert len(done) >= 1 and np.min(np.hypot(done[:, 0] - x, done[:, 1] - y)) <= rtguide.BOUNDARY_REACHED
    near = np.min(np.linalg.norm(again.viewpoints[:, None, :2] - done[None], axis=-1), 1)
    assert len(again.viewpoints) and np.all(near > rtguide.BOUNDARY_DONE_RADIUS)
    # Every first-step viewpoint away from the blacklisted ones is still offered.
    away = np.min(np.linalg.norm(first.viewpoints[:, None, :2] - done[None], axis=-1), 1) > rtguide.BOUNDARY_DONE_RADIUS
    assert {tuple(v) for v in first.viewpoints[away, :2]} <= {tuple(v) for v in again.viewpoints[:, :2]}
    arrays, meta = policy.state_dict()
    other = _open_space_explorer(0.0).policy
    other.load_state_dict(arrays, json.loads(json.dumps(meta)))
    assert other.boundary_done == policy.boundary_done


def test_boundary_viewpoints_take_the_largest_region_omega_or_the_mean_uncertainty():
    """On plaza0 after a look around from the start (obstacles in view, so the regions' Omega
    differ): with boundary_omega = "max" every boundary viewpoint scores the largest region Omega
    of the map (or its own region's, were that larger); with "mean", the larger of its region's
    and the map's mean u, below the largest region's."""
    scene = sim.make_scene("plaza0")
    cfg = config.replace(config.replace(SMALL, "guidance.boundary_viewpoints", True), "commitment.hysteresis", 0.0)
    ex = explore.Explorer(scene, cfg, seed=0)
    x, y, _ = ex.state
    for k in range(4):
        ex.state = np.array([x, y, 0.1 + k * np.pi / 2])
        ex.observe()
    pmap = ex.planning_map()
    c = ex.policy.candidates(ex, pmap)
    top = float(np.max(c.region_omega))
    assert top > 0 and c.boundary.any()
    np.testing.assert_allclose(c.omega[c.boundary], np.maximum(c.region_omega[c.region[c.boundary]], top), rtol=1e-6)
    ex.policy.cfg = config.replace(cfg, "guidance.boundary_omega", "mean")
    ex.policy.boundary_done = []
    m = ex.policy.candidates(ex, pmap)
    u = np.asarray(ex.uncertainty.value)[np.asarray(ex.mapper.gaussians.active) > 0.5]
    np.testing.assert_allclose(m.omega[m.boundary], np.maximum(m.region_omega[m.region[m.boundary]], u.mean()), rtol=1e-6)
    assert np.min(m.omega[m.boundary]) < top


def test_a_boundary_target_is_held_with_its_pieces_omega_until_its_piece_is_gone():
    """With commitment, a boundary target stays a candidate with (1 + hysteresis) x the Omega of
    the boundary viewpoints within BOUNDARY_RADIUS of it (an empty region's Omega is 0 and would
    drop it at once); once no boundary viewpoint is left there (cleared), it is dropped."""
    from rtguide_jax.policies import commitment

    ex = _open_space_explorer(0.5)
    policy, pmap = ex.policy, ex.planning_map()
    seen = []
    choose = policy.inner.choose
    policy.inner.choose = lambda w, p, c: seen.append(c) or choose(w, p, c)
    policy.decide(ex, pmap)
    target = policy.target
    assert target is not None and policy.target_boundary
    policy.decide(ex, pmap)
    c = seen[-1]
    assert policy.target[:3] == target[:3]  # held (its region found anew)
    t = np.flatnonzero((c.viewpoints[:, 0] == target[0]) & (c.viewpoints[:, 1] == target[1]) & c.boundary)
    near = c.boundary & (np.hypot(c.viewpoints[:, 0] - target[0], c.viewpoints[:, 1] - target[1])
                         <= commitment.BOUNDARY_RADIUS)
    near[t[-1]] = False
    assert len(t) == 2 and t[-1] == len(c.viewpoints) - 1  # its piece's viewpoint (same map) and the held row
    assert c.omega[t[-1]] == pytest.approx(1.5 * c.omega[near].max()) and c.omega[near].max() > 0
    # Its piece cleared: the inner policy offers no boundary viewpoint near the target any more.
    candidates = policy.inner.candidates

    def cleared(w, p):
        out = candidates(w, p)
        keep = np.hypot(out.viewpoints[:, 0] - target[0], out.viewpoints[:, 1] - target[1]) > 2.0
        return out._replace(viewpoints=out.viewpoints[keep], omega=out.omega[keep], region=out.region[keep],
                            boundary=out.boundary[keep])

    policy.inner.candidates = cleared
    policy.decide(ex, pmap)
    assert policy.target is not None and np.hypot(policy.target[0] - target[0], policy.target[1] - target[1]) > 2.0


def test_a_committed_method_keeps_its_target_until_it_is_gone_or_held_long_enough():
    """A method that commits (FisherRF, Ensemble) scores its candidates only when it has no target
    to continue: the cluster whose centroid lies within COMMIT_RADIUS of the last target stands
    for it (the frontiers shift), the failed-plan count goes on across such shifts, and after
    COMMIT_STEPS steps on one target it scores again.  Classic Frontier scores every step."""
    policy, world = _corridor_world()
    scored = []

    def score(world, clusters):
        scored.append(len(clusters))
        return np.asarray([c["centroid"][0] for c in clusters])  # prefers the far end of the corridor

    policy.score = score
    policy.commits = True
    policy.decide(world, None)
    far = policy.target
    assert len(scored) == 1 and np.linalg.norm(np.asarray(far) - [3.0, 1.65]) < 0.3
    policy.failed = 1
    policy.target = (far[0] - 0.5, far[1])  # the frontier shifted since the choice
    policy.decide(world, None)
    assert len(scored) == 1 and policy.target == far and policy.failed == 1  # continued, not rescored
    for _ in range(frontier.COMMIT_STEPS):
        policy.decide(world, None)
    assert len(scored) == 2 and policy.held == 0  # held long enough: scored afresh (same winner)
    policy.done.append(list(far))  # blacklisted: gone from the clusters
    policy.decide(world, None)
    assert len(scored) == 3 and np.linalg.norm(np.asarray(policy.target) - np.asarray(far)) > frontier.BLACKLIST_RADIUS
    plain, world = _corridor_world()
    calls = []
    plain.score = lambda w, c: calls.append(1) or -np.asarray([x["distance"] for x in c])
    for _ in range(3):
        plain.decide(world, None)
    assert len(calls) == 3
    # The count of steps held survives a checkpoint.
    arrays, meta = policy.state_dict()
    again, _ = _corridor_world()
    again.load_state_dict(arrays, meta)
    assert again.held == policy.held and again.target == policy.target
