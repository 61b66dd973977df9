"""Seeded procedural apartments and a JAX ray caster (the default simulator).

A scene is a set of solids on the floor: axis-aligned boxes (walls, with doorway
gaps, and furniture) and vertical cylinders, closed by a floor (z = 0) and a
ceiling (z = height).  Colours are procedural textures with detail at several
scales (0.05 m to 1 m), shaded by a fixed per-face factor, so they are view
independent, as the map's colours are.  Depth is metric z-depth; the camera ray
for pixel (u, v) is R ((u - cx) / fx, (v - cy) / fy, 1), so the ray parameter at a
hit *is* the z-depth.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax.sim.floor import on_walkable, sample_mask
from rtguide_jax.types import Intrinsics, Pose, camera_pose

_INF = 1e9
MAX_DEPTH = 5.0  # sensor truncation, metres (docs/conventions.md)


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Arrays describing the solids (host NumPy; converted to jnp inside kernels)."""

    box_lo: np.ndarray  # (B, 3)
    box_hi: np.ndarray  # (B, 3)
    box_color: np.ndarray  # (B, 3) base albedo
    cyl: np.ndarray  # (C, 4) centre x, centre y, radius, height
    cyl_color: np.ndarray  # (C, 3)
    height: float  # ceiling height
    interior_lo: np.ndarray  # (2,) footprint of the apartment (inside the outer walls)
    interior_hi: np.ndarray  # (2,)
    floor_color: np.ndarray  # (3,)
    ceiling_color: np.ndarray  # (3,)
    phases: np.ndarray  # (8,) texture phases
    # (R, 4) x0, y0, x1, y1 of each room's floor between the walls' faces (make_apartment), or None
    # (the single-space scenes): the ground truth of ``sim.floor.rooms``' tests.
    rooms: np.ndarray | None = None


def _texture(p, normal_axis, base, phases):
    """Albedo at world points p (..., 3) on faces whose normal is ``normal_axis`` (...,)."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    # In-plane coordinates of the face.
    a = jnp.where(normal_axis == 0, y, x)
    b = jnp.where(normal_axis == 2, y, z)
    two_pi = 2.0 * math.pi
    coarse = jnp.sin(two_pi * a / 1.3 + phases[0]) * jnp.sin(two_pi * b / 0.9 + phases[1])
    mid = jnp.sin(two_pi * (0.8 * a + 0.6 * b) / 0.31 + phases[2])
    fine = jnp.sin(two_pi * a / 0.11 + phases[3]) * jnp.sin(two_pi * b / 0.13 + phases[4])
    checker = jnp.sign(jnp.sin(two_pi * a / 0.5 + phases[5]) * jnp.sin(two_pi * b / 0.5 + phases[6]))
    pattern = 0.62 + 0.16 * coarse + 0.1 * mid + 0.06 * fine + 0.06 * checker
    shade = jnp.where(normal_axis == 2, 1.0, jnp.where(normal_axis == 0, 0.85, 0.7))
    return jnp.clip(base * (pattern * shade)[..., None], 0.0, 1.0)


def _ray_boxes(origin, d, lo, hi):
    """Nearest entry of one ray into each box: (B,) t (inf on miss) and (B,) entry axis."""
    safe = jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)
    t1 = (lo - origin) / safe
    t2 = (hi - origin) / safe
    tmin = jnp.minimum(t1, t2)  # (B, 3)
    tmax = jnp.maximum(t1, t2)
    t_near = jnp.max(tmin, axis=-1)
    t_far = jnp.min(tmax, axis=-1)
    hit = (t_near <= t_far) & (t_near > 1e-6)
    return jnp.where(hit, t_near, _INF), jnp.argmax(tmin, axis=-1)


def _ray_cylinders(origin, d, cyl):
    """Nearest hit of one ray with each vertical cylinder (side or top cap): (C,) t, (C,) axis."""
    cx, cy, r, h = cyl[:, 0], cyl[:, 1], cyl[:, 2], cyl[:, 3]
    ox, oy = origin[0] - cx, origin[1] - cy
    a = d[0] ** 2 + d[1] ** 2
    b = 2.0 * (ox * d[0] + oy * d[1])
    c = ox**2 + oy**2 - r**2
    disc = b * b - 4 * a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t_side = (-b - sq) / (2.0 * jnp.maximum(a, 1e-12))
    z_side = origin[2] + t_side * d[2]
    side_ok = (disc >= 0) & (a > 1e-12) & (t_side > 1e-6) & (z_side >= 0) & (z_side <= h)
    t_cap = (h - origin[2]) / jnp.where(jnp.abs(d[2]) < 1e-12, 1e-12, d[2])
    px, py = ox + t_cap * d[0], oy + t_cap * d[1]
    cap_ok = (t_cap > 1e-6) & (px**2 + py**2 <= r**2)
    t_s = jnp.where(side_ok, t_side, _INF)
    t_c = jnp.where(cap_ok, t_cap, _INF)
    axis = jnp.where(t_c < t_s, 2, 0)  # side faces shade like x faces
    return jnp.minimum(t_s, t_c), axis


def _cast_one(origin, d, geo_arrays):
    """Depth (ray parameter) and colour of one ray."""
    box_lo, box_hi, box_color, cyl, cyl_color, height, floor_c, ceil_c, phases = geo_arrays
    t_box, ax_box = _ray_boxes(origin, d, box_lo, box_hi)
    t_cyl, ax_cyl = _ray_cylinders(origin, d, cyl)
    safe_dz = jnp.where(jnp.abs(d[2]) < 1e-12, 1e-12, d[2])
    t_floor = jnp.where(d[2] < 0, (0.0 - origin[2]) / safe_dz, _INF)
    t_ceil = jnp.where(d[2] > 0, (height - origin[2]) / safe_dz, _INF)
    ib = jnp.argmin(t_box)
    ic = jnp.argmin(t_cyl)
    cand_t = jnp.stack([t_box[ib], t_cyl[ic], t_floor, t_ceil])
    cand_axis = jnp.stack([ax_box[ib], ax_cyl[ic], 2, 2])
    cand_base = jnp.stack([box_color[ib], cyl_color[ic], floor_c, ceil_c])
    k = jnp.argmin(cand_t)
    t = cand_t[k]
    p = origin + t * d
    color = _texture(p, cand_axis[k], cand_base[k], phases)
    hit = t < _INF * 0.5
    return jnp.where(hit, t, 0.0), jnp.where(hit, color, 0.0)


@jax.jit
def _cast(origin, dirs, geo_arrays):
    return jax.vmap(lambda d: _cast_one(origin, d, geo_arrays))(dirs)


class ProceduralScene:
    """A seeded apartment of several rooms joined by doorways, with furniture.

    Implements the ``Scene`` interface: ``render``, ``bounds``, ``is_free``,
    ``surface_samples``, ``test_poses``.
    """

    def __init__(self, geometry: Geometry, *, name: str = "procedural", depth_noise_var: float = 0.0,
                 max_depth: float = MAX_DEPTH, camera_height: float = 0.5):
        self.geometry = geometry
        self.name = name
        self.depth_noise_var = float(depth_noise_var)
        self.max_depth = float(max_depth)
        self.camera_height = float(camera_height)
        g = geometry
        # Kernels want non-empty arrays: a cylinder far away with negative height never hits.
        cyl = g.cyl if len(g.cyl) else np.array([[1e6, 1e6, 0.0, -1.0]])
        cyl_color = g.cyl_color if len(g.cyl) else np.zeros((1, 3))
        self._arrays = tuple(
            jnp.asarray(x, jnp.float32)
            for x in (g.box_lo, g.box_hi, g.box_color, cyl, cyl_color, g.height, g.floor_color, g.ceiling_color, g.phases)
        )

    # ----------------------------------------------------------------- sensor
    def render(self, intr: Intrinsics, pose: Pose, *, key=None):
        """RGB (H, W, 3) in [0, 1] and metric z-depth (H, W), 0 = no return.

        With ``depth_noise_var`` > 0 and a ``key``, Gaussian noise of that variance is
        added to valid depths; depths beyond ``max_depth`` are truncated to 0.
        """
        jj, ii = np.meshgrid(np.arange(intr.width) + 0.5, np.arange(intr.height) + 0.5)
        d_cam = np.stack([(jj - intr.cx) / intr.fx, (ii - intr.cy) / intr.fy, np.ones_like(jj)], -1).reshape(-1, 3)
        dirs = jnp.asarray(d_cam, jnp.float32) @ jnp.asarray(pose.R).T
        depth, rgb = _cast(jnp.asarray(pose.t, jnp.float32), dirs, self._arrays)
        depth = depth.reshape(intr.height, intr.width)
        rgb = rgb.reshape(intr.height, intr.width, 3)
        valid = depth > 0
        if self.depth_noise_var > 0 and key is not None:
            noise = jax.random.normal(key, depth.shape) * math.sqrt(self.depth_noise_var)
            depth = jnp.where(valid, jnp.maximum(depth + noise, 1e-3), 0.0)
        depth = jnp.where(depth > self.max_depth, 0.0, depth)
        return rgb, depth

    # ------------------------------------------------------------------ world
    @property
    def bounds(self):
        """(lo (3,), hi (3,)): the a-priori known enclosing box of the apartment."""
        g = self.geometry
        return (np.array([g.interior_lo[0], g.interior_lo[1], 0.0]), np.array([g.interior_hi[0], g.interior_hi[1], g.height]))

    def is_free(self, xy, robot_radius: float):
        """(M, 2) floor positions -> (M,) bool: the robot disc touches no solid and stays inside."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        if len(xy) > 8192:  # in chunks: the (points, solids, 2) arrays of a large scene stay small
            return np.concatenate([self.is_free(xy[k:k + 8192], robot_radius) for k in range(0, len(xy), 8192)])
        g = self.geometry
        inside = np.all((xy >= g.interior_lo + robot_radius) & (xy <= g.interior_hi - robot_radius), axis=1)
        lo, hi = g.box_lo[None, :, :2], g.box_hi[None, :, :2]
        nearest = np.clip(xy[:, None, :], lo, hi)
        box_hit = np.any(np.sum((xy[:, None, :] - nearest) ** 2, -1) < robot_radius**2, axis=1)
        if len(g.cyl):
            dc = np.linalg.norm(xy[:, None, :] - g.cyl[None, :, :2], axis=-1)
            cyl_hit = np.any(dc < g.cyl[None, :, 2] + robot_radius, axis=1)
        else:
            cyl_hit = np.zeros(len(xy), bool)
        return inside & ~box_hit & ~cyl_hit

    def reachable(self, xy, robot_radius: float):
        """(M, 2) -> (M,) bool: free and on the walkable floor (the largest connected piece of
        free floor, ``sim.floor``); a pocket that furniture walls off is free but not reachable."""
        return on_walkable(self, xy, robot_radius)

    def sample_free(self, n: int, rng, robot_radius: float = 0.25, *, clearance: float = 0.0):
        """(n, 2) positions drawn uniformly over the floor a robot of ``robot_radius`` reaches
        (:meth:`reachable`), each with ``clearance`` more room around it than the robot needs."""
        g = self.geometry
        out = []
        while sum(len(o) for o in out) < n:
            xy = rng.uniform(g.interior_lo, g.interior_hi, (4 * n + 16, 2))
            out.append(xy[sample_mask(self, xy, robot_radius, clearance)])
        return np.concatenate(out)[:n]

    def test_poses(self, n: int, seed: int = 0, robot_radius: float = 0.25):
        """Uniformly sampled reachable views: free positions, uniform yaw, camera height."""
        rng = np.random.default_rng(seed)
        xy = self.sample_free(n, rng, robot_radius)
        theta = rng.uniform(-math.pi, math.pi, n)
        return camera_pose(xy[:, 0], xy[:, 1], theta, self.camera_height)

    def surface_samples(self, n: int, seed: int = 0) -> np.ndarray:
        """(n, 3) points uniformly (by area) on the surfaces a camera inside can see."""
        rng = np.random.default_rng(seed)
        pts = []
        total = 0
        while total < n:
            cand = self._face_candidates(4 * n, rng)
            keep = self._observable(cand)
            pts.append(cand[keep])
            total += int(keep.sum())
        return np.concatenate(pts)[:n]

    def _face_candidates(self, m, rng):
        g = self.geometry
        faces = []  # (lo, hi) degenerate boxes (one axis flat)
        for lo, hi in zip(g.box_lo, g.box_hi):
            for axis in range(3):
                for side in (lo[axis], hi[axis]):
                    flo, fhi = lo.copy(), hi.copy()
                    flo[axis] = fhi[axis] = side
                    faces.append((flo, fhi))
        ilo = np.array([*g.interior_lo, 0.0])
        ihi = np.array([*g.interior_hi, 0.0])
        faces.append((ilo, ihi))
        faces.append((ilo + [0, 0, g.height], ihi + [0, 0, g.height]))
        lo = np.array([f[0] for f in faces])
        hi = np.array([f[1] for f in faces])
        ext = hi - lo
        area = ext[:, 0] * ext[:, 1] + ext[:, 1] * ext[:, 2] + ext[:, 0] * ext[:, 2]
        # Cylinders: side and cap, as extra "faces" sampled separately.
        cyl_side = 2 * np.pi * g.cyl[:, 2] * g.cyl[:, 3] if len(g.cyl) else np.zeros(0)
        cyl_cap = np.pi * g.cyl[:, 2] ** 2 if len(g.cyl) else np.zeros(0)
        weights = np.concatenate([area, cyl_side, cyl_cap])
        pick = rng.choice(len(weights), m, p=weights / weights.sum())
        out = np.zeros((m, 3))
        nf = len(faces)
        is_face = pick < nf
        f = pick[is_face]
        out[is_face] = lo[f] + rng.uniform(0, 1, (len(f), 3)) * ext[f]
        nc = len(g.cyl)
        side = (pick >= nf) & (pick < nf + nc)
        c = g.cyl[pick[side] - nf]
        ang = rng.uniform(0, 2 * np.pi, len(c))
        out[side] = np.stack([c[:, 0] + c[:, 2] * np.cos(ang), c[:, 1] + c[:, 2] * np.sin(ang), rng.uniform(0, 1, len(c)) * c[:, 3]], 1)
        cap = pick >= nf + nc
        c = g.cyl[pick[cap] - nf - nc]
        rad = c[:, 2] * np.sqrt(rng.uniform(0, 1, len(c)))
        ang = rng.uniform(0, 2 * np.pi, len(c))
        out[cap] = np.stack([c[:, 0] + rad * np.cos(ang), c[:, 1] + rad * np.sin(ang), c[:, 3]], 1)
        return out

    def _observable(self, p, eps=1e-4):
        g = self.geometry
        inside = np.all((p[:, :2] >= g.interior_lo - eps) & (p[:, :2] <= g.interior_hi + eps), 1)
        inside &= (p[:, 2] >= -eps) & (p[:, 2] <= g.height + eps)
        # Not buried inside another solid (shrunk by eps so its own face is not "inside").
        in_box = np.any(np.all((p[:, None] > g.box_lo[None] + eps) & (p[:, None] < g.box_hi[None] - eps), -1), 1)
        # Box tops at the ceiling and bottoms on the floor are hidden; so is floor under solids.
        under = np.zeros(len(p), bool)
        flat = (np.abs(p[:, 2]) < eps) | (np.abs(p[:, 2] - g.height) < eps)
        if flat.any():
            q = p[flat]
            covered = np.any(np.all((q[:, None, :2] > g.box_lo[None, :, :2] + eps) & (q[:, None, :2] < g.box_hi[None, :, :2] - eps), -1)
                             & ((np.abs(q[:, None, 2] - g.box_lo[None, :, 2]) < eps) | (np.abs(q[:, None, 2] - g.box_hi[None, :, 2]) < eps)), 1)
            if len(g.cyl):
                dc = np.linalg.norm(q[:, None, :2] - g.cyl[None, :, :2], axis=-1)
                covered |= np.any((dc < g.cyl[None, :, 2] - eps) & (q[:, None, 2] < eps), 1)
            under[np.flatnonzero(flat)] = covered
        in_cyl = np.zeros(len(p), bool)
        if len(g.cyl):
            dc = np.linalg.norm(p[:, None, :2] - g.cyl[None, :, :2], axis=-1)
            in_cyl = np.any((dc < g.cyl[None, :, 2] - eps) & (p[:, None, 2] < g.cyl[None, :, 3] - eps) & (p[:, None, 2] > eps), 1)
        return inside & ~in_box & ~under & ~in_cyl


# --------------------------------------------------------------- generators

def make_apartment(seed: int = 0, *, rooms=(2, 2), room_size=(3.0, 5.0), height=2.6, wall=0.1,
                   door=1.0, furniture_per_room=(1, 3), door_clearance=(0.3, 1.0)) -> Geometry:
    """A grid of rooms with doorways through every shared wall and furniture.

    No furniture goes into a doorway's clearance zone (``door_clearance`` = (metres beside the
    gap, metres into each room)): a piece drawn there is drawn again (up to 50 times, then left
    out), so the free space stays one connected piece for a robot of radius 0.25 m (tested):
    without it a cabinet can seal a room's only door.  Draws that meet no doorway are kept, so
    scenes without doors (the single rooms) are those of the unconstrained draw.
    """
    rng = np.random.default_rng(seed)
    nx, ny = rooms
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*room_size, nx))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*room_size, ny))])
    lo_list, hi_list = [], []
    h = height
    half = wall / 2

    side_gap, depth_gap = door_clearance
    zones = []  # (x0, y0, x1, y1) rectangles kept free of furniture in front of every doorway

    def wall_x(x, y0, y1, gaps):
        """Wall along y at x, from y0 to y1, with door gaps [(c - door/2, c + door/2)]."""
        zones.extend((x - depth_gap, c - door / 2 - side_gap, x + depth_gap, c + door / 2 + side_gap) for c in gaps)
        cuts = [y0] + [v for c in sorted(gaps) for v in (c - door / 2, c + door / 2)] + [y1]
        for a, b in zip(cuts[::2], cuts[1::2]):
            if b - a > 1e-3:
                lo_list.append([x - half, a, 0.0]); hi_list.append([x + half, b, h])

    def wall_y(y, x0, x1, gaps):
        zones.extend((c - door / 2 - side_gap, y - depth_gap, c + door / 2 + side_gap, y + depth_gap) for c in gaps)
        cuts = [x0] + [v for c in sorted(gaps) for v in (c - door / 2, c + door / 2)] + [x1]
        for a, b in zip(cuts[::2], cuts[1::2]):
            if b - a > 1e-3:
                lo_list.append([a, y - half, 0.0]); hi_list.append([b, y + half, h])

    # Doors: every interior wall segment between two rooms gets a door (connected apartment).
    for i in range(nx + 1):
        for j in range(ny):
            y0, y1 = ys[j], ys[j + 1]
            gaps = [] if i in (0, nx) else [rng.uniform(y0 + 0.4 + door / 2, y1 - 0.4 - door / 2)]
            wall_x(xs[i], y0, y1, gaps)
    for j in range(ny + 1):
        for i in range(nx):
            x0, x1 = xs[i], xs[i + 1]
            gaps = [] if j in (0, ny) else [rng.uniform(x0 + 0.4 + door / 2, x1 - 0.4 - door / 2)]
            wall_y(ys[j], x0, x1, gaps)
    n_walls = len(lo_list)
    cyl = []
    for i in range(nx):
        for j in range(ny):
            x0, x1, y0, y1 = xs[i] + half, xs[i + 1] - half, ys[j] + half, ys[j + 1] - half
            for _ in range(rng.integers(furniture_per_room[0], furniture_per_room[1] + 1)):
                for _attempt in range(50):
                    piece = _furniture(rng, x0, x1, y0, y1)
                    if not any(_overlaps(piece[1], z) for z in zones):
                        break
                else:
                    continue  # no place clear of the doorways: leave the piece out
                kind, rect, extra = piece
                if kind == "cyl":
                    cyl.append(extra)
                else:
                    lo_list.append([rect[0], rect[1], 0.0]); hi_list.append([rect[2], rect[3], extra])
    box_lo, box_hi = np.array(lo_list), np.array(hi_list)
    wall_colors = np.tile(rng.uniform(0.55, 0.95, (1, 3)), (n_walls, 1))
    furn_colors = rng.uniform(0.15, 0.95, (len(lo_list) - n_walls, 3))
    return Geometry(
        box_lo=box_lo, box_hi=box_hi, box_color=np.concatenate([wall_colors, furn_colors]).reshape(-1, 3),
        cyl=np.array(cyl).reshape(-1, 4), cyl_color=rng.uniform(0.2, 0.9, (len(cyl), 3)),
        height=float(height), interior_lo=np.array([xs[0] + half, ys[0] + half]),
        interior_hi=np.array([xs[-1] - half, ys[-1] - half]),
        floor_color=rng.uniform(0.4, 0.7, 3), ceiling_color=np.array([0.9, 0.9, 0.88]),
        phases=rng.uniform(0, 2 * np.pi, 8),
        rooms=np.array([[xs[i] + half, ys[j] + half, xs[i + 1] - half, ys[j + 1] - half]
                        for i in range(nx) for j in range(ny)]),
    )


def _furniture(rng, x0, x1, y0, y1):
    """One random piece in the room [x0, x1] x [y0, y1]: ("cyl", footprint box, [cx, cy, r, h]) or
    ("box", footprint (x0, y0, x1, y1), height).  Boxes stand against a wall, cylinders clear of
    the room centre, so the rooms stay traversable."""
    w, d = rng.uniform(0.4, 1.2), rng.uniform(0.35, 0.7)
    fh = rng.uniform(0.4, 1.6)
    side = rng.integers(4)
    if rng.uniform() < 0.3:
        r = rng.uniform(0.15, 0.35)
        cx = rng.uniform(x0 + 0.8, x1 - 0.8)
        cy = rng.uniform(y0 + 0.8, y1 - 0.8)
        if abs(cx - (x0 + x1) / 2) < 0.9 and abs(cy - (y0 + y1) / 2) < 0.9:
            cx = x0 + 0.6 + r
        return "cyl", (cx - r, cy - r, cx + r, cy + r), [cx, cy, r, fh]
    if side < 2:
        cx = rng.uniform(x0 + 1.2 + w / 2, max(x0 + 1.2 + w / 2, x1 - 1.2 - w / 2))
        cy = y0 + d / 2 + 0.02 if side == 0 else y1 - d / 2 - 0.02
        return "box", (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2), fh
    cy = rng.uniform(y0 + 1.2 + w / 2, max(y0 + 1.2 + w / 2, y1 - 1.2 - w / 2))
    cx = x0 + d / 2 + 0.02 if side == 2 else x1 - d / 2 - 0.02
    return "box", (cx - d / 2, cy - w / 2, cx + d / 2, cy + w / 2), fh


def _overlaps(a, b) -> bool:
    """Whether rectangles (x0, y0, x1, y1) a and b overlap."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def make_box_room(size=(4.0, 3.0), height=2.5, wall=0.1, seed=0) -> Geometry:
    """One empty rectangular room: four walls, floor and ceiling (tests and calibration)."""
    rng = np.random.default_rng(seed)
    L, W = size
    half = wall / 2
    lo = np.array([[-half, -half, 0], [L - half, -half, 0], [-half, -half, 0], [-half, W - half, 0]], float)
    hi = np.array([[half, W + half, height], [L + half, W + half, height], [L + half, half, height], [L + half, W + half, height]], float)
    return Geometry(
        box_lo=lo, box_hi=hi, box_color=np.tile([[0.8, 0.7, 0.6]], (4, 1)), cyl=np.zeros((0, 4)),
        cyl_color=np.zeros((0, 3)), height=float(height), interior_lo=np.array([half, half]),
        interior_hi=np.array([L - half, W - half]), floor_color=np.array([0.5, 0.5, 0.5]),
        ceiling_color=np.array([0.9, 0.9, 0.9]), phases=rng.uniform(0, 2 * np.pi, 8),
    )


# ------------------------------------------------------- large scenes (issue: scaling)

def _rect_gap(a, b) -> float:
    """Distance between the rectangles (x0, y0, x1, y1) a and b (0 where they overlap)."""
    dx = max(b[0] - a[2], a[0] - b[2], 0.0)
    dy = max(b[1] - a[3], a[1] - b[3], 0.0)
    return math.hypot(dx, dy)


def _scatter(rng, n_boxes, n_cylinders, area, taken, *, gap=1.2, box_side=(0.5, 2.5), box_height=(0.5, 2.5),
             radius=(0.2, 0.6), cyl_height=(0.6, 3.0), attempts=200):
    """Boxes [(lo (3,), hi (3,))] and cylinders [(cx, cy, r, h)] drawn uniformly in ``area``
    (x0, y0, x1, y1), each footprint at least ``gap`` metres from every other and from the
    rectangles ``taken`` (appended to).  Convex solids kept that far apart from each other and
    from the boundary leave the free floor of a robot narrower than ``gap`` one connected piece."""
    boxes, cyls = [], []
    for kind in ["box"] * n_boxes + ["cyl"] * n_cylinders:
        for _ in range(attempts):
            if kind == "box":
                w, d = rng.uniform(*box_side, 2)
                if w >= area[2] - area[0] or d >= area[3] - area[1]:
                    continue
                cx, cy = rng.uniform(area[0] + w / 2, area[2] - w / 2), rng.uniform(area[1] + d / 2, area[3] - d / 2)
                rect = (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2)
            else:
                r = rng.uniform(*radius)
                if 2 * r >= min(area[2] - area[0], area[3] - area[1]):
                    continue
                cx, cy = rng.uniform(area[0] + r, area[2] - r), rng.uniform(area[1] + r, area[3] - r)
                rect = (cx - r, cy - r, cx + r, cy + r)
            if all(_rect_gap(rect, t) >= gap for t in taken):
                break
        else:
            continue  # no room left for it
        taken.append(rect)
        if kind == "box":
            boxes.append(([rect[0], rect[1], 0.0], [rect[2], rect[3], rng.uniform(*box_height)]))
        else:
            cyls.append([cx, cy, r, rng.uniform(*cyl_height)])
    return boxes, cyls


def _perimeter(L, W, height, wall):
    """The four walls of a rectangle [0, L] x [0, W] (inner faces at wall / 2 inside it): (lo, hi)."""
    h = wall / 2
    return [([-h, -h, 0], [h, W + h, height]), ([L - h, -h, 0], [L + h, W + h, height]),
            ([-h, -h, 0], [L + h, h, height]), ([-h, W - h, 0], [L + h, W + h, height])]


def _geometry(rng, walls, solids, cyls, *, L, W, height, wall, wall_color=None):
    """A Geometry of walls (one colour), other boxes and cylinders (random colours)."""
    lo = np.array([b[0] for b in walls + solids], float).reshape(-1, 3)
    hi = np.array([b[1] for b in walls + solids], float).reshape(-1, 3)
    wall_color = rng.uniform(0.55, 0.95, 3) if wall_color is None else np.asarray(wall_color)
    colors = np.concatenate([np.tile(wall_color, (len(walls), 1)), rng.uniform(0.15, 0.95, (len(solids), 3))])
    return Geometry(box_lo=lo, box_hi=hi, box_color=colors.reshape(-1, 3), cyl=np.array(cyls, float).reshape(-1, 4),
                    cyl_color=rng.uniform(0.2, 0.9, (len(cyls), 3)), height=float(height),
                    interior_lo=np.array([wall / 2, wall / 2]), interior_hi=np.array([L - wall / 2, W - wall / 2]),
                    floor_color=rng.uniform(0.4, 0.7, 3), ceiling_color=np.array([0.9, 0.9, 0.88]),
                    phases=rng.uniform(0, 2 * np.pi, 8))


def make_plaza(seed: int = 0, *, size=(25.0, 20.0), n_boxes: int = 14, n_cylinders: int = 10, fence: float = 1.5,
               height: float = 8.0, wall: float = 0.1, gap: float = 1.2) -> Geometry:
    """An outdoor yard of size[0] x size[1] metres (500 m^2 by default, the paper's Outdoor 2)
    inside a ``fence`` metres high, with scattered boxes and cylinders at least ``gap`` apart.

    The scene keeps the ray caster's ceiling, at ``height``: from the 0.5 m camera with a
    vertical half field of view up to 37 degrees (4:3 at 90 degrees across) the first ceiling
    return lies beyond (height - 0.5) / 0.75 = 10 m, past the 5 m sensor range, so the camera sees
    an open sky."""
    rng = np.random.default_rng(seed)
    L, W = size
    walls = _perimeter(L, W, fence, wall)
    taken = [(-1.0, -1.0, L + 1.0, wall / 2), (-1.0, W - wall / 2, L + 1.0, W + 1.0),
             (-1.0, -1.0, wall / 2, W + 1.0), (L - wall / 2, -1.0, L + 1.0, W + 1.0)]
    boxes, cyls = _scatter(rng, n_boxes, n_cylinders, (wall, wall, L - wall, W - wall), taken, gap=gap)
    return _geometry(rng, walls, boxes, cyls, L=L, W=W, height=height, wall=wall)


def make_warehouse(seed: int = 0, *, size=(50.0, 30.0), height: float = 4.0, wall: float = 0.1,
                   shop_depth: float = 6.0, shop_width=(6.0, 9.0), door: float = 1.2, shelf_depth: float = 0.8,
                   shelf_length: float = 8.0, aisle: float = 2.8, cross_aisle: float = 3.0) -> Geometry:
    """An indoor floor of size[0] x size[1] metres (1500 m^2 by default): a hall with rows of
    shelves (``shelf_length`` x ``shelf_depth``, 1.8-2.6 m high, ``aisle`` metres apart, cut by
    ``cross_aisle`` wide cross aisles, a few left out), pallets and pillars in the open floor, and
    shops along the far wall (``shop_depth`` deep), each with a ``door`` wide doorway onto the hall
    and a counter at its back wall."""
    rng = np.random.default_rng(seed)
    L, W = size
    h = wall / 2
    walls = _perimeter(L, W, height, wall)
    front = W - shop_depth  # the shops' front wall
    # Shops: walls between them and a front wall with one doorway each.
    xs = [0.0]
    while L - xs[-1] > shop_width[1] + shop_width[0]:
        xs.append(xs[-1] + rng.uniform(*shop_width))
    xs.append(L)
    solids, taken = [], []
    for a, b in zip(xs[:-1], xs[1:]):
        c = rng.uniform(a + 1.0 + door / 2, b - 1.0 - door / 2)
        walls.append(([a, front - h, 0], [c - door / 2, front + h, height]))
        walls.append(([c + door / 2, front - h, 0], [b, front + h, height]))
        if b < L:
            walls.append(([b - h, front, 0], [b + h, W, height]))
        # A counter along the back wall, clear of the doorway's approach.
        w = rng.uniform(1.5, min(3.0, b - a - 2.0))
        cx = rng.uniform(a + 0.5 + w / 2, b - 0.5 - w / 2)
        solids.append(([cx - w / 2, W - h - 0.9, 0], [cx + w / 2, W - h - 0.3, rng.uniform(0.9, 1.2)]))
    # Shelves: rows from 2.5 m off the near wall, 2.5 m margin at both ends and before the shops.
    y = 2.5
    while y + shelf_depth <= front - 3.5:
        x = 2.5
        while x + shelf_length <= L - 2.5:
            if rng.uniform() > 0.15:  # a few left out: open bays
                solids.append(([x, y, 0], [x + shelf_length, y + shelf_depth, rng.uniform(1.8, 2.6)]))
            taken.append((x, y, x + shelf_length, y + shelf_depth))
            x += shelf_length + cross_aisle
        y += shelf_depth + aisle
    # Pallets and pillars in the open floor before the shops, clear of walls and doorways.
    taken += [(-1.0, -1.0, L + 1.0, 1.5), (-1.0, -1.0, 1.5, W + 1.0), (L - 1.5, -1.0, L + 1.0, W + 1.0),
              (-1.0, front - 1.0, L + 1.0, W + 1.0)]
    boxes, cyls = _scatter(rng, 6, 6, (1.0, 1.0, L - 1.0, front - 1.0), taken, gap=1.5, box_side=(0.8, 1.4),
                           box_height=(0.6, 1.5), radius=(0.2, 0.35), cyl_height=(height, height))
    return _geometry(rng, walls, solids + boxes, cyls, L=L, W=W, height=height, wall=wall)


def make_patch_box(box: float = 100.0, patch: float = 10.0, *, seed: int = 0, height: float = 2.5,
                   wall: float = 0.1) -> Geometry:
    """A ``patch`` x ``patch`` m closed room with a few boxes and cylinders at the corner of a
    ``box`` x ``box`` m box room (the room alone when ``box`` <= ``patch``): what a robot in the
    room sees is the same whatever ``box`` is, while the scene's bounds follow ``box``."""
    rng = np.random.default_rng(seed)
    walls = _perimeter(box, box, height, wall)
    if box > patch + wall:
        h = wall / 2
        walls += [([patch - h, -h, 0], [patch + h, patch + h, height]), ([-h, patch - h, 0], [patch + h, patch + h, height])]
    taken = [(-1.0, -1.0, patch + 1, 0.5), (-1.0, -1.0, 0.5, patch + 1), (patch - 0.5, -1.0, patch + 1, patch + 1),
             (-1.0, patch - 0.5, patch + 1, patch + 1)]
    boxes, cyls = _scatter(rng, 4, 3, (0.5, 0.5, patch - 0.5, patch - 0.5), taken, gap=1.2, box_height=(0.5, 1.5))
    return _geometry(rng, walls, boxes, cyls, L=box, W=box, height=height, wall=wall)
