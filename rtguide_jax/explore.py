"""Closed-loop active mapping (paper Fig. 2), in simulation: the receding-horizon loop.

observe -> map (10 iterations) -> uncertainty -> regions -> guidance path -> primitive A*
-> execute the first 1 s segment of the chosen trajectory on the simulated unicycle (one RGB-D
frame, mapped; ``ExploreConfig.segments_per_step``) -> repeat until the simulated-time budget is
spent.

The stateful shell :class:`Explorer` owns the robot, the mapper, the bookkeeping and the
guidance graph; it prints nothing (the CLI draws the progress bar through ``callback``).
Policies: ``rtguide`` (the paper), ``gt`` (a uniform survey of the free space, the paper's GT),
``frontier`` (frontier-based exploration on a 5 cm voxel map) and ``fisherrf`` (frontier paths
scored by FisherRF's information).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax import info, mapping, metrics, sim
from rtguide_jax.baselines import FREE, OCCUPIED, UNKNOWN, FrontierMap
from rtguide_jax.plan import collision, graph, primitives, regions, search
from rtguide_jax.types import Intrinsics, Pose, camera_pose


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    policy: str = "rtguide"
    width: int = 160
    height: int = 120
    hfov: float = 90.0
    camera_height: float = 0.5
    robot_radius: float = 0.2  # footprint radius for the ground-truth collision check
    iterations: int = 10
    densify_stride: int = 2
    # Further MapperConfig fields, as (name, value) pairs, e.g. (("per_view_pairs", True),).
    mapper_options: tuple = ()
    # The map's first capacity (Gaussian slots; it doubles when full).  Each capacity compiles the
    # mapper's train step, its render and the planner's query anew (~15 s of compilation per
    # bucket on a 2-core CPU); a map grows past 8k Gaussians in its first step.  A train step at
    # 32k slots with 7.6k Gaussians costs what one at 8k does (236 against 233 ms; 341 at 64k), so
    # the buckets below 32k are skipped.
    capacity: int = 1 << 15
    region_size: float = 2.5
    viewpoints_per_region: int = 8
    top_regions: int = 4
    # Metres: cost-benefit Omega / e^(d / scale) (the paper: Omega / e^d, d in metres; its scenes
    # are single floors of MP3D houses).  8 m since session 13; 4 m before.  On the mesh apartment
    # (300 s, the CPU shared by four runs; experiments/results/explore_mesh300_d8_s12) 8 m gave
    # coverage 0.870 / 19.76 dB against 0.720 / 17.35 with 4 m (explore_mesh300_s12): with 4 m the
    # south rooms' regions, 10-20 m away over the floor grid, lost to the living room's at
    # similar Omega.  On the procedural scenes at 300 s (closed_loop_s13_*_d8.md against
    # closed_loop_s11_*commit*.md, the same code but for the scale; pooled in
    # closed_loop_table3_s13.md): room0 29.13 dB / 0.958 against 28.51 / 0.918, room1 28.46 / 0.944
    # against 29.03 / 0.945, room2 27.25 / 0.923 against 25.84 / 0.899, apartment0 25.34 / 0.914
    # against 24.25 / 0.910 (mean 27.54 / 0.935 against 26.91 / 0.918; coverage >= 0.90 on all four
    # only with 8 m).  The map grows with what the robot sees (apartment0: 111k Gaussians at 300 s
    # against 101k).  FisherRF's frontier scores use the same scale.
    distance_scale: float = 8.0
    # Receding horizon: 1 s segments executed before replanning.  1: planning and mapping both at
    # 1 Hz, as the paper's robot ("Implementation Details"), one frame per step.  Measured on
    # room0-2 at 300 s (experiments/results/closed_loop_1hz_s8.md): 1.29-1.34 s of compute per step
    # against 2.15-3.24 s with 3, PSNR 28.08 / 28.49 / 26.40 against 28.33 / 28.47 / 26.04.
    segments_per_step: int = 1
    lambda_xi: float = 1.0
    ground_band: float = 0.1
    uncertainty: str = "l2"
    # Which Gaussians record a new displacement after a round (info.update_uncertainty):
    # "displacement" (the paper: any that moved), "touched" (those a gradient reached; the rest
    # keep their value however far Adam's momentum drifts them), "per_step" (touched, and the
    # displacement per touched iteration).  The default departs from the paper: with Adam a
    # round's displacement grows with the iterations a Gaussian was drawn in, so the paper's
    # rule marks what was just looked at.  Measured (README, "Status"): view selection on five
    # rooms, PSNR 19.83 vs 18.33 dB (mean; 3 rooms better by 0.4-4.8 dB, 2 worse by 0.1-1.6 dB);
    # closed loop room0-2 90 s, 23.84 vs 22.71 dB (mean; experiments/results/closed_loop_rooms90.md).
    uncertainty_rule: str = "per_step"
    occlusion: info.Occlusion | None = None  # occlusion-aware v(x, g) (a z-buffer test); None: the paper's
    # The planner's robot radius equals the body's (robot_radius): its margin, robot radius + 3 r, then
    # always covers the body however small the Gaussians of a close-up surface are.  Its body is a
    # vertical capsule from 0.3 to 1.0 m (check_column 0.7; the mesh scene's robot spans 0.1-1.2 m):
    # a ball at 0.3 m drives under table tops (session 14's one contact on the mesh apartment;
    # experiments/body_check_ab.py: the ball's chosen paths touched the ground truth in 4 of 39
    # plans there, the column's in none, for 1.28x the planning time; apartment0, 300 s: 25.68 dB /
    # coverage 0.922 / 0 contacts against the ball's 25.34 / 0.914 / 0).
    planner: search.PlannerConfig = search.PlannerConfig(robot_radius=0.2, radius_scale=3.0, time_limit=1.0,
                                                         max_expansions=1200, resolution=(0.2, 2 * math.pi / 16),
                                                         check_column=0.7)
    # Drive only where the camera has looked: a planned robot position whose footprint holds a
    # cell of a 5 cm floor grid that no depth ray has crossed (baselines.FrontierMap's UNKNOWN)
    # is in collision; the footprints the robot has stood on count as seen.  The Gaussian map
    # treats unseen space as free, so without it a turn into unseen space can meet an obstacle
    # the map does not hold (Explorer.contacts, in_planning_map False).
    known_space: bool = False
    # How viewpoints join the guidance tree.  "straight" (the paper): a collision-free straight
    # link to one of the nearest odometry nodes, so a viewpoint behind a doorway the robot has
    # not driven through is unreachable.  "grid" (default): besides, each viewpoint's travel
    # distance over a 5 cm floor grid (baselines.FrontierMap built from the depth images) on
    # which the seen obstacles, inflated by the robot radius, block and unseen space is free as
    # in the Gaussian map; the shorter of the two counts and the guidance path follows the grid.
    # apartment0, 150 s: 22.91 dB / coverage 0.77 against 22.25 / 0.71 with "straight", ~0.25 s
    # more planning per step (experiments/results/closed_loop_apartment0_150.md).
    guidance_links: str = "grid"
    # Commitment to the current target (ours; the paper picks the best viewpoint afresh at every
    # replanning): the last target viewpoint stays a candidate, scored with its region's current
    # Omega times (1 + target_hysteresis), until the robot is within the planner's goal radius of
    # it, its region's Omega is gone, or it is given up (below); a new viewpoint must beat it by
    # that factor.  At 1 Hz replanning the best viewpoint can swap between rooms from one step to
    # the next, and the robot then dithers between them (apartment0's corridor).  0: off (the
    # paper).  Measured at 300 s (experiments/results/closed_loop_s11_apt0_commit.md,
    # closed_loop_s11_rooms_commit.md; the same runs without: closed_loop_s10_apt0.md,
    # closed_loop_1hz_s8.md): apartment0 26.31 dB / coverage 0.906 against 24.62 / 0.877 (on the idle
    # machine, closed_loop_s11_apt0_commit_alone.md: 24.25 / 0.910, 1.57 s per step), room0
    # 28.51 / 0.918 against 28.08 / 0.912, room1 29.03 / 0.945 against 28.49 / 0.903.  Without the
    # give-up rule (target_patience 0) it was far worse on apartment0 (21.02 / 0.695,
    # closed_loop_s10_apt0_hyst.md): the robot held a target in the north-east room it never
    # reached within the goal radius and circled there for ~200 s.
    target_hysteresis: float = 0.5
    # The give-up rule of the commitment (ours; only with target_hysteresis > 0): a held target whose
    # travel distance (over the floor grid with guidance_links="grid", else straight) has not
    # shrunk by target_progress metres within target_patience steps is dropped, and viewpoints
    # within target_abandon_radius of it are no candidates for the next target_abandon_steps steps
    # (an unreachable target behind an obstacle the map holds late, or one inside the inflated
    # margin, is otherwise circled for the rest of the budget).  target_patience 0: never give up.
    target_patience: int = 10
    target_progress: float = 0.3
    target_abandon_radius: float = 1.0
    target_abandon_steps: int = 60
    viewpoint_min_fraction: float = 1.0  # graph.sample_viewpoints: distances in [f R, R] (1: the paper's R)
    test_views: int = 20
    coverage_samples: int = 20000
    accuracy_samples: int = metrics.ACCURACY_SAMPLES  # dense surface sample for accuracy_cm
    frontier_horizon: float = 2.5  # metres of the grid path the frontier baselines' primitives aim along
    # Spread collision checks and view utilities over every local device (rtguide_jax.parallel);
    # the answers are those of the single-device path.
    shard: bool = False
    # Local devices the mapper composites its tiles over (MapperConfig.devices; measured there).
    devices: int = 1


def _rng_state(rng):
    return json.loads(json.dumps(rng.bit_generator.state))


class Explorer:
    def __init__(self, scene, cfg: ExploreConfig = ExploreConfig(), *, seed: int = 0, start=None):
        if cfg.policy not in ("rtguide", "gt", "frontier", "fisherrf"):
            raise ValueError(f"unknown policy {cfg.policy!r}")
        if cfg.guidance_links not in ("straight", "grid"):
            raise ValueError(f"unknown guidance_links {cfg.guidance_links!r}; use straight or grid")
        if cfg.uncertainty_rule not in ("displacement", "touched", "per_step"):
            raise ValueError(f"unknown uncertainty rule {cfg.uncertainty_rule!r}; "
                             "use displacement, touched or per_step")
        fields = {f.name for f in dataclasses.fields(mapping.MapperConfig)}
        unknown = [k for k, _ in cfg.mapper_options if k not in fields]
        if unknown:
            raise ValueError(f"unknown mapper option(s) {unknown}; MapperConfig has {sorted(fields)}")
        self.scene = scene
        self.cfg = cfg
        self.seed = seed
        self.intr = Intrinsics.from_fov(cfg.width, cfg.height, cfg.hfov)
        self.mapper = mapping.OnlineMapper(
            self.intr, mapping.MapperConfig(**{"iterations": cfg.iterations, "densify_stride": cfg.densify_stride,
                                               "devices": cfg.devices, **dict(cfg.mapper_options)}), seed=seed,
            capacity=cfg.capacity)
        self.uncertainty = info.init_uncertainty(self.mapper.gaussians.capacity)
        self.graph = graph.GuidanceGraph(spacing=0.5)
        self.rng = np.random.default_rng(seed)
        if start is None:
            xy = scene.sample_free(1, np.random.default_rng(seed), cfg.robot_radius, clearance=0.3)[0]
            start = (float(xy[0]), float(xy[1]), float(np.random.default_rng(seed + 7).uniform(-math.pi, math.pi)))
        self.state = np.asarray(start, np.float64)
        self.sim_time = 0.0
        self.step_count = 0
        self.collisions = 0  # primitives stopped by a ground-truth contact
        # One row per stopped primitive: where, what was planned, and whether the planner's map
        # knew the obstacle (the contact point is in collision in the planning index).
        self.contacts: list[dict] = []
        self.stuck = 0
        self.log: list[dict] = []  # one row per executed segment / observation
        self.history: list[dict] = []  # one row per step (for plots)
        self.last_plan = None
        self.last_regions = None
        self.last_index = None
        self._survey = None
        # (x, y, yaw, region, best travel distance so far, steps since it last shrank) of the
        # last guidance target (target_hysteresis), and the given-up targets (x, y, until step).
        self._target = None
        self._abandoned: list = []
        self.survey_done_at = None  # gt: simulated time when the last survey point was reached
        self._gt_grid = None  # gt: the true free floor (_survey_grid)
        self._frontier = None
        self._frontier_done: list = []  # frontier targets reached (no longer goals)
        if cfg.policy in ("frontier", "fisherrf"):
            self._frontier = self._new_frontier_map()
        # The floor grid of known_space (the frontier map itself where a baseline keeps one).
        self._seen = self._frontier if self._frontier is not None else (
            self._new_frontier_map() if cfg.known_space or (cfg.policy == "rtguide" and cfg.guidance_links == "grid")
            else None)
        self.controls = primitives.control_set(cfg.planner.n_v, cfg.planner.v_max, cfg.planner.n_omega,
                                               cfg.planner.omega_max)
        self._coverage_pts = None
        self._accuracy_pts = None
        self._map_s, self._frames = 0.0, 0  # mapping time and frames of the step in flight
        self._mesh = None
        if cfg.shard:
            from rtguide_jax import parallel

            self._mesh = parallel.make_mesh()

    # ------------------------------------------------------------ sensing
    def pose(self, state=None):
        s = self.state if state is None else state
        return camera_pose(float(s[0]), float(s[1]), float(s[2]), self.cfg.camera_height)

    def observe(self, event: str = "observe"):
        pose = self.pose()
        rgb, depth = self.scene.render(self.intr, pose, key=jax.random.PRNGKey(self.seed * 100003 + len(self.log)))
        t_map = time.perf_counter()
        upd = self.mapper.add_frame(rgb, depth, pose)
        self._map_s += time.perf_counter() - t_map
        self._frames += 1
        rule = self.cfg.uncertainty_rule
        self.uncertainty = info.update_uncertainty(self.uncertainty, upd.means_before, upd.means_after, upd.active,
                                                   kind=self.cfg.uncertainty,
                                                   touched=None if rule == "displacement" else upd.touched,
                                                   per_step=rule == "per_step")
        if self._seen is not None:
            self._seen.integrate(np.asarray(depth), pose, self.intr)
            if self.cfg.known_space:
                self._mark_footprint()
        self.log.append({"t": self.sim_time, "x": float(self.state[0]), "y": float(self.state[1]),
                         "theta": float(self.state[2]), "step": self.step_count, "event": event})
        return upd

    # ----------------------------------------------------------- planning
    def _index(self, planner=None):
        p = self.cfg.planner if planner is None else planner
        # A slab index at the planner's check heights: every query of a plan (primitives, graph
        # links, contacts) is at those heights (~10x less work than the 3-D grid); with the
        # planner's column, each point checks its body's segment above it.
        idx = collision.CollisionIndex.build(self.mapper.gaussians, p.robot_radius, p.radius_scale,
                                             ground_band=self.cfg.ground_band, heights=p.check_heights,
                                             column=p.check_column)
        return idx

    @property
    def _info_intr(self):
        """The camera at 64 x 48 (same field of view): the exact metrics' image (issue 4)."""
        return Intrinsics.from_fov(64, 48, self.cfg.hfov)

    def _info_mesh(self):
        from rtguide_jax import parallel

        return self._mesh if self._mesh is not None else parallel.make_mesh(devices=jax.devices()[:1])

    def _collides(self, idx):
        """points (M, 3) -> (M,) bool against ``idx``, on one device or spread over the mesh,
        and against the obstacles the bumper found (``_bumps``)."""
        if self._mesh is None:
            check = idx.check
        else:
            from rtguide_jax import parallel

            check = lambda pts: parallel.index_check(idx, pts, mesh=self._mesh)  # noqa: E731
        if self.cfg.known_space:
            unseen, fm = self._unseen_near(), self._seen
            inner = check

            def check(pts):
                ij = fm.cell(np.asarray(pts, np.float64)[:, :2])
                return np.asarray(inner(pts)) | unseen[ij[:, 0], ij[:, 1]]
        bumps = self._bumps()
        if not len(bumps):
            return check
        # A robot centre closer than its radius (+2 cm) to a bumped obstacle point is in collision,
        # at every height: the map may not hold the obstacle (seen late, or never: a contact
        # while turning into space the camera has not seen).
        reach = self.cfg.planner.robot_radius + 0.02

        def with_bumps(pts):
            xy = np.asarray(pts, np.float64)[:, :2]
            d2 = np.min(np.sum((xy[:, None, :] - bumps[None]) ** 2, -1), axis=1)
            return np.asarray(check(pts)) | (d2 < reach * reach)

        return with_bumps

    def _mark_footprint(self):
        """The cells under the robot's footprint are known (it stands there): unknown -> free."""
        fm = self._seen
        r = self._footprint_cells() + 1  # the disk _unseen_near dilates by, + a cell
        c = fm.cell(self.state[:2])
        ii, jj = np.mgrid[c[0] - r:c[0] + r + 1, c[1] - r:c[1] + r + 1]
        keep = _disk(r) & (ii >= 0) & (jj >= 0) & (ii < fm.shape[0]) & (jj < fm.shape[1])
        sub = fm.grid[ii[keep], jj[keep]]
        fm.grid[ii[keep], jj[keep]] = np.where(sub == UNKNOWN, FREE, sub)

    def _footprint_cells(self) -> int:
        """The robot radius in floor-grid cells (rounded up)."""
        return int(np.ceil(self.cfg.robot_radius / self._seen.res))

    def _unseen_near(self):
        """(X, Y) bool over the floor grid: a robot centre in such a cell has an unseen cell
        within its footprint (the unknown cells dilated by the robot radius)."""
        from scipy import ndimage

        return ndimage.binary_dilation(self._seen.grid == UNKNOWN, structure=_disk(self._footprint_cells()))

    def _bumps(self):
        """(B, 2) obstacle points found by contacts: the robot's front at its radius along the
        heading of the blocked motion (what a bumper reports)."""
        return np.asarray([c["obstacle"] for c in self.contacts if "obstacle" in c], np.float64).reshape(-1, 2)

    def _segment_free(self, idx):
        heights = self.cfg.planner.check_heights
        collides = self._collides(idx)

        def free(a, b):
            """(K, 2), (K, 2) -> (K,) bool: every segment sampled every 10 cm, one query for all."""
            a, b = np.asarray(a, np.float64).reshape(-1, 2), np.asarray(b, np.float64).reshape(-1, 2)
            pts, owner = [], []
            for k in range(len(a)):
                n = max(2, int(np.linalg.norm(b[k] - a[k]) / 0.1) + 1)
                ts = np.linspace(0, 1, n)[:, None]
                states = np.c_[a[k] + ts * (b[k] - a[k]), np.zeros(n)][None]  # (1, n, 3) along it
                p = search.sample_points(states, heights)
                pts.append(p)
                owner.append(np.full(len(p), k))
            if not pts:
                return np.ones(0, bool)
            pts, owner = np.concatenate(pts), np.concatenate(owner)
            hit = np.asarray(collides(pts))  # the index pads the query (one compiled shape)
            return ~np.bincount(owner, weights=hit, minlength=len(a)).astype(bool)

        return free

    def _utility(self, states):
        states = np.asarray(states, np.float64)
        n = len(states)
        padded = np.concatenate([states, np.repeat(states[-1:], (-n) % 32, 0)])
        poses = camera_pose(padded[:, 0], padded[:, 1], padded[:, 2], self.cfg.camera_height)
        utility = info.view_utility
        if self._mesh is not None:
            from rtguide_jax import parallel

            utility = functools.partial(parallel.view_utility, mesh=self._mesh)
        xi = utility(self.mapper.gaussians, self.uncertainty.value, self.intr, poses, lambda_xi=self.cfg.lambda_xi,
                     ground_band=self.cfg.ground_band, occlusion=self.cfg.occlusion)
        return np.asarray(xi)[:n]

    def _guidance_goal(self, idx):
        """High level: regions' Omega, viewpoints around the best, Dijkstra, cost-benefit."""
        g = self.mapper.gaussians
        mask = info.planning_mask(g, ground_band=self.cfg.ground_band)
        reg = regions.region_utilities(g.means, self.uncertainty.value, mask, self.scene.bounds, size=self.cfg.region_size)
        self.last_regions = reg
        vps, om, rid = graph.sample_viewpoints(reg.centroids, reg.omega, reg.counts, self.intr,
                                               size=self.cfg.region_size, n_per_region=self.cfg.viewpoints_per_region,
                                               top_regions=self.cfg.top_regions, rng=self.rng,
                                               min_fraction=self.cfg.viewpoint_min_fraction, return_regions=True)
        dist = None
        if self.cfg.guidance_links == "grid":
            # Unknown cells count as traversable, as the Gaussian map's free space does (the A*
            # then plans against the map); cells near a seen obstacle (robot radius) do not.
            dist = self._seen.distances(self.state[:2], unknown=True)
        vps, om, rid = self._keep_target(vps, om, rid, np.asarray(reg.omega), dist)
        if len(vps) == 0:
            return None, []
        lo, hi = self.scene.bounds
        inside = np.all((vps[:, :2] >= lo[:2]) & (vps[:, :2] <= hi[:2]), 1)
        pts = np.c_[vps[:, :2], np.full(len(vps), self.cfg.planner.check_heights[0])].astype(np.float32)
        free = ~np.asarray(self._collides(idx)(pts)) & inside
        vps, om, rid = vps[free], om[free], rid[free]
        if len(vps) == 0:
            self._target = None
            return None, []
        best, path, scores = self.graph.plan(self.state[:2], vps, om, self._segment_free(idx),
                                             scale=self.cfg.distance_scale)
        along = path
        if self.cfg.guidance_links == "grid":
            best, path, on_grid = self._grid_links(vps, om, best, path, scores, dist)
            if on_grid:  # a grid path may wind back near the robot behind a wall: cut it by arc length
                pts = np.asarray(path, np.float64)
                along = pts[_arc_length(pts) <= self.cfg.planner.horizon]
        if best < 0:
            self._target = None
            return None, []
        if self.cfg.target_hysteresis > 0:
            new = (float(vps[best, 0]), float(vps[best, 1]), float(vps[best, 2]), int(rid[best]))
            if self._target is None or tuple(self._target[:4]) != new:  # a new target: its progress starts now
                self._target = new + (self._travel(new[0], new[1], dist), 0)
        goal = search.goal_on_path(np.asarray(along), self.state[:2], self.cfg.planner.horizon)
        return goal, path

    def _travel(self, x, y, dist=None):
        """The robot's travel distance to (x, y): over the floor grid's distances ``dist`` where
        given and finite there, else straight."""
        if dist is not None:
            i, j = self._seen.cell(np.array([[x, y]]))[0]
            if np.isfinite(dist[i, j]):
                return float(dist[i, j])
        return math.hypot(x - self.state[0], y - self.state[1])

    def _keep_target(self, vps, om, rid, omega, dist=None):
        """Appends the last target to the candidates with its hysteresis bonus (``target_hysteresis``),
        unless it is reached, its region no longer holds any Omega, or it is given up
        (``target_patience``); drops the candidates near given-up targets."""
        h = self.cfg.target_hysteresis
        if h <= 0:
            return vps, om, rid
        self._abandoned = [a for a in self._abandoned if a[2] > self.step_count]
        if self._target is not None:
            x, y, yaw, k, best, since = self._target
            if math.hypot(x - self.state[0], y - self.state[1]) <= self.cfg.planner.goal_radius or omega[k] <= 0:
                self._target = None
            else:
                d = self._travel(x, y, dist)
                best, since = (d, 0) if d <= best - self.cfg.target_progress else (best, since + 1)
                self._target = (x, y, yaw, k, best, since)
                if self.cfg.target_patience > 0 and since >= self.cfg.target_patience:
                    self._abandoned.append((x, y, self.step_count + self.cfg.target_abandon_steps))
                    self._target = None
        if self._abandoned and len(vps):
            a = np.asarray(self._abandoned, np.float64)[:, :2]
            far = np.min(np.linalg.norm(vps[:, None, :2] - a[None], axis=-1), 1) > self.cfg.target_abandon_radius
            vps, om, rid = vps[far], om[far], rid[far]
        if self._target is None:
            return vps, om, rid
        x, y, yaw, k = self._target[:4]
        return (np.vstack([vps, [[x, y, yaw]]]), np.append(om, (1.0 + h) * float(omega[k])),
                np.append(rid, k))

    def _grid_links(self, vps, om, best, path, scores, dist):
        """Viewpoints scored by the shorter of their tree distance and their travel distance over
        the floor grid (``dist``, from the robot); returns (best viewpoint, guidance path, whether
        the path is the grid's)."""
        fm = self._seen
        ij = fm.cell(vps[:, :2])
        grid = graph.cost_benefit(om, dist[ij[:, 0], ij[:, 1]], scale=self.cfg.distance_scale)
        k = int(np.argmax(grid))
        if grid[k] <= 0 or (best >= 0 and grid[k] <= scores[best]):
            return best, path, False  # the tree's path is as good (or nothing is reachable)
        cells = fm.path(dist, vps[k, :2])
        return k, [tuple(self.state[:2])] + [tuple(c) for c in cells] + [tuple(vps[k, :2])], True

    def plan(self):
        idx = self._index()
        self.last_index = idx
        self.graph.add_odometry(self.state[:2], self._segment_free(idx))
        if self.cfg.policy == "gt":
            goal, path = self._survey_goal(), []
        elif self.cfg.policy in ("frontier", "fisherrf"):
            goal, path = self._frontier_goal(idx), []
        else:
            goal, path = self._guidance_goal(idx)
        if goal is None:
            self.last_plan = None
            return None, goal, path
        utility = self._utility if self.cfg.policy == "rtguide" else None
        res = search.plan(self.state, goal, self._collides(idx), utility, self.cfg.planner)
        if res.status == "start_in_collision":
            # The robot sits inside the inflated map (an obstacle seen late): escape with the
            # bare footprint (no radius inflation) for this step, then the full margin again.
            escape = dataclasses.replace(self.cfg.planner, radius_scale=1.0)
            tight = self._index(escape)
            res = search.plan(self.state, goal, self._collides(tight), utility, escape)
            self.last_index = tight  # the index this plan was checked against (Explorer.contacts)
        self.last_plan = res
        return res, goal, path

    # ------------------------------------------------------------ baselines
    def _survey_goal(self):
        """GT: a uniform survey of the free space, planned on the ground truth (the paper's GT
        knows the scene): lawnmower points 1.25 m apart where the robot fits, those reachable
        from the start over the true free floor (:meth:`_survey_grid`), visited nearest first by
        travel distance; the primitives follow the grid path to the current point (its furthest
        point within ``frontier_horizon``), so a point behind a wall is reached through the door."""
        grid = self._survey_grid()
        dist = grid.distances(self.state[:2])
        if self._survey is None:
            lo, hi = self.scene.bounds
            xs = np.arange(lo[0] + 0.75, hi[0], 1.25)
            ys = np.arange(lo[1] + 0.75, hi[1], 1.25)
            pts = [(x, y) for i, x in enumerate(xs) for y in (ys if i % 2 == 0 else ys[::-1])]
            pts = np.asarray(pts)
            pts = pts[self.scene.is_free(pts, self.cfg.robot_radius + 0.1)]
            ij = grid.cell(pts)
            self._survey = list(pts[np.isfinite(dist[ij[:, 0], ij[:, 1]])])
            self._nearest_survey_first(grid, dist)
        while self._survey and (np.linalg.norm(np.asarray(self._survey[0]) - self.state[:2]) < 0.5 or self.stuck >= 3):
            self._survey.pop(0)  # reached, or unreachable after three failed plans
            self.stuck = 0
            self._nearest_survey_first(grid, dist)
            if not self._survey and self.survey_done_at is None:
                self.survey_done_at = self.sim_time  # the GT survey's duration (issue 6's budget unit)
        if not self._survey:
            return None
        return self._along(grid.path(dist, self._survey[0]), self._survey[0])

    def _nearest_survey_first(self, grid, dist):
        """Moves the survey point nearest by travel distance to the front (the next target)."""
        if len(self._survey) > 1:
            ij = grid.cell(np.asarray(self._survey))
            k = int(np.argmin(dist[ij[:, 0], ij[:, 1]]))
            self._survey.insert(0, self._survey.pop(k))

    def _survey_grid(self):
        """The true free floor on a 5 cm grid (cells where the robot's disc plus 5 cm fits), for GT."""
        if self._gt_grid is None:
            fm = FrontierMap(self.scene.bounds, resolution=0.05, robot_radius=0.0)
            centres = fm.origin + (np.indices(fm.shape).reshape(2, -1).T + 0.5) * fm.res
            free = self.scene.is_free(centres, self.cfg.robot_radius + 0.05).reshape(fm.shape)
            fm.grid[...] = np.where(free, FREE, OCCUPIED)
            self._gt_grid = fm
        return self._gt_grid

    def _along(self, path, target):
        """The goal the primitives aim at on a grid path: its furthest point within
        ``frontier_horizon`` of arc length (the target itself when the path is empty)."""
        if len(path) == 0:
            return np.asarray(target)
        return path[int(np.flatnonzero(_arc_length(path) <= self.cfg.frontier_horizon).max())]

    def _new_frontier_map(self):
        return FrontierMap(self.scene.bounds, resolution=0.05, max_range=5.0, robot_radius=self.cfg.planner.robot_radius)

    def _frontier_goal(self, idx):
        fm = self._frontier
        dist = fm.distances(self.state[:2])
        clusters = fm.clusters(self.state[:2], dist)
        # Frontiers reached but not cleared (unknown cells the camera cannot see from there) are
        # left out, as frontier explorers blacklist them; otherwise the robot would stay forever.
        done = np.asarray(self._frontier_done, np.float64).reshape(-1, 2)
        clusters = [c for c in clusters
                    if not len(done) or np.min(np.linalg.norm(done - np.asarray(c["centroid"]), axis=1)) > 0.5]
        if not clusters:
            return None

        def follow(target):
            # The primitives follow the grid path: their goal is its furthest point within R_H.
            return self._along(fm.path(dist, target), target)

        if self.cfg.policy == "frontier":
            # Nearest-first by travel distance on the grid (classic frontier exploration).
            d = [c["distance"] for c in clusters]
            return follow(clusters[int(np.argmin(d))]["centroid"])
        # FisherRF closed loop: frontier targets scored by Fisher information at a view facing them
        # (the information images at the exact metrics' 64 x 48; all targets in one batched call).
        h_train = getattr(self, "_h_train", None)
        top = clusters[:6]
        if h_train is None:
            scores = [float(c["size"]) for c in top]
        else:
            from rtguide_jax import parallel

            states = np.array([[c["centroid"][0], c["centroid"][1],
                                math.atan2(c["centroid"][1] - self.state[1], c["centroid"][0] - self.state[0])]
                               for c in top])
            poses = camera_pose(states[:, 0], states[:, 1], states[:, 2], self.cfg.camera_height)
            g = self.mapper.gaussians
            fisher = np.asarray(parallel.information_scores(g, info.conform(h_train, g), self._info_intr, poses,
                                                            mesh=self._info_mesh(), metric="fisher"))
            scores = [float(f) / math.exp(c["distance"] / self.cfg.distance_scale) for f, c in zip(fisher, top)]
        return follow(clusters[int(np.argmax(scores))]["centroid"])

    # ------------------------------------------------------------ execution
    def _execute(self, control) -> bool:
        """Runs one primitive on the simulated robot; stops at a ground-truth collision."""
        dt = self.cfg.planner.dt
        samples = np.asarray(primitives.sample_states(jnp.asarray(self.state, jnp.float32), jnp.asarray(control), dt, 8),
                         np.float64)
        free = self.scene.is_free(samples[:, :2], self.cfg.robot_radius)
        if not free.all():
            self.collisions += 1
            k = int(np.argmin(free))  # first colliding sample: stop just before it (a bumper)
            self._record_contact(samples[k], control)
            if k > 0:
                self.state = samples[k - 1]
            # The bump itself takes time (a blocked motion at its first sample still costs one
            # sample): simulated time always advances, so a plan repeated into the same obstacle
            # cannot stall the budget.
            self.sim_time += dt * max(k, 1) / 8
            return False
        self.state = samples[-1]
        self.state[2] = math.atan2(math.sin(self.state[2]), math.cos(self.state[2]))
        self.sim_time += dt
        return True

    def _record_contact(self, sample, control):
        mapped = None
        if self.last_index is not None:
            pts = search.sample_points(np.asarray(sample, np.float64)[None, None], self.cfg.planner.check_heights)
            mapped = bool(np.asarray(self.last_index.check(pts)).any())
        plan = self.last_plan
        r = self.cfg.planner.robot_radius
        self.contacts.append({"step": self.step_count, "t": self.sim_time, "state": [float(x) for x in self.state],
                              "at": [float(sample[0]), float(sample[1])], "control": [float(c) for c in control],
                              "obstacle": [float(sample[0] + r * math.cos(sample[2])),
                                           float(sample[1] + r * math.sin(sample[2]))],
                              "status": None if plan is None else plan.status, "in_planning_map": mapped,
                              "policy": self.cfg.policy})

    def _recover(self):
        """Stuck: turn in place (a different way each time, half turns after repeated failures)."""
        self.stuck += 1
        w = self.cfg.planner.omega_max * (1 if (self.stuck // 4) % 2 == 0 else -1)
        self._execute(np.array([0.0, w], np.float32))
        self.observe("recover")

    def step(self):
        """One receding-horizon iteration; returns a summary dict."""
        t0 = time.perf_counter()
        self._map_s, self._frames = 0.0, 0
        if self.step_count == 0 and not self.log:
            self.observe("start")
        t_plan = time.perf_counter()
        res, goal, path = self.plan()
        plan_s = time.perf_counter() - t_plan
        executed = 0
        if res is None or res.chosen is None or len(res.chosen.controls) == 0:
            if self._frontier is not None and goal is not None and (
                    np.linalg.norm(np.asarray(goal)[:2] - self.state[:2]) <= self.cfg.planner.goal_radius + 0.1):
                self._frontier_done.append([float(goal[0]), float(goal[1])])
            self._recover()
        else:
            self.stuck = 0
            for u in res.chosen.controls[: self.cfg.segments_per_step]:
                ok = self._execute(u)
                self.observe("segment")
                executed += 1
                if not ok:
                    break
        if self.cfg.policy == "fisherrf":
            self._h_train = info.add_views(getattr(self, "_h_train", None), self.mapper.gaussians, self._info_intr,
                                           self.pose())
        self.step_count += 1
        row = {"step": self.step_count, "sim_time_s": self.sim_time, "wall_s": time.perf_counter() - t0,
               "plan_s": plan_s, "map_s": self._map_s, "frames": self._frames,
               "max_pairs": self.mapper.last_pairs,
               "n_gaussians": int(np.asarray(self.mapper.gaussians.num_active())), "segments": executed,
               "status": None if res is None else res.status,
               "expansions": None if res is None else int(res.expansions), "collisions": self.collisions}
        self.history.append(row)
        return row

    def run(self, budget: float, callback: Callable | None = None, checkpoint: Callable | None = None):
        while self.sim_time < budget:
            row = self.step()
            if callback:
                callback(row)
            if checkpoint:
                checkpoint(self)
        return self

    # ------------------------------------------------------------ evaluation
    def coverage_points(self):
        if self._coverage_pts is None:
            self._coverage_pts = sim.observable_samples(self.scene, self.cfg.coverage_samples, seed=0, intr=self.intr)
        return self._coverage_pts

    def coverage(self, n: int | None = None):
        pts = self.coverage_points()
        if n is not None and n < len(pts):
            pts = pts[np.random.default_rng(0).choice(len(pts), n, replace=False)]
        g = self.mapper.gaussians
        active = np.asarray(g.active) > 0.5
        if n is not None:  # the progress bar's quick look: no accuracy against the dense sample
            return metrics.coverage(np.asarray(g.means)[active], pts)
        if self._accuracy_pts is None:
            self._accuracy_pts = self.scene.surface_samples(self.cfg.accuracy_samples, seed=1)
        return metrics.coverage(np.asarray(g.means)[active], pts, accuracy_points=self._accuracy_pts)

    def evaluate(self, n_views: int | None = None):
        n_views = n_views or self.cfg.test_views
        poses = self.scene.test_poses(n_views, seed=10_000 + self.seed)
        rows, shots = [], []
        for i in range(n_views):
            pose = Pose(poses.R[i], poses.t[i])
            rgb, depth = self.scene.render(self.intr, pose)
            out = self.mapper.render(pose)
            rows.append(metrics.image_metrics(out.color, rgb, out.depth, depth))
            if i < 4:
                shots.append((np.asarray(rgb), np.asarray(out.color), np.asarray(depth), np.asarray(out.depth)))
        result = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
        result.update(self.coverage())
        result.update(collisions=self.collisions,
                      collisions_unmapped=sum(c["in_planning_map"] is False for c in self.contacts),
                      sim_time_s=self.sim_time, steps=self.step_count,
                      n_gaussians=int(np.asarray(self.mapper.gaussians.num_active())))
        return result, shots

    # ------------------------------------------------------------ checkpoints
    def state_dict(self):
        g = self.mapper.gaussians
        leaves = jax.tree_util.tree_leaves(self.mapper.opt_state)
        arrays = {"g_" + f.name: np.asarray(getattr(g, f.name)) for f in dataclasses.fields(g)}
        arrays.update({f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)})
        arrays["u_value"], arrays["u_seen"] = np.asarray(self.uncertainty.value), np.asarray(self.uncertainty.seen)
        for i, kf in enumerate(self.mapper.keyframes):
            arrays[f"kf_rgb_{i}"], arrays[f"kf_depth_{i}"] = np.asarray(kf.rgb), np.asarray(kf.depth)
            arrays[f"kf_R_{i}"], arrays[f"kf_t_{i}"] = np.asarray(kf.pose.R), np.asarray(kf.pose.t)
        if self._frontier is not None:
            arrays["frontier_grid"] = self._frontier.grid
        elif self._seen is not None:
            arrays["seen_grid"] = self._seen.grid
        h_train = getattr(self, "_h_train", None)
        if h_train is not None:  # FisherRF's accumulated Hessian
            arrays.update({"h_train_" + f: np.asarray(getattr(h_train, f)) for f in info._FIELDS + ("active",)})
        meta = {
            "step": self.step_count, "sim_time": self.sim_time, "state": self.state.tolist(),
            "collisions": self.collisions, "contacts": self.contacts, "stuck": self.stuck, "log": self.log,
            "history": self.history,
            "graph": {"odom": self.graph.odom, "edges": {str(k): v for k, v in self.graph.odom_edges.items()}},
            "rng": _rng_state(self.rng), "mapper_rng": _rng_state(self.mapper.rng),
            "mapper": {"frames_seen": self.mapper.frames_seen, "max_pairs": self.mapper.max_pairs,
                       "n_keyframes": len(self.mapper.keyframes), "n_opt": len(leaves)},
            "survey": None if self._survey is None else [list(map(float, p)) for p in self._survey],
            "survey_done_at": self.survey_done_at,
            "frontier_done": self._frontier_done,
            "target": None if self._target is None else list(self._target),
            "abandoned": [list(a) for a in self._abandoned],
            "config": {"seed": self.seed, "policy": self.cfg.policy, "uncertainty_rule": self.cfg.uncertainty_rule,
                       "target_hysteresis": self.cfg.target_hysteresis, "distance_scale": self.cfg.distance_scale,
                       "check_column": self.cfg.planner.check_column, "time_limit": self.cfg.planner.time_limit,
                       "max_expansions": self.cfg.planner.max_expansions},
        }
        return arrays, meta

    def load_state_dict(self, arrays, meta):
        from rtguide_jax.types import Gaussians

        g = Gaussians(**{f.name: jnp.asarray(arrays["g_" + f.name]) for f in dataclasses.fields(Gaussians)})
        self.mapper.gaussians = g
        template = self.mapper.optimizer.init(g)
        treedef = jax.tree_util.tree_structure(template)
        leaves = [jnp.asarray(arrays[f"opt_{i}"]) for i in range(meta["mapper"]["n_opt"])]
        self.mapper.opt_state = jax.tree_util.tree_unflatten(treedef, leaves)
        self.uncertainty = info.Uncertainty(jnp.asarray(arrays["u_value"]), jnp.asarray(arrays["u_seen"]))
        self.mapper.keyframes = [
            mapping.Frame(jnp.asarray(arrays[f"kf_rgb_{i}"]), jnp.asarray(arrays[f"kf_depth_{i}"]),
                          Pose(jnp.asarray(arrays[f"kf_R_{i}"]), jnp.asarray(arrays[f"kf_t_{i}"])))
            for i in range(meta["mapper"]["n_keyframes"])]
        self.mapper.frames_seen = meta["mapper"]["frames_seen"]
        self.mapper.max_pairs = meta["mapper"]["max_pairs"]
        self.step_count, self.sim_time = meta["step"], meta["sim_time"]
        self.state = np.asarray(meta["state"], np.float64)
        self.collisions, self.stuck = meta["collisions"], meta["stuck"]
        self.contacts = list(meta.get("contacts", []))
        self.log, self.history = meta["log"], meta["history"]
        self.graph.odom = [tuple(p) for p in meta["graph"]["odom"]]
        self.graph.odom_edges = {int(k): [tuple(e) for e in v] for k, v in meta["graph"]["edges"].items()}
        self.rng.bit_generator.state = meta["rng"]
        self.mapper.rng.bit_generator.state = meta["mapper_rng"]
        self._survey = None if meta["survey"] is None else [np.asarray(p) for p in meta["survey"]]
        self.survey_done_at = meta.get("survey_done_at")
        self._frontier_done = [list(p) for p in meta.get("frontier_done", [])]
        target = meta.get("target")
        self._target = None if target is None else (
            float(target[0]), float(target[1]), float(target[2]), int(target[3]),
            float(target[4]) if len(target) > 4 else math.inf, int(target[5]) if len(target) > 5 else 0)
        self._abandoned = [(float(a[0]), float(a[1]), int(a[2])) for a in meta.get("abandoned", [])]
        if "frontier_grid" in arrays:
            self._frontier = self._new_frontier_map()
            self._frontier.grid = arrays["frontier_grid"]
            self._seen = self._frontier
        if "seen_grid" in arrays:
            self._seen = self._new_frontier_map()
            self._seen.grid = arrays["seen_grid"]
        if "h_train_means" in arrays:
            from rtguide_jax.types import Gaussians

            self._h_train = Gaussians(**{f: jnp.asarray(arrays["h_train_" + f]) for f in info._FIELDS + ("active",)})


def _arc_length(path) -> np.ndarray:
    """(K,) arc length along a (K, 2) polyline from its first point."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


def _disk(r: int) -> np.ndarray:
    """(2r + 1, 2r + 1) bool: the cells within ``r`` cells of the centre one."""
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return xx * xx + yy * yy <= r * r
