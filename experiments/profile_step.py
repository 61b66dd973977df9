"""Where an explorer step's time goes: cProfile over steps of the closed loop (issue 6).

Runs the explorer (default config) on a scene for ``--warmup`` steps, then profiles ``--steps``
more with cProfile and reports, per step, the wall time, the planner's and mapper's parts (the
step history) and the cumulative time of the functions that matter (mapping frame, planning,
A*, collision queries, index build, guidance, utilities, free-space grid).  JAX dispatches
asynchronously: a mapping round's train steps are waited for at its first host read (the
pruning mask), so mapping time shows under ``add_frame`` as a whole, not under its parts.

Usage:  python experiments/profile_step.py [--scene apartment0] [--warmup 80] [--steps 30] [--tag T]
Writes experiments/results/profile_step[_TAG].json.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import platform
import pstats
import time

import jax
import numpy as np

from rtguide_jax import explore, sim

WATCH = {
    "add_frame": ("mapping.py", "add_frame"),
    "plan": ("explore.py", "plan"),
    "astar": ("search.py", "astar"),
    "collision_hit_counts": ("collision.py", "hit_counts"),
    "collision_index_build": ("collision.py", "build"),
    "guidance_goal": ("explore.py", "_guidance_goal"),
    "view_utility": ("explore.py", "_utility"),
    "graph_plan": ("graph.py", "plan"),
    "free_grid_integrate": ("baselines.py", "integrate"),
    "densify": ("mapping.py", "_densify"),
    "recover": ("explore.py", "_recover"),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="apartment0")
    ap.add_argument("--warmup", type=int, default=80)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    ex = explore.Explorer(sim.make_scene(args.scene), explore.ExploreConfig(), seed=args.seed)
    for _ in range(args.warmup):
        ex.step()
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for _ in range(args.steps):
        ex.step()
    prof.disable()
    wall = time.perf_counter() - t0
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    parts = {}
    for key, (fname, func) in WATCH.items():
        hits = [(v[1], v[3]) for (f, _, name), v in stats.items() if f.endswith(fname) and name == func]
        if hits:
            parts[key] = {"calls": int(sum(h[0] for h in hits)), "s_per_step": sum(h[1] for h in hits) / args.steps}
    hist = ex.history[-args.steps:]
    out = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                       "backend": jax.default_backend()},
           "settings": {k: v for k, v in vars(args).items() if k != "out"},
           "wall_per_step_s": wall / args.steps,
           "history_means_s": {k: float(np.mean([r[k] for r in hist])) for k in ("wall_s", "plan_s", "map_s")},
           "history_medians_s": {k: float(np.median([r[k] for r in hist])) for k in ("wall_s", "plan_s", "map_s")},
           "n_gaussians": int(np.asarray(ex.mapper.gaussians.num_active())),
           "cumulative": parts}
    print(json.dumps(out, indent=1))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"profile_step{args.tag}.json"), "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
