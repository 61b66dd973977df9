"""The planner's view of the world at one step: collision checks and view utility on the current map."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from rtguide_jax import info, parallel
from rtguide_jax.plan import collision, search
from rtguide_jax.types import camera_pose, capacity_bucket


class PlanningMap:
    """Built once per step from the map; every query of that step's plan goes through it.

    ``collides`` checks robot positions against a slab index of the Gaussians at the planner's
    check heights (with its column: the body's segment above each point) and against the obstacle
    points the bumper found (the map may not hold them: seen late, or never).
    """

    def __init__(self, gaussians, uncertainty, intr, cfg, planner=None, *, bumps=None, mesh=None):
        self.planner = cfg.planner if planner is None else planner
        self.cfg, self.intr, self.mesh = cfg, intr, mesh
        self.gaussians, self.uncertainty = gaussians, uncertainty
        p = self.planner
        self.index = collision.CollisionIndex.build(gaussians, p.robot_radius, p.radius_scale, ground_band=cfg.ground_band,
                                                    heights=p.check_heights, column=p.check_column,
                                                    footprint=p.footprint_reach)
        self.bumps = np.zeros((0, 2)) if bumps is None else np.asarray(bumps, np.float64).reshape(-1, 2)

    def escape(self, robot_radius: float | None = None) -> "PlanningMap":
        """The same map with the bare footprint (no radius inflation), and the planner's robot
        ``robot_radius`` wide (None: as it is): for a robot that sits inside the inflated map (an
        obstacle seen late) to get out."""
        tight = dataclasses.replace(self.planner, radius_scale=1.0,
                                    robot_radius=self.planner.robot_radius if robot_radius is None else robot_radius)
        return PlanningMap(self.gaussians, self.uncertainty, self.intr, self.cfg, tight, bumps=self.bumps,
                           mesh=self.mesh)

    def collides(self, pts) -> np.ndarray:
        """(M, 3) points -> (M,) bool, True where a robot centred there collides."""
        if self.mesh is None:
            hit = np.asarray(self.index.check(self._padded(pts)))[: len(pts)]
        else:
            hit = np.asarray(parallel.index_check(self.index, pts, mesh=self.mesh))
        if not len(self.bumps):
            return hit
        # A robot centre closer than its radius (+2 cm) to a bumped obstacle point collides, at every height.
        reach = self.planner.robot_radius + 0.02
        xy = np.asarray(pts, np.float64)[:, :2]
        d2 = np.min(np.sum((xy[:, None, :] - self.bumps[None]) ** 2, -1), axis=1)
        return hit | (d2 < reach * reach)

    def _padded(self, pts) -> np.ndarray:
        """(M, 3) points padded on the host to a power of two (>= the index's query floor) with
        points far outside the index at the first check height: the index's own padding and
        slicing of a device array run as eager ops, which compile once per distinct M (~70 ms each
        on a 2-core CPU, several per step); on the host every query of a step shares a shape."""
        pts = np.asarray(pts, np.float32).reshape(-1, 3)
        rows = capacity_bucket(len(pts), minimum=collision.QUERY_MIN_POINTS)
        if rows == len(pts):
            return pts
        far = np.asarray(self.index.origin).min(0)[:2] - 1e4
        pad = np.tile(np.array([far[0], far[1], self.planner.check_heights[0]], np.float32), (rows - len(pts), 1))
        return np.concatenate([pts, pad])

    def segment_free(self, a, b) -> np.ndarray:
        """(K, 2), (K, 2) -> (K,) bool: each straight segment a -> b sampled every 10 cm is free."""
        a, b = np.asarray(a, np.float64).reshape(-1, 2), np.asarray(b, np.float64).reshape(-1, 2)
        pts, owner = [], []
        for k in range(len(a)):
            n = max(2, int(np.linalg.norm(b[k] - a[k]) / 0.1) + 1)
            ts = np.linspace(0, 1, n)[:, None]
            states = np.c_[a[k] + ts * (b[k] - a[k]), np.zeros(n)][None]  # (1, n, 3) along it
            p = search.sample_points(states, self.planner.check_heights)
            pts.append(p)
            owner.append(np.full(len(p), k))
        if not pts:
            return np.ones(0, bool)
        pts, owner = np.concatenate(pts), np.concatenate(owner)
        hit = self.collides(pts)  # the index pads the query (one compiled shape)
        return ~np.bincount(owner, weights=hit, minlength=len(a)).astype(bool)

    def utility(self, states) -> np.ndarray:
        """(K, 3) robot states -> (K,) view utility xi (eq. 10) of the camera there."""
        states = np.asarray(states, np.float64)
        n = len(states)
        padded = np.concatenate([states, np.repeat(states[-1:], (-n) % 32, 0)])  # 32-multiples: few compiled shapes
        poses = camera_pose(padded[:, 0], padded[:, 1], padded[:, 2], self.cfg.camera.height_m)
        utility = info.view_utility if self.mesh is None else functools.partial(parallel.view_utility, mesh=self.mesh)
        xi = utility(self.gaussians, self.uncertainty.value, self.intr, poses, lambda_xi=self.cfg.guidance.lambda_xi,
                     ground_band=self.cfg.ground_band, occlusion=None)
        return np.asarray(xi)[:n]
