"""Time per step of the view-utility metrics on one map, in one run: the heuristic (paper's v and
occlusion-aware) against the exact trace and FisherRF, on the same candidates (the target: the
heuristic >= 100x faster), with nothing else measured beside them.

The map is built as in ``view_selection.py`` (0.5 m grid x 8 yaws, 50 mapping iterations per
view, the per-step bookkeeping), walking ``--steps`` random steps; then the candidates of the
last viewpoint (its unvisited neighbours, padded as in the protocol) are scored ``--reps`` times
by each metric after a warm-up, medians reported.  ``view_selection.py`` times the same metrics
inside its runs, where the map changes every step and other runs may share the CPU; this script
gives the ratio on a quiet machine.

    python experiments/info_timing.py --scenes room0 --steps 30 --reps 3 --tag _room0
    -> experiments/results/info_timing_room0.json + .png
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from common import median_time, provenance  # noqa: E402
from view_selection import Grid, pad_poses  # noqa: E402

import rtguide_jax as rg  # noqa: E402
from rtguide_jax import info, mapping, parallel, sim  # noqa: E402


def build_map(scene_name, args, intr, info_intr):
    scene = sim.make_scene(scene_name)
    grid = Grid(scene)
    view = grid.start(args.seed)
    mapper = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=args.iterations), seed=args.seed)
    unc = info.init_uncertainty(mapper.gaussians.capacity)
    rng = np.random.default_rng(args.seed + 1)
    h_train, visited = None, {view}
    for step in range(args.steps + 1):
        pose = grid.poses([view])
        pose = rg.Pose(pose.R[0], pose.t[0])
        rgb, depth = scene.render(intr, pose)
        upd = mapper.add_frame(rgb, depth, pose)
        unc = info.update_uncertainty(unc, upd.means_before, upd.means_after, upd.active, touched=upd.touched,
                                      per_step=True)
        h_train = info.add_views(h_train, mapper.gaussians, info_intr, pose)
        if step == args.steps:
            break
        near = [c for c in grid.neighbours(view) if c not in visited] or grid.neighbours(view)
        view = near[int(rng.integers(len(near)))]
        visited.add(view)
    cands = [c for c in grid.neighbours(view) if c not in visited] or grid.neighbours(view)
    return mapper.gaussians, unc.value, info.conform(h_train, mapper.gaussians), pad_poses(grid.poses(cands)), len(cands)


def metrics_times(g, u, h, poses, intr, info_intr, mesh, reps):
    var = info.variance_from_uncertainty(g, u)
    out = {"heuristic_paper_s": median_time(lambda: info.view_utility(g, u, intr, poses), reps),
           "heuristic_occluded_s": median_time(lambda: info.view_utility(g, u, intr, poses,
                                                                         occlusion=info.Occlusion()), reps)}
    out["exact_trace_s"] = median_time(
        lambda: parallel.information_scores(g, var, info_intr, poses, mesh=mesh, metric="trace"), reps)
    out["fisherrf_s"] = median_time(
        lambda: parallel.information_scores(g, h, info_intr, poses, mesh=mesh, metric="fisher"), reps)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["room0", "room1", "room2", "room3", "room4"])
    ap.add_argument("--steps", type=int, default=30, help="random steps that build the map")
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default="")
    ap.add_argument("--note", default="", help="recorded with the machine (e.g. that other work shared it)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    intr = rg.Intrinsics.from_fov(args.width, args.height, 90.0)
    info_intr = rg.Intrinsics.from_fov(64, 48, 90.0)
    mesh = parallel.make_mesh()
    rows = []
    for name in args.scenes:
        g, u, h, poses, n = build_map(name, args, intr, info_intr)
        row = {"scene": name, "n_gaussians": int(np.asarray(g.num_active())), "capacity": g.capacity,
               "candidates": n, "padded": int(poses.R.shape[0])}
        row.update(metrics_times(g, u, h, poses, intr, info_intr, mesh, args.reps))
        for metric in ("exact_trace_s", "fisherrf_s"):
            for heur in ("heuristic_paper_s", "heuristic_occluded_s"):
                row[f"ratio_{metric[:-2]}_{heur[10:-2]}"] = row[metric] / row[heur]
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    machine = provenance(args.note, __file__)
    os.makedirs(args.out, exist_ok=True)
    base = os.path.join(args.out, f"info_timing{args.tag}")
    with open(base + ".json", "w") as f:
        json.dump({"machine": machine, "settings": {k: v for k, v in vars(args).items() if k != "out"},
                   "rows": rows}, f, indent=2)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    keys = [("heuristic_paper_s", "heuristic (paper v)"), ("heuristic_occluded_s", "heuristic (occlusion-aware)"),
            ("exact_trace_s", "exact trace"), ("fisherrf_s", "FisherRF")]
    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.arange(len(rows))
    for i, (k, label) in enumerate(keys):
        ax.bar(x + (i - 1.5) * 0.2, [r[k] for r in rows], 0.2, label=label)
    ax.set_yscale("log")
    ax.set_xticks(x, [f"{r['scene']}\n{r['n_gaussians'] // 1000}k G, {r['candidates']} cand." for r in rows])
    ax.set_ylabel("s per step (median)")
    ax.set_title("Metric time per step on the same candidates")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(base + ".png", dpi=120)


if __name__ == "__main__":
    main()
