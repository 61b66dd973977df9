"""A/B timing of the mapper's train step with its tiles composited over 1, 2, ... devices (issue 6).

XLA runs a CPU device's while loops on one thread, so the compositing (most of a mapping
iteration) uses one core; ``MapperConfig.devices`` splits the tiles over several devices, which
on a CPU split into one device per core (``parallel.split_cpu``) run in parallel.  This maps the
first ``--frames`` frames of a survey (``map_survey.py``'s path, 10 iterations, stride 2) with
one device, then on the final map times, interleaved (view by view, repetition by repetition, so
that the machine's drift hits all alike), one train step (value_and_grad of the mapping loss and
the Adam update) and one forward render on the last 8 views for each device count, and checks
the gradients against one device's.

Usage:  python experiments/devices_ab.py [--scene room0] [--frames 80] [--devices 1 2] [--reps 5]
Writes experiments/results/devices_ab[_TAG].json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax import parallel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="room0")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--devices", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    have = parallel.split_cpu(max(args.devices))  # before the first array
    if have < max(args.devices):
        raise SystemExit(f"--devices {max(args.devices)}: only {have} devices")

    import rtguide_jax as rg
    from rtguide_jax import mapping, sim

    sys.path.insert(0, os.path.dirname(__file__))
    from map_survey import survey_poses

    intr = rg.Intrinsics.from_fov(160, 120, 90.0)
    scene = sim.make_scene(args.scene)
    m = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=10, densify_stride=2))
    frames = []
    t0 = time.perf_counter()
    for x, y, th in survey_poses(scene, 1.25, 8)[: args.frames]:
        pose = rg.camera_pose(x, y, th, 0.5)
        rgb, depth = scene.render(intr, pose)
        m.add_frame(rgb, depth, pose)
        frames.append(mapping.Frame(jnp.asarray(rgb), jnp.asarray(depth), pose))
    print(f"mapped {len(frames)} frames in {time.perf_counter() - t0:.0f} s, "
          f"{int(m.gaussians.num_active())} Gaussians", flush=True)
    views = frames[-8:]
    mp = max(m._pair_budgets(views))
    steps, renders = [], []
    for d in args.devices:
        cfg = dataclasses.replace(m.cfg, devices=d)
        opt, step, _, _ = mapping._kernels(intr, mapping._step_config(cfg))
        steps.append(lambda g, s, fr, step=step: step(g, s, fr, None, max_pairs=mp))
        renders.append(jax.jit(lambda g, fr, cfg=cfg: rg.render.render(
            g, intr, fr.pose, tile_size=cfg.tile_size, tile_capacity=cfg.tile_capacity, max_pairs=mp,
            chunk=cfg.chunk, devices=cfg.devices).color))
    g, state = m.gaussians, m.opt_state
    # Gradients against one device's (through the updated means: Adam's first step moves each
    # touched mean by ~lr, so any gradient difference shows as a difference there).
    ref = [np.asarray(steps[0](g, state, fr)[0].means) for fr in views]
    diffs = []
    for f in steps:
        diffs.append(max(float(np.max(np.abs(np.asarray(f(g, state, fr)[0].means) - r))) for fr, r in zip(views, ref)))
    for f in renders:
        for fr in views:
            jax.block_until_ready(f(g, fr))
    wall = np.zeros((len(args.devices), 2, len(views), args.reps))
    cpu = np.zeros_like(wall)
    for rep in range(args.reps):
        for vi, fr in enumerate(views):
            for di in range(len(args.devices)):
                for k, fn in enumerate((lambda: steps[di](g, state, fr), lambda: renders[di](g, fr))):
                    c0, w0 = time.process_time(), time.perf_counter()
                    jax.block_until_ready(fn())
                    wall[di, k, vi, rep] = time.perf_counter() - w0
                    cpu[di, k, vi, rep] = time.process_time() - c0
    rows = []
    for di, d in enumerate(args.devices):
        row = {"devices": d, "max_abs_mean_diff_vs_first": diffs[di]}
        for k, part in enumerate(("train_step", "render_forward")):
            med = np.median(wall[di, k], -1)  # per view
            row[f"{part}_ms_median_per_view"] = round(1e3 * float(np.mean(med)), 1)
            row[f"{part}_cpu_ms_median_per_view"] = round(1e3 * float(np.mean(np.median(cpu[di, k], -1))), 1)
        rows.append(row)
    for row in rows:
        row["train_step_speedup_vs_first"] = round(rows[0]["train_step_ms_median_per_view"] /
                                                   row["train_step_ms_median_per_view"], 3)
        row["render_speedup_vs_first"] = round(rows[0]["render_forward_ms_median_per_view"] /
                                               row["render_forward_ms_median_per_view"], 3)
        print(json.dumps(row), flush=True)
    out = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                       "backend": jax.default_backend(), "devices": [str(x) for x in jax.local_devices()]},
           "settings": {k: v for k, v in vars(args).items() if k != "out"},
           "gaussians": int(np.asarray(m.gaussians.num_active())), "max_pairs": int(mp), "rows": rows}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"devices_ab{args.tag}.json"), "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
