"""Per-step planning and mapping time against the scene's size at equal explored area, and
closed-loop runs on the large procedural scenes.

Equal explored area: the same closed 10 x 10 m room (sim.make_patch_box) at the corner of box
rooms of 10, 40 and 100 m; the robot maps the same 16 views inside it (4 positions x 4 yaws) in
each, then plans from the same state; medians over the repeats after a warm-up pass over one box; all boxes in one
process, so the ratios hold on a shared machine.

    python experiments/scaling_scenes.py [--boxes 10 40 100] [--repeats 7]
    python experiments/scaling_scenes.py --closed-loop [--scenes plaza0 warehouse0] [--budget 900]

--closed-loop runs RT-GuIDE (boundary viewpoints on) on each scene, checkpointed every 10 steps
under results/scaling_scenes_runs/<scene>/ and resumed from there; it records the distance from
the start, the farthest distance so far and the coverage (2000 samples, every 10 steps) over
simulated time, and plots them.  Writes results/scaling_scenes.json / .png (the measurement) and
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

from rtguide_jax import explore, io as rio, sim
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
    cfg = small_config()
    results = {}
    for name in args.scenes:
        run_dir = os.path.join(RESULTS, "scaling_scenes_runs", name)
        os.makedirs(run_dir, exist_ok=True)
        scene = sim.make_scene(name)
        ex = explore.Explorer(scene, cfg, seed=args.seed)
        record_path = os.path.join(run_dir, "record.json")
        record = {"start": [float(v) for v in ex.state[:2]], "rows": []}
        if os.path.exists(os.path.join(run_dir, "ck", "state.json")) or os.path.exists(os.path.join(run_dir, "ck")):
            try:
                arrays, meta = rio.load_checkpoint(os.path.join(run_dir, "ck"))
                ex.load_state_dict(arrays, meta)
                with open(record_path) as f:
                    record = json.load(f)
            except (OSError, ValueError, KeyError):
                pass
        start = np.asarray(record["start"])

        def save(e):
            if e.step_count % 10 == 0:
                record["rows"][-1]["coverage"] = float(e.coverage(2000)["coverage"])
                a, m = e.state_dict()
                rio.save_checkpoint(os.path.join(run_dir, "ck"), a, m)
                with open(record_path, "w") as f:
                    json.dump(record, f)

        def row(r):
            d = float(np.hypot(*(ex.state[:2] - start)))
            far = max(d, record["rows"][-1]["farthest_m"] if record["rows"] else 0.0)
            record["rows"].append({"t": r["sim_time_s"], "dist_m": d, "farthest_m": far, "plan_s": r["plan_s"],
                                   "wall_s": r["wall_s"], "collisions": r["collisions"]})

        ex.run(args.budget, callback=row, checkpoint=save)
        rows = record["rows"]
        results[name] = {"budget_s": args.budget, "sim_time_s": ex.sim_time, "steps": ex.step_count,
                         "collisions": ex.collisions, "farthest_m": rows[-1]["farthest_m"] if rows else 0.0,
                         "coverage": float(ex.coverage(2000)["coverage"]),
                         "plan_s_median": float(np.median([r["plan_s"] for r in rows])),
                         "wall_s_median": float(np.median([r["wall_s"] for r in rows])), "rows": rows}
        with open(record_path, "w") as f:
            json.dump(record, f)
    out = {"command": f"python experiments/scaling_scenes.py --closed-loop --scenes {' '.join(args.scenes)} "
                      f"--budget {args.budget:g} --seed {args.seed}", **machine(), "runs": results}
    with open(os.path.join(RESULTS, "scaling_scenes_closed_loop.json"), "w") as f:
        json.dump(out, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for name, res in results.items():
        t = [r["t"] for r in res["rows"]]
        axes[0].plot(t, [r["dist_m"] for r in res["rows"]], label=f"{name} distance")
        axes[0].plot(t, [r["farthest_m"] for r in res["rows"]], "--", label=f"{name} farthest")
        cov = [(r["t"], r["coverage"]) for r in res["rows"] if "coverage" in r]
        if cov:
            axes[1].plot(*zip(*cov), "o-", label=name)
    axes[0].set_xlabel("simulated s"); axes[0].set_ylabel("m from start"); axes[0].legend(fontsize=7)
    axes[1].set_xlabel("simulated s"); axes[1].set_ylabel("coverage"); axes[1].legend(fontsize=7)
    fig.suptitle(f"{out['date'][:10]} {out['commit'][:8]} (shared 2-core CPU)", fontsize=8)
    fig.tight_layout(); fig.savefig(os.path.join(RESULTS, "scaling_scenes_closed_loop.png"), dpi=120)
    for name, res in results.items():
        print(name, {k: v for k, v in res.items() if k != "rows"})


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boxes", type=float, nargs="+", default=[10.0, 40.0, 100.0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--closed-loop", action="store_true")
    ap.add_argument("--scenes", nargs="+", default=["plaza0", "warehouse0"])
    ap.add_argument("--budget", type=float, default=900.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.makedirs(RESULTS, exist_ok=True)
    closed_loop(args) if args.closed_loop else scaling(args)


if __name__ == "__main__":
    main()
