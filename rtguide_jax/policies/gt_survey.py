"""GT: a survey planned on the ground truth, the upper reference of Table III (the paper's GT was
tele-operated to survey the scene uniformly; this one knows the scene exactly).

The views are chosen by greedy set cover: candidate views stand on a ``SPACING`` lattice of the
floor reachable from the start (the true free floor on a 5 cm grid, the cells where the robot's
disc plus 5 cm fits) facing ``YAWS`` directions; the surface samples are ``SAMPLES`` area-uniform
points of the scene's surfaces, and a view sees a sample when the sample is in its image at the
camera's field of view, in front of it and at the scene's depth there (:func:`sim.seen_from`, at
``VIEW_WIDTH`` x ``VIEW_HEIGHT``, within the sensor's range).  The samples no candidate sees are not
observable; the view that sees the most of those still unseen is taken until every observable sample
is seen.  The chosen views' positions are visited in a short order (nearest neighbour by travel
distance from the start, then 2-opt on the travel distances), each reached along the grid path with
the same primitive planner as every method; at a position the robot turns in place (towards the
nearest) until it has faced each of the position's chosen yaws.  A position is dropped when its yaws are done, after
``FAILED_PLANS`` failed plans in a row towards it, or when ``PATIENCE`` steps towards it have not
brought the robot ``PROGRESS`` metres nearer (in travel distance over the true floor) than it has been (a plan that moves one segment and
then fails, over and over, resets the failures every other step; the commitment rule of
``policies.commitment`` gives up a target the same way).  When none is left, ``survey_done_at`` records
the simulated time and the survey starts again in the reverse order (from where the robot is), so
the reference spends the same budget as every method: the paper's GT map is built from its
survey's data offline, trained for as long as it needs, and a second pass is the closed-loop
equivalent (more frames and iterations over every part of the scene).  ``passes`` counts the
passes begun; a scene with no reachable view ends the run at once ("nothing to survey").
"""

from __future__ import annotations

import math

import numpy as np

from rtguide_jax.baselines import FREE, OCCUPIED, FrontierMap
from rtguide_jax.policies.base import Decision, PolicyBase, along

SPACING = 0.5  # metres between candidate positions
YAWS = 8  # candidate headings per position
SAMPLES = 3000  # surface samples the views must cover
VIEW_WIDTH, VIEW_HEIGHT = 80, 60  # the visibility renders (the camera's field of view)
FAILED_PLANS = 3  # failed plans in a row after which a position is dropped
REACHED = 0.5  # metres: a position this near is reached
FACED = math.radians(30.0)  # a chosen yaw this near the heading is faced
TURN_STEPS = 10  # steps of turning at a stop after which its yaws left are given up (more than a full turn)
PATIENCE = 10  # steps towards a stop without PROGRESS after which it is dropped (CommitmentConfig's values)
PROGRESS = 0.3  # metres nearer than the nearest the robot has been to the stop

_VISIBILITY: dict = {}  # (scene name, settings) -> (candidate views, visibility matrix): one per process


def greedy_cover(seen: np.ndarray) -> list[int]:
    """Rows of the (views, samples) bool matrix ``seen`` that together see every sample some row
    sees: each time the row seeing the most of the samples still unseen (the lowest index on ties)."""
    left = seen.any(axis=0)
    chosen = []
    while left.any():
        gain = (seen & left).sum(axis=1)
        k = int(np.argmax(gain))
        chosen.append(k)
        left &= ~seen[k]
    return chosen


def tour(dist: np.ndarray) -> list[int]:
    """An open tour of the points 1..n-1 from point 0 under the (n, n) travel distances ``dist``:
    nearest neighbour, then 2-opt until no reversal shortens it.  Returns the visiting order of
    1..n-1 (point 0 is the start, not visited)."""
    n = len(dist)
    order, left = [0], set(range(1, n))
    while left:
        nxt = min(left, key=lambda j: (dist[order[-1], j], j))
        order.append(nxt)
        left.remove(nxt)
    improved = True
    while improved:
        improved = False
        for i in range(1, n - 1):
            for j in range(i + 1, n):
                a, b = order[i - 1], order[i]
                c = order[j]
                d = order[j + 1] if j + 1 < n else None
                before = dist[a, b] + (dist[c, d] if d is not None else 0.0)
                after = dist[a, c] + (dist[b, d] if d is not None else 0.0)
                if after < before - 1e-9:
                    order[i:j + 1] = order[i:j + 1][::-1]
                    improved = True
    return order[1:]


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class GTSurvey(PolicyBase):
    name = "gt"

    def __init__(self, cfg, scene, *, seed: int):
        self.cfg = cfg
        self.scene = scene
        self.stops: list | None = None  # [(x, y, [yaws left])], the current one first
        self.plan: list = []  # the survey's stops in tour order, as planned
        self.passes = 0  # passes of the survey begun
        self.arrived = False  # at the current stop, turning to its yaws
        self.turns = 0  # steps turned at the current stop
        self.nearest = math.inf  # the nearest the robot has been to the current stop (metres)
        self.idle = 0  # steps towards the current stop since it last came PROGRESS nearer
        self.survey_done_at: float | None = None
        self._grid = None

    # -- the plan -------------------------------------------------------------------------
    def candidates(self, grid, dist) -> np.ndarray:
        """(m, 3) candidate views (x, y, yaw): lattice positions reachable over the true floor."""
        lo, hi = self.scene.bounds
        xs = np.arange(lo[0] + SPACING / 2, hi[0], SPACING)
        ys = np.arange(lo[1] + SPACING / 2, hi[1], SPACING)
        pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
        pts = pts[np.asarray(self.scene.is_free(pts, self.cfg.robot_radius + 0.1), bool)]
        ij = grid.cell(pts)
        pts = pts[np.isfinite(dist[ij[:, 0], ij[:, 1]])]
        yaws = 2 * np.pi * np.arange(YAWS) / YAWS
        return np.asarray([(x, y, w) for x, y in pts for w in yaws], np.float64).reshape(-1, 3)

    def visibility(self, views: np.ndarray) -> np.ndarray:
        """(views, SAMPLES) bool: which surface samples each view sees (cached per scene and views)."""
        from rtguide_jax import sim
        from rtguide_jax.types import Intrinsics, Pose, camera_pose

        key = (getattr(self.scene, "name", id(self.scene)), views.tobytes(), self.cfg.camera.hfov,
               self.cfg.camera.height_m)
        if key not in _VISIBILITY:
            intr = Intrinsics.from_fov(VIEW_WIDTH, VIEW_HEIGHT, self.cfg.camera.hfov)
            pts = np.asarray(self.scene.surface_samples(SAMPLES, seed=0), np.float64)
            rows = []
            for x, y, w in views:
                pose = camera_pose(x, y, w, self.cfg.camera.height_m)
                rows.append(sim.seen_from(self.scene, intr, Pose(pose.R, pose.t), pts))
            _VISIBILITY.clear()
            _VISIBILITY[key] = np.asarray(rows, bool).reshape(len(views), len(pts))
        return _VISIBILITY[key]

    def plan_survey(self, world) -> list:
        """The stops: the greedy cover's views grouped by position, in tour order."""
        grid = self.grid()
        start = world.state[:2]
        dist0 = grid.distances(start)
        views = self.candidates(grid, dist0)
        if not len(views):
            return []
        chosen = views[greedy_cover(self.visibility(views))]
        positions = np.unique(chosen[:, :2], axis=0)
        pts = np.vstack([start[None], positions])
        d = np.zeros((len(pts), len(pts)))
        for i, p in enumerate(pts):
            field = grid.distances(p)
            ij = grid.cell(pts)
            d[i] = field[ij[:, 0], ij[:, 1]]
        d = np.where(np.isfinite(d), d, 1e6)
        d = np.minimum(d, d.T)
        stops = []
        for k in tour(d):
            p = positions[k - 1]
            yaws = chosen[np.all(chosen[:, :2] == p, axis=1), 2]
            stops.append((float(p[0]), float(p[1]), [float(w) for w in yaws]))
        return stops

    # -- the loop's questions ---------------------------------------------------------------
    def decide(self, world, pmap) -> Decision:
        if self.stops is None:
            self.plan = self.plan_survey(world)
            self.stops = [(x, y, list(ws)) for x, y, ws in self.plan]
            self.passes = 1
        if not self.plan:
            return Decision(None, [], finished="nothing to survey")
        for _ in range(2):  # this pass's next stop, or the next pass's first
            if not self.stops:  # a pass is done: the next one in the reverse order
                if self.survey_done_at is None:
                    self.survey_done_at = world.sim_time
                order = self.plan if self.passes % 2 == 0 else self.plan[::-1]
                self.stops = [(x, y, list(ws)) for x, y, ws in order]
                self.passes += 1
            decision = self.next_stop(world)
            if decision is not None:
                return decision
        return Decision(None, [], look_around=True)

    def next_stop(self, world) -> Decision | None:
        """The step towards (or at) the current stop; None when the pass has no stop left."""
        while self.stops:
            x, y, yaws = self.stops[0]
            if np.linalg.norm(np.array([x, y]) - world.state[:2]) < REACHED:
                self.arrived = True
            if self.arrived:  # turn in place until every yaw of the stop has been faced
                yaws[:] = [w for w in yaws if abs(float(wrap(w - world.state[2]))) > FACED]
                if yaws and self.turns < TURN_STEPS:
                    self.turns += 1
                    nearest = min(yaws, key=lambda w: abs(float(wrap(w - world.state[2]))))
                    return Decision(None, [], look_around=True, turn=1 if wrap(nearest - world.state[2]) >= 0 else -1)
            if self.arrived or world.stuck >= FAILED_PLANS:
                self._next(world)
                continue
            grid = self.grid()
            dist = grid.distances(world.state[:2])
            gap = float(dist[tuple(grid.cell((x, y)))])  # progress in travel distance over the true floor
            if gap < self.nearest - PROGRESS:
                self.nearest, self.idle = gap, 0
            else:
                self.idle += 1
            if self.idle > PATIENCE:
                self._next(world)
                continue
            goal = along(grid.path(dist, (x, y)), (x, y), self.cfg.guidance.frontier_horizon)
            return Decision(goal, [tuple(world.state[:2]), (x, y)])
        return None

    def _next(self, world) -> None:
        """The current stop is done or given up: on to the next, with a clean count."""
        self.stops.pop(0)
        self.arrived, self.turns, self.nearest, self.idle = False, 0, math.inf, 0
        world.stuck = 0

    def grid(self) -> FrontierMap:
        """The true free floor on a 5 cm grid (cells where the robot's disc plus 5 cm fits)."""
        if self._grid is None:
            fm = FrontierMap(self.scene.bounds, resolution=0.05, robot_radius=0.0)
            centres = fm.centres(np.indices(fm.shape).reshape(2, -1).T)
            free = self.scene.is_free(centres, self.cfg.robot_radius + 0.05).reshape(fm.shape)
            fm.grid[...] = np.where(free, FREE, OCCUPIED)
            self._grid = fm
        return self._grid

    def summary(self) -> dict:
        return {"survey_done_at_s": self.survey_done_at, "survey_passes": self.passes,
                "survey_views": int(sum(len(ws) for _, _, ws in self.plan))}

    def state_dict(self):
        return {}, {"survey_stops": self.stops, "survey_plan": self.plan, "survey_passes": self.passes,
                    "survey_arrived": self.arrived, "survey_turns": self.turns, "survey_done_at": self.survey_done_at,
                    "survey_nearest": None if math.isinf(self.nearest) else self.nearest, "survey_idle": self.idle}

    def load_state_dict(self, arrays, meta):
        stops = meta.get("survey_stops")
        self.stops = None if stops is None else [(float(x), float(y), [float(w) for w in ws]) for x, y, ws in stops]
        self.plan = [(float(x), float(y), [float(w) for w in ws]) for x, y, ws in meta.get("survey_plan", [])]
        self.passes = int(meta.get("survey_passes", 0))
        self.arrived = bool(meta.get("survey_arrived", False))
        self.turns = int(meta.get("survey_turns", 0))
        self.survey_done_at = meta.get("survey_done_at")
        nearest = meta.get("survey_nearest")
        self.nearest = math.inf if nearest is None else float(nearest)
        self.idle = int(meta.get("survey_idle", 0))
