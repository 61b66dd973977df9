"""An explorer's state as (arrays, JSON meta), and back: what ``io.save_checkpoint`` writes.

Version 2 (this one): the map, the optimiser's state, the uncertainty and the keyframes as arrays;
the robot, the logs and the mapper's counters as meta; the policy's own state under ``policy``
(arrays prefixed ``policy_``); the run's settings as ``config`` (``config.to_dict``) and its seed.
Version 1 (no ``version`` key: a flat config and the policies' state at the top level) loads
through :func:`migrate`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax import info, mapping
from rtguide_jax.explore import config as config_mod
from rtguide_jax.policies.base import rng_state
from rtguide_jax.types import Gaussians, Pose

VERSION = 2
_PREFIX = "policy_"


def state_dict(ex) -> tuple[dict, dict]:
    g, mapper = ex.mapper.gaussians, ex.mapper
    leaves = jax.tree_util.tree_leaves(mapper.opt_state)
    arrays = {"g_" + f.name: np.asarray(getattr(g, f.name)) for f in dataclasses.fields(g)}
    arrays.update({f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)})
    arrays["u_value"], arrays["u_seen"] = np.asarray(ex.uncertainty.value), np.asarray(ex.uncertainty.seen)
    for i, kf in enumerate(mapper.keyframes):
        arrays[f"kf_rgb_{i}"], arrays[f"kf_depth_{i}"] = np.asarray(kf.rgb), np.asarray(kf.depth)
        arrays[f"kf_R_{i}"], arrays[f"kf_t_{i}"] = np.asarray(kf.pose.R), np.asarray(kf.pose.t)
    arrays["seen_grid"], arrays["seen_origin"] = np.asarray(ex.seen.grid), np.asarray(ex.seen.origin)
    p_arrays, p_meta = ex.policy.state_dict()
    arrays.update({_PREFIX + k: np.asarray(v) for k, v in p_arrays.items()})
    meta = {"version": VERSION, "seed": ex.seed, "config": config_mod.to_dict(ex.cfg),
            "step": ex.step_count, "sim_time": ex.sim_time, "state": ex.state.tolist(),
            "collisions": ex.collisions, "contacts": ex.contacts, "stuck": ex.stuck, "log": ex.log,
            "finished": ex.finished, "finished_at": ex.finished_at,
            "history": ex.history, "mapper_rng": rng_state(mapper.rng),
            "mapper": {"frames_seen": mapper.frames_seen, "max_pairs": mapper.max_pairs,
                       "n_keyframes": len(mapper.keyframes), "n_opt": len(leaves)},
            "policy": p_meta}
    return arrays, meta


def load_state_dict(ex, arrays: dict, meta: dict) -> None:
    """Restores ``ex`` (made with the checkpoint's config and seed) from a checkpoint of any version."""
    arrays, meta = migrate(arrays, meta)
    mapper = ex.mapper
    g = Gaussians(**{f.name: jnp.asarray(arrays["g_" + f.name]) for f in dataclasses.fields(Gaussians)})
    mapper.gaussians = g
    treedef = jax.tree_util.tree_structure(mapper.optimizer.init(g))
    mapper.opt_state = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(arrays[f"opt_{i}"]) for i in range(meta["mapper"]["n_opt"])])
    ex.uncertainty = info.Uncertainty(jnp.asarray(arrays["u_value"]), jnp.asarray(arrays["u_seen"]))
    mapper.keyframes = [
        mapping.Frame(jnp.asarray(arrays[f"kf_rgb_{i}"]), jnp.asarray(arrays[f"kf_depth_{i}"]),
                      Pose(jnp.asarray(arrays[f"kf_R_{i}"]), jnp.asarray(arrays[f"kf_t_{i}"])))
        for i in range(meta["mapper"]["n_keyframes"])]
    mapper.frames_seen, mapper.max_pairs = meta["mapper"]["frames_seen"], meta["mapper"]["max_pairs"]
    mapper.rng.bit_generator.state = meta["mapper_rng"]
    ex.step_count, ex.sim_time = meta["step"], meta["sim_time"]
    ex.state = np.asarray(meta["state"], np.float64)
    ex.collisions, ex.stuck = meta["collisions"], meta["stuck"]
    ex.contacts = list(meta.get("contacts", []))
    ex.finished, ex.finished_at = meta.get("finished"), meta.get("finished_at")
    ex.log, ex.history = meta["log"], meta["history"]
    if "seen_grid" in arrays:  # a checkpoint made before the seen grid existed starts it empty
        # (it ran with first_segment "map": config_mod.V2_MISSING)
        ex.seen.set_grid(arrays["seen_grid"], arrays["seen_origin"])
    ex.mark_footprint()
    ex.policy.load_state_dict({k[len(_PREFIX):]: v for k, v in arrays.items() if k.startswith(_PREFIX)},
                              meta["policy"])


# Version 1 kept these policy arrays and meta keys at the top level (array: its version-2 name).
_V1_POLICY_ARRAYS = {"frontier_grid": "frontier_grid", "seen_grid": "floor_grid"}
_V1_POLICY_META = ("graph", "rng", "target", "abandoned", "survey", "survey_done_at", "frontier_done")


_META_KEYS = ("step", "sim_time", "state", "collisions", "stuck", "log", "history", "mapper", "mapper_rng")
_ARRAY_KEYS = ("g_means", "g_active", "u_value", "u_seen")


def check(arrays: dict, meta: dict) -> None:
    """Raises ValueError unless (arrays, meta) is an exploration checkpoint this code can resume."""
    missing = [k for k in _META_KEYS if k not in meta] + [k for k in _ARRAY_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"not a checkpoint of an exploration run (no {', '.join(missing)})")
    migrate(arrays, meta)


def migrate(arrays: dict, meta: dict) -> tuple[dict, dict]:
    """A checkpoint of any version as a version-2 one (the one migration table of checkpoints)."""
    version = meta.get("version", 1)
    if version == VERSION:
        if isinstance(meta.get("config"), dict):
            meta = {**meta, "config": config_mod.fill_v2(meta["config"])}
        return arrays, meta
    if version != 1:
        raise ValueError(f"checkpoint version {version} is newer than this rtguide_jax reads ({VERSION})")
    arrays = dict(arrays)
    for old, new in _V1_POLICY_ARRAYS.items():
        if old in arrays:
            arrays[_PREFIX + new] = arrays.pop(old)
    for k in [k for k in arrays if k.startswith("h_train_")]:
        arrays[_PREFIX + k] = arrays.pop(k)
    flat = meta.get("config", {})
    policy = {k: meta[k] for k in _V1_POLICY_META if k in meta}
    meta = {k: v for k, v in meta.items() if k not in _V1_POLICY_META}
    meta.update(version=VERSION, seed=flat.get("seed"), config=config_mod.from_v1(flat), policy=policy)
    return arrays, meta
