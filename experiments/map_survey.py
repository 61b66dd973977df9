"""The paper's "GT" run: map a scripted survey of each scene, evaluate on held-out views.

The survey visits a grid of free positions (``--spacing`` metres, serpentine order) and turns
on the spot through ``--yaws`` headings at each; every view is one RGB-D frame for the
mapper (known poses).  Then PSNR / SSIM / LPIPS / depth RMSE on uniformly sampled test poses,
coverage (5 cm) / accuracy / completion against surface samples, Gaussians, and mapping time
per frame (median after the first, compiling, frames).

Usage:  python experiments/map_survey.py [--quick] [--scenes apartment0 apartment1 ...]
Writes experiments/results/map_survey[_TAG].json and .png (true and rendered test views).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import jax
import numpy as np
from tqdm import tqdm

import rtguide_jax as rg
from rtguide_jax import io as rio
from rtguide_jax import mapping, metrics, sim
from common import machine_info  # beside this script


def survey_poses(scene, spacing: float, yaws: int, robot_radius: float = 0.25):
    lo, hi = scene.bounds
    xs = np.arange(lo[0] + spacing / 2, hi[0], spacing)
    ys = np.arange(lo[1] + spacing / 2, hi[1], spacing)
    pts = []
    for i, x in enumerate(xs):
        col = ys if i % 2 == 0 else ys[::-1]
        for y in col:
            pts.append((x, y))
    pts = np.array(pts)
    pts = pts[scene.reachable(pts, robot_radius)]  # the walkable floor: a robot's survey goes nowhere else
    poses = []
    for k, (x, y) in enumerate(pts):
        for j in range(yaws):
            theta = 2 * math.pi * j / yaws + (math.pi / yaws) * (k % 2)
            poses.append((x, y, theta))
    return np.array(poses)


def evaluate(mapper, scene, intr, n_test: int, seed: int = 123):
    poses = scene.test_poses(n_test, seed=seed)
    rows = []
    shots = []
    for i in range(n_test):
        pose = rg.Pose(poses.R[i], poses.t[i])
        rgb, depth = scene.render(intr, pose)
        out = mapper.render(pose)
        rows.append(metrics.image_metrics(out.color, rgb, out.depth, depth))
        if i < 3:
            shots.append((np.asarray(rgb), np.asarray(out.color), np.asarray(depth), np.asarray(out.depth)))
    mean = metrics.mean_metrics(rows)
    active = np.asarray(mapper.gaussians.active) > 0.5
    surface = sim.observable_samples(scene, 20000, seed=0, intr=intr)
    geo = metrics.coverage(np.asarray(mapper.gaussians.means)[active], surface,
                           accuracy_points=scene.surface_samples(metrics.ACCURACY_SAMPLES, seed=1))
    geo["coverage_all_surfaces"] = metrics.coverage(np.asarray(mapper.gaussians.means)[active],
                                                    scene.surface_samples(20000, seed=0))["coverage"]
    geo["observable_fraction"] = len(surface) / 20000
    geo.update(coverage_diagnosis(mapper.gaussians, surface))
    return {**mean, **geo, "n_gaussians": int(active.sum())}, shots


def coverage_diagnosis(g, surface) -> dict:
    """Why samples are not covered: coverage at looser thresholds (spacing-limited maps gain
    there), and of the uncovered samples the share lying within two radii of their nearest
    Gaussian (inside the map's splats, only too far from a centre) and their median distance."""
    from scipy.spatial import cKDTree

    active = np.asarray(g.active) > 0.5
    means, radii = np.asarray(g.means)[active], np.asarray(g.radii)[active]
    d, i = cKDTree(means).query(surface)
    miss = d >= 0.05
    return {"coverage_10cm": float(np.mean(d < 0.10)), "coverage_20cm": float(np.mean(d < 0.20)),
            "uncovered_within_2_radii": float(np.mean(d[miss] < 2 * radii[i[miss]])) if miss.any() else 0.0,
            "uncovered_median_distance_cm": float(np.median(d[miss]) * 100) if miss.any() else 0.0,
            "median_radius_cm": float(np.median(radii) * 100)}


def _field(text):
    """'lr_colors=0.005' -> ('lr_colors', 0.005), typed as MapperConfig's default of that field."""
    import argparse
    import dataclasses

    key, _, value = text.partition("=")
    if key not in {f.name for f in dataclasses.fields(mapping.MapperConfig)} or not value:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE with a MapperConfig field, got {text!r}")
    default = getattr(mapping.MapperConfig, key)
    return key, (value.lower() in ("1", "true", "yes") if isinstance(default, bool) else type(default)(value))


def run_scene(name, intr, iterations, args):
    scene = sim.make_scene(name)
    path = survey_poses(scene, args.spacing, args.yaws)
    if args.max_frames:
        path = path[: args.max_frames]
    fields = dict(iterations=iterations, densify_stride=args.densify_stride, min_spacing=args.min_spacing,
                  spacing_factor=args.spacing_factor, tile_size=args.tile_size)
    fields.update(args.set)  # --set overrides the named flags too
    mapper = mapping.OnlineMapper(intr, mapping.MapperConfig(**fields))
    times = []
    for x, y, th in tqdm(path, desc=f"{name} {iterations} it", leave=False):
        pose = rg.camera_pose(x, y, th, 0.5)
        rgb, depth = scene.render(intr, pose)
        t0 = time.perf_counter()
        mapper.add_frame(rgb, depth, pose)
        jax.block_until_ready(mapper.gaussians.means)
        times.append(time.perf_counter() - t0)
    result, shots = evaluate(mapper, scene, intr, args.test_views)
    # Compilation happens when the capacity or pair buffer grows: report the median and the
    # mean over frames after the first few.
    steady = times[3:] if len(times) > 6 else times
    result.update(scene=name, iterations=iterations, frames=len(path),
                  time_per_frame_median_s=float(np.median(steady)), time_per_frame_mean_s=float(np.mean(steady)),
                  time_per_frame_all_mean_s=float(np.mean(times)), capacity=mapper.gaussians.capacity)
    return result, shots


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["apartment0", "apartment1", "apartment2", "apartment"])
    ap.add_argument("--iterations", nargs="+", type=int, default=[10, 50])
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    # 1.1 m: room0-2 meet 25 dB, coverage 0.95 and 1 s per frame at once (results/map_survey_rooms_1.1m.json;
    # docs/findings.md has 1.0 and 1.25 m).
    ap.add_argument("--spacing", type=float, default=1.1, help="survey grid spacing, metres")
    ap.add_argument("--yaws", type=int, default=8)
    ap.add_argument("--test-views", type=int, default=20)
    ap.add_argument("--densify-stride", type=int, default=2, help="1: a Gaussian per pixel (SplaTAM)")
    ap.add_argument("--min-spacing", type=float, default=mapping.MapperConfig.min_spacing,
                    help="spacing rule of the densification in metres (0: SplaTAM's rules only)")
    ap.add_argument("--spacing-factor", type=float, default=mapping.MapperConfig.spacing_factor)
    ap.add_argument("--tile-size", type=int, default=mapping.MapperConfig.tile_size, help="MapperConfig.tile_size")
    ap.add_argument("--set", nargs="+", default=[], type=_field, metavar="FIELD=VALUE",
                    help="other MapperConfig fields, e.g. --set lr_colors=0.005 lr_means=2e-4")
    ap.add_argument("--max-frames", type=int, default=0, help="cut each survey (0: whole)")
    ap.add_argument("--quick", action="store_true", help="one scene, 10 iterations, 12 frames")
    ap.add_argument("--tag", default="", help="suffix for the result files")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    if args.quick:
        args.scenes, args.iterations, args.max_frames, args.test_views = ["apartment0"], [10], 12, 5
    intr = rg.Intrinsics.from_fov(args.width, args.height, 90.0)
    results, gallery = [], []
    for name in args.scenes:
        for it in args.iterations:
            try:
                res, shots = run_scene(name, intr, it, args)
            except ImportError as e:  # the mesh extra is missing
                print(f"skipping {name}: {e}")
                break
            results.append(res)
            gallery.append((f"{name}, {it} it", shots))
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()}), flush=True)
    os.makedirs(args.out, exist_ok=True)
    out = {
        "machine": machine_info(),
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
        "targets": {"time_per_frame_10it_s<=1.0": None, "psnr_db>=25 (procedural)": None, "coverage>=0.95 (procedural)": None},
        "results": results,
    }
    proc = [r for r in results if r["scene"] != "apartment"]
    ten = [r for r in results if r["iterations"] == 10]
    if ten:
        out["targets"]["time_per_frame_10it_s<=1.0"] = all(r["time_per_frame_median_s"] <= 1.0 for r in ten)
    if proc:
        out["targets"]["psnr_db>=25 (procedural)"] = all(r["psnr"] >= 25 for r in proc)
        out["targets"]["coverage>=0.95 (procedural)"] = all(r["coverage"] >= 0.95 for r in proc)
    suffix = ("_quick" if args.quick else "") + args.tag
    with open(os.path.join(args.out, f"map_survey{suffix}.json"), "w") as f:
        json.dump(out, f, indent=2)
    # Gallery: per run, three test views: true | rendered colour, true | rendered depth.
    rows = []
    for label, shots in gallery:
        for rgb, col, d, dh in shots:
            rows.append(np.concatenate([rio.to_uint8(rgb), rio.to_uint8(col), rio.depth_to_rgb(d, 5.0),
                                        rio.depth_to_rgb(np.where(d > 0, dh, 0), 5.0)], 1))
    if rows:
        rio.save_png(os.path.join(args.out, f"map_survey{suffix}.png"), np.concatenate(rows, 0))
    print(json.dumps(out["targets"]))


if __name__ == "__main__":
    main()
