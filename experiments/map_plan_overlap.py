"""What running the mapper beside the planner would save: the paper's two 1 Hz modules, in one
process on this machine's cores.

Explores ``--scene`` with RT-GuIDE for ``--warmup`` simulated seconds (the defaults: 160 x 120),
then, on that map, times in rounds (each a median over ``--reps``):

* map: a mapping round, ``OnlineMapper.fine_tuned`` over the last keyframe window with the
  mapper's iterations (the kernels of a frame's round, without its densification render);
* plan: ``Explorer.plan()``, the policy's decision and the A* on the same map;
* sequential: map then plan (what a step does today);
* overlapped: the mapping round in a thread while the main thread plans (a pipelined step, whose
  planner would see the map one frame old).

The overlap's gain is sequential / overlapped; the planner's own time in the overlap says what
the contention costs it.  Nothing of the run is changed: the rounds only read its map.

Usage:  python experiments/map_plan_overlap.py [--scene apartment0] [--warmup 25] [--reps 6]
        -> experiments/results/map_plan_overlap_{scene}.json
"""

from __future__ import annotations

import argparse
import os
import threading
import time

import jax
import numpy as np

import common  # beside this script
from rtguide_jax import sim
from rtguide_jax.explore.loop import Explorer


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="apartment0")
    ap.add_argument("--warmup", type=float, default=25.0, help="simulated seconds explored before timing")
    ap.add_argument("--reps", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], metavar="PATH=VALUE", help="explorer settings")
    ap.add_argument("--note", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    if args.reps < 1 or args.warmup <= 0:
        ap.error("--reps must be >= 1 and --warmup > 0")
    try:
        settings = common.parse_settings(args.set)
    except ValueError as e:
        ap.error(f"--set: {e}")
    cfg = common.method_config("rtguide", settings=settings)
    ex = Explorer(sim.make_scene(args.scene), cfg, seed=args.seed)
    while ex.sim_time < args.warmup:
        ex.step()
    m = ex.mapper
    frames = m.keyframes[-m.cfg.keyframe_window:]

    def map_round():
        jax.block_until_ready(m.fine_tuned(frames, m.cfg.iterations, seed=1))

    def plan():
        ex.plan()

    for _ in range(2):  # compile both at these shapes
        map_round()
        plan()
    rows = []
    for r in range(args.reps):
        t = time.perf_counter()
        map_round()
        t_map = time.perf_counter() - t
        t = time.perf_counter()
        plan()
        t_plan = time.perf_counter() - t
        t = time.perf_counter()
        th = threading.Thread(target=map_round)
        th.start()
        plan()
        t_plan_beside = time.perf_counter() - t
        th.join()
        t_both = time.perf_counter() - t
        rows.append({"map_s": t_map, "plan_s": t_plan, "sequential_s": t_map + t_plan, "overlapped_s": t_both,
                     "plan_beside_map_s": t_plan_beside})
        print(f"round {r}: map {t_map:.3f} s, plan {t_plan:.3f} s, overlapped {t_both:.3f} s", flush=True)
    med = {k: float(np.median([row[k] for row in rows])) for k in rows[0]}
    ratios = [row["sequential_s"] / row["overlapped_s"] for row in rows]
    out = {"machine": common.provenance(args.note, __file__), "scene": args.scene, "warmup_s": args.warmup,
           "seed": args.seed, "settings": settings, "camera": [ex.intr.width, ex.intr.height],
           "n_gaussians": int(np.asarray(m.gaussians.num_active())), "rounds": rows, "median_s": med,
           "sequential_over_overlapped_median": float(np.median(ratios))}
    path = os.path.join(args.out, f"map_plan_overlap_{args.scene}.json")
    common.write_json(path, out, indent=1)
    print(f"median: map {med['map_s']:.3f}, plan {med['plan_s']:.3f}, sequential {med['sequential_s']:.3f}, "
          f"overlapped {med['overlapped_s']:.3f} s ({out['sequential_over_overlapped_median']:.2f}x) -> {path}")


if __name__ == "__main__":
    main()
