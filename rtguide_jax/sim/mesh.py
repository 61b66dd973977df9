"""Mesh scenes rendered headless with Panda3D (optional extra ``mesh``).

Any model Panda3D loads (bam, egg, obj, gltf, ...) becomes a Scene: colour and
metric z-depth from an offscreen buffer (``load-display p3headlessgl``), depth
linearised from the depth buffer; shading is unlit (texture and vertex colours
only), hence view independent, as the map's colours are.  Free space, bounds
and surface samples come from the mesh's triangles.

Frames: Panda3D is z-up like our world; its camera looks along +y with z up,
our (OpenCV) camera along +z with y down, so the camera node's axes are
(x, y, z)_panda = (x, z, -y)_opencv.
"""

from __future__ import annotations

import math
import os

import numpy as np

from rtguide_jax.sim.floor import on_walkable, sample_mask
from rtguide_jax.types import Intrinsics, Pose, camera_pose

_BASE = None
_CELL = 0.05  # floor grid cell, metres


def _panda():
    """One offscreen ShowBase per process (Panda3D allows a single one)."""
    global _BASE
    if _BASE is None:
        try:
            from panda3d.core import loadPrcFileData
        except ImportError as e:  # pragma: no cover - exercised without the extra
            raise ImportError("mesh scenes need the 'mesh' extra: pip install 'rtguide-jax[mesh]'") from e
        loadPrcFileData("", "load-display p3headlessgl\nwindow-type offscreen\naudio-library-name null\n"
                            "sync-video false\nframebuffer-srgb false\nnotify-level error\n"
                            "default-directnotify-level error\nwin-size 16 16\n")
        from direct.showbase.ShowBase import ShowBase

        _BASE = ShowBase(windowType="offscreen")
        _BASE.disableMouse()
    return _BASE


def model_triangles(node) -> np.ndarray:
    """(T, 3, 3) world-space triangles of every GeomNode below ``node``."""
    from panda3d.core import GeomVertexReader

    tris = []
    for np_path in node.findAllMatches("**/+GeomNode"):
        mat = np.array(np_path.getNetTransform().getMat()).reshape(4, 4)  # row-vector convention
        gnode = np_path.node()
        for gi in range(gnode.getNumGeoms()):
            geom = gnode.getGeom(gi).decompose()
            vdata = geom.getVertexData()
            reader = GeomVertexReader(vdata, "vertex")
            verts = []
            while not reader.isAtEnd():
                v = reader.getData3()
                verts.append((v[0], v[1], v[2]))
            verts = np.array(verts, np.float64).reshape(-1, 3)
            if len(verts) == 0:
                continue
            world = np.c_[verts, np.ones(len(verts))] @ mat
            for pi in range(geom.getNumPrimitives()):
                prim = geom.getPrimitive(pi)
                idx = np.array([prim.getVertex(k) for k in range(prim.getNumVertices())], np.int64)
                if len(idx) >= 3:
                    tris.append(world[idx[: len(idx) // 3 * 3], :3].reshape(-1, 3, 3))
    return np.concatenate(tris) if tris else np.zeros((0, 3, 3))


class MeshScene:
    """A Scene from a mesh file; same interface as ``ProceduralScene``."""

    def __init__(self, path: str, *, name: str | None = None, depth_noise_var: float = 0.0,
                 max_depth: float = 5.0, camera_height: float = 0.5, near: float = 0.05, far: float = 50.0,
                 floor_band=(0.1, 1.2)):
        if not os.path.exists(path):
            raise FileNotFoundError(f"scene file not found: {path}")
        base = _panda()
        from panda3d.core import Filename

        self.path = path
        self.builtin = False  # make_scene("apartment") sets it: runs name the scene, not its file
        self.name = name or os.path.splitext(os.path.basename(path))[0]
        try:
            self.model = base.loader.loadModel(Filename.fromOsSpecific(os.path.abspath(path)), noCache=True)
        except Exception as e:  # noqa: BLE001 - Panda3D raises IOError subclasses
            raise ValueError(f"Panda3D could not load {path}: {e}") from e
        if self.model is None or self.model.isEmpty():
            raise ValueError(f"Panda3D could not load {path}")
        self.model.setShaderOff(1)
        self.model.setLightOff(1)
        self.model.setTwoSided(True)
        self.depth_noise_var = float(depth_noise_var)
        self.max_depth = float(max_depth)
        self.camera_height = float(camera_height)
        self.near, self.far = float(near), float(far)
        self.triangles = model_triangles(self.model)
        if len(self.triangles) == 0:
            raise ValueError(f"{path} has no triangles")
        self.floor_z = _floor_height(self.triangles)
        self._floor_cells, self._cell_origin = self._floor_grid()
        # The a-priori known enclosing box: the floor's extent, from the floor up to the
        # model's top or 3 m above the floor (scenery outside the floor is not mapped).
        cells = np.argwhere(self._floor_cells)
        lo_xy = self._cell_origin + cells.min(0) * _CELL
        hi_xy = self._cell_origin + (cells.max(0) + 1) * _CELL
        top = min(float(self.triangles[:, :, 2].max()), self.floor_z + 3.0)
        self._bounds = (np.array([*lo_xy, self.floor_z]), np.array([*hi_xy, top]))
        self._buffers = {}
        self._obstacles = self._obstacle_points(floor_band)

    # --------------------------------------------------------------- sensor
    def _buffer(self, intr: Intrinsics):
        if intr in self._buffers:
            return self._buffers[intr]
        base = _panda()
        from panda3d.core import (Camera, FrameBufferProperties, GraphicsOutput, GraphicsPipe, NodePath, Texture,
                                  WindowProperties)

        fbp = FrameBufferProperties()
        fbp.setRgbColor(True)
        fbp.setRgbaBits(8, 8, 8, 8)
        fbp.setDepthBits(24)
        fbp.setFloatDepth(True)
        props = WindowProperties.size(intr.width, intr.height)
        buf = base.graphicsEngine.makeOutput(base.pipe, f"rtguide-{len(self._buffers)}", -2, fbp, props,
                                             GraphicsPipe.BFRefuseWindow, base.win.getGsg(), base.win)
        if buf is None:
            raise RuntimeError("Panda3D could not create an offscreen buffer (is EGL available?)")
        color = Texture()
        depth = Texture()
        depth.setFormat(Texture.FDepthComponent32)
        buf.addRenderTexture(color, GraphicsOutput.RTMCopyRam, GraphicsOutput.RTPColor)
        buf.addRenderTexture(depth, GraphicsOutput.RTMCopyRam, GraphicsOutput.RTPDepth)
        buf.setClearColor((0, 0, 0, 1))
        cam = NodePath(Camera("cam"))
        cam.node().setLens(self._lens(intr))
        cam.reparentTo(base.render)
        dr = buf.makeDisplayRegion()
        dr.setCamera(cam)
        self.model.reparentTo(base.render)
        self._buffers[intr] = (buf, color, depth, cam)
        return self._buffers[intr]

    def _lens(self, intr: Intrinsics):
        """A Panda3D lens equal to the pinhole ``intr``: film in pixels, focal length fx."""
        from panda3d.core import PerspectiveLens

        lens = PerspectiveLens()
        # Film in pixel units, focal length fx; fy != fx is a taller film.
        lens.setFilmSize(intr.width, intr.height * intr.fx / intr.fy)
        lens.setFocalLength(intr.fx)
        # Principal point off the image centre.  Panda3D's film offset moves the film, not the
        # axis (x enters negated; film y is up, image v down), checked against the ray caster in tests.
        lens.setFilmOffset(intr.width / 2.0 - intr.cx, (intr.cy - intr.height / 2.0) * intr.fx / intr.fy)
        lens.setNearFar(self.near, self.far)
        return lens

    def render(self, intr: Intrinsics, pose: Pose, *, key=None):
        """RGB (H, W, 3) in [0, 1] and metric z-depth (H, W), 0 = no return."""
        import jax
        import jax.numpy as jnp
        from panda3d.core import LMatrix4f

        base = _panda()
        buf, color, depth, cam = self._buffer(intr)
        R = np.asarray(pose.R, np.float64)
        t = np.asarray(pose.t, np.float64)
        axes = np.stack([R[:, 0], R[:, 2], -R[:, 1]], 0)  # rows: panda camera x, y, z in world
        mat = np.eye(4)
        mat[:3, :3] = axes
        mat[3, :3] = t
        cam.setMat(LMatrix4f(*mat.reshape(-1).tolist()))
        for other, *_ in self._buffers.values():
            other.setActive(other is buf)
        base.graphicsEngine.renderFrame()
        base.graphicsEngine.renderFrame()  # the copy to RAM lands one frame late on some drivers
        rgba = np.frombuffer(color.getRamImageAs("RGBA"), np.uint8).reshape(intr.height, intr.width, 4)
        rgb = rgba[::-1, :, :3].astype(np.float32) / 255.0
        zbuf = np.frombuffer(depth.getRamImage(), np.float32).reshape(intr.height, intr.width)[::-1]
        n, f = self.near, self.far
        z = n * f / np.maximum(f - zbuf * (f - n), 1e-12)  # window depth in [0, 1] -> forward distance
        z = np.where(zbuf >= 1.0 - 1e-7, 0.0, z).astype(np.float32)
        if self.depth_noise_var > 0 and key is not None:
            noise = np.asarray(jax.random.normal(key, z.shape)) * math.sqrt(self.depth_noise_var)
            z = np.where(z > 0, np.maximum(z + noise, 1e-3), 0.0).astype(np.float32)
        z = np.where(z > self.max_depth, 0.0, z)
        return jnp.asarray(rgb), jnp.asarray(z)

    # ---------------------------------------------------------------- world
    @property
    def bounds(self):
        return self._bounds

    def _obstacle_points(self, band, spacing=0.03):
        """Points every ``spacing`` on triangles that reach into the robot's height band above the floor."""
        tri = self.triangles
        z = tri[:, :, 2] - self.floor_z
        hit = (z.max(1) >= band[0]) & (z.min(1) <= band[1])
        tri = tri[hit]
        if len(tri) == 0:
            return np.zeros((0, 2))
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        counts = np.maximum(1, np.ceil(area / spacing**2)).astype(int)
        counts = np.minimum(counts, 20000)
        rng = np.random.default_rng(0)
        rep = np.repeat(np.arange(len(tri)), counts)
        pts = _sample_triangles(tri[rep], rng)
        keep = (pts[:, 2] - self.floor_z >= band[0]) & (pts[:, 2] - self.floor_z <= band[1])
        pts = np.concatenate([pts[keep], tri.reshape(-1, 3)])  # vertices too: thin slivers
        return pts[:, :2]

    def _floor_grid(self):
        """Boolean grid of 5 cm cells covered by the walking surface's triangles."""
        tri = self.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.maximum(np.linalg.norm(n, axis=1), 1e-12)
        floor = (n[:, 2] > 0.95 * norm) & (np.abs(tri[:, :, 2].mean(1) - self.floor_z) < 0.02)
        ft = tri[floor] if floor.any() else tri
        # A barycentric lattice on each triangle, spaced at most half a cell along both edges from
        # the first vertex (so along every direction in the triangle), marks every cell the
        # triangle covers; random samples left holes under long thin triangles.
        pts = [ft.reshape(-1, 3)]
        e1, e2 = ft[:, 1] - ft[:, 0], ft[:, 2] - ft[:, 0]
        e3 = ft[:, 2] - ft[:, 1]
        longest = np.max(np.stack([np.linalg.norm(e, axis=1) for e in (e1, e2, e3)]), axis=0)
        steps = np.maximum(1, np.ceil(longest / (0.5 * _CELL))).astype(int)
        for m in np.unique(steps):
            sel = steps == m
            i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
            keep = (i + j) <= m
            a, b = (i[keep] / m)[None, :, None], (j[keep] / m)[None, :, None]
            pts.append((ft[sel, 0][:, None] + a * e1[sel][:, None] + b * e2[sel][:, None]).reshape(-1, 3))
        pts = np.concatenate(pts)[:, :2]
        origin = pts.min(0)
        idx = np.floor((pts - origin) / _CELL).astype(int)
        grid = np.zeros(idx.max(0) + 1, bool)
        grid[idx[:, 0], idx[:, 1]] = True
        return grid, origin

    def on_floor(self, xy):
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        idx = np.floor((xy - self._cell_origin) / _CELL).astype(int)
        ok = np.all((idx >= 0) & (idx < np.array(self._floor_cells.shape)), 1)
        out = np.zeros(len(xy), bool)
        out[ok] = self._floor_cells[idx[ok, 0], idx[ok, 1]]
        return out

    def is_free(self, xy, robot_radius: float):
        from scipy.spatial import cKDTree

        xy = np.atleast_2d(np.asarray(xy, np.float64))
        lo, hi = self._bounds
        inside = np.all((xy >= lo[:2] + robot_radius) & (xy <= hi[:2] - robot_radius), 1) & self.on_floor(xy)
        if not hasattr(self, "_tree"):
            self._tree = cKDTree(self._obstacles) if len(self._obstacles) else None
        if self._tree is None:
            return inside
        d, _ = self._tree.query(xy)
        return inside & (d > robot_radius)

    def reachable(self, xy, robot_radius: float):
        """(M, 2) -> (M,) bool: free and on the walkable floor, the largest connected piece of
        free floor (``sim.floor``).  The assetcoop apartment's two western rooms have no
        doorway from it: free, but no robot gets there."""
        return on_walkable(self, xy, robot_radius)

    def sample_free(self, n: int, rng, robot_radius: float = 0.25, *, clearance: float = 0.0):
        """(n, 2) positions drawn uniformly over the floor a robot of ``robot_radius`` reaches
        (:meth:`reachable`), each with ``clearance`` more room around it than the robot needs."""
        lo, hi = self._bounds
        out, total = [], 0
        for _ in range(1000):
            xy = rng.uniform(lo[:2], hi[:2], (8 * n + 32, 2))
            xy = xy[sample_mask(self, xy, robot_radius, clearance)]
            out.append(xy)
            total += len(xy)
            if total >= n:
                break
        if total < n:
            raise RuntimeError(f"found only {total} free positions in {self.name}")
        return np.concatenate(out)[:n]

    def test_poses(self, n: int, seed: int = 0, robot_radius: float = 0.25):
        rng = np.random.default_rng(seed)
        xy = self.sample_free(n, rng, robot_radius)
        theta = rng.uniform(-math.pi, math.pi, n)
        return camera_pose(xy[:, 0], xy[:, 1], theta, self.floor_z + self.camera_height)

    def surface_samples(self, n: int, seed: int = 0) -> np.ndarray:
        """(n, 3) points uniformly by area on the mesh's triangles inside ``bounds``."""
        rng = np.random.default_rng(seed)
        lo, hi = self._bounds
        c = self.triangles.mean(1)
        tri = self.triangles[np.all((c >= lo - 1e-6) & (c <= hi + 1e-6), 1)]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        pick = rng.choice(len(tri), n, p=area / area.sum())
        return _sample_triangles(tri[pick], rng)


def _floor_height(tri) -> float:
    """The walking surface: the height holding the most upward-facing horizontal area."""
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.maximum(np.linalg.norm(n, axis=1), 1e-12)
    up = n[:, 2] > 0.95 * norm
    if not up.any():
        return float(tri[:, :, 2].min())
    bins = np.round(tri[up, :, 2].mean(1) * 100).astype(np.int64)
    values, inverse = np.unique(bins, return_inverse=True)
    weight = np.bincount(inverse, weights=0.5 * norm[up])
    return float(values[np.argmax(weight)] / 100.0)


def _sample_triangles(tri, rng):
    r1 = np.sqrt(rng.uniform(0, 1, len(tri)))[:, None]
    r2 = rng.uniform(0, 1, len(tri))[:, None]
    return (1 - r1) * tri[:, 0] + r1 * (1 - r2) * tri[:, 1] + r1 * r2 * tri[:, 2]


def write_egg(path: str, boxes_lo, boxes_hi, *, color=(0.8, 0.8, 0.8)) -> None:
    """Writes axis-aligned boxes as a Panda3D .egg mesh (tests: mesh vs ray caster)."""
    verts, polys = [], []
    for lo, hi in zip(np.asarray(boxes_lo, float), np.asarray(boxes_hi, float)):
        c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        base = len(verts)
        verts.extend(c.tolist())
        # Corner index = 4 ix + 2 iy + iz.
        for quad in ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)):
            polys.append([base + q for q in quad])
    lines = ["<CoordinateSystem> { Z-Up }", "<VertexPool> pool {"]
    for i, v in enumerate(verts):
        lines.append(f"  <Vertex> {i} {{ {v[0]:.6f} {v[1]:.6f} {v[2]:.6f} <RGBA> {{ {color[0]} {color[1]} {color[2]} 1 }} }}")
    lines.append("}")
    lines.append("<Group> boxes {")
    for p in polys:
        lines.append(f"  <Polygon> {{ <VertexRef> {{ {' '.join(map(str, p))} <Ref> {{ pool }} }} }}")
    lines.append("}")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def assetcoop_apartment_path() -> str:
    """Path of the furnished apartment of the PyPI package panda3d-assetcoop."""
    try:
        import assetcoop
    except ImportError as e:
        raise ImportError("the 'apartment' scene needs panda3d-assetcoop: pip install 'rtguide-jax[mesh]'") from e
    path = os.path.join(os.path.dirname(assetcoop.__file__), "bam", "models", "scenes", "appartment.bam")
    if not os.path.exists(path):
        raise FileNotFoundError(f"panda3d-assetcoop has no {path}")
    return path
