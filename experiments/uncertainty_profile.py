"""Where the displacement heuristic puts its high-uncertainty Gaussians (a profile for issue 4).

The paper reads u = |mu_after - mu_before| as uncertainty: large near the boundary between
observed and unobserved space and where measurements are few, small where the map has
settled.  This script runs the viewpoint-selection agent of ``view_selection.py`` (same grid,
same mapper settings) and, after every mapping round, splits the Gaussians into

* ``newborn``: added from this frame,
* ``in_view``: older, visible in this frame (occlusion-aware, against the rendered depth),
* ``out_of_view``: older, not visible in this frame (they still move when a keyframe of the
  window shows them),

and records their displacement this round, the share of class H that was visible in the frame
just taken, the rank correlation of u with a Gaussian's age and with how many frames have
seen it, and the policy's heading change per step.  If u measured what the paper reads into
it, u would fall with the number of observations and H would lie outside the last view.

Usage:  python experiments/uncertainty_profile.py [--scenes room0] [--steps 30] [--policy rtguide random]
                                                 [--rule displacement|touched|per_step] [--tag T]
Writes experiments/results/uncertainty_profile[T].json and .png.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys

import jax
import numpy as np
from scipy import stats
from tqdm import tqdm

import rtguide_jax as rg
from rtguide_jax import info, mapping, sim

sys.path.insert(0, os.path.dirname(__file__))
from view_selection import YAWS, Grid, pad_poses  # noqa: E402

GROUPS = ("newborn", "in_view", "out_of_view")


def quantiles(x):
    return [float(v) for v in np.quantile(x, [0.1, 0.5, 0.9])] if len(x) else None


def run(scene_name, policy, args, intr):
    scene = sim.make_scene(scene_name)
    grid = Grid(scene)
    rng = np.random.default_rng(args.seed + 1)
    view = grid.start(args.seed)
    mapper = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=args.iterations,
                                                             densify_stride=args.densify_stride), seed=args.seed)
    unc = info.init_uncertainty(mapper.gaussians.capacity)
    birth = np.zeros(0, int)
    n_obs = np.zeros(0, int)
    visited = {view}
    rows = []
    for step in tqdm(range(args.steps + 1), desc=f"{scene_name} {policy}", leave=False):
        pose = grid.poses([view])
        pose = rg.Pose(pose.R[0], pose.t[0])
        rgb, depth = scene.render(intr, pose)
        upd = mapper.add_frame(rgb, depth, pose)
        n = upd.active.shape[0]
        if len(birth) < n:
            birth = np.concatenate([birth, np.full(n - len(birth), -1)])
            n_obs = np.concatenate([n_obs, np.zeros(n - len(n_obs), int)])
        act = np.asarray(upd.active)
        born = act & (birth < 0)
        birth[born] = step
        birth[~act], n_obs[~act] = -1, 0
        g = mapper.gaussians
        seen_now = np.asarray(info.visible(g, intr, pose, depth_image=mapper.render(pose).depth)) & act
        n_obs[seen_now] += 1
        disp = np.linalg.norm(upd.means_after - upd.means_before, axis=1)
        unc = info.update_uncertainty(unc, upd.means_before, upd.means_after, upd.active,
                                      touched=None if args.rule == "displacement" else upd.touched,
                                      per_step=args.rule == "per_step")
        u = np.asarray(unc.value)
        plan = np.asarray(info.planning_mask(g))
        cls = np.asarray(info.classify(u, plan))
        groups = {"newborn": born & plan, "in_view": ~born & seen_now & plan, "out_of_view": ~born & ~seen_now & plan & act}
        row = {"step": step, "gaussians": int(act.sum()), "added": int(born.sum()),
               "disp_mm": {k: quantiles(1e3 * disp[m]) for k, m in groups.items()},
               "share_of_H": {k: float(np.sum(m & (cls == info.HIGH)) / max(np.sum(cls == info.HIGH), 1))
                              for k, m in groups.items()},
               "H_in_last_view": float(np.sum(seen_now & (cls == info.HIGH)) / max(np.sum(cls == info.HIGH), 1))}
        if step >= 3:
            age = step - birth
            row["rho_u_age"] = float(stats.spearmanr(u[plan], age[plan]).statistic)
            row["rho_u_observations"] = float(stats.spearmanr(u[plan], n_obs[plan]).statistic)
        if step == args.steps:
            rows.append(row)
            break
        near = grid.neighbours(view)
        cands = [c for c in near if c not in visited] or near
        if policy == "rtguide":
            scores = np.asarray(info.view_utility(g, u, intr, pad_poses(grid.poses(cands))))[: len(cands)]
            best = np.flatnonzero(scores >= scores.max())
            nxt = cands[int(rng.choice(best))]
        else:
            nxt = cands[int(rng.integers(len(cands)))]
        row["heading_change"] = int(abs((nxt[2] - view[2] + YAWS // 2) % YAWS - YAWS // 2))
        rows.append(row)
        view = nxt
        visited.add(view)
    return rows


def summary(rows):
    late = [r for r in rows if r["step"] >= 3]
    med = lambda k: float(np.mean([r["disp_mm"][k][1] for r in late if r["disp_mm"][k]]))  # noqa: E731
    return {
        "median_disp_mm": {k: med(k) for k in GROUPS},
        "share_of_H": {k: float(np.mean([r["share_of_H"][k] for r in late])) for k in GROUPS},
        "H_in_last_view": float(np.mean([r["H_in_last_view"] for r in late])),
        "rho_u_age": float(np.mean([r["rho_u_age"] for r in late])),
        "rho_u_observations": float(np.mean([r["rho_u_observations"] for r in late])),
        "mean_heading_change": float(np.mean([r["heading_change"] for r in rows if "heading_change" in r])),
    }


def plot(path, runs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for name, rows in runs.items():
        if not name.endswith("rtguide"):
            continue
        steps = [r["step"] for r in rows]
        for k, c in zip(GROUPS, ("C3", "C1", "C0")):
            med = [r["disp_mm"][k][1] if r["disp_mm"][k] else np.nan for r in rows]
            axes[0].plot(steps, med, color=c, label=f"{name}: {k}")
        axes[1].plot(steps, [r["H_in_last_view"] for r in rows], label=name)
    for name, rows in runs.items():
        late = [r for r in rows if "rho_u_observations" in r]
        axes[2].plot([r["step"] for r in late], [r["rho_u_observations"] for r in late], label=f"{name}: u vs #obs")
        axes[2].plot([r["step"] for r in late], [r["rho_u_age"] for r in late], "--", label=f"{name}: u vs age")
    axes[0].set(xlabel="step", ylabel="median displacement this round [mm]", title="displacement by group")
    axes[1].set(xlabel="step", ylabel="share of H visible in the view just taken", ylim=(0, 1), title="where H lies")
    axes[2].set(xlabel="step", ylabel="Spearman rho", title="u against age / observations")
    for a in axes:
        a.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["room0", "room1"])
    ap.add_argument("--policy", nargs="+", default=["rtguide", "random"], choices=["rtguide", "random"])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--densify-stride", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rule", default="displacement", choices=["displacement", "touched", "per_step"],
                    help="which Gaussians record a new u after a round (info.update_uncertainty)")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    intr = rg.Intrinsics.from_fov(args.width, args.height, 90.0)
    runs, summaries = {}, {}
    for scene_name in args.scenes:
        for policy in args.policy:
            key = f"{scene_name} {policy}"
            runs[key] = run(scene_name, policy, args, intr)
            summaries[key] = summary(runs[key])
            print(key, json.dumps(summaries[key]), flush=True)
    os.makedirs(args.out, exist_ok=True)
    payload = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                           "backend": jax.default_backend()},
               "settings": {k: v for k, v in vars(args).items() if k != "out"},
               "summary": summaries, "runs": runs}
    with open(os.path.join(args.out, f"uncertainty_profile{args.tag}.json"), "w") as f:
        json.dump(payload, f, indent=1)
    plot(os.path.join(args.out, f"uncertainty_profile{args.tag}.png"), runs)


if __name__ == "__main__":
    main()
