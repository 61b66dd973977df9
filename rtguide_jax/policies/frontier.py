"""Frontier exploration (Yamauchi): the nearest frontier cluster by travel distance.

The policy keeps a 5 cm occupancy grid of the floor (:class:`rtguide_jax.baselines.FrontierMap`)
from the depth images; frontiers are known-free cells next to unknown ones, clustered; the
primitives follow the grid path to the chosen cluster (its furthest point within the guidance's
``frontier_horizon``).  A frontier reached but not cleared (unknown cells the camera cannot see
from there) is left out from then on, as frontier explorers blacklist them.
"""

from __future__ import annotations

import numpy as np

from rtguide_jax.policies.base import Decision, PolicyBase, along
from rtguide_jax.policies.rtguide import new_floor_grid


class Frontier(PolicyBase):
    name = "frontier"

    def __init__(self, cfg, scene, *, seed: int):
        self.cfg = cfg
        self.floor = new_floor_grid(scene, cfg)
        self.done: list = []  # frontier targets reached (no longer goals)

    def observe(self, world, depth, pose) -> None:
        self.floor.integrate(np.asarray(depth), pose, world.intr)

    def clusters(self, world):
        """Reachable frontier clusters, nearest first, without the reached ones; and the distance field."""
        dist = self.floor.distances(world.state[:2])
        clusters = self.floor.clusters(world.state[:2], dist)
        done = np.asarray(self.done, np.float64).reshape(-1, 2)
        clusters = [c for c in clusters
                    if not len(done) or np.min(np.linalg.norm(done - np.asarray(c["centroid"]), axis=1)) > 0.5]
        return clusters, dist

    def score(self, world, clusters) -> np.ndarray:
        """Higher is better: nearest first by travel distance (classic frontier exploration)."""
        return -np.asarray([c["distance"] for c in clusters])

    def decide(self, world, pmap) -> Decision:
        clusters, dist = self.clusters(world)
        if not clusters:
            return Decision(None, [])
        target = clusters[int(np.argmax(self.score(world, clusters)))]["centroid"]
        goal = along(self.floor.path(dist, target), target, self.cfg.guidance.frontier_horizon)
        return Decision(goal, [])

    def no_plan(self, world, decision) -> None:
        goal = decision.goal
        if goal is not None and np.linalg.norm(np.asarray(goal)[:2] - world.state[:2]) <= self.cfg.planner.goal_radius + 0.1:
            self.done.append([float(goal[0]), float(goal[1])])

    def state_dict(self):
        return {"frontier_grid": self.floor.grid}, {"frontier_done": self.done}

    def load_state_dict(self, arrays, meta):
        self.floor.grid = np.array(arrays["frontier_grid"])
        self.done = [list(p) for p in meta.get("frontier_done", [])]
