"""FisherRF's closed loop (Jiang et al.): frontier targets scored by Fisher information.

The candidates are the six nearest frontier clusters of :class:`Frontier`; each is scored by the
information of a view at it, facing it from the robot, under the diagonal Laplace approximation
(``info.fisher_score``: sum diag(J^T J) / (H_train + lambda), lambda = 1e-6), divided by
e^(travel distance / distance_scale).  As FisherRF, only the colour image counts (no depth), and
H_train is computed when the candidates are scored, at the map's current parameters, over the
training views: the mapper's keyframes, at most ``TRAIN_VIEWS`` of them evenly spaced over the
run (the latest included; all of them is FisherRF's choice, which grows with the run).  The
information images are rendered at 64 x 48 (same field of view), all candidates in one batched call.
The chosen target is travelled to (FisherRF's loop: the next best view, then the next) and the
candidates are scored again once it is blacklisted or no frontier cluster lies within
``frontier.COMMIT_RADIUS`` of it (cleared), or after ``frontier.COMMIT_STEPS`` steps on it; until
then the nearest cluster within that radius stands for it (the frontiers shift as the map grows),
so the target may move up to that radius per step.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from rtguide_jax import info, parallel
from rtguide_jax.policies.frontier import Frontier
from rtguide_jax.types import Intrinsics, camera_pose

CANDIDATES = 6  # nearest frontier clusters scored per step
TRAIN_VIEWS = 16  # keyframes H_train is summed over (evenly spaced, the latest included)
LAMBDA = 1e-6  # FisherRF's regulariser of H_train


def train_views(n: int, most: int = TRAIN_VIEWS) -> list[int]:
    """Indices of the keyframes H_train sums over: all when n <= most, else ``most`` evenly spaced
    from the first to the latest."""
    if n <= most:
        return list(range(n))
    return sorted({int(round(k)) for k in np.linspace(0, n - 1, most)})


def candidate_poses(world, clusters, height: float):
    """The batched camera poses of the candidate views: at each cluster's centroid, facing it from
    the robot (FisherRF's and the Ensemble's candidates)."""
    states = np.array([[c["centroid"][0], c["centroid"][1],
                        math.atan2(c["centroid"][1] - world.state[1], c["centroid"][0] - world.state[0])]
                       for c in clusters])
    return camera_pose(states[:, 0], states[:, 1], states[:, 2], height)


class FisherRF(Frontier):
    name = "fisherrf"
    commits = True  # the next best view is travelled to before the next is chosen

    def __init__(self, cfg, scene, *, seed: int):
        super().__init__(cfg, scene, seed=seed)
        self.info_intr = Intrinsics.from_fov(64, 48, cfg.camera.hfov)

    def h_train(self, world):
        """diag(J^T J) of the colour images of the training views at the map's current parameters."""
        g, frames = world.mapper.gaussians, world.mapper.keyframes
        h = None
        for k in train_views(len(frames)):
            h = info.add_views(h, g, self.info_intr, frames[k].pose, rgb_only=True)
        return h

    def score(self, world, clusters) -> np.ndarray:
        top = clusters[:CANDIDATES]
        h_train = self.h_train(world)
        if h_train is None:
            return np.asarray([float(c["size"]) for c in top])
        poses = candidate_poses(world, top, self.cfg.camera.height_m)
        g = world.mapper.gaussians
        mesh = world.device_mesh if world.device_mesh is not None else parallel.make_mesh(devices=jax.devices()[:1])
        fisher = np.asarray(parallel.information_scores(g, h_train, self.info_intr, poses, mesh=mesh, metric="fisher",
                                                        lam=LAMBDA, rgb_only=True))
        return np.asarray([float(f) / math.exp(c["distance"] / self.cfg.guidance.distance_scale)
                           for f, c in zip(fisher, top)])
