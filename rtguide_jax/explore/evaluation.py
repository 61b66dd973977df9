"""A run's evaluation: held-out test views (PSNR, SSIM, LPIPS, depth RMSE) and coverage."""

from __future__ import annotations

import numpy as np

from rtguide_jax import metrics, sim
from rtguide_jax.types import Pose


class Evaluator:
    """Keeps the scene's surface samples (drawn once) and scores maps against them."""

    def __init__(self, scene, cfg, intr, *, seed: int):
        self.scene, self.cfg, self.intr, self.seed = scene, cfg, intr, seed
        self._coverage_pts = None
        self._accuracy_pts = None

    def coverage_points(self) -> np.ndarray:
        if self._coverage_pts is None:
            self._coverage_pts = sim.observable_samples(self.scene, self.cfg.coverage_samples, seed=0, intr=self.intr)
        return self._coverage_pts

    def coverage(self, g, n: int | None = None) -> dict:
        """Coverage of the observable surface samples by the map ``g``; with ``n``, a quick look
        on n of them and no accuracy against the dense surface sample."""
        pts = self.coverage_points()
        if n is not None and n < len(pts):
            pts = pts[np.random.default_rng(0).choice(len(pts), n, replace=False)]
        active = np.asarray(g.active) > 0.5
        if n is not None:
            return metrics.coverage(np.asarray(g.means)[active], pts)
        if self._accuracy_pts is None:
            self._accuracy_pts = self.scene.surface_samples(self.cfg.accuracy_samples, seed=1)
        return metrics.coverage(np.asarray(g.means)[active], pts, accuracy_points=self._accuracy_pts)

    def evaluate(self, mapper, n_views: int | None = None):
        """Image metrics over the test poses (seeded by the run's seed), coverage and map size;
        and the first four views' (gt rgb, rendered rgb, gt depth, rendered depth)."""
        n_views = n_views or self.cfg.test_views
        poses = self.scene.test_poses(n_views, seed=10_000 + self.seed)
        rows, shots = [], []
        for i in range(n_views):
            pose = Pose(poses.R[i], poses.t[i])
            rgb, depth = self.scene.render(self.intr, pose)
            out = mapper.render(pose)
            rows.append(metrics.image_metrics(out.color, rgb, out.depth, depth, with_lpips=self.cfg.lpips))
            if i < 4:
                shots.append((np.asarray(rgb), np.asarray(out.color), np.asarray(depth), np.asarray(out.depth)))
        result = metrics.mean_metrics(rows)
        result.update(self.coverage(mapper.gaussians))
        result["n_gaussians"] = int(np.asarray(mapper.gaussians.num_active()))
        return result, shots


def recovery_fraction(history: list[dict]) -> float | None:
    """The fraction of the exploring steps (not those refining the map after the method finished)
    that turned in place for want of a plan."""
    steps = [h for h in history if h.get("branch") != "refine"]
    if not steps:
        return None
    return float(np.mean([h["branch"].startswith("recover") if "branch" in h else h.get("segments", 1) == 0
                          for h in steps]))
