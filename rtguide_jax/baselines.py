"""Baselines of the closed-loop experiment (paper Sec. V-C).

``FrontierMap``: a 5 cm occupancy grid of the floor (the obstacle band of a voxel map projected
to 2-D, as ground robots use), built by casting a subsample of each depth image's rays;
frontier cells are known-free cells next to unknown ones, clustered by connectivity, with their
travel distance on the grid (breadth-first search over free cells).
"""

from __future__ import annotations

from collections import deque

import numpy as np

UNKNOWN, FREE, OCCUPIED = 0, 1, 2


class FrontierMap:
    def __init__(self, bounds, *, resolution: float = 0.05, max_range: float = 5.0, band=(0.1, 2.0),
                 ray_stride: int = 4, min_cluster: int = 8):
        lo, hi = bounds
        self.origin = np.asarray(lo[:2], np.float64)
        self.res = float(resolution)
        self.shape = tuple(int(x) for x in np.ceil((np.asarray(hi[:2]) - self.origin) / self.res) + 1)
        self.grid = np.zeros(self.shape, np.uint8)
        self.max_range = max_range
        self.band = band
        self.stride = ray_stride
        self.min_cluster = min_cluster

    def cell(self, xy):
        ij = np.floor((np.asarray(xy, np.float64) - self.origin) / self.res).astype(int)
        return np.clip(ij, 0, np.array(self.shape) - 1)

    def integrate(self, depth, pose, intr):
        """Marks cells along each (subsampled) ray free, and its end occupied if in the obstacle band."""
        s = self.stride
        ii, jj = np.mgrid[s // 2 : intr.height : s, s // 2 : intr.width : s]
        d = depth[ii, jj]
        valid = d > 0
        d = np.where(valid, d, self.max_range)  # no return: free up to the range
        cam = np.stack([(jj + 0.5 - intr.cx) / intr.fx * d, (ii + 0.5 - intr.cy) / intr.fy * d, d], -1).reshape(-1, 3)
        R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
        end = cam @ R.T + t
        hit = valid.reshape(-1) & (end[:, 2] > self.band[0]) & (end[:, 2] < self.band[1])
        start = self.cell(t[:2])
        stop = self.cell(end[:, :2])
        n = int(np.max(np.abs(stop - start).max(1), initial=1)) + 1
        f = np.linspace(0.0, 1.0, n)[None, :, None]
        cells = np.round(start[None, None, :] + f * (stop - start)[:, None, :]).astype(int)  # (R, n, 2)
        # Free along the ray, excluding its last cell when that cell holds the obstacle.
        last = np.zeros(cells.shape[:2], bool)
        last[:, -1] = hit
        free_cells = cells[~last]
        known_occ = self.grid[free_cells[:, 0], free_cells[:, 1]] == OCCUPIED
        self.grid[free_cells[~known_occ, 0], free_cells[~known_occ, 1]] = FREE
        occ = stop[hit]
        self.grid[occ[:, 0], occ[:, 1]] = OCCUPIED

    def frontier_mask(self):
        free = self.grid == FREE
        unknown = self.grid == UNKNOWN
        nb = np.zeros_like(unknown)
        nb[1:] |= unknown[:-1]; nb[:-1] |= unknown[1:]; nb[:, 1:] |= unknown[:, :-1]; nb[:, :-1] |= unknown[:, 1:]
        return free & nb

    def distances(self, xy):
        """Breadth-first travel distance (metres) over free cells from ``xy``; inf where unreachable."""
        start = tuple(self.cell(xy))
        dist = np.full(self.shape, np.inf)
        passable = self.grid == FREE
        passable[start] = True
        dist[start] = 0.0
        q = deque([start])
        while q:
            i, j = q.popleft()
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                a, b = i + di, j + dj
                if 0 <= a < self.shape[0] and 0 <= b < self.shape[1] and passable[a, b] and dist[a, b] == np.inf:
                    dist[a, b] = dist[i, j] + self.res
                    q.append((a, b))
        return dist

    def clusters(self, robot_xy):
        """Frontier clusters: [{centroid (x, y), size, distance}], reachable ones, nearest first."""
        from scipy import ndimage

        mask = self.frontier_mask()
        labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
        if n == 0:
            return []
        dist = self.distances(robot_xy)
        out = []
        for k in range(1, n + 1):
            cells = np.argwhere(labels == k)
            if len(cells) < self.min_cluster:
                continue
            dd = dist[cells[:, 0], cells[:, 1]]
            if not np.isfinite(dd).any():
                continue
            mean = cells.mean(0)
            pick = cells[np.argmin(np.where(np.isfinite(dd), np.linalg.norm(cells - mean, axis=1), np.inf))]
            out.append({"centroid": tuple(self.origin + (pick + 0.5) * self.res), "size": int(len(cells)),
                        "distance": float(np.nanmin(np.where(np.isfinite(dd), dd, np.nan)))})
        return sorted(out, key=lambda c: c["distance"])
