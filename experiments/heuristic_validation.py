"""The heuristic validated link by link: from the exact trace (eq. 9) to the count of eq. 10.

Along view-selection runs (the protocol of ``view_selection.py``: a 0.5 m x 8-yaw grid, the
untaken reachable neighbours as candidates, one RGB-D frame and ``--iterations`` mapping
iterations per step), every candidate of every step is scored by every link of
``info.link_scores`` (info.LINKS) on the same Gaussians (above the 0.1 m ground band), the same
image (``--info-width`` x ``--info-height``) and the same Var (u, and u^2 as the sq variant).
The robot moves to the argmax of ``--drive`` (default the exact trace, ties at random).

Per step, for each link against the exact trace and for each adjacent pair of links: Spearman
and Kendall over the candidates, top-1 agreement, top-5 overlap, and the regret of choosing by
the approximation (the exact information of the exact argmax minus that of the approximation's
argmax, as a fraction of the former; tied argmaxes are averaged, as a random tie-break would).
At the end of a run, for every Gaussian above the band: Spearman of u against its geometric
error (distance of its mean to the nearest of 200k ground-truth surface samples) and against its
rendering error (depth and colour at its centre's pixel, averaged over the last 10 views taken
in which it is visible and not occluded).  Time per candidate of each link alone
(``info.single_link``): the median of 3 calls after one warm-up, at step ``--timing-step`` of
each scene's first seed, at the info image size and at 160x120.

Usage:  python experiments/heuristic_validation.py [--scenes ...] [--seeds 0 1 2] [--steps 100]
Each (scene, seed) run is written to experiments/results/heuristic_validation_runs/ when it
finishes and skipped when the command is run again; a run cut off goes on from its last step
(heuristic_validation_partial[TAG]/SCENE_seedN.json, written after every step: the views taken so
far, the rows and the random state; the map is rebuilt by mapping those views again, which is
deterministic, at a frame's cost a step instead of the links' scoring); the summary files
experiments/results/heuristic_validation[TAG].json / .md / .png are rewritten from every finished
run whose settings match.  Nothing depends on wall time except the timing figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np
from scipy import spatial, stats

import rtguide_jax as rg
from rtguide_jax import info, mapping, sim
from common import machine_info, median_time, write_json  # beside this script
from view_selection import Grid, pad_poses

PREFIX = "heuristic_validation"
KINDS = ("l2", "sq")
LINKS = info.LINKS
LABELS = {"exact": "1 exact Tr(J Var J^T)", "sparsity": "2 sparsity Tr(B Var B^T)",
          "visible_sum": "3 sum of Var, nonzero column", "paper_visible_sum": "4 sum of Var, paper v",
          "eq10": "5 eq. 10, paper v", "eq10_occluded": "5' eq. 10, occlusion-aware v"}
PAIRS = [("exact", "sparsity"), ("sparsity", "visible_sum"), ("visible_sum", "paper_visible_sum"),
         ("paper_visible_sum", "eq10"), ("eq10", "eq10_occluded"), ("visible_sum", "eq10_occluded")]
STATS = ("spearman", "kendall", "top1", "top5", "regret")
# Candidates are padded to this many (9 cells x 8 yaws - 1 = 71 at most): one compiled shape per
# map capacity; the padding poses repeat the first candidate and are dropped from every statistic.
CANDIDATE_PAD = 80
# Settings that must match for a finished run to be reused.
KEEP = ("steps", "iterations", "width", "height", "info_width", "info_height", "densify_stride", "drive")


def argmax_set(x):
    return np.flatnonzero(x >= x.max() - 1e-6 * max(abs(float(x.max())), 1e-30))


def compare(ref, approx):
    """The statistics of choosing by ``approx`` instead of ``ref`` over one step's candidates."""
    out = {}
    if np.ptp(ref) > 0 and np.ptp(approx) > 0:
        out["spearman"] = float(stats.spearmanr(ref, approx).statistic)
        out["kendall"] = float(stats.kendalltau(ref, approx).statistic)
    else:
        out["spearman"] = out["kendall"] = None
    best_ref, best_app = argmax_set(ref), argmax_set(approx)
    out["top1"] = float(np.mean(np.isin(best_app, best_ref)))
    k = min(5, len(ref))
    out["top5"] = float(len(set(np.argsort(-ref, kind="stable")[:k]) & set(np.argsort(-approx, kind="stable")[:k])) / k)
    top = float(ref.max())
    out["regret"] = float(np.mean(top - ref[best_app]) / top) if top > 0 else None
    return out


def step_stats(scores):
    """{kind: {"vs_exact": {link: stats}, "pairs": {"a>b": stats}}} for one step."""
    res = {}
    for kind, s in scores.items():
        res[kind] = {"vs_exact": {l: compare(s["exact"], s[l]) for l in LINKS if l != "exact"},
                     "pairs": {f"{a}>{b}": compare(s[a], s[b]) for a, b in PAIRS}}
    return res


def time_links(g, u, intr, poses, settings, reps=3):
    """Seconds per candidate of each link alone: median of ``reps`` calls after one warm-up."""
    p = poses.R.shape[0]
    out = {}
    for link in LINKS:
        out[link] = median_time(lambda: info.single_link(g, u, intr, poses, link, settings=settings), reps) / p
    return out


def proxy_check(scene, mapper, u, views, grid, intr, n_surface=200_000):
    """Does u mark a wrong Gaussian?  Spearman of u against geometric and rendering errors."""
    g = mapper.gaussians
    keep = np.asarray(info.planning_mask(g)) & np.isfinite(np.asarray(u))
    means = np.asarray(g.means)[keep]
    uk = np.asarray(u)[keep]
    surface = scene.surface_samples(n_surface, seed=0)
    geo = spatial.cKDTree(surface).query(means)[0]
    depth_err = np.zeros(len(means))
    colour_err = np.zeros(len(means))
    seen = np.zeros(len(means))
    for v in views[-10:]:
        pose = grid.poses([v])
        pose = rg.Pose(pose.R[0], pose.t[0])
        rgb, depth = scene.render(intr, pose)
        out = mapper.render(pose)
        D = np.asarray(out.depth) / np.maximum(np.asarray(out.silhouette), 1e-6)
        pc = (means - np.asarray(pose.t)) @ np.asarray(pose.R)
        d = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uu = intr.fx * pc[:, 0] / d + intr.cx
            vv = intr.fy * pc[:, 1] / d + intr.cy
        on = (d > 0.01) & (uu >= 0) & (uu < intr.width) & (vv >= 0) & (vv < intr.height)
        j = np.clip(np.nan_to_num(uu).astype(int), 0, intr.width - 1)
        i = np.clip(np.nan_to_num(vv).astype(int), 0, intr.height - 1)
        gt = np.asarray(depth)[i, j]
        vis = on & (np.abs(d - D[i, j]) < 0.1) & (gt > 0)
        depth_err += np.where(vis, np.abs(D[i, j] - gt), 0.0)
        colour_err += np.where(vis, np.abs(np.asarray(out.color)[i, j] - np.asarray(rgb)[i, j]).mean(-1), 0.0)
        seen += vis
    m = seen > 0
    rho = lambda a, b: float(stats.spearmanr(a, b).statistic) if len(a) > 2 and np.ptp(a) > 0 and np.ptp(b) > 0 else None  # noqa: E731
    return {"gaussians": int(keep.sum()), "spearman_u_geometric_error": rho(uk, geo),
            "geometric_error_median_m": float(np.median(geo)),
            "gaussians_seen_in_last_views": int(m.sum()),
            "spearman_u_depth_error": rho(uk[m], depth_err[m] / seen[m]),
            "spearman_u_colour_error": rho(uk[m], colour_err[m] / seen[m]),
            "spearman_geometric_error_depth_error": rho(geo[m], depth_err[m] / seen[m])}


def run_settings(args) -> dict:
    """The settings that make a run (what a finished or cut-off run must match)."""
    return {k: v for k, v in vars(args).items()
            if k not in ("out", "report_only", "tag", "scenes", "seeds", "timing_scenes", "stop_after")}


def run(scene_name, seed, args, timing: bool, partial: str | None = None, stop_after: int | None = None):
    """One view-selection run.  ``partial``: the file of a cut-off run to go on from (when it holds
    this run's settings) and to write after every step; ``stop_after``: return None after that
    many steps of this call (a cut-off run, for the tests)."""
    scene = sim.make_scene(scene_name)
    grid = Grid(scene)
    intr = rg.Intrinsics.from_fov(args.width, args.height, 90.0)
    info_intr = rg.Intrinsics.from_fov(args.info_width, args.info_height, 90.0)
    settings = info.LinkSettings()
    view = grid.start(seed)
    mapper = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=args.iterations,
                                                             densify_stride=args.densify_stride), seed=seed)
    unc = info.init_uncertainty(mapper.gaussians.capacity)
    rng = np.random.default_rng(seed + 1)
    frame = 0

    def observe(v):
        nonlocal unc, frame
        pose = grid.poses([v])
        pose = rg.Pose(pose.R[0], pose.t[0])
        rgb, depth = scene.render(intr, pose, key=jax.random.PRNGKey(1000 * seed + frame))
        frame += 1
        upd = mapper.add_frame(rgb, depth, pose)
        unc = info.update_uncertainty(unc, upd.means_before, upd.means_after, upd.active)

    observe(view)
    path, visited, steps, scatter, timings = [view], {view}, [], [], {}
    key = {"scene": scene_name, "seed": seed, "settings": run_settings(args)}
    if partial and os.path.exists(partial):
        with open(partial) as f:
            saved = json.load(f)
        if {k: saved.get(k) for k in key} == key:
            for v in saved["path"][1:]:  # the same frames mapped again give the same map
                v = tuple(v)
                visited.add(v)
                path.append(v)
                observe(v)
            view = path[-1]
            steps, scatter, timings = saved["steps"], saved["scatter"], saved["timing"]
            rng.bit_generator.state = saved["rng"]
    done_now = 0
    for step in range(len(steps), args.steps):
        near = grid.neighbours(view)
        if not near:
            break
        cands = [c for c in near if c not in visited] or near
        poses = pad_poses(grid.poses(cands), CANDIDATE_PAD)
        g = mapper.gaussians
        t0 = time.perf_counter()
        both = info.link_scores(g, unc.value, info_intr, poses, settings=settings, kinds=KINDS)
        scores = {k: {l: np.asarray(v, np.float64)[: len(cands)] for l, v in s.items()} for k, s in both.items()}
        wall = time.perf_counter() - t0
        steps.append({"step": step, "candidates": len(cands), "gaussians": int(np.asarray(g.num_active())),
                      "all_links_s": wall, **step_stats(scores)})
        if step % args.scatter_every == 0:
            scatter.append({"step": step, **{k: {l: v.tolist() for l, v in s.items()} for k, s in scores.items()}})
        if timing and step == args.timing_step:
            for w, h in {(args.info_width, args.info_height), (160, 120)}:
                ti = rg.Intrinsics.from_fov(w, h, 90.0)
                timings[f"{w}x{h}"] = time_links(g, unc.value, ti, poses, settings)
            timings["candidates"] = int(poses.R.shape[0])
            timings["gaussians"] = int(np.asarray(g.num_active()))
        drive = scores[args.drive_kind][args.drive]
        view = cands[int(rng.choice(argmax_set(drive)))]
        visited.add(view)
        path.append(view)
        observe(view)
        print(f"{scene_name} seed {seed} step {step}: {len(cands)} candidates, {wall:.1f} s", flush=True)
        if partial:
            write_json(partial, {**key, "path": [list(map(int, v)) for v in path], "steps": steps, "scatter": scatter,
                                  "timing": timings, "rng": rng.bit_generator.state})
        done_now += 1
        if stop_after is not None and done_now >= stop_after:
            return None
    proxy = proxy_check(scene, mapper, unc.value, path, grid, intr)
    return {"scene": scene_name, "seed": seed, "steps": steps, "scatter": scatter, "timing": timings,
            "proxy": proxy, "path": [list(map(int, v)) for v in path]}


# ------------------------------------------------------------------ report

def _vals(runs, kind, group, key, stat):
    """Per run, the mean over its steps of one statistic (None-free)."""
    per_run = []
    for r in runs:
        v = [s[kind][group][key][stat] for s in r["steps"] if s[kind][group][key][stat] is not None]
        if v:
            per_run.append(float(np.mean(v)))
    return per_run


def summarise(runs):
    out = {}
    for kind in KINDS:
        out[kind] = {"vs_exact": {}, "pairs": {}}
        for group, keys in (("vs_exact", [l for l in LINKS if l != "exact"]), ("pairs", [f"{a}>{b}" for a, b in PAIRS])):
            for key in keys:
                out[kind][group][key] = {}
                for st in STATS:
                    v = _vals(runs, kind, group, key, st)
                    out[kind][group][key][st] = {"mean": float(np.mean(v)) if v else None,
                                                 "std": float(np.std(v)) if v else None, "runs": len(v)}
    return out


def write(out_dir, tag, payload):
    base = os.path.join(out_dir, f"{PREFIX}{tag}")
    with open(base + ".json", "w") as f:
        json.dump(payload, f, indent=1)
    s, runs, summ = payload["settings"], payload["runs"], payload["summary"]
    cov = {}
    for r in runs:
        cov.setdefault(r["scene"], []).append(f"seed {r['seed']} ({len(r['steps'])} steps)")
    md = [f"# The heuristic link by link ({s['steps']} steps, {s['iterations']} mapping iterations, "
          f"{s['width']}x{s['height']} images, links at {s['info_width']}x{s['info_height']}, driven by {s['drive']})", "",
          f"Machine: {payload['machine']['platform']}, {payload['machine']['cpu_count']} cores, "
          f"JAX {payload['machine']['jax']} ({payload['machine']['backend']}).  Commit {payload.get('commit', '?')}.", "",
          "Runs: " + "; ".join(f"{k}: {', '.join(v)}" for k, v in sorted(cov.items())) + ".", "",
          "Each cell: mean over runs of the per-run mean over steps, +- the standard deviation over runs.", ""]
    for kind in KINDS:
        for group, title, keys in (("vs_exact", "each link against the exact trace",
                                    [l for l in LINKS if l != "exact"]),
                                   ("pairs", "adjacent links (the first as reference)", [f"{a}>{b}" for a, b in PAIRS])):
            md += [f"## Var = {'u' if kind == 'l2' else 'u^2'}: {title}", "",
                   "| link | " + " | ".join(STATS) + " |", "|---" * (len(STATS) + 1) + "|"]
            for key in keys:
                cells = []
                for st in STATS:
                    c = summ[kind][group][key][st]
                    cells.append("-" if c["mean"] is None else f"{c['mean']:.3f} +- {c['std']:.3f}")
                name = LABELS.get(key, " > ".join(LABELS[x].split(" ")[0] for x in key.split(">")))
                md.append(f"| {name} | " + " | ".join(cells) + " |")
            md.append("")
    timed = [r for r in runs if r.get("timing")]
    if timed:
        sizes = sorted({k for r in timed for k in r["timing"] if "x" in k}, key=lambda k: int(k.split("x")[0]))
        md += ["## Seconds per candidate of each link alone (median of 3 after a warm-up; one step per scene)", "",
               "| link | " + " | ".join(f"{z} (median over scenes)" for z in sizes) + " | exact / link at "
               + sizes[-1] + " |", "|---" * (len(sizes) + 2) + "|"]
        for link in LINKS:
            med = [float(np.median([r["timing"][z][link] for r in timed])) for z in sizes]
            ratio = float(np.median([r["timing"][sizes[-1]]["exact"] / r["timing"][sizes[-1]][link] for r in timed]))
            md.append(f"| {LABELS[link]} | " + " | ".join(f"{m:.2e}" for m in med) + f" | {ratio:.0f}x |")
        md += ["", "Scenes timed: " + ", ".join(f"{r['scene']} ({r['timing']['candidates']} candidates, "
                                                   f"{r['timing']['gaussians']} Gaussians)" for r in timed), ""]
    md += ["## Does u mark a wrong Gaussian?  Spearman over the Gaussians above the band, end of each run", "",
           "| scene | seed | Gaussians | u vs geometric error | u vs depth error | u vs colour error | "
           "geometric vs depth error | median geometric error [m] |", "|---|---|---|---|---|---|---|---|"]
    f3 = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    for r in runs:
        p = r["proxy"]
        md.append(f"| {r['scene']} | {r['seed']} | {p['gaussians']} | {f3(p['spearman_u_geometric_error'])} | "
                  f"{f3(p['spearman_u_depth_error'])} | {f3(p['spearman_u_colour_error'])} | "
                  f"{f3(p['spearman_geometric_error_depth_error'])} | {p['geometric_error_median_m']:.3f} |")
    with open(base + ".md", "w") as f:
        f.write("\n".join(md) + "\n")
    plot(base + ".png", runs)


def plot(path, runs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    approx = [l for l in LINKS if l != "exact"]
    scenes = sorted({r["scene"] for r in runs})
    fig, axes = plt.subplots(2, len(approx), figsize=(3.3 * len(approx), 6.4))
    for j, link in enumerate(approx):
        ax = axes[0, j]
        for si, sc in enumerate(scenes):
            first = True
            for r in runs:
                if r["scene"] != sc:
                    continue
                for s in r["scatter"]:
                    ex = np.asarray(s["l2"]["exact"])
                    ap = np.asarray(s["l2"][link], float)
                    # Per step, both scaled to their maximum: steps of different maps on one axis.
                    ax.scatter(ex / max(ex.max(), 1e-30), ap / max(np.abs(ap).max(), 1e-30), s=4, alpha=0.4,
                               color=f"C{si}", label=sc if first else None)
                    first = False
        ax.set_title(LABELS[link], fontsize=8)
        ax.set_xlabel("exact / step max", fontsize=7)
        if j == 0:
            ax.set_ylabel("link / step max", fontsize=7)
            ax.legend(fontsize=6, markerscale=2)
        reg = [s["l2"]["vs_exact"][link]["regret"] for r in runs for s in r["steps"]
               if s["l2"]["vs_exact"][link]["regret"] is not None]
        axes[1, j].hist(reg, bins=np.linspace(0, 1, 21), color="C3")
        axes[1, j].set_xlabel("regret (fraction of the exact max)", fontsize=7)
        axes[1, j].set_title(f"mean {np.mean(reg):.3f}" if reg else "", fontsize=8)
        if j == 0:
            axes[1, j].set_ylabel("steps", fontsize=7)
    fig.suptitle("Var = u; scatter every few steps, coloured by scene; regret of choosing by the link", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["room0", "room1", "room2", "room3", "room4", "apartment"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--info-width", type=int, default=64)
    ap.add_argument("--info-height", type=int, default=48)
    ap.add_argument("--densify-stride", type=int, default=2)
    ap.add_argument("--drive", default="exact", choices=list(LINKS), help="the link whose argmax the robot takes")
    ap.add_argument("--drive-kind", default="l2", choices=list(KINDS))
    ap.add_argument("--scatter-every", type=int, default=10, help="keep every candidate's scores every N steps")
    ap.add_argument("--timing-step", type=int, default=3, help="step timed on each timed scene's first seed")
    ap.add_argument("--timing-scenes", nargs="+", default=None, help="scenes timed (default: all)")
    ap.add_argument("--tag", default="")
    ap.add_argument("--report-only", action="store_true", help="run nothing: rewrite the summary from finished runs")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)  # tests: cut a run off
    args = ap.parse_args(argv)
    settings = run_settings(args)
    run_dir = os.path.join(args.out, f"{PREFIX}_runs{args.tag}")
    partial_dir = os.path.join(args.out, f"{PREFIX}_partial{args.tag}")
    os.makedirs(run_dir, exist_ok=True)
    machine = machine_info()
    commit = os.popen("git rev-parse --short HEAD 2>/dev/null").read().strip()

    def finished():
        runs = []
        for name in sorted(n for n in os.listdir(run_dir) if n.endswith(".json")):
            with open(os.path.join(run_dir, name)) as f:
                r = json.load(f)
            if all(r["settings"].get(k) == settings[k] for k in KEEP):
                runs.append(r)
        return runs

    for scene_name in [] if args.report_only else args.scenes:
        for seed in args.seeds:
            path = os.path.join(run_dir, f"{scene_name}_seed{seed}.json")
            if any(r["scene"] == scene_name and r["seed"] == seed for r in finished()):
                continue
            try:
                timed = seed == args.seeds[0] and (args.timing_scenes is None or scene_name in args.timing_scenes)
                os.makedirs(partial_dir, exist_ok=True)
                partial = os.path.join(partial_dir, f"{scene_name}_seed{seed}.json")
                res = run(scene_name, seed, args, timing=timed, partial=partial, stop_after=args.stop_after)
            except ImportError as e:  # the mesh extra is missing
                print(f"skipping {scene_name}: {e}")
                break
            if res is None:  # cut off (--stop-after): the partial file holds it
                return
            res.update(settings=settings, machine=machine, commit=commit)
            write_json(path, res)
            os.remove(partial)
    runs = finished()
    if runs:
        slim = [{k: v for k, v in r.items() if k != "path"} for r in runs]
        write(args.out, args.tag, {"machine": machine, "commit": commit, "settings": settings,
                                   "summary": summarise(runs), "runs": slim})


if __name__ == "__main__":
    main()
