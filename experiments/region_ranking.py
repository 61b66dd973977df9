"""Which regions the high-level planner prefers at the end of a run (issue 6 diagnosis).

Loads the checkpoint of an ``rtguide explore`` run, recomputes the regions' utilities Omega (the
paper's mean uncertainty per 2.5 m cuboid, ground band left out) and ranks them by the guidance
score Omega e^(-d / distance_scale) from the robot's last position, with each region's Gaussian
count.  Made to see why RT-GuIDE stayed in its start room on apartment0 (session 6: the best
regions were 0.1 m ceiling slivers of that room; the room itself turned out to be sealed off by
furniture, fixed in the scene generator).

Usage:  python experiments/region_ranking.py RUN_DIR [--scene apartment0] [--top 10]
Writes experiments/results/region_ranking[_TAG].json.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from rtguide_jax import explore, info, io as rio, sim
from rtguide_jax.plan import regions


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", help="an rtguide explore --out folder (holds checkpoint/)")
    ap.add_argument("--scene", default="apartment0")
    ap.add_argument("--top", type=int, default=10)
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    scene = sim.make_scene(args.scene)
    arrays, meta = rio.load_checkpoint(os.path.join(args.run_dir, "checkpoint"))
    cfg = explore.ExploreConfig(policy=meta["config"]["policy"], uncertainty_rule=meta["config"]["uncertainty_rule"])
    ex = explore.Explorer(scene, cfg, seed=meta["config"]["seed"])
    ex.load_state_dict(arrays, meta)
    g = ex.mapper.gaussians
    mask = info.planning_mask(g, ground_band=cfg.ground_band)
    reg = regions.region_utilities(g.means, ex.uncertainty.value, mask, scene.bounds, size=cfg.region_size)
    omega, count, centroid = np.asarray(reg.omega), np.asarray(reg.counts), np.asarray(reg.centroids)
    dist = np.linalg.norm(centroid[:, :2] - ex.state[:2], axis=1)
    score = omega * np.exp(-dist / cfg.distance_scale)
    rows = [{"region": int(i), "centroid": centroid[i, :2].round(3).tolist(), "omega": float(omega[i]),
             "gaussians": int(count[i]), "distance_m": float(dist[i]), "score": float(score[i])}
            for i in np.argsort(-score) if count[i] > 0][: args.top]
    for r in rows:
        print(json.dumps(r))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"region_ranking{args.tag}.json"), "w") as f:
        json.dump({"run_dir": args.run_dir, "scene": args.scene, "robot_xy": ex.state[:2].tolist(),
                   "sim_time_s": ex.sim_time, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
