"""Run outputs: metrics.json, map.ply, trajectory.csv and plots (drivers only; no library state)."""

from __future__ import annotations

import csv
import json
import os

import numpy as np

from rtguide_jax import io as rio


def write_run(out: str, explorer, *, wall_time_s: float, extra: dict | None = None) -> dict:
    """Evaluates the run and writes its outputs; ``extra`` goes into metrics.json as it is."""
    result, shots = explorer.evaluate()
    result.update(extra or {})
    result.update(wall_time_s=float(wall_time_s), scene=getattr(explorer.scene, "name", None),
                  scene_file=scene_file(explorer.scene), seed=explorer.seed, policy=explorer.cfg.policy,
                  compute_per_step_s=float(np.median([h["wall_s"] for h in explorer.history])) if explorer.history else None)
    write_map_files(out, explorer, result)
    with open(os.path.join(out, "history.json"), "w") as f:
        json.dump(explorer.history, f)
    plot_views(os.path.join(out, "views.png"), shots)
    plot_history(os.path.join(out, "metrics_over_time.png"), explorer.history)
    return result


def scene_file(scene) -> str | None:
    """The mesh file a run's scene was loaded from (``rtguide evaluate`` loads it again), or None
    for a built-in scene, which the run names instead: the mesh apartment's file lies inside the
    installed package, a path that need not exist where the run is evaluated."""
    return None if getattr(scene, "builtin", False) else getattr(scene, "path", None)


def write_map_files(out: str, explorer, result: dict) -> None:
    """What ``rtguide evaluate OUT`` reads back: map.ply, metrics.json (``result``, which names the
    scene and seed), trajectory.csv (the explorer's log: t, x, y, theta, step, event), and the
    top-down plot of the path."""
    rio.write_ply(os.path.join(out, "map.ply"), explorer.mapper.gaussians)
    with open(os.path.join(out, "trajectory.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["t", "x", "y", "theta", "step", "event"])
        w.writeheader()
        w.writerows(explorer.log)
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump({**result, "evaluation_settings": evaluation_settings(explorer)}, f, indent=2)
    plot_topdown(os.path.join(out, "topdown.png"), explorer)


def evaluation_settings(explorer) -> dict:
    """How the run's metrics were taken (its camera, the test views, the surface samples): what
    ``rtguide evaluate`` needs to give the same figures from map.ply."""
    cam, ev = explorer.cfg.camera, explorer.cfg.evaluation
    return {"width": int(cam.width), "height": int(cam.height), "hfov": float(cam.hfov),
            "test_views": int(ev.test_views), "coverage_samples": int(ev.coverage_samples),
            "accuracy_samples": int(ev.accuracy_samples), "lpips": bool(ev.lpips)}


def saved_evaluation_settings(saved: dict) -> dict:
    """:func:`evaluation_settings` of a run from its metrics.json; for a file written before they
    were recorded, the explorer's defaults under the run's camera settings where the file has them
    (the experiments' ``settings``, e.g. camera.width=80), else the defaults."""
    from rtguide_jax.explore import config

    cfg = config.ExploreConfig()
    out = {"width": cfg.camera.width, "height": cfg.camera.height, "hfov": cfg.camera.hfov,
           "test_views": cfg.evaluation.test_views, "coverage_samples": cfg.evaluation.coverage_samples,
           "accuracy_samples": cfg.evaluation.accuracy_samples, "lpips": cfg.evaluation.lpips}
    legacy = saved.get("settings") if isinstance(saved.get("settings"), dict) else {}
    for key in ("width", "height", "hfov"):
        if f"camera.{key}" in legacy:
            out[key] = legacy[f"camera.{key}"]
    for key in ("test_views", "coverage_samples", "accuracy_samples", "lpips"):
        if f"evaluation.{key}" in legacy:
            out[key] = legacy[f"evaluation.{key}"]
    recorded = saved.get("evaluation_settings") or {}
    if not isinstance(recorded, dict):
        raise ValueError(f"evaluation_settings must be an object, not {recorded!r}")
    out.update(recorded)
    for key, value in out.items():
        if key == "lpips":
            if not isinstance(value, bool):
                raise ValueError(f"evaluation setting lpips = {value!r} is not true or false")
            continue
        ok = 0.0 < float(value) < 180.0 if key == "hfov" else (float(value) == int(value) and int(value) >= 1)
        if not ok:
            raise ValueError(f"evaluation setting {key} = {value!r} is out of range")
        out[key] = float(value) if key == "hfov" else int(value)
    return out


def evaluate_map(g, scene, *, seed: int = 0, n_views: int = 20, width: int = 160, height: int = 120,
                 hfov: float = 90.0, coverage_samples: int = 20000, accuracy_samples: int | None = None,
                 lpips: bool = True, path_xy=None, misses_png: str | None = None) -> dict:
    """Metrics of a saved map against the scene: the test poses, camera and surface samples of the
    run that made it when given its :func:`evaluation_settings` (the defaults are the explorer's).

    With ``path_xy`` (the robot's (T, 2) positions, e.g. from trajectory.csv), ``result["misses"]``
    breaks the uncovered surface samples down by their distance to the path and to the map
    (:func:`metrics.coverage_misses`), and ``misses_png`` gets a top-down plot of them."""
    from rtguide_jax import metrics, sim
    from rtguide_jax import render as rr
    from rtguide_jax.types import Intrinsics, Pose

    intr = Intrinsics.from_fov(int(width), int(height), float(hfov))
    poses = scene.test_poses(n_views, seed=10_000 + seed)
    rows = []
    for i in range(n_views):
        pose = Pose(poses.R[i], poses.t[i])
        rgb, depth = scene.render(intr, pose)
        out = rr.render(g, intr, pose)
        rows.append(metrics.image_metrics(out.color, rgb, out.depth, depth, with_lpips=lpips))
    result = metrics.mean_metrics(rows)
    active = np.asarray(g.active) > 0.5
    means = np.asarray(g.means)[active]
    pts = sim.observable_samples(scene, int(coverage_samples), seed=0, intr=intr)
    dense = scene.surface_samples(int(accuracy_samples or metrics.ACCURACY_SAMPLES), seed=1)
    result.update(metrics.coverage(means, pts, accuracy_points=dense))
    result["n_gaussians"] = int(active.sum())
    if path_xy is not None:
        missed, result["misses"] = metrics.coverage_misses(means, pts, path_xy)
        if misses_png:
            plot_misses(misses_png, pts, missed, path_xy, scene.bounds, result["coverage"])
    return result


def plot_misses(path, pts, missed, path_xy, bounds, coverage):
    """Top-down: the observable surface samples the map covers (grey) and misses (red), and the
    robot's path."""
    plt = _mpl()
    path_xy = np.asarray(path_xy, np.float64).reshape(-1, 2)
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.scatter(pts[~missed, 0], pts[~missed, 1], s=0.4, c="0.7", label="covered")
    ax.scatter(pts[missed, 0], pts[missed, 1], s=0.8, c="tab:red", label="missed")
    if len(path_xy):
        ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="tab:blue", lw=0.8, label="robot path")
    lo, hi = bounds
    ax.set_xlim(lo[0] - 0.3, hi[0] + 0.3); ax.set_ylim(lo[1] - 0.3, hi[1] + 0.3)
    ax.set_aspect("equal"); ax.legend(loc="upper right", fontsize=8, markerscale=6)
    ax.set_title(f"observable surface samples: coverage {coverage:.3f} (5 cm)")
    fig.tight_layout(); fig.savefig(path, dpi=120); plt.close(fig)


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_topdown(path, explorer):
    plt = _mpl()
    g = explorer.mapper.gaussians
    active = np.asarray(g.active) > 0.5
    m = np.asarray(g.means)[active]
    u = np.asarray(explorer.uncertainty.value)[active]
    fig, ax = plt.subplots(figsize=(7, 6))
    reg = explorer.last_regions
    if reg is not None:
        lo = reg.lo  # the known box's corner
        cx, cy = reg.cell[0], reg.cell[1]
        om = np.asarray(reg.omega).reshape(reg.dims).max(axis=2)
        ax.imshow(om.T, origin="lower", extent=(lo[0], lo[0] + cx * reg.dims[0], lo[1], lo[1] + cy * reg.dims[1]),
                  cmap="Oranges", alpha=0.35)
    keep = m[:, 2] > 0.1
    sc = ax.scatter(m[keep, 0], m[keep, 1], c=np.log10(u[keep] + 1e-6), s=0.3, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="log10 uncertainty")
    traj = np.array([[r["x"], r["y"]] for r in explorer.log])
    if len(traj):
        ax.plot(traj[:, 0], traj[:, 1], "r-", lw=1.2, label="trajectory")
        ax.plot(*traj[0], "go", label="start")
        ax.plot(*traj[-1], "r^", label="end")
    lo, hi = explorer.scene.bounds
    ax.set_xlim(lo[0] - 0.3, hi[0] + 0.3); ax.set_ylim(lo[1] - 0.3, hi[1] + 0.3)
    ax.set_aspect("equal"); ax.legend(loc="upper right", fontsize=8)
    ax.set_title("map (Gaussians above the floor), region utility, trajectory")
    fig.tight_layout(); fig.savefig(path, dpi=120); plt.close(fig)


def plot_plan(path, g, res, start, goal, *, ground_band: float = 0.1):
    """Top-down view of a planned path in a map: obstacles, A* candidates, the chosen path."""
    plt = _mpl()
    active = np.asarray(g.active) > 0.5
    m = np.asarray(g.means)[active]
    keep = m[:, 2] > ground_band
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.scatter(m[keep, 0], m[keep, 1], s=0.3, c="0.4", label="obstacle Gaussians")
    for i, c in enumerate(res.candidates):
        ax.plot(c.states[:, 0], c.states[:, 1], "-", color="C0", lw=0.8, alpha=0.6, label="candidates" if i == 0 else None)
    if res.chosen is not None:
        ax.plot(res.chosen.states[:, 0], res.chosen.states[:, 1], "-", color="C1", lw=2.0, label="chosen")
    ax.plot(start[0], start[1], "go", label="start")
    ax.plot(goal[0], goal[1], "r*", ms=12, label="goal")
    ax.set_aspect("equal"); ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"plan: {res.status}, {res.expansions} expansions, {res.time_s:.2f} s")
    fig.tight_layout(); fig.savefig(path, dpi=120); plt.close(fig)


def plot_views(path, shots):
    if not shots:
        return
    rows = [np.concatenate([rio.to_uint8(rgb), rio.to_uint8(col), rio.depth_to_rgb(d, 5.0),
                            rio.depth_to_rgb(np.where(d > 0, dh, 0), 5.0)], 1) for rgb, col, d, dh in shots]
    rio.save_png(path, np.concatenate(rows, 0))


def plot_history(path, history):
    if not history:
        return
    plt = _mpl()
    t = [h["sim_time_s"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    axes[0].plot(t, [h["n_gaussians"] for h in history]); axes[0].set_title("Gaussians")
    cov = [(h["sim_time_s"], h["coverage"]) for h in history if h.get("coverage") is not None]
    if cov:
        axes[1].plot(*zip(*cov), "o-")
    axes[1].set_title("coverage (2k samples)"); axes[1].set_ylim(0, 1)
    axes[2].plot(t, [h["wall_s"] for h in history]); axes[2].set_title("compute per step [s]")
    for ax in axes:
        ax.set_xlabel("simulated time [s]"); ax.grid(alpha=0.3)
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)
