"""GT: a uniform survey of the free space, planned on the ground truth (the paper's GT knows the scene).

Lawnmower points 1.25 m apart where the robot fits, those reachable from the start over the true
free floor (a 5 cm grid of the cells where the robot's disc plus 5 cm fits), visited nearest first
by travel distance; the primitives follow the grid path to the current point (its furthest point
within ``frontier_horizon``), so a point behind a wall is reached through the door.  A point is
dropped when reached or after three failed plans towards it; when none is left the method has
finished (the run ends), and ``survey_done_at`` records the simulated time at which the last point went.
"""

from __future__ import annotations

import numpy as np

from rtguide_jax.baselines import FREE, OCCUPIED, FrontierMap
from rtguide_jax.policies.base import Decision, PolicyBase, along

SPACING = 1.25  # metres between survey points
FAILED_PLANS = 3  # failed plans in a row after which a point is dropped


class GTSurvey(PolicyBase):
    name = "gt"

    def __init__(self, cfg, scene, *, seed: int):
        self.cfg = cfg
        self.scene = scene
        self.points: list | None = None  # the survey points left, the current one first
        self.survey_done_at: float | None = None
        self._grid = None

    def decide(self, world, pmap) -> Decision:
        goal = self.next_goal(world)
        return Decision(goal, [], finished="survey complete" if goal is None else None)

    def next_goal(self, world):
        grid = self.grid()
        dist = grid.distances(world.state[:2])
        if self.points is None:
            self.points = self.lawnmower(grid, dist)
            self._nearest_first(grid, dist)
        # World.stuck counts the loop's failed plans in a row; a dropped point starts it afresh.
        while self.points and (np.linalg.norm(np.asarray(self.points[0]) - world.state[:2]) < 0.5
                               or world.stuck >= FAILED_PLANS):
            self.points.pop(0)
            world.stuck = 0
            self._nearest_first(grid, dist)
            if not self.points and self.survey_done_at is None:
                self.survey_done_at = world.sim_time
        if not self.points:
            return None
        return along(grid.path(dist, self.points[0]), self.points[0], self.cfg.guidance.frontier_horizon)

    def lawnmower(self, grid, dist) -> list:
        lo, hi = self.scene.bounds
        xs = np.arange(lo[0] + 0.75, hi[0], SPACING)
        ys = np.arange(lo[1] + 0.75, hi[1], SPACING)
        pts = np.asarray([(x, y) for i, x in enumerate(xs) for y in (ys if i % 2 == 0 else ys[::-1])])
        pts = pts[self.scene.is_free(pts, self.cfg.robot_radius + 0.1)]
        ij = grid.cell(pts)
        return list(pts[np.isfinite(dist[ij[:, 0], ij[:, 1]])])

    def _nearest_first(self, grid, dist):
        """Moves the survey point nearest by travel distance to the front (the next target)."""
        if len(self.points) > 1:
            ij = grid.cell(np.asarray(self.points))
            k = int(np.argmin(dist[ij[:, 0], ij[:, 1]]))
            self.points.insert(0, self.points.pop(k))

    def grid(self) -> FrontierMap:
        """The true free floor on a 5 cm grid (cells where the robot's disc plus 5 cm fits)."""
        if self._grid is None:
            fm = FrontierMap(self.scene.bounds, resolution=0.05, robot_radius=0.0)
            centres = fm.origin + (np.indices(fm.shape).reshape(2, -1).T + 0.5) * fm.res
            free = self.scene.is_free(centres, self.cfg.robot_radius + 0.05).reshape(fm.shape)
            fm.grid[...] = np.where(free, FREE, OCCUPIED)
            self._grid = fm
        return self._grid

    def summary(self) -> dict:
        return {"survey_done_at_s": self.survey_done_at}

    def state_dict(self):
        return {}, {"survey": None if self.points is None else [list(map(float, p)) for p in self.points],
                    "survey_done_at": self.survey_done_at}

    def load_state_dict(self, arrays, meta):
        self.points = None if meta.get("survey") is None else [np.asarray(p) for p in meta["survey"]]
        self.survey_done_at = meta.get("survey_done_at")
