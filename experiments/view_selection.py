"""Viewpoint selection (the paper's Sec. V-A, Tables I and II) on our scenes.

The agent stands on a 0.5 m grid in x and y with 8 yaws.  Each step it scores every reachable
neighbouring viewpoint (the 8 grid neighbours and its own cell, every yaw) that it has not
taken before (FisherRF's protocol selects among views not yet taken; without it the greedy
agent of every method can shuttle between two views) by the method's metric, moves to the
best, observes one RGB-D frame, and maps it with 50 iterations.  After the last step the map is evaluated on uniformly sampled test poses of
the noise-free scene: PSNR, SSIM, LPIPS, depth RMSE.

Methods (Table I: the heuristic against the exact metrics; Table II: the heuristic's ablation):

* ``rtguide``          xi = |H visible| - |L visible| (eq. 10), u = |d mu|
* ``rtguide_sum``      sum of u over visible Gaussians
* ``rtguide_sq``       xi with u = |d mu|^2 (the paper's derivation)
* ``rtguide_noise``, ``rtguide_sq_noise``   the same with depth noise of variance 0.1
* ``exact_trace``      Tr(J Var J^T), Var from u on the means (eq. 9), exact by autodiff (64 x 48)
* ``exact_trace_per_step``  the same with u kept per gradient step (the explorer's default)
* ``fisherrf``         FisherRF's sum(diag(J^T J) / (H_train + 1e-6)) (64 x 48); H_train is
                       accumulated when a view is taken (FisherRF recomputes it over all
                       training views at the current parameters each selection; accumulation
                       is what an online robot can afford)
* ``ensemble``         the Ensemble baseline: 5 leave-one-out models of the latest keyframes
                       (``policies.ensemble``), the patch-wise variance of their renders
* ``random``           a random reachable neighbour

Variants of the bookkeeping (info.update_uncertainty), not in the paper's tables:
``rtguide_fresh`` (a newborn's birth round is not recorded), ``rtguide_reset`` (Adam re-initialised
every frame, as SplaTAM), ``rtguide_touched`` (only Gaussians a gradient reached record a new u)
and ``rtguide_per_step`` (touched, and u is the displacement per touched iteration); on top of
the per-step rule, ``rtguide_per_step_fresh`` (birth round not recorded) and
``rtguide_per_step_occluded`` (occlusion-aware v(x, g), ``info.Occlusion()``).

Beside each step of ``exact_trace`` the heuristic is evaluated on the same candidates, and the
Spearman rank correlation between the two is recorded.  The time per step is the metric's
time to score all candidates (median after two warm-up steps, results on the host).

Usage:  python experiments/view_selection.py [--quick] [--scenes ...] [--methods ...] [--steps 100]
Writes experiments/results/table1_view_selection[_TAG].json / .md / .png; finished (scene, method) runs
are kept in the JSON and skipped when the command is run again (``--fresh`` starts over).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import jax
import numpy as np
from scipy import stats
from tqdm import tqdm

import rtguide_jax as rg
from rtguide_jax import info, mapping, metrics, parallel, sim
from rtguide_jax.policies import ensemble
from common import machine_info, pool_rows  # beside this script

# The result files: PREFIX{--tag}.json / .md / .png (Table I and the Table II ablation).
PREFIX = "table1_view_selection"

METHODS = {
    "rtguide": dict(metric="heuristic", mode="count", kind="l2", noise=0.0, label="RT-GuIDE"),
    "rtguide_sum": dict(metric="heuristic", mode="sum", kind="l2", noise=0.0, label="RT-GuIDE-sum"),
    "rtguide_sq": dict(metric="heuristic", mode="count", kind="sq", noise=0.0, label="RT-GuIDE-sq"),
    "rtguide_noise": dict(metric="heuristic", mode="count", kind="l2", noise=0.1, label="RT-GuIDE (noise 0.1)"),
    "rtguide_sq_noise": dict(metric="heuristic", mode="count", kind="sq", noise=0.1, label="RT-GuIDE-sq (noise 0.1)"),
    "exact_trace": dict(metric="exact", kind="l2", noise=0.0, label="exact trace"),
    "fisherrf": dict(metric="fisher", kind="l2", noise=0.0, label="FisherRF"),
    "ensemble": dict(metric="ensemble", kind="l2", noise=0.0, label="Ensemble"),
    "random": dict(metric="random", kind="l2", noise=0.0, label="random"),
    # Variants of the bookkeeping (not in the paper's tables; see info.update_uncertainty).
    "rtguide_fresh": dict(metric="heuristic", mode="count", kind="l2", noise=0.0, fresh="mean",
                          label="RT-GuIDE (birth round not recorded)"),
    "rtguide_reset": dict(metric="heuristic", mode="count", kind="l2", noise=0.0, reset=True,
                          label="RT-GuIDE (Adam reset per frame)"),
    "rtguide_touched": dict(metric="heuristic", mode="count", kind="l2", noise=0.0, touched=True,
                            label="RT-GuIDE (moved = got a gradient)"),
    "rtguide_per_step": dict(metric="heuristic", mode="count", kind="l2", noise=0.0, touched=True, per_step=True,
                             label="RT-GuIDE (displacement per gradient step)"),
    "rtguide_per_step_fresh": dict(metric="heuristic", mode="count", kind="l2", noise=0.0, touched=True,
                                   per_step=True, fresh="mean",
                                   label="RT-GuIDE (per gradient step, birth round not recorded)"),
    "rtguide_per_step_occluded": dict(metric="heuristic", mode="count", kind="l2", noise=0.0, touched=True,
                                      per_step=True, occlusion=True,
                                      label="RT-GuIDE (per gradient step, occlusion-aware v)"),
}
# Table II's ablation on the explorer's bookkeeping (u per gradient step, occlusion-aware v): the
# paper's rows above with that bookkeeping, so the heuristic that Table I compares is the one ablated.
for _base in ("sum", "sq", "noise", "sq_noise"):
    _spec = METHODS[f"rtguide_{_base}"]
    _label = _spec["label"]
    _label = (_label[:-1] + ", " if _label.endswith(")") else _label + " (") + "per gradient step, occlusion-aware v)"
    METHODS[f"rtguide_per_step_occluded_{_base}"] = {**_spec, "touched": True, "per_step": True, "occlusion": True,
                                                     "label": _label}
METHODS.update({
    # The exact metric with Var from the per-step u (the explorer's default bookkeeping); its
    # Spearman column compares it with rtguide_per_step's xi on the same candidates.
    "exact_trace_per_step": dict(metric="exact", kind="l2", noise=0.0, touched=True, per_step=True,
                                 label="exact trace (u per gradient step)"),
})
TABLE_I = ["rtguide", "exact_trace", "fisherrf", "ensemble", "random"]
TABLE_I_PER_STEP = ["rtguide_per_step", "rtguide_per_step_occluded", "exact_trace_per_step", "fisherrf", "ensemble", "random"]
TABLE_II = ["rtguide", "rtguide_sum", "rtguide_sq", "rtguide_noise", "rtguide_sq_noise"]
TABLE_II_PER_STEP = ["rtguide_per_step_occluded", "rtguide_per_step_occluded_sum", "rtguide_per_step_occluded_sq",
                     "rtguide_per_step_occluded_noise", "rtguide_per_step_occluded_sq_noise"]
# The -sum row each heuristic is held against (the same bookkeeping and visibility).
SUM_OF = {"rtguide": "rtguide_sum", "rtguide_per_step_occluded": "rtguide_per_step_occluded_sum"}
VARIANTS = ["rtguide_per_step", "rtguide_per_step_fresh", "rtguide_per_step_occluded", "rtguide_fresh",
            "rtguide_reset", "rtguide_touched", "random"]
GRID = 0.5
YAWS = 8
ROBOT_RADIUS = 0.25


class Grid:
    """The free viewpoints of a scene: 0.5 m cells x 8 yaws."""

    def __init__(self, scene):
        lo, hi = scene.bounds
        self.xs = np.arange(lo[0] + GRID / 2, hi[0], GRID)
        self.ys = np.arange(lo[1] + GRID / 2, hi[1], GRID)
        xy = np.stack(np.meshgrid(self.xs, self.ys, indexing="ij"), -1)
        self.free = scene.is_free(xy.reshape(-1, 2), ROBOT_RADIUS).reshape(xy.shape[:2])
        self.scene = scene

    def xy(self, i, j):
        return np.array([self.xs[i], self.ys[j]])

    def start(self, seed):
        rng = np.random.default_rng(seed)
        p = self.scene.sample_free(1, rng, ROBOT_RADIUS)[0]
        cells = np.argwhere(self.free)
        d = np.linalg.norm(np.stack([self.xs[cells[:, 0]], self.ys[cells[:, 1]]], 1) - p, axis=1)
        i, j = cells[int(np.argmin(d))]
        return int(i), int(j), int(rng.integers(YAWS))

    def neighbours(self, view):
        """Reachable neighbouring viewpoints of ``view`` (i, j, k): the segment there is free."""
        i, j, k = view
        out = []
        here = self.xy(i, j)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if not (0 <= a < len(self.xs) and 0 <= b < len(self.ys)) or not self.free[a, b]:
                    continue
                there = self.xy(a, b)
                seg = here + np.linspace(0, 1, 6)[:, None] * (there - here)
                if not np.all(self.scene.is_free(seg, ROBOT_RADIUS)):
                    continue
                out.extend((a, b, kk) for kk in range(YAWS) if (a, b, kk) != (i, j, k))
        return out

    def poses(self, views):
        v = np.asarray(views)
        return rg.camera_pose(self.xs[v[:, 0]], self.ys[v[:, 1]], 2 * math.pi * v[:, 2] / YAWS, 0.5)


def pad_poses(poses, multiple=16):
    """Pads a pose batch to a multiple of ``multiple`` (one compiled shape for ~70 candidates)."""
    p = poses.R.shape[0]
    extra = (-p) % multiple
    if not extra:
        return poses
    R = np.concatenate([np.asarray(poses.R), np.repeat(np.asarray(poses.R)[:1], extra, 0)])
    t = np.concatenate([np.asarray(poses.t), np.repeat(np.asarray(poses.t)[:1], extra, 0)])
    return rg.Pose(R, t)


def run(scene_name, method, args, intr, info_intr, mesh):
    spec = METHODS[method]
    scene = sim.make_scene(scene_name, depth_noise_var=spec["noise"])
    clean = sim.make_scene(scene_name)
    grid = Grid(clean)
    view = grid.start(args.seed)
    mapper = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=args.iterations,
                                                             densify_stride=args.densify_stride,
                                                             reset_optimizer=spec.get("reset", False)),
                                    seed=args.seed)
    unc = info.init_uncertainty(mapper.gaussians.capacity)
    rng = np.random.default_rng(args.seed + 1)
    h_train = None
    frame = 0

    def observe(v):
        nonlocal unc, h_train, frame
        pose = grid.poses([v])
        pose = rg.Pose(pose.R[0], pose.t[0])
        rgb, depth = scene.render(intr, pose, key=jax.random.PRNGKey(1000 * args.seed + frame))
        frame += 1
        upd = mapper.add_frame(rgb, depth, pose)
        unc = info.update_uncertainty(unc, upd.means_before, upd.means_after, upd.active, kind=spec["kind"],
                                      fresh=spec.get("fresh", "displacement"),
                                      touched=upd.touched if spec.get("touched") else None,
                                      per_step=spec.get("per_step", False))
        if spec["metric"] == "fisher":
            h_train = info.add_views(h_train, mapper.gaussians, info_intr, pose)

    observe(view)
    times, path = [], [view]
    rhos, heur_times = {"paper": [], "occluded": []}, {"paper": [], "occluded": []}
    visited = {view}
    for _ in tqdm(range(args.steps), desc=f"{scene_name} {method}", leave=False):
        near = grid.neighbours(view)
        if not near:
            break
        # Views taken before are no candidates (as FisherRF selects from the views not yet
        # taken); only when every neighbour was taken may the agent pass through one again.
        cands = [c for c in near if c not in visited] or near
        poses = pad_poses(grid.poses(cands))
        g = mapper.gaussians
        t0 = time.perf_counter()
        if spec["metric"] == "heuristic":
            scores = info.view_utility(g, unc.value, intr, poses, mode=spec["mode"],
                                       occlusion=info.Occlusion() if spec.get("occlusion") else None)
        elif spec["metric"] == "exact":
            scores = parallel.information_scores(g, info.variance_from_uncertainty(g, unc.value), info_intr, poses,
                                                 mesh=mesh, metric="trace")
        elif spec["metric"] == "fisher":
            scores = parallel.information_scores(g, info.conform(h_train, g), info_intr, poses, mesh=mesh,
                                                 metric="fisher")
        elif spec["metric"] == "ensemble":
            models = ensemble.loo_models(mapper, 1_000_003 * args.seed + ensemble.MODELS * len(path))
            scores = ensemble.ensemble_scores(mapper, models, grid.poses(cands))
        else:
            scores = rng.uniform(size=poses.R.shape[0])
        scores = np.asarray(scores)[: len(cands)]
        times.append(time.perf_counter() - t0)
        if spec["metric"] in ("exact", "fisher"):
            # The heuristic on the same candidates and map, timed beside the exact metric (the
            # speed ratio of one run on one machine), and its rank agreement with the metric;
            # both with the paper's v and with the occlusion-aware one.
            for key, occ in (("paper", None), ("occluded", info.Occlusion())):
                t1 = time.perf_counter()
                xi = np.asarray(info.view_utility(g, unc.value, intr, poses, occlusion=occ))[: len(cands)]
                heur_times[key].append(time.perf_counter() - t1)
                if spec["metric"] == "exact" and np.ptp(xi) > 0 and np.ptp(scores) > 0:
                    rhos[key].append(float(stats.spearmanr(xi, scores).statistic))
        best = np.flatnonzero(scores >= scores.max() - 1e-12 * max(abs(scores.max()), 1.0))
        view = cands[int(rng.choice(best))]  # ties broken at random
        visited.add(view)
        path.append(view)
        observe(view)
    # Evaluation on uniformly sampled test poses of the noise-free scene.
    poses = clean.test_poses(args.test_views, seed=10_000 + args.seed)
    rows = []
    for i in range(args.test_views):
        pose = rg.Pose(poses.R[i], poses.t[i])
        rgb, depth = clean.render(intr, pose)
        out = mapper.render(pose)
        rows.append(metrics.image_metrics(out.color, rgb, out.depth, depth))
    res = metrics.mean_metrics(rows)
    steady = times[2:] if len(times) > 4 else times
    res.update(scene=scene_name, method=method, steps=len(path) - 1,
               n_gaussians=int(np.asarray(mapper.gaussians.num_active())),
               metric_time_per_step_s=float(np.median(steady)) if steady else float("nan"),
               candidates_per_step=float(np.mean([len(grid.neighbours(v)) for v in path[:-1]])) if len(path) > 1 else 0,
               spearman_mean=float(np.mean(rhos["paper"])) if rhos["paper"] else None,
               spearman_median=float(np.median(rhos["paper"])) if rhos["paper"] else None,
               spearman_steps=len(rhos["paper"]),
               spearman_occluded_mean=float(np.mean(rhos["occluded"])) if rhos["occluded"] else None,
               spearman_occluded_median=float(np.median(rhos["occluded"])) if rhos["occluded"] else None,
               path=[list(map(int, v)) for v in path])
    for key, ts in heur_times.items():  # the heuristic timed in this run (exact and Fisher runs)
        ts = ts[2:] if len(ts) > 4 else ts
        if ts:
            res[f"heuristic_{key}_time_per_step_s"] = float(np.median(ts))
    return res


def views_seen(scene_name, path, intr, samples: dict, n: int = 4000) -> dict:
    """What a run's taken views reach, whatever map they made: the share of the scene's observable
    surface samples (``sim.observable_samples``, n of them) that some view of ``path`` sees
    (``sim.seen_from``), and the median over the views of each view's median ray-cast depth
    (a method that keeps looking at near surfaces sees little of the room)."""
    scene = sim.make_scene(scene_name)
    if scene_name not in samples:
        samples[scene_name] = sim.observable_samples(scene, n)
    pts = samples[scene_name]
    grid = Grid(scene)
    poses = grid.poses([tuple(v) for v in path])
    seen = np.zeros(len(pts), bool)
    depths = []
    for i in range(poses.R.shape[0]):
        pose = rg.Pose(poses.R[i], poses.t[i])
        _, depth = scene.render(intr, pose)
        depth = np.asarray(depth)
        seen |= sim.seen_from(scene, intr, pose, pts, depth=depth)
        depths.append(float(np.median(depth[depth > 0])) if (depth > 0).any() else float("nan"))
    return {"views_coverage": float(seen.mean()), "view_depth_median_m": float(np.nanmedian(depths))}


def table(rows, methods, scenes):
    cols = [("psnr", "PSNR [dB]"), ("ssim", "SSIM"), ("lpips", "LPIPS"), ("depth_rmse", "RMSE [m]"),
            ("metric_time_per_step_s", "metric s/step"), ("views_coverage", "views' coverage")]
    lines = ["| method | " + " | ".join(c[1] for c in cols) + " | scenes |", "|---" * (len(cols) + 2) + "|"]
    for m in methods:
        sel = [r for r in rows if r["method"] == m and r["scene"] in scenes]
        if not sel:
            continue
        vals = [np.mean([r.get(c, np.nan) for r in sel]) for c, _ in cols]
        fmt = ["%.2f" % vals[0], "%.3f" % vals[1], "%.3f" % vals[2], "%.3f" % vals[3], "%.4f" % vals[4],
               "%.3f" % vals[5]]
        lines.append(f"| {METHODS[m]['label']} | " + " | ".join(fmt) + f" | {len(sel)} |")
    return "\n".join(lines)


def write(out_dir, tag, payload):
    rows = payload["rows"]
    base = os.path.join(out_dir, f"{PREFIX}{tag}")
    with open(base + ".json", "w") as f:
        json.dump(payload, f, indent=2)
    scenes = sorted({r["scene"] for r in rows})
    # Means over the scenes that every method of a table finished (a fair comparison).
    def common(methods):
        done = [s for s in scenes if all(any(r["scene"] == s and r["method"] == m for r in rows) for m in methods
                                         if any(r["method"] == m for r in rows))]
        return done
    s = payload["settings"]
    md = [f"# Viewpoint selection ({s['steps']} steps, {s['iterations']} mapping iterations, "
          f"{s['width']}x{s['height']} images, exact metrics at 64x48, seed {s['seed']})", "",
          f"Machine: {payload['machine']['platform']}, {payload['machine']['cpu_count']} cores, "
          f"JAX {payload['machine']['jax']} ({payload['machine']['backend']}).", "",
          "## Table I: the heuristic against the exact metrics (means over scenes)", "",
          table(rows, TABLE_I, common(TABLE_I)), "",
          "## Table I with the per-step bookkeeping (the explorer's default; means over scenes)", "",
          table(rows, TABLE_I_PER_STEP, common(TABLE_I_PER_STEP)), "",
          "## Table II: ablation of the heuristic (means over scenes)", "",
          table(rows, TABLE_II, common(TABLE_II)), "",
          "## Table II on the explorer's bookkeeping (u per gradient step, occlusion-aware v; means over scenes)",
          "", table(rows, TABLE_II_PER_STEP, common(TABLE_II_PER_STEP)), "",
          "## Variants of the bookkeeping and visibility (means over scenes)", "",
          table(rows, VARIANTS, common(VARIANTS)), "",
          "## Spearman rank correlation, heuristic xi vs exact trace, over each step's candidates", "",
          "| scene | bookkeeping | steps | mean rho | median rho |", "|---|---|---|---|---|"]
    for r in rows:
        if METHODS[r["method"]]["metric"] == "exact" and r["spearman_mean"] is not None:
            book = "per gradient step" if METHODS[r["method"]].get("per_step") else "paper"
            md.append(f"| {r['scene']} | {book} | {r['spearman_steps']} | {r['spearman_mean']:.3f} | "
                      f"{r['spearman_median']:.3f} |")
            if r.get("spearman_occluded_mean") is not None:
                md.append(f"| {r['scene']} | {book}, occlusion-aware v | {r['spearman_steps']} | "
                          f"{r['spearman_occluded_mean']:.3f} | {r['spearman_occluded_median']:.3f} |")
    timed = [r for r in rows if r.get("heuristic_paper_time_per_step_s")]
    if timed:
        md += ["", "## Speed in the same run: the metric against the heuristic on the same candidates", "",
               "| scene | metric | metric s/step | heuristic s/step (paper v) | ratio | "
               "heuristic s/step (occlusion-aware v) | ratio |", "|---|---|---|---|---|---|---|"]
        for r in timed:
            e, hp, ho = (r["metric_time_per_step_s"], r["heuristic_paper_time_per_step_s"],
                         r.get("heuristic_occluded_time_per_step_s", float("nan")))
            md.append(f"| {r['scene']} | {METHODS[r['method']]['label']} | {e:.3f} | {hp:.4f} | {e / hp:.0f}x | "
                      f"{ho:.4f} | {e / ho:.0f}x |")
    md += ["", "## Per scene", "",
           "The taken views' reach, whatever map they made: the share of the observable surface some taken "
           "view sees, and the median over the views of each view's median depth.", "",
           "| scene | method | PSNR | SSIM | LPIPS | RMSE | metric s/step | Gaussians | views' coverage | view depth [m] |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        reach = (f"{r['views_coverage']:.3f} | {r['view_depth_median_m']:.2f}" if "views_coverage" in r else "- | -")
        md.append(f"| {r['scene']} | {METHODS[r['method']]['label']} | {r['psnr']:.2f} | {r['ssim']:.3f} | "
                  f"{r['lpips']:.3f} | {r['depth_rmse']:.3f} | {r['metric_time_per_step_s']:.4f} | {r['n_gaussians']} | "
                  f"{reach} |")
    t = payload.get("targets")
    if t:
        md += ["", "## Targets", ""] + [f"- {k}: {v}" for k, v in t.items()]
    with open(base + ".md", "w") as f:
        f.write("\n".join(md) + "\n")
    plot(base + ".png", rows)


def targets(rows):
    t = {}
    for heur, exact, tag in (("rtguide", "exact_trace", ""),
                             ("rtguide_per_step", "exact_trace_per_step", " (per-step bookkeeping)"),
                             ("rtguide_per_step_occluded", "exact_trace_per_step",
                              " (per-step bookkeeping, occlusion-aware v)")):
        # Every comparison over the scenes all its methods ran on.
        sum_m = SUM_OF.get(heur)
        group = (heur, exact, "fisherrf", "random") + ((sum_m,) if sum_m else ())
        have = [m for m in group if any(r["method"] == m for r in rows)]
        scenes = {r["scene"] for r in rows if r["method"] == heur}
        for m in have:
            scenes &= {r["scene"] for r in rows if r["method"] == m}

        def mean(m, key, scenes=scenes):
            v = [r[key] for r in rows if r["method"] == m and r["scene"] in scenes]
            return float(np.mean(v)) if v else None

        p = {m: mean(m, "psnr") for m in METHODS}
        if scenes:
            t[f"scenes compared{tag}"] = ", ".join(sorted(scenes))
        h, e, f = (mean(m, "metric_time_per_step_s") for m in (heur, exact, "fisherrf"))
        if h and e and f:
            t[f"heuristic >= 100x faster than exact trace and FisherRF{tag}"] = f"{e / h:.0f}x, {f / h:.0f}x"
        # The same ratio timed within each exact / Fisher run, on its candidates (one machine state).
        key = f"heuristic_{'occluded' if METHODS[heur].get('occlusion') else 'paper'}_time_per_step_s"
        inrun = {m: [r["metric_time_per_step_s"] / r[key] for r in rows
                     if r["method"] == m and r["scene"] in scenes and r.get(key)] for m in (exact, "fisherrf")}
        if inrun[exact] and inrun["fisherrf"]:
            lo = min(np.median(inrun[exact]), np.median(inrun["fisherrf"]))
            t[f"heuristic >= 100x faster, timed in the same runs{tag}"] = (
                f"{np.median(inrun[exact]):.0f}x, {np.median(inrun['fisherrf']):.0f}x (median over scenes; "
                f"{'met' if lo >= 100 else 'NOT met'})")
        if p[heur] is not None and p[exact] is not None and p["fisherrf"] is not None:
            best = max(p[exact], p["fisherrf"])
            t[f"within 1.5 dB of the better exact metric{tag}"] = (
                f"{p[heur] - best:+.2f} dB ({'met' if p[heur] >= best - 1.5 else 'NOT met'})")
        for other in ("random", "ensemble") + ((sum_m,) if sum_m else ()):
            if p[heur] is not None and p[other] is not None:
                t[f"above {other}{tag}"] = f"{p[heur] - p[other]:+.2f} dB ({'met' if p[heur] > p[other] else 'NOT met'})"
    return t


def plot(path, rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    scenes = sorted({r["scene"] for r in rows})
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    w = 0.8 / max(len(methods), 1)
    for k, m in enumerate(methods):
        vals = [next((r["psnr"] for r in rows if r["scene"] == s and r["method"] == m), np.nan) for s in scenes]
        axes[0].bar(np.arange(len(scenes)) + k * w, vals, w, label=METHODS[m]["label"])
    axes[0].set_xticks(np.arange(len(scenes)) + 0.4 - w / 2, scenes, fontsize=8)
    axes[0].set_ylabel("PSNR on test views [dB]")
    axes[0].legend(fontsize=7)
    ts = [np.mean([r["metric_time_per_step_s"] for r in rows if r["method"] == m]) for m in methods]
    axes[1].bar(range(len(methods)), ts, color=[f"C{k}" for k in range(len(methods))])
    axes[1].set_yscale("log")
    axes[1].set_xticks(range(len(methods)), [METHODS[m]["label"] for m in methods], rotation=30, fontsize=7, ha="right")
    axes[1].set_ylabel("metric time per step [s]")
    rho = [(r["scene"], r["spearman_mean"]) for r in rows if r["method"] == "exact_trace" and r["spearman_mean"] is not None]
    if rho:
        axes[2].bar(range(len(rho)), [v for _, v in rho])
        axes[2].set_xticks(range(len(rho)), [s for s, _ in rho], fontsize=8)
    axes[2].axhline(0, color="k", lw=0.8)
    axes[2].set_ylabel("Spearman rho (heuristic vs exact trace)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser()
    # Single rooms, as the paper's iTHOR scenes; the multi-room apartments and the mesh apartment
    # can be named too (100 steps of 0.5 m cover only part of an apartment).
    ap.add_argument("--scenes", nargs="+", default=["room0", "room1", "room2", "room3", "room4", "apartment"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--densify-stride", type=int, default=2)
    ap.add_argument("--test-views", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="smoke run: one scene, 4 steps, 10 iterations, 48x36")
    ap.add_argument("--fresh", action="store_true", help="ignore finished runs in the JSON")
    ap.add_argument("--tag", default="")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: rewrite the tables, targets and plot from the finished rows (and --merge)")
    ap.add_argument("--merge", nargs="+", default=[], metavar="TAG",
                    help="first take the finished rows of these tags' JSONs (same settings; the first "
                         "row of a (scene, method) wins), e.g. to pool runs made in parallel")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    if args.quick:
        args.scenes, args.steps, args.iterations, args.width, args.height, args.test_views = (
            ["room0"], 4, 10, 48, 36, 4)
        args.tag = args.tag or "_quick"
    intr = rg.Intrinsics.from_fov(args.width, args.height, 90.0)
    info_intr = rg.Intrinsics.from_fov(64, 48, 90.0)
    mesh = parallel.make_mesh()  # every local device; one CPU device here
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"{PREFIX}{args.tag}.json")
    settings = {k: v for k, v in vars(args).items() if k not in ("out", "fresh", "report_only")}
    rows = []
    keep = ("steps", "iterations", "width", "height", "seed", "densify_stride", "test_views")
    if os.path.exists(path) and not args.fresh:
        with open(path) as f:
            old = json.load(f)
        if all(old["settings"].get(k) == settings[k] for k in keep):
            rows = old["rows"]
    rows = pool_rows(rows, args.out, PREFIX, args.merge, settings, keep)
    machine = machine_info()
    for scene_name in [] if args.report_only else args.scenes:
        for method in args.methods:
            if any(r["scene"] == scene_name and r["method"] == method for r in rows):
                continue
            try:
                res = run(scene_name, method, args, intr, info_intr, mesh)
            except ImportError as e:  # the mesh extra is missing
                print(f"skipping {scene_name}: {e}")
                break
            rows.append(res)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items() if k != "path"}),
                  flush=True)
            write(args.out, args.tag, {"machine": machine, "settings": settings, "rows": rows, "targets": targets(rows)})
    samples: dict = {}
    for r in rows:  # the views' reach, from the path (rows of earlier commits too)
        if "views_coverage" not in r and r.get("path"):
            r.update(views_seen(r["scene"], r["path"], intr, samples))
    if rows:  # the tables and targets again, also when every run was already finished
        write(args.out, args.tag, {"machine": machine, "settings": settings, "rows": rows, "targets": targets(rows)})


if __name__ == "__main__":
    main()
