"""A look inside the loop: a live viser scene, or a rerun recording (extra ``viz``).

:func:`snapshot` gathers what the robot is thinking after a step, as plain NumPy arrays: the
map's Gaussians, the trajectory so far, the motion primitives from the robot's state (free
ones green, colliding ones red, checked against the last plan's collision index), the A*
candidates and the chosen one, region utilities, and the camera frustum.  Two sinks show it:

* :class:`ViserView` serves a viser scene (Gaussian splats through viser's splat API), bound to
  127.0.0.1 unless told otherwise;
* :class:`RerunRecorder` writes the same to a rerun ``.rrd`` file, one time step per loop step.

Neither module is imported unless a sink is made, so the loop pays nothing when they are off.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rtguide_jax.types import Pose

FREE_RGB = (40, 180, 60)
BLOCKED_RGB = (220, 40, 40)
CANDIDATE_RGB = (60, 120, 230)
CHOSEN_RGB = (250, 180, 0)
TRAJECTORY_RGB = (20, 20, 20)
FRUSTUM_RGB = (230, 0, 230)  # not viser's default (20, 20, 20): the frustum sits on the trajectory's end


@dataclasses.dataclass
class Snapshot:
    step: int
    sim_time: float
    centers: np.ndarray  # (N, 3) active Gaussians
    radii: np.ndarray  # (N,)
    colors: np.ndarray  # (N, 3) in [0, 1]
    opacities: np.ndarray  # (N,)
    trajectory: np.ndarray  # (K, 3) robot positions so far (at the camera's height)
    primitives: list  # [(S, 3) polyline] from the robot's state
    primitive_free: np.ndarray  # (len(primitives),) bool
    candidates: list  # [(L, 3) polyline] A* candidates of the last plan
    chosen: np.ndarray | None  # (L, 3) the chosen candidate
    region_centres: np.ndarray  # (R, 3)
    region_utility: np.ndarray  # (R,)
    camera: Pose  # camera-to-world (x right, y down, z forward)
    fov_y: float  # radians
    aspect: float


def _gaussian_arrays(g, max_gaussians):
    active = np.asarray(g.active) > 0.5
    idx = np.flatnonzero(active)
    if max_gaussians is not None and len(idx) > max_gaussians:
        idx = idx[np.linspace(0, len(idx) - 1, max_gaussians).astype(int)]
    means = np.asarray(g.means)[idx]
    radii = np.exp(np.asarray(g.log_radii)[idx])
    colors = np.clip(np.asarray(g.colors)[idx], 0.0, 1.0)
    opac = 1.0 / (1.0 + np.exp(-np.asarray(g.logit_opacities)[idx]))
    return means.astype(np.float32), radii.astype(np.float32), colors.astype(np.float32), opac.astype(np.float32)


def snapshot(explorer, *, max_gaussians: int | None = 200_000) -> Snapshot:
    """What the explorer knows and plans after its last step (host NumPy arrays)."""
    from rtguide_jax.plan import primitives, search

    ex = explorer
    cfg = ex.cfg
    h = cfg.camera.height_m
    centers, radii, colors, opac = _gaussian_arrays(ex.mapper.gaussians, max_gaussians)
    traj = np.array([[r["x"], r["y"], h] for r in ex.log], np.float32).reshape(-1, 3)
    # The primitives from the robot's state, each checked as the planner checks it.
    pc = cfg.planner
    ends, samples = primitives.expand(np.asarray(ex.state, np.float32), ex.controls, pc.dt, pc.samples_per_primitive)
    samples = np.asarray(samples)  # (K, S, 3)
    moving = ~((ex.controls[:, 0] == 0) & (ex.controls[:, 1] == 0))
    samples = samples[moving]
    idx = ex.last_index
    if idx is not None:
        pts = search.sample_points(samples, pc.check_heights)
        hit = np.asarray(idx.check(pts)).reshape(len(samples), -1).any(axis=1)
    else:
        hit = np.zeros(len(samples), bool)
    prims = [np.c_[s[:, :2], np.full(len(s), h)].astype(np.float32) for s in samples]
    res = ex.last_plan
    cands, chosen = [], None
    if res is not None:
        cands = [np.c_[c.states[:, :2], np.full(len(c.states), h)].astype(np.float32) for c in res.candidates]
        if res.chosen is not None:
            chosen = np.c_[res.chosen.states[:, :2], np.full(len(res.chosen.states), h)].astype(np.float32)
    reg = ex.last_regions
    if reg is not None:
        om = np.asarray(reg.omega)
        keep = np.asarray(reg.counts) > 0
        rc = np.asarray(reg.centroids)[keep].astype(np.float32)
        ru = om[keep].astype(np.float32)
    else:
        rc, ru = np.zeros((0, 3), np.float32), np.zeros((0,), np.float32)
    intr = ex.intr
    return Snapshot(step=ex.step_count, sim_time=float(ex.sim_time), centers=centers, radii=radii, colors=colors,
                    opacities=opac, trajectory=traj, primitives=prims, primitive_free=~hit, candidates=cands,
                    chosen=chosen, region_centres=rc, region_utility=ru, camera=ex.pose(),
                    fov_y=2.0 * math.atan(intr.height / (2.0 * intr.fy)), aspect=intr.width / intr.height)


def _segments(polylines):
    """[(S, 3)] -> (sum(S - 1), 2, 3) line segments."""
    segs = [np.stack([p[:-1], p[1:]], 1) for p in polylines if len(p) > 1]
    return np.concatenate(segs) if segs else np.zeros((0, 2, 3), np.float32)


def _utility_rgb(u):
    """Region utility -> colour (blue low, red high) as uint8 (R, 3)."""
    if len(u) == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = float(np.min(u)), float(np.max(u))
    s = (u - lo) / max(hi - lo, 1e-9)
    return (np.stack([s, 0.2 + 0.0 * s, 1.0 - s], 1) * 255).astype(np.uint8)


def _wxyz(R):
    """Rotation matrix -> unit quaternion (w, x, y, z)."""
    R = np.asarray(R, np.float64)
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


class ViserView:
    """A viser server showing the explorer; ``update(explorer)`` after each step, ``close()`` at the end."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, *, max_gaussians: int | None = 200_000):
        try:
            import viser
        except ImportError as e:  # pragma: no cover - the extra is installed in CI
            raise ImportError("the live view needs the 'viz' extra: pip install 'rtguide-jax[viz]'") from e
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host, self.port = host, self.server.get_port()
        self.max_gaussians = max_gaussians
        self.updates = 0

    def update(self, explorer) -> Snapshot:
        s = snapshot(explorer, max_gaussians=self.max_gaussians)
        sc = self.server.scene
        if len(s.centers):
            cov = (s.radii**2)[:, None, None] * np.eye(3, dtype=np.float32)[None]  # isotropic
            sc.add_gaussian_splats("/map/gaussians", centers=s.centers, covariances=cov, rgbs=s.colors,
                                   opacities=s.opacities[:, None])
        if len(s.trajectory) > 1:
            sc.add_line_segments("/robot/trajectory", _segments([s.trajectory]), TRAJECTORY_RGB, thickness=0.02)
        free = [p for p, f in zip(s.primitives, s.primitive_free) if f]
        blocked = [p for p, f in zip(s.primitives, s.primitive_free) if not f]
        for name, lines, rgb in (("free", free, FREE_RGB), ("blocked", blocked, BLOCKED_RGB),
                                 ("candidates", s.candidates, CANDIDATE_RGB)):
            segs = _segments(lines)
            if len(segs):
                sc.add_line_segments(f"/plan/{name}", segs, rgb, thickness=0.015)
            else:
                sc.add_line_segments(f"/plan/{name}", np.zeros((1, 2, 3), np.float32), rgb, visible=False)
        if s.chosen is not None:
            sc.add_line_segments("/plan/chosen", _segments([s.chosen]), CHOSEN_RGB, thickness=0.03)
        if len(s.region_centres):
            sc.add_point_cloud("/regions/utility", s.region_centres, _utility_rgb(s.region_utility), point_size=0.25,
                               point_shape="circle")
        sc.add_camera_frustum("/robot/camera", fov=s.fov_y, aspect=s.aspect, scale=0.3, color=FRUSTUM_RGB,
                              wxyz=_wxyz(s.camera.R), position=np.asarray(s.camera.t, np.float64))
        self.updates += 1
        return s

    def close(self):
        self.server.stop()


class RerunRecorder:
    """Records the explorer to a rerun ``.rrd`` file; ``update(explorer)`` after each step, ``close()`` at the end."""

    def __init__(self, path: str, *, max_gaussians: int | None = 200_000):
        try:
            import rerun as rr
        except ImportError as e:  # pragma: no cover - the extra is installed in CI
            raise ImportError("recording needs the 'viz' extra: pip install 'rtguide-jax[viz]'") from e
        self.rr = rr
        self.path = path
        self.rec = rr.RecordingStream("rtguide_jax")
        self.rec.save(path)
        self.max_gaussians = max_gaussians
        self.updates = 0

    def update(self, explorer) -> Snapshot:
        rr, rec = self.rr, self.rec
        s = snapshot(explorer, max_gaussians=self.max_gaussians)
        rr.set_time("step", sequence=s.step, recording=rec)
        rr.set_time("sim_time", duration=s.sim_time, recording=rec)
        rgba = np.c_[s.colors, s.opacities[:, None]]
        rec.log("map/gaussians", rr.Points3D(s.centers, radii=s.radii, colors=rgba))
        rec.log("robot/trajectory", rr.LineStrips3D([s.trajectory], colors=[TRAJECTORY_RGB]))
        free = [p for p, f in zip(s.primitives, s.primitive_free) if f]
        blocked = [p for p, f in zip(s.primitives, s.primitive_free) if not f]
        for name, lines, rgb in (("free", free, FREE_RGB), ("blocked", blocked, BLOCKED_RGB),
                                 ("candidates", s.candidates, CANDIDATE_RGB)):
            rec.log(f"plan/{name}", rr.LineStrips3D(lines, colors=[rgb] * len(lines)))
        rec.log("plan/chosen", rr.LineStrips3D([] if s.chosen is None else [s.chosen], colors=[CHOSEN_RGB]))
        rec.log("regions/utility", rr.Points3D(s.region_centres, radii=0.25, colors=_utility_rgb(s.region_utility),
                                               labels=[f"{u:.3g}" for u in s.region_utility]))
        cam = s.camera
        rec.log("robot/camera", rr.Transform3D(translation=np.asarray(cam.t), mat3x3=np.asarray(cam.R)))
        intr = explorer.intr
        rec.log("robot/camera", rr.Pinhole(focal_length=[intr.fx, intr.fy], principal_point=[intr.cx, intr.cy],
                                           width=intr.width, height=intr.height))
        self.updates += 1
        return s

    def close(self):
        self.rec.flush()
        self.rec.disconnect()


__all__ = ["Snapshot", "snapshot", "ViserView", "RerunRecorder"]
