"""Baselines of the closed-loop experiment (paper Sec. V-C).

``FrontierMap``: a 5 cm occupancy grid of the floor (the obstacle band of a voxel map projected
to 2-D, as ground robots use), built by casting a subsample of each depth image's rays;
frontier cells are known-free cells next to unknown ones, clustered by connectivity, with their
travel distance on the grid (8-connected shortest paths over free cells, occupied cells
inflated by the robot's radius) and the grid path there, which the motion primitives follow.

The grid covers either a given box (``bounds``) or, with ``bounds=None``, what the depth images
have reached: it starts empty and grows in whole chunks of ``chunk`` x ``chunk`` cells, aligned to
a world lattice of chunk-sized squares, so that every cell keeps its world position and the
grid's cost per step (Dijkstra, clusters) follows the mapped area, not the scene's extent.
"""

from __future__ import annotations

import math

import numpy as np

UNKNOWN, FREE, OCCUPIED = 0, 1, 2
_STEPS = ((1, 0), (0, 1), (1, 1), (1, -1), (-1, 0), (0, -1), (-1, -1), (-1, 1))  # 8-neighbourhood


class FrontierMap:
    def __init__(self, bounds, *, resolution: float = 0.05, max_range: float = 5.0, band=(0.1, 2.0),
                 ray_stride: int = 4, min_cluster: int = 8, robot_radius: float = 0.0, column_stride: int = 1,
                 obstacle_range: float | None = None, chunk: int = 64, margin: float = 1.0):
        self.res = float(resolution)
        self.growing = bounds is None
        self.chunk = int(chunk)  # cells per side of a growth chunk (growing grid only)
        self.margin = float(margin)  # metres of unknown cells kept around what the rays reached (growing grid)
        if self.growing:
            self.origin = np.zeros(2)
            self.shape = (0, 0)
        else:
            lo, hi = bounds
            self.origin = np.asarray(lo[:2], np.float64)
            self.shape = tuple(int(x) for x in np.ceil((np.asarray(hi[:2]) - self.origin) / self.res) + 1)
        self.grid = np.zeros(self.shape, np.uint8)
        self.max_range = max_range  # metres along a ray marked free (ROS costmap_2d's raytrace_range)
        # Metres within which a return marks its cell occupied (costmap_2d's obstacle_range); None: max_range.
        self.obstacle_range = max_range if obstacle_range is None else float(obstacle_range)
        self.band = band
        self.stride = ray_stride  # image rows between cast rays
        self.column_stride = column_stride  # image columns between cast rays (1: every column, so
        # neighbouring rays stay within a cell of each other out to ~5 m at 160 px and 90 degrees)
        self.min_cluster = min_cluster
        self.robot_radius = float(robot_radius)  # occupied cells are inflated by it for travel

    def cell(self, xy):
        ij = np.floor((np.asarray(xy, np.float64) - self.origin) / self.res).astype(int)
        return np.clip(ij, 0, np.array(self.shape) - 1)

    def centres(self, ij) -> np.ndarray:
        """(..., 2) cell indices -> the (x, y) of the cells' centres."""
        return self.origin + (np.asarray(ij, np.float64) + 0.5) * self.res

    def contains(self, xy):
        """(M,) bool: which floor positions (M, 2) lie on the grid (elsewhere :meth:`cell` clips)."""
        ij = np.floor((np.atleast_2d(np.asarray(xy, np.float64)) - self.origin) / self.res)
        return np.all((ij >= 0) & (ij < np.array(self.shape)), axis=1)

    def set_grid(self, grid, origin=None):
        """Replaces the cells (a checkpoint's), with their origin for a growing grid."""
        self.grid = np.array(grid, np.uint8)
        self.shape = self.grid.shape
        if origin is not None:
            self.origin = np.asarray(origin, np.float64).reshape(2)

    def ensure(self, lo_xy, hi_xy):
        """Grows a growing grid (whole chunks, unknown cells) to cover the box [lo_xy, hi_xy]."""
        if not self.growing:
            return
        side = self.chunk * self.res
        lo = np.floor(np.asarray(lo_xy, np.float64) / side) * side
        hi = np.ceil(np.asarray(hi_xy, np.float64) / side) * side
        if self.grid.size:
            old_hi = self.origin + np.array(self.shape) * self.res
            if np.all(lo >= self.origin - 1e-9) and np.all(hi <= old_hi + 1e-9):
                return
            lo, hi = np.minimum(lo, self.origin), np.maximum(hi, old_hi)
        shape = tuple(int(x) for x in np.round((hi - lo) / self.res))
        grid = np.zeros(shape, np.uint8)
        if self.grid.size:
            off = np.round((self.origin - lo) / self.res).astype(int)
            grid[off[0]:off[0] + self.shape[0], off[1]:off[1] + self.shape[1]] = self.grid
        self.origin, self.shape, self.grid = lo, shape, grid

    def integrate(self, depth, pose, intr):
        """Marks cells along each (subsampled) ray free up to ``max_range``, and a return in the
        obstacle band occupied if within ``obstacle_range`` (its cell is never marked free)."""
        s, c = self.stride, self.column_stride
        ii, jj = np.mgrid[s // 2 : intr.height : s, c // 2 : intr.width : c]
        d = depth[ii, jj].reshape(-1)
        valid = d > 0
        d = np.where(valid, d, self.max_range)  # no return: free up to the range
        rays = np.stack([(jj + 0.5 - intr.cx) / intr.fx, (ii + 0.5 - intr.cy) / intr.fy, np.ones(ii.shape)],
                        -1).reshape(-1, 3)  # camera frame, unit depth
        R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
        end = (rays * d[:, None]) @ R.T + t
        obstacle = valid & (end[:, 2] > self.band[0]) & (end[:, 2] < self.band[1]) & (d <= self.max_range)
        hit = obstacle & (d <= self.obstacle_range)
        far = d > self.max_range  # a return beyond the range: the ray is free up to the range only
        if far.any():
            end[far] = (rays[far] * self.max_range) @ R.T + t
        if self.growing:  # the rays' reach plus a rim of unknown cells (frontiers need unknown neighbours)
            xy = np.vstack([end[:, :2], t[None, :2]])
            self.ensure(xy.min(0) - self.margin, xy.max(0) + self.margin)
        start = self.cell(t[:2])
        stop = self.cell(end[:, :2])
        n = int(np.max(np.abs(stop - start).max(1), initial=1)) + 1
        occ = stop[hit]
        # Rays with the same last cell and the same obstacle flag mark the same cells (all start
        # at the camera's cell and take n samples): one of each (the rows of an image column
        # that meet one wall share their last cell).  The cells marked are the same set.
        if len(stop):
            lo = stop.min(0)
            key = ((stop[:, 0] - lo[0]) * (int(stop[:, 1].max() - lo[1]) + 1) + (stop[:, 1] - lo[1])) * 2 + obstacle
            _, first = np.unique(key, return_index=True)
            stop, obstacle = stop[first], obstacle[first]
        f = np.linspace(0.0, 1.0, n)[None, :, None]
        cells = np.round(start[None, None, :] + f * (stop - start)[:, None, :]).astype(int)  # (R, n, 2)
        # Free along the ray, excluding its last cell when that cell holds the obstacle.
        last = np.zeros(cells.shape[:2], bool)
        last[:, -1] = obstacle
        free_cells = cells[~last]
        known_occ = self.grid[free_cells[:, 0], free_cells[:, 1]] == OCCUPIED
        self.grid[free_cells[~known_occ, 0], free_cells[~known_occ, 1]] = FREE
        self.grid[occ[:, 0], occ[:, 1]] = OCCUPIED

    def known_free(self, xy) -> np.ndarray:
        """(M, 2) floor positions -> (M,) bool: on the grid and in a cell marked free."""
        return self._marked(xy, FREE)

    def occupied(self, xy) -> np.ndarray:
        """(M, 2) floor positions -> (M,) bool: on the grid and in a cell marked occupied (a
        return's cell: no later ray marks it free)."""
        return self._marked(xy, OCCUPIED)

    def _marked(self, xy, value) -> np.ndarray:
        """(M, 2) floor positions -> (M,) bool: on the grid and in a cell holding ``value``."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        inside = self.contains(xy)
        out = np.zeros(len(xy), bool)
        if inside.any():
            ij = self.cell(xy[inside])
            out[inside] = self.grid[ij[:, 0], ij[:, 1]] == value
        return out

    def _disc(self, xy, radius: float):
        """(rows, cols, centres, inside) of the cells around ``xy`` (the grid grown to hold them):
        ``inside`` where a cell's centre lies within ``radius`` of ``xy``."""
        xy = np.asarray(xy, np.float64)[:2]
        self.ensure(xy - radius - self.margin, xy + radius + self.margin)
        lo, hi = self.cell(xy - radius), self.cell(xy + radius)
        ii, jj = np.mgrid[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1]
        centres = self.centres(np.stack([ii, jj], -1))
        return ii, jj, centres, np.sum((centres - xy) ** 2, -1) <= radius * radius

    def mark_disc(self, xy, radius: float) -> None:
        """Marks the cells whose centres lie within ``radius`` of ``xy`` free (where the robot's body
        has been), except cells a return marked occupied."""
        ii, jj, _, inside = self._disc(xy, radius)
        inside &= self.grid[ii, jj] != OCCUPIED
        self.grid[ii[inside], jj[inside]] = FREE

    def mark_occupied_disc(self, xy, radius: float, *, outside=None) -> None:
        """Marks the unknown cells whose centres lie within ``radius`` of ``xy`` occupied (a bump
        against a solid no ray has shown), except those within ``outside`` = (centre, radius)."""
        ii, jj, centres, inside = self._disc(xy, radius)
        if outside is not None:
            c, r = np.asarray(outside[0], np.float64)[:2], float(outside[1])
            inside &= np.sum((centres - c) ** 2, -1) > r * r
        inside &= self.grid[ii, jj] == UNKNOWN
        self.grid[ii[inside], jj[inside]] = OCCUPIED

    def known_box(self):
        """(lo (2,), hi (2,)) of the cells the rays have marked free or occupied; None if none."""
        known = self.grid != UNKNOWN
        rows, cols = np.flatnonzero(known.any(1)), np.flatnonzero(known.any(0))
        if not len(rows):
            return None
        lo = self.origin + np.array([rows[0], cols[0]]) * self.res
        hi = self.origin + (np.array([rows[-1], cols[-1]]) + 1) * self.res
        return lo, hi

    def frontier_mask(self):
        free = self.grid == FREE
        unknown = self.grid == UNKNOWN
        nb = np.zeros_like(unknown)
        nb[1:] |= unknown[:-1]; nb[:-1] |= unknown[1:]; nb[:, 1:] |= unknown[:, :-1]; nb[:, :-1] |= unknown[:, 1:]
        return free & nb

    def passable(self, unknown: bool = False, radius: float | None = None):
        """Known-free cells (and unknown ones, with ``unknown``) farther than ``radius`` (default
        ``robot_radius``) from every occupied cell."""
        return self._passable(self.grid, unknown, self.robot_radius if radius is None else radius)

    def _passable(self, grid, unknown: bool, radius: float):
        free = grid != OCCUPIED if unknown else grid == FREE
        if int(np.ceil(radius / self.res)) <= 0:
            return free
        from scipy import ndimage

        occ = grid == OCCUPIED
        if not occ.any():
            return free
        clearance = ndimage.distance_transform_edt(~occ) * self.res  # metres to the nearest occupied cell
        return free & (clearance > radius)

    def distances(self, xy, unknown: bool = False, *, radius: float | None = None, within=None):
        """Shortest travel distance (metres, 8-connected: steps of res and res * sqrt 2) over
        passable cells (:meth:`passable` with ``radius``) from ``xy`` (unknown cells too, with
        ``unknown``); inf where unreachable (Dijkstra of SciPy's csgraph).  With ``within``, a box
        (lo (2,), hi (2,)) in metres, only over the cells in it and the source's (inf beyond): the
        cost follows the box, not the grid."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        self.ensure(np.asarray(xy[:2]) - self.margin, np.asarray(xy[:2]) + self.margin)
        radius = self.robot_radius if radius is None else float(radius)
        start = self.cell(xy)
        lo, hi = np.zeros(2, int), np.array(self.shape)
        if within is not None:
            blo, bhi = self.cell(np.asarray(within[0], np.float64)[:2]), self.cell(np.asarray(within[1], np.float64)[:2])
            lo, hi = np.minimum(blo, start), np.maximum(bhi, start) + 1
        # The clearance needs the occupied cells within ``radius`` outside the window too.
        pad = int(np.ceil(radius / self.res)) + 1
        plo, phi = np.maximum(lo - pad, 0), np.minimum(hi + pad, self.shape)
        passable = self._passable(self.grid[plo[0]:phi[0], plo[1]:phi[1]], unknown, radius)
        passable = passable[lo[0] - plo[0]:hi[0] - plo[0], lo[1] - plo[1]:hi[1] - plo[1]]
        shape = passable.shape
        src = tuple(start - lo)
        passable[src] = True
        ids = np.arange(passable.size).reshape(shape)
        rows, cols, w = [], [], []
        for di, dj in _STEPS[:4]:  # each undirected edge once
            a = passable[max(di, 0):shape[0] + min(di, 0), max(dj, 0):shape[1] + min(dj, 0)]
            b = passable[max(-di, 0):shape[0] + min(-di, 0), max(-dj, 0):shape[1] + min(-dj, 0)]
            ia = ids[max(di, 0):shape[0] + min(di, 0), max(dj, 0):shape[1] + min(dj, 0)]
            ib = ids[max(-di, 0):shape[0] + min(-di, 0), max(-dj, 0):shape[1] + min(-dj, 0)]
            both = a & b
            rows.append(ia[both]); cols.append(ib[both])
            w.append(np.full(int(both.sum()), self.res * math.hypot(di, dj)))
        graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(passable.size, passable.size)).tocsr()
        sub = dijkstra(graph, directed=False, indices=ids[src]).reshape(shape)
        if within is None:
            return sub
        dist = np.full(self.shape, np.inf)
        dist[lo[0]:hi[0], lo[1]:hi[1]] = sub
        return dist

    def lookup(self, dist, xy) -> np.ndarray:
        """(M,) values of a field over the grid's cells (e.g. :meth:`distances`) at floor positions
        (M, 2); inf off the grid."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        ij = self.cell(xy)
        return np.where(self.contains(xy), dist[ij[:, 0], ij[:, 1]], np.inf)

    def path(self, dist, target_xy):
        """(K, 2) shortest grid path from the distance field's source to ``target_xy`` (cell
        centres), found by descending ``dist``; empty if unreachable."""
        ij = tuple(self.cell(target_xy))
        if not np.isfinite(dist[ij]):
            return np.zeros((0, 2))
        cells = [ij]
        while dist[ij] > 0:
            i, j = ij
            best, best_d = None, np.inf
            for di, dj in _STEPS:
                a, b = i + di, j + dj
                if 0 <= a < self.shape[0] and 0 <= b < self.shape[1]:
                    step = self.res * math.hypot(di, dj)
                    if abs(dist[a, b] + step - dist[ij]) < 1e-6 and dist[a, b] < best_d:
                        best, best_d = (a, b), dist[a, b]
            if best is None:  # pragma: no cover - a shortest-path field always has a predecessor
                raise RuntimeError("broken distance field")
            ij = best
            cells.append(ij)
        return self.centres(cells[::-1])

    def clusters(self, robot_xy, dist=None, piece: float | None = None):
        """Frontier clusters: [{centroid (x, y), size, distance}], reachable ones, nearest first.

        ``centroid`` is the cluster's reachable cell nearest its mean; ``distance`` the travel
        distance to its nearest reachable cell.  With ``piece`` (metres), a cluster whose cells
        span more than ``piece`` (its bounding box's diagonal) is cut by a ``piece`` x ``piece``
        lattice into pieces, each a cluster of its own if it has ``min_cluster`` cells (the whole
        cluster is kept when none has): in open space the frontier is one ring around the known
        floor, whose mean lies inside it, near the robot, and whose one centroid stands for all
        of it when blacklisted.
        """
        from scipy import ndimage

        mask = self.frontier_mask()
        labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
        if n == 0:
            return []
        dist = self.distances(robot_xy) if dist is None else dist
        cells = np.argwhere(labels > 0)
        lab = labels[cells[:, 0], cells[:, 1]]
        order = np.argsort(lab, kind="stable")
        cells, lab = cells[order], lab[order]
        bounds = np.searchsorted(lab, np.arange(1, n + 2))
        out = []
        groups = []
        for k in range(n):
            c = cells[bounds[k] : bounds[k + 1]]
            if len(c) < self.min_cluster:
                continue
            if piece is not None and np.linalg.norm(np.ptp(c, axis=0)) * self.res > piece:
                square = np.floor(self.centres(c) / piece).astype(np.int64)
                _, part = np.unique(square, axis=0, return_inverse=True)
                parts = [c[part.reshape(-1) == q] for q in range(int(part.max()) + 1)]
                parts = [q for q in parts if len(q) >= self.min_cluster]
                groups.extend(parts or [c])
            else:
                groups.append(c)
        for c in groups:
            dd = dist[c[:, 0], c[:, 1]]
            ok = np.isfinite(dd)
            if not ok.any():
                continue
            mean = c.mean(0)
            pick = c[np.argmin(np.where(ok, np.linalg.norm(c - mean, axis=1), np.inf))]
            out.append({"centroid": tuple(self.centres(pick)), "size": int(len(c)),
                        "distance": float(dd[ok].min())})
        return sorted(out, key=lambda c: c["distance"])
