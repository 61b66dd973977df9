"""The Ensemble baseline (the paper's Sec. V, Tables I and III): candidate views scored by the
variance across an ensemble of maps trained with the leave-one-out procedure at each step.

The candidates are those of :class:`FisherRF` (the six nearest frontier clusters, each seen from a
view at its centroid facing it from the robot, the score divided by e^(travel distance /
distance_scale)): the paper implements its closed-loop Ensemble "similarly" to its FisherRF.  At
each scoring, ``MODELS`` maps are made from the current one: model k is the map optimised for
``ITERATIONS`` more steps over the latest ``MODELS`` keyframes less the k-th of them (leave one
out; ``OnlineMapper.fine_tuned``, a fresh optimiser state each), so the models differ where the
map rests on one view only.  Each model renders each candidate at the mapper's camera; a
candidate's score is the patch-wise variance: every image average-pooled into ``PATCH`` x
``PATCH`` pixel patches, the variance over the models of each patch's colour, summed over the
channels and averaged over the patches (patches, not pixels: a sub-pixel shift of an edge between
two models is no disagreement about the scene).  The paper trains 5 models; ``ITERATIONS`` is the
explorer's per-frame budget halved, so the ensemble costs 2.5 mapping rounds per scoring.  As
FisherRF's, a chosen target is travelled to before the candidates are scored again.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from rtguide_jax.policies.fisherrf import CANDIDATES, candidate_poses
from rtguide_jax.policies.frontier import Frontier

MODELS = 5  # the paper's ensemble size
ITERATIONS = 5  # optimiser steps per model and scoring (the explorer maps each frame with 10)
PATCH = 8  # pixels per patch edge


def patch_variance(images) -> jnp.ndarray:
    """(K, H, W, 3) renders of K models -> the patch-wise variance score (see the module doc)."""
    k, h, w, c = images.shape
    hp, wp = h // PATCH, w // PATCH
    pooled = images[:, : hp * PATCH, : wp * PATCH].reshape(k, hp, PATCH, wp, PATCH, c).mean(axis=(2, 4))
    return jnp.mean(jnp.sum(jnp.var(pooled, axis=0), axis=-1))


def leave_one_out(n_frames: int, models: int = MODELS) -> list[list[int]]:
    """For each model, the indices (into the latest ``min(n_frames, models)`` keyframes, oldest
    first) it trains on: all but one, a different one per model (cycling when there are fewer
    frames than models); with a single frame every model trains on it."""
    m = min(n_frames, models)
    if m <= 1:
        return [[0] * (m > 0) for _ in range(models)]
    return [[i for i in range(m) if i != k % m] for k in range(models)]


def loo_models(mapper, seed: int, models: int = MODELS, iterations: int = ITERATIONS) -> list:
    """The leave-one-out ensemble of ``mapper``'s current map: ``models`` maps, model k optimised
    for ``iterations`` steps over the latest ``models`` keyframes less the k-th of them (frames
    drawn with seed ``seed + k``)."""
    frames = mapper.keyframes[-models:]
    return [mapper.fine_tuned([frames[i] for i in keep], iterations, seed=(seed + k) % (2 ** 32))
            for k, keep in enumerate(leave_one_out(len(frames), models))]


def ensemble_scores(mapper, models: list, poses) -> np.ndarray:
    """(P,) the patch-wise variance of the models' renders at each of the P ``poses`` (a batched Pose)."""
    out = []
    for i in range(poses.R.shape[0]):
        pose = type(poses)(poses.R[i], poses.t[i])
        out.append(float(patch_variance(jnp.stack([mapper.render_gaussians(g, pose).color for g in models]))))
    return np.asarray(out)


class Ensemble(Frontier):
    name = "ensemble"
    commits = True  # the next best view is travelled to before the next is chosen

    def __init__(self, cfg, scene, *, seed: int):
        super().__init__(cfg, scene, seed=seed)
        self.seed = seed
        self.scorings = 0  # how many times candidates were scored (each model's draw of frames)

    def models(self, world) -> list:
        """The leave-one-out ensemble of the current map (MODELS maps)."""
        out = loo_models(world.mapper, self.seed * 1_000_003 + self.scorings * MODELS)
        self.scorings += 1
        return out

    def score(self, world, clusters) -> np.ndarray:
        top = clusters[:CANDIDATES]
        if len(world.mapper.keyframes) < 2:  # nothing to leave out yet
            return np.asarray([float(c["size"]) for c in top])
        poses = candidate_poses(world, top, self.cfg.camera.height_m)
        variance = ensemble_scores(world.mapper, self.models(world), poses)
        return np.asarray([float(v) / math.exp(c["distance"] / self.cfg.guidance.distance_scale)
                           for v, c in zip(variance, top)])

    def state_dict(self):
        arrays, meta = super().state_dict()
        meta["ensemble_scorings"] = self.scorings
        return arrays, meta

    def load_state_dict(self, arrays, meta):
        super().load_state_dict(arrays, meta)
        self.scorings = int(meta.get("ensemble_scorings", 0))
