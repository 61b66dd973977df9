"""FisherRF's closed loop (Jiang et al.): frontier targets scored by Fisher information.

The candidates are the six nearest frontier clusters of :class:`Frontier`; each is scored by the
information of a view at it, facing it from the robot, given the training views' Hessian H_train
(diagonal Laplace approximation, ``info.information_scores`` with ``metric="fisher"``), divided by
e^(travel distance / distance_scale).  H_train accumulates diag(J^T J) of each step's view.  The
information images are rendered at 64 x 48 (same field of view), all targets in one batched call.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from rtguide_jax import info, parallel
from rtguide_jax.policies.frontier import Frontier
from rtguide_jax.types import Gaussians, Intrinsics, camera_pose

CANDIDATES = 6  # nearest frontier clusters scored per step


class FisherRF(Frontier):
    name = "fisherrf"

    def __init__(self, cfg, scene, *, seed: int):
        super().__init__(cfg, scene, seed=seed)
        self.info_intr = Intrinsics.from_fov(64, 48, cfg.camera.hfov)
        self.h_train: Gaussians | None = None

    def score(self, world, clusters) -> np.ndarray:
        top = clusters[:CANDIDATES]
        if self.h_train is None:
            return np.asarray([float(c["size"]) for c in top])
        states = np.array([[c["centroid"][0], c["centroid"][1],
                            math.atan2(c["centroid"][1] - world.state[1], c["centroid"][0] - world.state[0])]
                           for c in top])
        poses = camera_pose(states[:, 0], states[:, 1], states[:, 2], self.cfg.camera.height_m)
        g = world.mapper.gaussians
        mesh = world.device_mesh if world.device_mesh is not None else parallel.make_mesh(devices=jax.devices()[:1])
        fisher = np.asarray(parallel.information_scores(g, info.conform(self.h_train, g), self.info_intr, poses,
                                                        mesh=mesh, metric="fisher"))
        return np.asarray([float(f) / math.exp(c["distance"] / self.cfg.guidance.distance_scale)
                           for f, c in zip(fisher, top)])

    def after_step(self, world) -> None:
        super().after_step(world)
        self.h_train = info.add_views(self.h_train, world.mapper.gaussians, self.info_intr, world.pose())

    def state_dict(self):
        arrays, meta = super().state_dict()
        if self.h_train is not None:
            arrays.update({"h_train_" + f: np.asarray(getattr(self.h_train, f)) for f in info.PARAMETER_FIELDS + ("active",)})
        return arrays, meta

    def load_state_dict(self, arrays, meta):
        super().load_state_dict(arrays, meta)
        if "h_train_means" in arrays:
            import jax.numpy as jnp

            self.h_train = Gaussians(**{f: jnp.asarray(arrays["h_train_" + f]) for f in info.PARAMETER_FIELDS + ("active",)})
