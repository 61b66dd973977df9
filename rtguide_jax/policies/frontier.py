"""Frontier exploration (Yamauchi): the nearest frontier cluster by travel distance.

The policy keeps a 5 cm occupancy grid of the floor (:class:`rtguide_jax.baselines.FrontierMap`)
from the depth images; frontiers are known-free cells next to unknown ones, clustered (a cluster
wider than ``PIECE`` cut into pieces); the primitives follow the grid path to the chosen cluster
(its furthest point within the guidance's ``frontier_horizon``).  A frontier reached but not
cleared (unknown cells the camera cannot see from there), or one towards which
``MAX_FAILED_PLANS`` plans in a row failed, is blacklisted (as explore_lite does) and never
chosen again.  When no reachable frontier is left, the robot turns in
place to look around; after a full turn with none, the method has finished: the run ends and
records when.
"""

from __future__ import annotations

import numpy as np

from rtguide_jax.baselines import FrontierMap
from rtguide_jax.policies.base import Decision, PolicyBase, along_free


# The occupancy grid's ranges: ROS costmap_2d's defaults (explore_lite explores on such a costmap):
# rays clear cells up to 3 m, returns within 2.5 m mark obstacles.  With the camera's full 5 m the
# grid of a small apartment is known from its middle, and the method ends without entering rooms.
RAYTRACE_RANGE = 3.0
OBSTACLE_RANGE = 2.5
MAX_FAILED_PLANS = 2
# Steps of turning in place (a full turn at the planner's top turn rate) before the method gives
# up on finding a frontier: it looks around first, as at its start.
LOOK_AROUND_STEPS = 7  # failed plans in a row towards one frontier before it is blacklisted
BLACKLIST_RADIUS = 0.5  # metres: a cluster whose centroid is this close to a blacklisted one is left out
# Metres: a frontier cluster spanning more than this is cut into lattice squares of this size
# (``FrontierMap.clusters(piece=)``), each a goal of its own, as RT-GuIDE's boundary viewpoints
# are: in open space the frontier is one ring around the robot, whose single centroid lies near
# the robot and, once reached and blacklisted, would take the whole ring with it.
PIECE = 2.5


# Metres within which a frontier cluster of this step counts as the committed target of the last
# (frontiers shift as the map grows) for a method that commits (``Frontier.commits``).
COMMIT_RADIUS = 1.0
COMMIT_STEPS = 15  # steps after which a committed method scores its candidates afresh all the same


class Frontier(PolicyBase):
    name = "frontier"
    # Whether a chosen target is kept until it is reached, cleared or blacklisted (FisherRF's and
    # the Ensemble's loop: pick the next best view, travel to it, pick again), rather than chosen
    # afresh every step.  Classic frontier exploration picks the nearest cluster every step (its
    # choice changes only when the frontiers do).
    commits = False

    def __init__(self, cfg, scene, *, seed: int):
        self.cfg = cfg
        self.floor = FrontierMap(scene.bounds, resolution=0.05, max_range=RAYTRACE_RANGE,
                                 obstacle_range=OBSTACLE_RANGE, robot_radius=cfg.planner.robot_radius)
        self.done: list = []  # blacklisted frontier targets (x, y): reached but not cleared, or unreachable
        self.target: tuple | None = None  # the cluster centroid of the current goal
        self.failed = 0  # failed plans in a row towards it
        self.looked = 0  # steps turned in place in a row for want of a frontier
        self.held = 0  # steps the current target has been kept without scoring (``commits``)

    def observe(self, world, depth, pose) -> None:
        self.floor.integrate(np.asarray(depth), pose, world.intr)

    def clusters(self, world):
        """Reachable frontier clusters, nearest first, without the reached ones; and the distance field."""
        dist = self.floor.distances(world.state[:2])
        clusters = self.floor.clusters(world.state[:2], dist, piece=PIECE)
        done = np.asarray(self.done, np.float64).reshape(-1, 2)
        clusters = [c for c in clusters if not len(done) or
                    np.min(np.linalg.norm(done - np.asarray(c["centroid"]), axis=1)) > BLACKLIST_RADIUS]
        return clusters, dist

    def score(self, world, clusters) -> np.ndarray:
        """Higher is better: nearest first by travel distance (classic frontier exploration)."""
        return -np.asarray([c["distance"] for c in clusters])

    def decide(self, world, pmap) -> Decision:
        clusters, dist = self.clusters(world)
        if not clusters:
            self.target = None
            if self.looked < LOOK_AROUND_STEPS:
                self.looked += 1
                return Decision(None, [], look_around=True)
            return Decision(None, [], finished="no reachable frontier left")
        self.looked = 0
        kept = self.committed(clusters)
        pick = kept if kept is not None else clusters[int(np.argmax(self.score(world, clusters)))]
        target = tuple(float(v) for v in pick["centroid"])
        if kept is not None:  # the same frontier, moved: the count of failed plans goes on
            self.target, self.held = target, self.held + 1
        else:
            if target != self.target:
                self.target, self.failed = target, 0
            self.held = 0
        path = self.floor.path(dist, target)
        goal = along_free(path, target, self.cfg.guidance.frontier_horizon, pmap)
        return Decision(goal, [tuple(world.state[:2])] + [tuple(p) for p in path])

    def committed(self, clusters):
        """The cluster that continues the current target (its centroid within ``COMMIT_RADIUS``),
        for a method that commits; None when it does not, has no target, or the target is gone."""
        if not self.commits or self.target is None or self.held >= COMMIT_STEPS:
            return None
        d = [float(np.linalg.norm(np.asarray(c["centroid"]) - np.asarray(self.target))) for c in clusters]
        k = int(np.argmin(d))
        return clusters[k] if d[k] <= COMMIT_RADIUS else None

    def no_plan(self, world, decision) -> None:
        goal = decision.goal
        if goal is None:
            return
        self.failed += 1
        reached = np.linalg.norm(np.asarray(goal)[:2] - world.state[:2]) <= self.cfg.planner.goal_radius + 0.1
        if reached:  # the goal is where the robot stands and the frontier is still there: not cleared
            self.done.append([float(goal[0]), float(goal[1])])
        if (reached or self.failed >= MAX_FAILED_PLANS) and self.target is not None:
            self.done.append(list(self.target))
            self.target, self.failed = None, 0

    def after_step(self, world) -> None:
        if world.stuck == 0:  # the step executed a plan
            self.failed = 0

    def state_dict(self):
        return {"frontier_grid": self.floor.grid}, {"frontier_done": self.done, "frontier_target": self.target,
                                                    "frontier_failed": self.failed, "frontier_looked": self.looked,
                                                    "frontier_held": self.held}

    def load_state_dict(self, arrays, meta):
        self.floor.grid = np.array(arrays["frontier_grid"])
        self.done = [list(p) for p in meta.get("frontier_done", [])]
        target = meta.get("frontier_target")
        self.target = None if target is None else tuple(target)
        self.failed = int(meta.get("frontier_failed", 0))
        self.looked = int(meta.get("frontier_looked", 0))
        self.held = int(meta.get("frontier_held", 0))
