"""How the planner checks its robot's body: cost and safety of three models, on one map, interleaved.

* ``ball``: one ball at 0.3 m (``PlannerConfig.check_heights=(0.3,)``, the explorer's default);
* ``heights3``: balls at 0.3, 0.7 and 1.0 m (three queries per point);
* ``column``: a vertical capsule from 0.3 to 1.0 m (``check_column=0.7``, one query per point).

The map stands in for a converged one: ``n`` Gaussians sampled uniformly by area on the scene's
true surfaces (radius half their median nearest-neighbour spacing).  The same start / goal pairs
(free floor positions 2-5 m apart) are planned with each model, the models interleaved per pair,
with the explorer's planner settings.  Reported per model: median and total plan time, collision
points checked, statuses, and how many chosen trajectories touch the ground truth (the scene's
``is_free`` at the robot radius, sampled 32 times per primitive): the obstacles a model misses.

Usage:  python experiments/body_check_ab.py [--scene apartment] [--pairs 40] [--tag _x]
        -> experiments/results/body_check_ab{tag}.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

import rtguide_jax as rg
from rtguide_jax import explore
from rtguide_jax.plan import collision, primitives, search

MODELS = {"ball": dict(check_heights=(0.3,)), "heights3": dict(check_heights=(0.3, 0.7, 1.0)),
          "column": dict(check_heights=(0.3,), check_column=0.7)}


def surface_map(scene, n, seed=0):
    pts = np.asarray(scene.surface_samples(n, seed), np.float64)
    pts[:, 2] -= float(getattr(scene, "floor_z", 0.0))  # heights above the floor, as the explorer's
    d, _ = cKDTree(pts).query(pts, k=2)
    r = 0.5 * float(np.median(d[:, 1]))
    return rg.Gaussians.create(pts.astype(np.float32), np.full(n, r, np.float32), np.full((n, 3), 0.5, np.float32),
                               np.full(n, 0.9, np.float32)), r


def touches(scene, traj, cfg, robot_radius):
    """Whether the trajectory's robot leaves the ground truth's free space anywhere."""
    s = jnp.asarray(traj.states[0], jnp.float32)
    for u in traj.controls:
        _, samples = primitives.expand(s, jnp.asarray(u)[None], cfg.dt, 32)
        if not scene.is_free(np.asarray(samples)[0, :, :2], robot_radius).all():
            return True
        s = primitives.integrate(s, jnp.asarray(u), cfg.dt)
    return False


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="apartment")
    ap.add_argument("--gaussians", type=int, default=150_000)
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=None,
                    help="the planner's wall-time limit per plan (default: the explorer's); a large one "
                         "times every model's whole search (the expansion limit still holds)")
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    scene = rg.sim.make_scene(args.scene)
    base = explore.ExploreConfig().planner
    if args.time_limit is not None:
        base = dataclasses.replace(base, time_limit=float(args.time_limit))
    robot_radius = explore.ExploreConfig().robot_radius
    g, r = surface_map(scene, args.gaussians, args.seed)
    cfgs = {k: dataclasses.replace(base, **v) for k, v in MODELS.items()}
    rows = {k: {"plan_s": [], "checked": [], "expansions": [], "status": {}, "touches": 0, "build_s": 0.0}
            for k in MODELS}
    idx = {}
    for k, cfg in cfgs.items():
        t0 = time.perf_counter()
        idx[k] = collision.CollisionIndex.build(g, cfg.robot_radius, cfg.radius_scale, heights=cfg.check_heights,
                                                column=cfg.check_column)
        jax.block_until_ready(idx[k].order)
        rows[k]["build_s"] = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    free = scene.sample_free(20 * args.pairs, rng, robot_radius)
    pairs = []
    for a in free:
        d = np.linalg.norm(free - a, axis=1)
        ok = np.flatnonzero((d > 2.0) & (d < 5.0))
        if len(ok):
            pairs.append((a, free[rng.choice(ok)], rng.uniform(-np.pi, np.pi)))
        if len(pairs) == args.pairs + 1:
            break
    for k, cfg in cfgs.items():  # compile every query shape once, untimed
        search.plan(np.r_[pairs[0][0], pairs[0][2]], pairs[0][1], idx[k].check, None, cfg)
    for i, (a, b, yaw) in enumerate(pairs[1:]):
        order = list(cfgs) if i % 2 == 0 else list(cfgs)[::-1]
        for k in order:
            cfg = cfgs[k]
            res = search.plan(np.r_[a, yaw], b, idx[k].check, None, cfg)
            row = rows[k]
            row["plan_s"].append(res.time_s)
            row["checked"].append(res.checked_points)
            row["expansions"].append(res.expansions)
            row["status"][res.status] = row["status"].get(res.status, 0) + 1
            if res.chosen is not None and len(res.chosen.controls):
                row["touches"] += int(touches(scene, res.chosen, cfg, robot_radius))
        print(f"pair {i + 1}/{len(pairs) - 1}: " + "  ".join(
            f"{k} {rows[k]['plan_s'][-1] * 1e3:.0f} ms" for k in cfgs), flush=True)
    summary = {k: {"median_plan_s": float(np.median(v["plan_s"])), "total_plan_s": float(np.sum(v["plan_s"])),
                   "median_checked_points": float(np.median(v["checked"])),
                   "median_expansions": float(np.median(v["expansions"])), "status": v["status"],
                   "chosen_touching_ground_truth": v["touches"], "index_build_s": v["build_s"],
                   "check": MODELS[k]} for k, v in rows.items()}
    out = {"scene": args.scene, "floor_z": float(getattr(scene, "floor_z", 0.0)), "gaussians": args.gaussians, "gaussian_radius": r, "pairs": len(pairs) - 1,
           "summary": summary, "per_pair": {k: {"plan_s": v["plan_s"], "checked": v["checked"]} for k, v in rows.items()},
           "planner": dataclasses.asdict(base), "machine": platform.processor() or platform.machine(),
           "cpu_count": os.cpu_count(), "jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"body_check_ab{args.tag}.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    for k, s in summary.items():
        print(f"{k:9s} median {s['median_plan_s'] * 1e3:6.0f} ms  total {s['total_plan_s']:6.1f} s  "
              f"points {s['median_checked_points']:7.0f}  statuses {s['status']}  touching GT "
              f"{s['chosen_touching_ground_truth']}", flush=True)
    print("wrote", path)


if __name__ == "__main__":
    main()
