"""RT-GuIDE's high-level guidance (paper Sec. IV-B): regions -> viewpoints -> guidance tree.

Omega per 2.5 m region from the uncertain Gaussians (eq. 8), viewpoints facing the top regions,
the odometry/viewpoint tree's Dijkstra, the cost-benefit Omega / e^(d / scale); the A* then goes
towards the guidance path's point at its horizon and ranks its top trajectories by the view
utility (eq. 11).  The selection is split in two (:meth:`RTGuide.candidates`, :meth:`RTGuide.choose`)
so that a wrapper such as :class:`rtguide_jax.policies.commitment.Commitment` can edit the
candidate viewpoints in between.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np

from rtguide_jax import info
from rtguide_jax.baselines import FREE, UNKNOWN, FrontierMap
from rtguide_jax.plan import graph, regions, search
from rtguide_jax.policies.base import Decision, PolicyBase, arc_length, rng_state


class Candidates(NamedTuple):
    viewpoints: np.ndarray  # (V, 3) x, y, yaw
    omega: np.ndarray  # (V,) the Omega each viewpoint is scored with
    region: np.ndarray  # (V,) int, each viewpoint's region
    region_omega: np.ndarray  # (R,) Omega of every region
    travel: Callable  # (x, y) -> the robot's travel distance there (metres)
    regions: regions.RegionUtilities
    boundary: np.ndarray | None = None  # (V,) bool, the viewpoints on the known space's boundary
    # (V,) bool, the region viewpoints the robot has just taken a frame from (guidance.taken_radius):
    # chosen only when none of the others can be (:meth:`RTGuide.choose`).  None: nothing taken.
    taken: np.ndarray | None = None


def subset(c: Candidates, keep) -> Candidates:
    """``c`` with only the viewpoints ``keep`` (a (V,) bool or index array)."""
    pick = (lambda a: None if a is None else np.asarray(a)[keep])  # noqa: E731
    return c._replace(viewpoints=c.viewpoints[keep], omega=c.omega[keep], region=c.region[keep],
                      boundary=pick(c.boundary), taken=pick(c.taken))


class Choice(NamedTuple):
    decision: Decision
    chosen: tuple | None  # (x, y, yaw, region) of the chosen viewpoint
    reason: str  # "ok", "no_candidates", "blocked" (none collision-free) or "unreachable"


class RTGuide(PolicyBase):
    name = "rtguide"

    def __init__(self, cfg, scene, *, seed: int):
        if cfg.guidance.links not in ("straight", "grid"):
            raise ValueError(f"unknown guidance links {cfg.guidance.links!r}; use straight or grid")
        if cfg.guidance.boundary_omega not in ("max", "mean"):
            raise ValueError(f"unknown guidance boundary_omega {cfg.guidance.boundary_omega!r}; use max or mean")
        self.cfg = cfg
        # The robot is not told the scene's extent: regions, viewpoints and the floor grid follow
        # the map's (regions.known_box), so their cost per step follows the mapped area.
        self.graph = graph.GuidanceGraph(spacing=0.5)
        self.rng = np.random.default_rng(seed)
        # The floor grid of the "grid" links and the boundary viewpoints (FrontierMap: seen free /
        # occupied / unknown cells), grown in chunks over what the depth images reached.
        use_floor = cfg.guidance.links == "grid" or cfg.guidance.boundary_viewpoints
        self.floor = new_floor_grid(scene, cfg) if use_floor else None
        self.known = None  # (lo (3,), hi (3,)) the known box of the last decision
        # Boundary viewpoints (x, y) reached with their boundary still there: no candidates again.
        self.boundary_done: list = []

    # ------------------------------------------------------------ the loop's hooks
    def observe(self, world, depth, pose) -> None:
        if self.floor is not None:
            self.floor.integrate(np.asarray(depth), pose, world.intr)

    def decide(self, world, pmap) -> Decision:
        return self.choose(world, pmap, self.candidates(world, pmap)).decision

    def candidates(self, world, pmap) -> Candidates:
        """Regions' Omega and the viewpoints around the best; adds the robot's odometry node."""
        self.graph.add_odometry(world.state[:2], pmap.segment_free)
        g, gc = world.mapper.gaussians, self.cfg.guidance
        mask = info.planning_mask(g, ground_band=self.cfg.ground_band)
        active = np.asarray(g.active) > 0.5
        self.known = regions.known_box(np.asarray(g.means), active,
                                       None if self.floor is None else self.floor.known_box(), margin=gc.known_margin)
        reg = regions.region_utilities(g.means, world.uncertainty.value, mask, self.known, size=gc.region_size)
        vps, om, rid = graph.sample_viewpoints(reg.centroids, reg.omega, reg.counts, world.intr,
                                               size=gc.region_size, n_per_region=gc.viewpoints_per_region,
                                               top_regions=gc.top_regions, rng=self.rng, return_regions=True)
        taken = np.zeros(len(vps), bool)
        if gc.taken_radius > 0 and len(vps):
            since = world.step_count - gc.taken_steps
            poses = [(e["x"], e["y"], e["theta"]) for e in getattr(world, "log", []) if e["step"] > since]
            taken = graph.views_taken(vps, poses, radius=gc.taken_radius, yaw=math.radians(gc.taken_yaw))
        # Unknown cells count as traversable, as the Gaussian map's free space does (the A* then
        # plans against the map); cells near a seen obstacle (robot radius) do not.
        dist = self.floor.distances(world.state[:2], unknown=True) if self.floor is not None else None
        self._dist = dist
        boundary = np.zeros(len(vps), bool)
        if gc.boundary_viewpoints:
            u = np.asarray(world.uncertainty.value)[active]
            prior = float(u.mean()) if len(u) else 0.0
            if gc.boundary_omega == "max":
                prior = max(prior, float(np.max(reg.omega)) if np.size(reg.omega) else 0.0)
            bv = self.open_boundary(dist, world.state)
            boundary = np.r_[boundary, np.ones(len(bv), bool)]
            if len(bv):
                ijk = np.clip(np.floor((np.c_[bv[:, :2], np.zeros(len(bv))] - reg.lo) / reg.cell).astype(int), 0,
                              np.array(reg.dims) - 1)
                brid = (ijk[:, 0] * reg.dims[1] + ijk[:, 1]) * reg.dims[2] + ijk[:, 2]
                bom = np.maximum(np.asarray(reg.omega)[brid], prior)
                vps, om, rid = np.vstack([vps, bv]), np.concatenate([om, bom]), np.concatenate([rid, brid])
        taken = np.r_[taken, np.zeros(len(vps) - len(taken), bool)]
        return Candidates(vps, om, rid, np.asarray(reg.omega), lambda x, y: self.travel(world.state, x, y, dist), reg,
                          boundary, taken if taken.any() else None)

    def choose(self, world, pmap, c: Candidates) -> Choice:
        """The best viewpoint by cost-benefit over the tree (and the floor grid) and the A*'s goal,
        among the viewpoints not just taken (``c.taken``); among all of them when none of those
        is collision-free and reachable (in a small room every view is taken in time, and the
        rest lie by walls and furniture: turning in place for want of a goal is worse)."""
        if c.taken is not None and np.any(c.taken):
            first = self._choose(world, pmap, subset(c, ~np.asarray(c.taken, bool)))
            if first.chosen is not None:
                return first
        return self._choose(world, pmap, c)

    def _choose(self, world, pmap, c: Candidates) -> Choice:
        vps, om, rid, reg = c.viewpoints, c.omega, c.region, c.regions
        if len(vps) == 0:
            return Choice(Decision(None, [], True, reg), None, "no_candidates")
        # Viewpoints in the known box, or on a cell of the floor grid seen free.
        lo, hi = self.known
        inside = np.all((vps[:, :2] >= lo[:2]) & (vps[:, :2] <= hi[:2]), 1)
        if self.floor is not None:
            ij = self.floor.cell(vps[:, :2])
            inside |= self.floor.contains(vps[:, :2]) & (self.floor.grid[ij[:, 0], ij[:, 1]] == FREE)
        heights = self.cfg.planner.check_heights
        pts = np.c_[vps[:, :2], np.full(len(vps), heights[0])].astype(np.float32)
        free = ~np.asarray(pmap.collides(pts)) & inside
        vps, om, rid = vps[free], om[free], rid[free]
        if len(vps) == 0:
            return Choice(Decision(None, [], True, reg), None, "blocked")
        state = world.state
        best, path, scores = self.graph.plan(state[:2], vps, om, pmap.segment_free,
                                             scale=self.cfg.guidance.distance_scale)
        along = path
        if self.floor is not None:
            best, path, on_grid = self.grid_links(state, vps, om, best, path, scores, self._dist)
            if on_grid:  # a grid path may wind back near the robot behind a wall: cut it by arc length
                pts = np.asarray(path, np.float64)
                along = pts[arc_length(pts) <= self.cfg.planner.horizon]
        if best < 0:
            return Choice(Decision(None, [], True, reg), None, "unreachable")
        goal = search.goal_on_path(np.asarray(along), state[:2], self.cfg.planner.horizon)
        chosen = (float(vps[best, 0]), float(vps[best, 1]), float(vps[best, 2]), int(rid[best]))
        return Choice(Decision(goal, path, True, reg), chosen, "ok")

    def open_boundary(self, dist, state) -> np.ndarray:
        """The boundary viewpoints of this step, without those reached before: one within
        ``BOUNDARY_REACHED`` of the robot whose piece of boundary is still there was not cleared
        from where it stands, and it and every viewpoint within ``BOUNDARY_DONE_RADIUS`` of it are
        left out from now on (explore_lite's blacklist of frontiers reached but not cleared)."""
        gc = self.cfg.guidance
        limit = gc.top_regions * gc.viewpoints_per_region
        pieces = boundary_pieces(self.floor, dist, piece=gc.region_size)  # the grid's work, once
        for _ in range(2):  # the second pass: the limit's nearest, once the reached are gone
            done = np.asarray(self.boundary_done, np.float64).reshape(-1, 2)
            bv = nearest_pieces(pieces, limit, exclude=(done, BOUNDARY_DONE_RADIUS))
            reached = np.hypot(bv[:, 0] - state[0], bv[:, 1] - state[1]) <= BOUNDARY_REACHED
            if not reached.any():
                break
            self.boundary_done += bv[reached, :2].tolist()
        return bv[~reached]

    def travel(self, state, x, y, dist=None) -> float:
        """The robot's travel distance to (x, y): over the floor grid's distances ``dist`` where
        given and finite there, else straight."""
        if dist is not None and self.floor.contains(np.array([[x, y]]))[0]:
            i, j = self.floor.cell(np.array([[x, y]]))[0]
            if np.isfinite(dist[i, j]):
                return float(dist[i, j])
        return math.hypot(x - state[0], y - state[1])

    def grid_links(self, state, vps, om, best, path, scores, dist):
        """Viewpoints scored by the shorter of their tree distance and their travel distance over
        the floor grid (``dist``, from the robot); returns (best viewpoint, guidance path, whether
        the path is the grid's)."""
        fm = self.floor
        ij = fm.cell(vps[:, :2])
        on = fm.contains(vps[:, :2])  # off the grid: unknown, no grid distance
        grid = graph.cost_benefit(om, np.where(on, dist[ij[:, 0], ij[:, 1]], np.inf),
                                  scale=self.cfg.guidance.distance_scale)
        k = int(np.argmax(grid))
        if grid[k] <= 0 or (best >= 0 and grid[k] <= scores[best]):
            return best, path, False  # the tree's path is as good (or nothing is reachable)
        cells = fm.path(dist, vps[k, :2])
        return k, [tuple(state[:2])] + [tuple(c) for c in cells] + [tuple(vps[k, :2])], True

    # ------------------------------------------------------------ checkpoints
    def state_dict(self):
        arrays = {} if self.floor is None else {"floor_grid": self.floor.grid, "floor_origin": self.floor.origin}
        meta = {"graph": {"odom": self.graph.odom, "edges": {str(k): v for k, v in self.graph.odom_edges.items()}},
                "rng": rng_state(self.rng), "boundary_done": self.boundary_done}
        return arrays, meta

    def load_state_dict(self, arrays, meta):
        self.graph.odom = [tuple(p) for p in meta["graph"]["odom"]]
        self.graph.odom_edges = {int(k): [tuple(e) for e in v] for k, v in meta["graph"]["edges"].items()}
        self.rng.bit_generator.state = meta["rng"]
        self.boundary_done = [list(map(float, p)) for p in meta.get("boundary_done", [])]
        if self.floor is not None and "floor_grid" in arrays:
            self.floor.set_grid(arrays["floor_grid"], arrays.get("floor_origin"))


def new_floor_grid(scene, cfg) -> FrontierMap:
    """The 5 cm floor grid built from the depth images, grown in 3.2 m chunks over what they
    reached (``scene`` is not consulted: the robot is not told the scene's extent)."""
    return FrontierMap(None, resolution=0.05, max_range=5.0, robot_radius=cfg.planner.robot_radius)


# Metres: a boundary viewpoint this close to the robot counts as reached (the planner's goal
# radius, 0.4 m, and the 10 cm Frontier allows); one within BOUNDARY_DONE_RADIUS of a reached
# one that stayed is the same piece of boundary (pieces shift as the map grows).
BOUNDARY_REACHED = 0.5
BOUNDARY_DONE_RADIUS = 1.0


def nearest_pieces(pieces, limit: int, exclude=None) -> np.ndarray:
    """(V <= limit, 3) of :func:`boundary_pieces`' rows, nearest by travel distance first,
    without those within ``exclude = (points (P, 2), radius)``."""
    vps = pieces
    if exclude is not None and len(exclude[0]) and len(vps):
        near = np.min(np.linalg.norm(vps[:, None, :2] - np.asarray(exclude[0])[None], axis=-1), 1)
        vps = vps[near > exclude[1]]
    return vps[np.argsort(vps[:, 3])][:limit, :3]


def boundary_pieces(fm: FrontierMap, dist, *, piece: float = 2.5) -> np.ndarray:
    """(N, 4) x, y, yaw and travel distance of one viewpoint per piece of the known space's
    boundary: per frontier cluster of the floor grid (known-free cells within 3 cells of unknown
    space, joined up to 7 cells apart, at least ``fm.min_cluster`` cells, cut by a ``piece``
    metre lattice) that ``dist`` (the travel distances from the robot) reaches, at the cell
    nearest the piece's mean, facing the unknown side; in no particular order."""
    from scipy import ndimage

    # Unknown space is the unknown cells left after closing the known ones over 2 cells: specks
    # between the subsampled rays (they fan out past a cell apart a few metres out) are no boundary.
    unknown = (fm.grid == UNKNOWN) & ~ndimage.binary_closing(fm.grid != UNKNOWN, np.ones((3, 3)), iterations=2,
                                                             border_value=1)
    beside = ndimage.binary_dilation(unknown, np.ones((3, 3)), iterations=3)  # within 3 cells (the closing's reach)
    mask = (fm.grid == FREE) & beside & np.isfinite(dist)
    # Clusters join cells up to 7 cells apart (the ends of neighbouring rays) into one.
    labels, n = ndimage.label(ndimage.binary_dilation(mask, np.ones((3, 3)), iterations=3), structure=np.ones((3, 3)))
    labels = np.where(mask, labels, 0)
    if n == 0:
        return np.zeros((0, 4))
    # The outward direction: the gradient of the unknown space's share over 9 x 9 cells.
    out_i, out_j = np.gradient(ndimage.uniform_filter(unknown.astype(np.float64), size=9))
    # A cluster is cut into pieces of one ``piece`` x ``piece`` metre lattice square each, so a
    # ring of boundary around the robot gives a viewpoint on every side, each facing outward.
    cells = np.argwhere(labels > 0)
    square = np.floor(fm.centres(cells) / piece).astype(np.int64)
    _, lab = np.unique(np.c_[labels[cells[:, 0], cells[:, 1]], square], axis=0, return_inverse=True)
    lab = lab.reshape(-1)
    n = int(lab.max()) + 1
    size = np.bincount(lab, minlength=n)
    mean = np.stack([np.bincount(lab, cells[:, k], n) for k in range(2)], 1) / np.maximum(size, 1)[:, None]
    d2 = np.sum((cells - mean[lab]) ** 2, 1)
    order = np.lexsort((d2, lab))  # by piece, nearest to its mean first
    first = order[np.searchsorted(lab[order], np.arange(n))]  # (n,) each piece's nearest cell
    gi, gj = (np.bincount(lab, g[cells[:, 0], cells[:, 1]], n) for g in (out_i, out_j))
    vps = []
    for k in np.flatnonzero(size >= fm.min_cluster):
        i, j = cells[first[k]]
        xy = fm.centres([i, j])
        vps.append((xy[0], xy[1], math.atan2(gj[k], gi[k]), dist[i, j]))
    return np.asarray(vps, np.float64).reshape(-1, 4)
