"""Per-step planning and mapping time against the scene's size at equal explored area, and
closed-loop runs on the large procedural scenes.

Equal explored area: the same closed 10 x 10 m room (sim.make_patch_box) at the corner of box
rooms of 10, 40 and 100 m; the robot maps the same 16 views inside it (4 positions x 4 yaws) in
each, then plans from the same state; medians over the repeats after a warm-up pass over one box; all boxes in one
process, so the ratios hold on a shared machine.

    python experiments/scaling_scenes.py [--boxes 10 40 100] [--repeats 7]
    python experiments/scaling_scenes.py --closed-loop [--scenes plaza0 warehouse0] [--budget 900] [--seeds 0 1 2]
                                         [--report-only]

--closed-loop runs the cells of experiments/table3.py's grid "large" (RT-GuIDE with boundary
viewpoints and Frontier on each scene, 80 x 60 and densify stride 1 (the grid's settings), the A*
bounded by expansions; checkpointed under
results/table3_runs/CELL/ and resumed from there; the table in
results/table3_closed_loop_large_scenes.md), then takes each cell's distance from the start, the
farthest distance so far and the coverage (2000 samples, every 10 steps) over simulated time,
and plots them.  Writes results/scaling_scenes.json / .png (the measurement) and
results/scaling_scenes_closed_loop.json / .png.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import subprocess
import time

import numpy as np

from rtguide_jax import explore, sim
from rtguide_jax.explore import config

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")


def small_config(boundary: bool = True):
    cfg = config.replace(config.ExploreConfig(), "camera.width", 80)
    cfg = config.replace(cfg, "camera.height", 60)
    return config.replace(cfg, "guidance.boundary_viewpoints", boundary)


def machine() -> dict:
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip()
    return {"machine": platform.node(), "cpu_count": os.cpu_count(), "load_avg_1m": os.getloadavg()[0],
            "shared": True, "date": datetime.datetime.now().isoformat(timespec="seconds"), "commit": commit}


def measure_box(box: float, repeats: int, cfg) -> dict:
    scene = sim.ProceduralScene(sim.make_patch_box(box, 10.0, seed=0), name=f"patch_in_{box:g}m")
    ex = explore.Explorer(scene, cfg, seed=0, start=(2.5, 2.5, 0.0))
    map_s = []
    for x, y in ((2.5, 2.5), (7.5, 2.5), (7.5, 7.5), (2.5, 7.5)):
        if not scene.is_free(np.array([[x, y]]), cfg.robot_radius)[0]:
            continue
        for k in range(4):
            ex.state = np.array([x, y, 0.3 + k * math.pi / 2])
            t = time.perf_counter()
            ex.observe()
            map_s.append(time.perf_counter() - t)
    ex.state = np.array([5.0, 5.0, 0.0]) if scene.is_free(np.array([[5.0, 5.0]]), cfg.robot_radius)[0] else ex.state
    plan_s = []
    for _ in range(repeats + 2):
        t = time.perf_counter()
        ex.plan()
        plan_s.append(time.perf_counter() - t)
    policy = getattr(ex.policy, "inner", ex.policy)
    reg = ex.last_decision.regions if ex.last_decision is not None else None
    return {"box_m": box, "bounds": [list(map(float, b)) for b in scene.bounds],
            "plan_s_median": float(np.median(plan_s[2:])), "plan_s": plan_s,
            "map_s_median": float(np.median(map_s[4:])), "map_s": map_s,
            "floor_grid_cells": int(policy.floor.grid.size), "floor_grid_shape": list(policy.floor.grid.shape),
            "bounds_grid_cells": int(np.prod(np.ceil((scene.bounds[1][:2] - scene.bounds[0][:2]) / 0.05) + 1)),
            "regions": None if reg is None else int(np.prod(reg.dims)),
            "collision_cells": int(ex.last_index.cell_start.shape[0] - 1),
            "n_gaussians": int(np.asarray(ex.mapper.gaussians.num_active()))}


def scaling(args):
    cfg = small_config()
    measure_box(args.boxes[-1], 1, cfg)  # warm-up: every kernel compiled before the measured boxes
    rows = [measure_box(b, args.repeats, cfg) for b in args.boxes]
    base = rows[0]["plan_s_median"]
    for r in rows:
        r["plan_ratio_to_first"] = r["plan_s_median"] / base
    out = {"command": "python experiments/scaling_scenes.py " + " ".join(f"--boxes {' '.join(map(str, args.boxes))}".split())
           + f" --repeats {args.repeats}", "camera": [cfg.camera.width, cfg.camera.height], **machine(), "rows": rows}
    with open(os.path.join(RESULTS, "scaling_scenes.json"), "w") as f:
        json.dump(out, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    boxes = [r["box_m"] for r in rows]
    ax.plot(boxes, [r["plan_s_median"] for r in rows], "o-", label="planning per step")
    ax.plot(boxes, [r["map_s_median"] for r in rows], "s-", label="mapping per frame")
    ax.set_xscale("log"); ax.set_xlabel("scene box (m), same 10 x 10 m explored"); ax.set_ylabel("median s")
    ax.set_title(f"{out['date'][:10]} {out['commit'][:8]} (shared 2-core CPU)", fontsize=8); ax.legend()
    fig.tight_layout(); fig.savefig(os.path.join(RESULTS, "scaling_scenes.png"), dpi=120)
    for r in rows:
        print(f"box {r['box_m']:>5g} m: plan {r['plan_s_median']:.3f} s (x{r['plan_ratio_to_first']:.2f}), "
              f"map {r['map_s_median']:.3f} s, floor cells {r['floor_grid_cells']} (bounds grid {r['bounds_grid_cells']})")


def closed_loop(args):
    """The large scenes' cells through experiments/table3.py's grid "large" (checkpointed, resumed,
    the A* bounded by expansions, the commit checked), then distance from the start, the farthest
    distance so far and coverage over simulated time for each cell."""
    import table3  # beside this script

    tag = "_large_scenes"
    argv = ["--grid", "large", "--scenes", *[f"{sc}:{args.budget:g}" for sc in args.scenes],
            "--seeds", *[str(s) for s in args.seeds],
            "--tag", tag, "--out", args.out, "--workers", str(args.workers)]  # the grid's settings: 80 x 60, stride 1
    if args.methods:
        argv += ["--methods", *args.methods]
    if args.report_only:  # the finished cells as they are, of whichever commit (the table names them)
        argv += ["--report-only", "--any-commit"]
    table3.main(argv)
    with open(os.path.join(args.out, f"table3_closed_loop{tag}.json")) as f:
        table = json.load(f)
    results = {}
    for r in table["rows"]:
        folder = os.path.join(args.out, "table3_runs", table3.cell_name(r["scene"], r["method"], r["seed"]))
        txy = table3.trajectory(folder, ("t", "x", "y"))
        dist = np.hypot(txy[:, 1] - txy[0, 1], txy[:, 2] - txy[0, 2])
        results[f"{r['scene']}/{r['method']}/s{r['seed']}"] = {
            **{k: r.get(k) for k in ("scene", "method", "seed", "budget", "psnr", "coverage", "collisions", "steps",
                                     "finished_at_s", "recovery_fraction")},
            "farthest_m": float(dist.max()), "t": txy[:, 0].tolist(), "dist_m": dist.tolist(),
            "farthest_so_far_m": np.maximum.accumulate(dist).tolist(),
            "coverage_over_time": r.get("coverage_over_time", [])}
    out = {"command": "python experiments/scaling_scenes.py --closed-loop " + " ".join(
        [f"--scenes {' '.join(args.scenes)}", f"--budget {args.budget:g}", f"--seeds {' '.join(map(str, args.seeds))}"]),
           "table": f"table3_closed_loop{tag}.md", **machine(), "commits": table["commits"], "runs": results}
    with open(os.path.join(args.out, "scaling_scenes_closed_loop.json"), "w") as f:
        json.dump(out, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted({res["scene"] for res in results.values()}, key=args.scenes.index)
    methods = sorted({res["method"] for res in results.values()})
    colours = {m: f"C{k}" for k, m in enumerate(methods)}
    fig, axes = plt.subplots(len(scenes), 2, figsize=(10, 3.6 * len(scenes)), squeeze=False)
    for row, scene in zip(axes, scenes):
        for name, res in results.items():
            if res["scene"] != scene:
                continue
            c, first = colours[res["method"]], res["seed"] == min(args.seeds)
            row[0].plot(res["t"], res["farthest_so_far_m"], "-", color=c, lw=1.0,
                        label=f"{res['method']} farthest so far" if first else None)
            row[0].plot(res["t"], res["dist_m"], ":", color=c, lw=0.5, label=f"{res['method']} distance" if first else None)
            if res["coverage_over_time"]:
                row[1].plot(*zip(*res["coverage_over_time"]), "-", color=c, lw=1.0, label=res["method"] if first else None)
        row[0].set_title(f"{scene}: metres from the start (one line per seed)", fontsize=9)
        row[1].set_title(f"{scene}: coverage (2000 samples)", fontsize=9)
        for ax in row:
            ax.set_xlabel("simulated s"); ax.legend(fontsize=6)
    fig.suptitle(f"{out['date'][:10]} {' + '.join(out['commits'])} (2-core CPU)", fontsize=8)
    fig.tight_layout(); fig.savefig(os.path.join(args.out, "scaling_scenes_closed_loop.png"), dpi=120)
    for name, res in results.items():
        print(name, {k: v for k, v in res.items() if k not in ("t", "dist_m", "farthest_so_far_m", "coverage_over_time")})


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boxes", type=float, nargs="+", default=[10.0, 40.0, 100.0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--closed-loop", action="store_true")
    ap.add_argument("--scenes", nargs="+", default=["plaza0", "warehouse0"])
    ap.add_argument("--budget", type=float, default=900.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--methods", nargs="+", help="closed loop: instead of the grid's (rtguide_boundary frontier)")
    ap.add_argument("--workers", type=int, default=1, help="closed loop: cells at once")
    ap.add_argument("--out", default=RESULTS, help="closed loop: the results folder (default experiments/results)")
    ap.add_argument("--report-only", action="store_true",
                    help="closed loop: run nothing; the table and plots from the finished cells, of any commit")
    args = ap.parse_args()
    os.makedirs(RESULTS, exist_ok=True)
    closed_loop(args) if args.closed_loop else scaling(args)


if __name__ == "__main__":
    main()
