"""The topological guidance tree (paper Sec. IV-B, high level) and Dijkstra.

Odometry nodes are added along the travelled path when none lies within ``spacing``, joined to
their nearest odometry nodes.  Each planning iteration samples viewpoints around high-Omega
regions, at the shortest distance that fits the region in the field of view, facing its
centroid, joined to the nearest odometry node by a collision-free segment.  Dijkstra from the
robot's node gives the distance d to every viewpoint; the cost-benefit Omega / e^(d / scale)
picks the guidance path.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np


def dijkstra(n_nodes: int, edges: dict, source: int) -> tuple[np.ndarray, np.ndarray]:
    """Shortest distances and predecessors from ``source``; edges: {u: [(v, w), ...]}."""
    dist = np.full(n_nodes, np.inf)
    prev = np.full(n_nodes, -1, np.int64)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        for v, w in edges.get(u, ()):
            nd = d + w
            if nd < dist[v]:
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, v))
    return dist, prev


def path_to(prev: np.ndarray, target: int) -> list[int]:
    out = []
    while target >= 0:
        out.append(int(target))
        target = int(prev[target])
    return out[::-1]


def cost_benefit(omega, distance, *, scale: float = 1.0):
    """Omega / e^(d / scale) (paper, after topo2020indoor); unreachable (inf) scores 0."""
    omega = np.asarray(omega, np.float64)
    distance = np.asarray(distance, np.float64)
    return np.where(np.isfinite(distance), omega * np.exp(-distance / scale), 0.0)


def views_taken(viewpoints, poses, *, radius: float, yaw: float) -> np.ndarray:
    """(V,) bool: which viewpoints (V, 3) (x, y, yaw) lie within ``radius`` metres and ``yaw``
    radians of heading of one of the ``poses`` (P, 3) the robot took a frame from: their image
    is, up to that overlap, one the map already has."""
    vps = np.asarray(viewpoints, np.float64).reshape(-1, 3)
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    if not len(vps) or not len(poses):
        return np.zeros(len(vps), bool)
    near = np.hypot(vps[:, None, 0] - poses[None, :, 0], vps[:, None, 1] - poses[None, :, 1]) <= radius
    turn = np.abs(np.angle(np.exp(1j * (vps[:, None, 2] - poses[None, :, 2])))) <= yaw
    return np.any(near & turn, axis=1)


def viewing_distance(size: float, hfov: float, vfov: float) -> float:
    """Shortest distance from a cube's centre to a camera that fits the cube in its field of view."""
    return 0.5 * size / math.tan(0.5 * min(hfov, vfov)) + 0.5 * size


@dataclass
class GuidanceGraph:
    """Odometry nodes (persistent) and viewpoint nodes (resampled every planning iteration)."""

    spacing: float = 0.5
    neighbours: int = 3
    odom: list = field(default_factory=list)  # [(x, y)]
    odom_edges: dict = field(default_factory=dict)

    def add_odometry(self, xy, segment_free=None) -> int:
        """Adds a node at ``xy`` unless one lies within ``spacing``; returns the nearest node's index."""
        xy = (float(xy[0]), float(xy[1]))
        if self.odom:
            d = np.linalg.norm(np.asarray(self.odom) - xy, axis=1)
            if d.min() < self.spacing:
                return int(d.argmin())
        idx = len(self.odom)
        self.odom.append(xy)
        self.odom_edges.setdefault(idx, [])
        if idx > 0:
            d = np.linalg.norm(np.asarray(self.odom[:-1]) - xy, axis=1)
            near = np.argsort(d)[: self.neighbours]
            ok = _free(segment_free, np.asarray(self.odom)[near], np.repeat([xy], len(near), 0))
            for j in near[ok]:
                self.odom_edges[idx].append((int(j), float(d[j])))
                self.odom_edges.setdefault(int(j), []).append((idx, float(d[j])))
        return idx

    def nearest_odometry(self, xy) -> int:
        return int(np.linalg.norm(np.asarray(self.odom) - np.asarray(xy)[:2], axis=1).argmin())

    def plan(self, robot_xy, viewpoints, omegas, segment_free=None, *, scale: float = 1.0):
        """Best viewpoint by cost-benefit and the guidance path to it.

        Args:
          viewpoints: (V, 3) candidate (x, y, yaw); omegas: (V,) their region's Omega.
          segment_free: callable(a (K, 2), b (K, 2)) -> (K,) bool, whether each segment a -> b is
            free, for viewpoint-to-odometry links (all candidate links are checked in one call).
        Returns: (index of the viewpoint or -1, path as a list of (x, y), scores (V,)).
        """
        n_odom = len(self.odom)
        edges = {k: list(v) for k, v in self.odom_edges.items()}
        start = self.nearest_odometry(robot_xy)
        vps = np.asarray(viewpoints, np.float64).reshape(-1, 3)
        odom = np.asarray(self.odom, np.float64).reshape(-1, 2)
        d = np.linalg.norm(odom[None] - vps[:, None, :2], axis=-1)  # (V, O)
        near = np.argsort(d, axis=1)[:, : self.neighbours]  # (V, k)
        ok = _free(segment_free, odom[near.reshape(-1)], np.repeat(vps[:, :2], near.shape[1], 0)).reshape(near.shape)
        for i in range(len(vps)):
            for j, free in zip(near[i], ok[i]):
                if free:  # the nearest odometry node with a free link
                    edges.setdefault(int(j), []).append((n_odom + i, float(d[i, j])))
                    break
        n = n_odom + len(viewpoints)
        dist, prev = dijkstra(n, edges, start)
        scores = cost_benefit(omegas, dist[n_odom:], scale=scale)
        if len(scores) == 0 or not np.any(scores > 0):
            return -1, [], scores
        best = int(np.argmax(scores))
        nodes = path_to(prev, n_odom + best)
        pts = [self.odom[k] if k < n_odom else tuple(np.asarray(viewpoints)[k - n_odom][:2]) for k in nodes]
        return best, [tuple(robot_xy[:2])] + pts, scores


def _free(segment_free, a, b) -> np.ndarray:
    """(K,) bool: segment_free on the K segments a -> b in one call (all free without a check)."""
    if segment_free is None or len(a) == 0:
        return np.ones(len(a), bool)
    return np.asarray(segment_free(np.asarray(a, np.float64), np.asarray(b, np.float64)), bool).reshape(len(a))


def sample_viewpoints(centroids, omegas, counts, intr, *, size: float, n_per_region: int = 8, top_regions: int = 4,
                      rng=None, camera_height: float = 0.5, min_fraction: float = 1.0, return_regions: bool = False):
    """Viewpoints (x, y, yaw) around the top-Omega regions' centroids, facing them.

    The paper puts them at the shortest distance R that fits the region in the field of view
    (``min_fraction`` = 1: on that circle).  ``min_fraction`` < 1 draws each distance uniformly
    in [min_fraction R, R]: closer viewpoints inside the region itself (e.g. a region that
    straddles two rooms, whose circle at R lies in one room and behind walls on the other side).
    Not measured as a default.  ``return_regions``: also return each viewpoint's region index.
    """
    rng = rng or np.random.default_rng(0)
    omegas = np.asarray(omegas)
    order = [int(k) for k in np.argsort(-omegas) if omegas[k] > 0 and np.asarray(counts)[k] > 0][:top_regions]
    hfov = 2 * math.atan(0.5 * intr.width / intr.fx)
    vfov = 2 * math.atan(0.5 * intr.height / intr.fy)
    far = viewing_distance(size, hfov, vfov)
    vps, om, rid = [], [], []
    for k in order:
        c = np.asarray(centroids)[k]
        angles = rng.uniform(0, 2 * math.pi, n_per_region)
        radii = far * (rng.uniform(min_fraction, 1.0, n_per_region) if min_fraction < 1.0 else np.ones(n_per_region))
        for a, radius in zip(angles, radii):
            x, y = c[0] + radius * math.cos(a), c[1] + radius * math.sin(a)
            vps.append((x, y, math.atan2(c[1] - y, c[0] - x)))
            om.append(float(omegas[k]))
            rid.append(k)
    vps, om = np.asarray(vps, np.float64).reshape(-1, 3), np.asarray(om)
    return (vps, om, np.asarray(rid, np.int64)) if return_regions else (vps, om)
