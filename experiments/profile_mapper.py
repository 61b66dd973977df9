"""Where a mapping frame's time goes, and how the render's pair buffer size drives it.

Maps the first ``--frames`` frames of the apartment survey (``map_survey.py``'s path) and times,
per frame after ``--skip`` frames, densification, the optimisation iterations (each train step
blocked on), keyframe selection and pruning.  Then, on the final map, one value_and_grad of the
mapping loss over the last 8 survey views for several pair-buffer sizes (the sort and expansion
of the (tile, Gaussian) buffer), and one iteration taken apart on the mapper's last window
(projection, binning, forward render, the loss's forward and value_and_grad, the Adam update),
each as a median over 3 interleaved rounds of the window's views (the train step's ratio
to a forward and backward render taken per round and view).  Run it with ``PYTHONPATH`` pointing at another
checkout to compare code versions on the same machine, back to back.

With ``--checkpoint DIR`` (a closed-loop run's checkpoint: ``rtguide explore --checkpoint`` or a
Table III cell's) the mapper is the run's, restored with the map it had, and the frames are
rendered at the last ``--frames`` poses of its log (every other one): the cost of a frame on a
grown map, e.g. of a large scene late in a run; the camera and mapper settings are the run's.

With ``--cell DIR`` (a finished closed-loop run's folder: ``rtguide explore --out DIR`` or a Table
III cell, whose checkpoint is gone) the mapper starts from the run's final map.ply, with the
camera and mapper settings its metrics.json lists, and maps frames rendered at the last
``--frames`` poses of its trajectory.csv (every other one); the first ``--skip`` frames, which
fill the keyframe window and grow the pair buffer, are left out of the medians.  The optimiser's
moments start at zero there, which changes no step's cost.

Usage:  python experiments/profile_mapper.py [--scene apartment0] [--frames 60] [--skip 40] [--devices 2] [--width 80 --height 60]
        python experiments/profile_mapper.py --checkpoint DIR --scene plaza0 --frames 16 --skip 2 [--cull]
        python experiments/profile_mapper.py --cell DIR --frames 48 --skip 10
Writes experiments/results/profile_mapper[_TAG].json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import rtguide_jax as rg
from rtguide_jax import mapping, parallel, sim

sys.path.insert(0, os.path.dirname(__file__))
from map_survey import survey_poses  # noqa: E402
from common import provenance  # noqa: E402


def parse_args():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="apartment0")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--skip", type=int, default=40, help="frames mapped before timing starts")
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--width", type=int, default=160, help="image width (pixels)")
    ap.add_argument("--height", type=int, default=120, help="image height (pixels)")
    ap.add_argument("--densify-stride", type=int, default=2)
    ap.add_argument("--pairs", nargs="+", type=int, default=[16, 17, 18, 19], help="log2 pair-buffer sizes")
    ap.add_argument("--per-view-pairs", action="store_true", help="MapperConfig.per_view_pairs")
    ap.add_argument("--cull", action="store_true", help="MapperConfig.cull")
    ap.add_argument("--min-spacing", type=float, default=mapping.MapperConfig.min_spacing)
    ap.add_argument("--spacing-factor", type=float, default=mapping.MapperConfig.spacing_factor)
    ap.add_argument("--tile-size", type=int, default=mapping.MapperConfig.tile_size, help="MapperConfig.tile_size")
    ap.add_argument("--devices", type=int, default=1,
                    help="MapperConfig.devices; on a CPU, split into that many devices (parallel.split_cpu)")
    ap.add_argument("--checkpoint", default=None, metavar="DIR",
                    help="profile the mapper of this closed-loop checkpoint (its map and settings) at its last poses")
    ap.add_argument("--cell", default=None, metavar="DIR",
                    help="profile a finished run's final map (DIR/map.ply) at the last poses of DIR/trajectory.csv, "
                         "with the camera and mapper settings of DIR/metrics.json")
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    return ap.parse_args()


def main():
    args = parse_args()
    if args.devices > 1 and parallel.split_cpu(args.devices) < args.devices:  # before the first array
        raise SystemExit(f"--devices {args.devices}: only {jax.local_device_count()} devices")
    if args.cell:
        m, intr, frames, args.scene = from_cell(args.cell, args.frames)
    elif args.checkpoint:
        m, intr, frames = from_checkpoint(args.checkpoint, sim.make_scene(args.scene), args.frames, cull=args.cull)
    else:
        scene = sim.make_scene(args.scene)
        intr = rg.Intrinsics.from_fov(args.width, args.height, 90.0)
        frames = render_frames(scene, intr, [rg.camera_pose(x, y, th, 0.5)
                                             for x, y, th in survey_poses(scene, 1.25, 8)[: args.frames]])
        m = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=args.iterations, densify_stride=args.densify_stride,
                                                            per_view_pairs=args.per_view_pairs, cull=args.cull,
                                                            min_spacing=args.min_spacing,
                                                            spacing_factor=args.spacing_factor,
                                                            tile_size=args.tile_size, devices=args.devices))
    per_frame = time_frames(m, frames, args.skip)
    by_pairs = grad_by_pairs(m, intr, frames[-8:], args.pairs)
    parts = iteration_parts(m, intr, frames[-1])
    print("one iteration by part (ms, median over the window):", json.dumps(parts), flush=True)
    walk = walk_profile(m, intr, frames[-8:])
    print("where the compositing walk goes (means over the last 8 views):", json.dumps(walk), flush=True)
    out = {"machine": provenance("", __file__),
           "settings": {k: v for k, v in vars(args).items() if k != "out"},
           "code": os.path.dirname(rg.__file__),
           "camera": [intr.width, intr.height], "mapper": dataclasses.asdict(m.cfg),
           "gaussians": int(np.asarray(m.gaussians.num_active())), "mapper_max_pairs": int(m.max_pairs),
           "per_frame_median_s": per_frame, "value_and_grad_8_views_s_by_max_pairs": by_pairs,
           "iteration_parts_ms": parts, "walk": walk}
    print(json.dumps(out["per_frame_median_s"]), "mapper max_pairs", m.max_pairs)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"profile_mapper{args.tag}.json"), "w") as f:
        json.dump(out, f, indent=2)


def from_checkpoint(folder: str, scene, n_frames: int, cull: bool = False):
    """(mapper, intrinsics, frames) of a closed-loop checkpoint: its explorer restored (its
    configuration, ``mapper.cull`` set by ``cull``), and RGB-D frames rendered at every other of
    the last ``n_frames`` poses of its log."""
    from rtguide_jax import explore, io as rio
    from rtguide_jax.explore import checkpoint, config

    arrays, meta = checkpoint.migrate(*rio.load_checkpoint(folder))
    cfg = config.replace(config.from_dict(meta["config"]), "mapper.cull", bool(cull))
    ex = explore.Explorer(scene, cfg, seed=int(meta["seed"]))
    ex.load_state_dict(arrays, meta)
    poses = [ex.pose(np.array([r["x"], r["y"], r["theta"]])) for r in meta["log"][-n_frames::2]]
    return ex.mapper, ex.intr, render_frames(scene, ex.intr, poses)


def from_cell(folder: str, n_frames: int):
    """(mapper, intrinsics, frames, scene name) of a finished run's folder: a mapper of the run's
    camera and mapper settings (the defaults under metrics.json's ``settings``) holding its final
    map.ply, and RGB-D frames rendered at every other of the last ``n_frames`` poses of its
    trajectory.csv."""
    import csv

    from rtguide_jax import io as rio
    from rtguide_jax.explore import config

    with open(os.path.join(folder, "metrics.json")) as f:
        saved = json.load(f)
    cfg = config.from_dict(saved.get("settings") or {})
    g = rio.read_ply(os.path.join(folder, "map.ply"))
    intr = rg.Intrinsics.from_fov(cfg.camera.width, cfg.camera.height, cfg.camera.hfov)
    m = mapping.OnlineMapper(intr, cfg.mapper, seed=int(saved.get("seed", 0)),
                             capacity=rg.capacity_bucket(g.capacity, minimum=1))
    m.gaussians = g.with_capacity(m.gaussians.capacity)
    m.opt_state = m.optimizer.init(m.gaussians)
    with open(os.path.join(folder, "trajectory.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    poses = [rg.camera_pose(float(r["x"]), float(r["y"]), float(r["theta"]), cfg.camera.height_m)
             for r in rows[-n_frames::2]]
    scene = sim.make_scene(saved["scene"])
    return m, intr, render_frames(scene, intr, poses), saved["scene"]


def render_frames(scene, intr, poses) -> list:
    """(rgb, depth, pose) of the scene at each of ``poses``."""
    return [(*scene.render(intr, pose), pose) for pose in poses]


def time_frames(m, frames, skip):
    """Maps ``frames`` with ``m``, timing its parts; medians (s) per frame after the first ``skip``."""
    times = {"densify": [], "iterations": [], "window": [], "prune": [], "total": []}
    step_times = []

    def timed(fn, key):
        def run(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            jax.block_until_ready(out)
            times[key].append(time.perf_counter() - t0)
            return out
        return run

    step = m._step

    def timed_step(*a, **k):
        t0 = time.perf_counter()
        out = step(*a, **k)
        jax.block_until_ready(out)
        step_times.append(time.perf_counter() - t0)
        return out

    m._step = timed_step
    m._densify, m._window, m._prune = timed(m._densify, "densify"), timed(m._window, "window"), timed(m._prune, "prune")
    for rgb, depth, pose in frames:
        n0 = len(step_times)
        t0 = time.perf_counter()
        m.add_frame(rgb, depth, pose)
        jax.block_until_ready(m.gaussians.means)
        times["total"].append(time.perf_counter() - t0)
        times["iterations"].append(sum(step_times[n0:]))
    return {k: float(np.median(v[skip:])) for k, v in times.items()}


def grad_by_pairs(m, intr, frames, pairs):
    """Seconds of value_and_grad of the loss summed over ``frames``, per log2 pair-buffer size."""
    cfg = m.cfg
    views = [mapping.Frame(jnp.asarray(r), jnp.asarray(d), p) for r, d, p in frames]
    by_pairs = {}
    for lg in pairs:
        f = jax.jit(jax.value_and_grad(lambda g, fr, mp=1 << lg: mapping.mapping_loss(g, intr, fr, cfg, mp)))
        total = 0.0
        for fr in views:
            jax.block_until_ready(f(m.gaussians, fr))
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                jax.block_until_ready(f(m.gaussians, fr))
                ts.append(time.perf_counter() - t0)
            total += float(np.median(ts))
        by_pairs[str(1 << lg)] = total
        print(f"max_pairs 2^{lg}: value_and_grad on {len(views)} views {total:.3f} s", flush=True)
    return by_pairs


def walk_profile(m, intr, frames, chunk: int = 8, groups: int = 16):
    """Where the compositing loop's work goes, replayed on the host for the views ``frames``.

    Per tile the composite walks its depth-sorted list in chunks until every pixel of the tile's
    group is saturated (T < 1e-4) or the group's longest list ends.  Reported (means over views):
    pixels saturated by the end of their list, the tile list length, chunks walked per group
    (``compositing.TILE_GROUPS`` groups of tiles sorted by list length) against the chunks the
    longest list alone would need, and the share of walked (pixel, Gaussian) pairs that come
    after the pixel's transmittance fell below 0.01 (contributions that change it by < 1%) or
    that a saturated pixel skips.
    """
    from rtguide_jax.render.binning import bin_gaussians
    from rtguide_jax.render.compositing import tile_pixels
    from rtguide_jax.render.projection import ALPHA_MAX, ALPHA_MIN, T_MIN, project

    cfg = m.cfg
    out = {"saturated_pixels": [], "list_length_mean": [], "list_length_max": [], "chunks_walked_per_group": [],
           "chunks_of_longest_list": [], "walked_after_T_below_0.01": [], "walked_after_saturation": []}
    pix = np.asarray(tile_pixels(intr.width, intr.height, cfg.tile_size))  # (T, P, 2)
    for rgb, depth, pose in frames:
        proj = project(m.gaussians, intr, pose)
        tl = bin_gaussians(proj, intr.width, intr.height, tile_size=cfg.tile_size, tile_capacity=cfg.tile_capacity,
                           max_pairs=max(m.max_pairs, 1 << 16))
        ids, counts = np.asarray(tl.ids), np.minimum(np.asarray(tl.counts), cfg.tile_capacity)
        m2, r2, al = np.asarray(proj.means2d), np.asarray(proj.radii2d), np.asarray(proj.alphas)
        n = len(al)
        sat, steps_needed, dim_share, sat_share = [], [], [], []
        for t in range(ids.shape[0]):
            k = int(counts[t])
            if k == 0:
                sat.append(np.zeros(pix.shape[1], bool))
                steps_needed.append(0)
                continue
            g = ids[t, :k]
            g = g[g < n]
            d = pix[t][:, None, :] - m2[g][None]  # (P, k, 2)
            q = 0.5 * np.sum((d / r2[g][None]) ** 2, -1)
            raw = al[g][None] * np.exp(-q)
            a = np.where(raw >= ALPHA_MIN, np.minimum(raw, ALPHA_MAX), 0.0)
            T = np.cumprod(1.0 - a, axis=1)  # after each contribution
            done = T < T_MIN
            first = np.where(done.any(1), done.argmax(1), k)  # position where the pixel stops
            sat.append(done.any(1))
            # The tile walks until its last pixel stops (a group until its last tile does).
            walked = int(first.max()) + 1 if done.all() else k
            steps_needed.append(-(-walked // chunk))
            dim = np.sum(T[:, :walked] < 0.01, 1)
            dim_share.append((dim.sum(), walked * len(first)))
            sat_share.append((np.sum(np.maximum(walked - first - 1, 0)), walked * len(first)))
        steps_needed = np.asarray(steps_needed)
        order = np.argsort(-steps_needed)
        size = -(-len(order) // groups)
        per_group = [steps_needed[order[i:i + size]].max() for i in range(0, len(order), size)]
        out["saturated_pixels"].append(float(np.mean(np.concatenate(sat))))
        out["list_length_mean"].append(float(counts.mean()))
        out["list_length_max"].append(float(counts.max()))
        out["chunks_walked_per_group"].append(float(np.mean(per_group)))
        out["chunks_of_longest_list"].append(float(-(-counts.max() // chunk)))
        tot = sum(b for _, b in dim_share)
        out["walked_after_T_below_0.01"].append(float(sum(a for a, _ in dim_share) / max(tot, 1)))
        out["walked_after_saturation"].append(float(sum(a for a, _ in sat_share) / max(tot, 1)))
    return {k: round(float(np.mean(v)), 4) for k, v in out.items()}


ROUNDS = 3  # interleaved rounds of iteration_parts over the window's views


def iteration_parts(m, intr, last):
    """Times (ms) of an iteration's parts on the window the mapper would use for ``last``."""
    from rtguide_jax import render
    from rtguide_jax.render.binning import bin_gaussians
    from rtguide_jax.render.projection import project

    g, cfg = m.gaussians, m.cfg
    window = m._window(mapping.Frame(jnp.asarray(last[0]), jnp.asarray(last[1]), last[2]))
    mp = max(m._pair_budgets(window))
    w, h = intr.width, intr.height
    fns = {
        "project": jax.jit(lambda g, fr: project(g, intr, fr.pose).means2d),
        "project_and_bin": jax.jit(lambda g, fr: bin_gaussians(project(g, intr, fr.pose), w, h, tile_size=cfg.tile_size,
                                                               tile_capacity=cfg.tile_capacity, max_pairs=mp).ids),
        "render_forward": jax.jit(lambda g, fr: render.render(g, intr, fr.pose, tile_size=cfg.tile_size,
                                                              tile_capacity=cfg.tile_capacity, max_pairs=mp,
                                                              chunk=cfg.chunk, devices=cfg.devices).color),
        "loss_forward": jax.jit(lambda g, fr: mapping.mapping_loss(g, intr, fr, cfg, mp)),
        "loss_value_and_grad": jax.jit(jax.value_and_grad(lambda g, fr: mapping.mapping_loss(g, intr, fr, cfg, mp))),
        # A forward and backward render of the same view and map, nothing else: the target's
        # yardstick (an iteration <= 1.2x this).  The scalar is a fixed weighting of colour and depth.
        "render_value_and_grad": jax.jit(jax.value_and_grad(lambda g, fr: _render_scalar(g, intr, fr, cfg, mp))),
        "train_step": lambda g, fr: m._step(g, m.opt_state, fr, None, max_pairs=mp),
    }
    for f in fns.values():  # compiled (and warmed) for every view first
        for fr in window:
            jax.block_until_ready(f(g, fr))
    # Interleaved: every round times each part on each view in turn, so the machine's drift
    # (25% between hours here) falls on all parts alike and the ratio is taken per (round, view).
    ts = {name: [] for name in fns}
    for _ in range(ROUNDS):
        for fr in window:
            for name, f in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(g, fr))
                ts[name].append(time.perf_counter() - t0)
    out = {name: round(1e3 * float(np.median(v)), 2) for name, v in ts.items()}
    ratio = np.asarray(ts["train_step"]) / np.asarray(ts["render_value_and_grad"])
    grads = jax.tree_util.tree_map(jnp.ones_like, g)
    adam = jax.jit(lambda g, s, gr: optax.apply_updates(g, m.optimizer.update(gr, s, g)[0]))
    jax.block_until_ready(adam(g, m.opt_state, grads))
    t0 = time.perf_counter()
    jax.block_until_ready(adam(g, m.opt_state, grads))
    out["adam_update"] = round(1e3 * (time.perf_counter() - t0), 2)
    out.update(max_pairs=mp, window_views=len(window), rounds=ROUNDS,
               train_step_over_render_value_and_grad=round(float(np.median(ratio)), 3))
    return out


def _render_scalar(g, intr, fr, cfg, mp):
    from rtguide_jax import render

    out = render.render(g, intr, fr.pose, tile_size=cfg.tile_size, tile_capacity=cfg.tile_capacity, max_pairs=mp,
                        chunk=cfg.chunk, t_stop=cfg.t_stop, devices=cfg.devices)
    return jnp.sum(out.color * jnp.nan_to_num(fr.rgb)) + jnp.sum(out.depth * jnp.nan_to_num(fr.depth))


if __name__ == "__main__":
    main()
