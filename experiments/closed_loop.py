"""The paper's closed-loop table (Table III) on our scenes: RT-GuIDE against the baselines.

Methods: rtguide (the paper's uncertainty rule), rtguide_per_step (the explorer's default rule,
displacement per gradient step), frontier (frontier-based exploration on a 5 cm grid),
fisherrf (frontier targets scored by FisherRF's information), gt (a uniform survey path).
Each runs for the same simulated-time budget from the same start; metrics on held-out test
views (PSNR, SSIM, LPIPS, depth RMSE), coverage of observable surfaces, collisions and compute
per step.

Usage:  python experiments/closed_loop.py [--scenes ...] [--methods ...] [--budget 150]
Writes experiments/results/closed_loop.json, closed_loop.md (a Table III) and closed_loop.png.
Each run is checkpointed every 20 steps (--checkpoint-every); run the same command again after
an interruption and it goes on from there (run_one).
One Table III from runs of several sessions (each its own --tag) and the issue's targets:
        python experiments/closed_loop.py --report-only --budget 300 --tag _table3 --merge TAG... \
            --methods rtguide_per_step_commit_d8 frontier fisherrf gt
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import time

import numpy as np
from tqdm import tqdm

from rtguide_jax import explore, info, io as rio, parallel, report, sim
from pooling import pool_rows  # beside this script
from timing import machine_info  # beside this script

COLUMNS = [("psnr", "PSNR [dB]"), ("ssim", "SSIM"), ("lpips", "LPIPS"), ("depth_rmse", "RMSE [m]"),
           ("coverage", "coverage"), ("collisions", "collisions"),
           ("collisions_unmapped", "unmapped"), ("compute_per_step_s", "s/step"),
           ("plan_per_step_s", "plan s/step"), ("map_per_frame_s", "map s/frame"), ("frames_per_step", "frames/step"),
           ("compute_per_sim_s", "s/sim s")]


# The planner of sessions 1-14: its robot a ball at 0.3 m (no column).
BALL = dataclasses.replace(explore.ExploreConfig().planner, check_column=0.0)

# Methods: the explorer's policies, and RT-GuIDE with the uncertainty-rule variants of
# info.update_uncertainty (not in the paper's table).
METHODS = {
    "rtguide": dict(policy="rtguide", uncertainty_rule="displacement"),  # the paper's rule
    "frontier": dict(policy="frontier"),
    "fisherrf": dict(policy="fisherrf"),
    "gt": dict(policy="gt"),
    "rtguide_touched": dict(policy="rtguide", uncertainty_rule="touched"),
    "rtguide_per_step": dict(policy="rtguide", uncertainty_rule="per_step"),
    # ExploreConfig.known_space: drive only where the camera has looked.
    "rtguide_per_step_known": dict(policy="rtguide", uncertainty_rule="per_step", known_space=True),
    "gt_known": dict(policy="gt", known_space=True),
    # ExploreConfig.guidance_links="straight": the paper's viewpoint links only (no grid distances).
    "rtguide_per_step_straight": dict(policy="rtguide", uncertainty_rule="per_step", guidance_links="straight"),
    # ExploreConfig.segments_per_step: 1 (the default since session 8) replans after every 1 s
    # segment, planning and mapping both at 1 Hz as the paper's robot; 3 was the default before.
    "rtguide_per_step_1hz": dict(policy="rtguide", uncertainty_rule="per_step", segments_per_step=1),
    "rtguide_per_step_3seg": dict(policy="rtguide", uncertainty_rule="per_step", segments_per_step=3),
    # MapperConfig.per_view_pairs: each window view's own pair buffer (no shared, only-growing one).
    "rtguide_per_step_pv": dict(policy="rtguide", uncertainty_rule="per_step", mapper_options=(("per_view_pairs", True),)),
    "rtguide_per_step_cull": dict(policy="rtguide", uncertainty_rule="per_step", mapper_options=(("cull", True),)),
    # ExploreConfig.occlusion: the occlusion-aware v(x, g) (a z-buffer of the centres) in the
    # region utilities, as in view_selection.py's rtguide_per_step_occluded.
    "rtguide_per_step_occ": dict(policy="rtguide", uncertainty_rule="per_step", occlusion=info.Occlusion()),
    # ExploreConfig.target_hysteresis: the last target stays a candidate with its Omega x 1.5.
    "rtguide_per_step_hyst": dict(policy="rtguide", uncertainty_rule="per_step", target_hysteresis=0.5,
                                  target_patience=0),
    # The same with the give-up rule (ExploreConfig.target_patience: 10 steps without 0.3 m of
    # progress); the explorer's default since session 11.
    "rtguide_per_step_commit": dict(policy="rtguide", uncertainty_rule="per_step", target_hysteresis=0.5),
    # The same with the cost-benefit's distance scale doubled (Omega / e^(d / 8 m)): far regions
    # weigh more (session 12: on the mesh apartment's 300 s, coverage 0.870 against 0.720); the
    # explorer's default since session 13.
    # The planner's body is pinned to the ball at 0.3 m it had then (check_column 0; the column is
    # the default since session 15).
    "rtguide_per_step_commit_d8": dict(policy="rtguide", uncertainty_rule="per_step", target_hysteresis=0.5,
                                       distance_scale=8.0, planner=BALL),
    # The same with the planner's robot checked at 0.3, 0.7 and 1.0 m (PlannerConfig.check_heights;
    # the default checks 0.3 m only): the mesh apartment's one contact at 800 s (session 14) was a
    # table top 0.72-0.78 m above the floor with nothing under it, which the GT robot (0.1-1.2 m)
    # hits and the planner drove under.  apartment0, 300 s (closed_loop_s14_apt0_h3.md): 25.29 dB /
    # coverage 0.8996, 0 contacts, planning 1.95 s per step against 25.34 / 0.914 / 1.15 s with 0.3 m
    # only (closed_loop_s13_apt0_d8.md, a machine of the same speed).  The mesh at 800 s: not run.
    "rtguide_per_step_commit_d8_h3": dict(policy="rtguide", uncertainty_rule="per_step", target_hysteresis=0.5,
                                          distance_scale=8.0, planner=dataclasses.replace(
                                              BALL, check_heights=(0.3, 0.7, 1.0))),
    # The same with the robot checked as one vertical capsule from 0.3 to 1.0 m
    # (PlannerConfig.check_column 0.7, plan.collision): the whole body band in one query per point,
    # where the three heights above take three and leave the gaps between their balls unchecked.
    # The explorer's default since session 15 (apartment0, 300 s: closed_loop_s15_apt0_col.md).
    "rtguide_per_step_commit_d8_col": dict(policy="rtguide", uncertainty_rule="per_step", target_hysteresis=0.5,
                                           distance_scale=8.0, planner=dataclasses.replace(
                                               explore.ExploreConfig().planner, check_column=0.7)),
    # The baselines with the explorer's default distance scale (FisherRF scores its frontier
    # targets by information / e^(d / scale); Frontier and GT do not use it).
    "fisherrf_d8": dict(policy="fisherrf", distance_scale=8.0),
}
# Every other RT-GuIDE method keeps the paper's fresh target choice at each replanning, as when
# it was measured (ExploreConfig.target_hysteresis was 0 by default until session 11), and every
# other method the distance scale of 4 m it was measured with (the default until session 13).
for _spec in METHODS.values():
    if _spec.get("policy") == "rtguide":
        _spec.setdefault("target_hysteresis", 0.0)
    _spec.setdefault("distance_scale", 4.0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["apartment0", "apartment1", "apartment2"])
    ap.add_argument("--methods", nargs="+", default=["rtguide_per_step", "rtguide", "frontier", "fisherrf", "gt"],
                    choices=list(METHODS))
    ap.add_argument("--budget", type=float, default=150.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--fresh", action="store_true", help="ignore finished runs in the JSON")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: rewrite the table, targets and plot from the finished rows (and --merge)")
    ap.add_argument("--merge", nargs="+", default=[], metavar="TAG",
                    help="first take the finished rows of --methods from these tags' JSONs (same budget and seed; the "
                         "first row of a (scene, method) wins), e.g. one Table III from runs of several sessions")
    ap.add_argument("--primary", default=None, choices=list(METHODS),
                    help="the RT-GuIDE method the targets are checked for (default: the first rtguide* of "
                         "--methods that has rows)")
    ap.add_argument("--devices", type=int, default=1, metavar="N",
                    help="devices the mapper composites over (ExploreConfig.devices); on a CPU split into N "
                         "(parallel.split_cpu); 1: one device, as every run before session 14")
    ap.add_argument("--checkpoint-every", type=int, default=20, metavar="STEPS",
                    help="checkpoint each run every STEPS steps and resume an interrupted one (0: off)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    if args.devices > 1 and not args.report_only:
        got = parallel.split_cpu(args.devices)  # before the first array
        if got < args.devices:
            raise SystemExit(f"--devices {args.devices}: only {got} devices")
    os.makedirs(args.out, exist_ok=True)
    rows = []
    path = os.path.join(args.out, f"closed_loop{args.tag}.json")
    if os.path.exists(path) and not args.fresh:
        with open(path) as f:
            old = json.load(f)
        if old["settings"].get("budget") == args.budget and old["settings"].get("seed") == args.seed:
            rows = [r for r in old["rows"] if "plan_per_step_s" in r]  # finished runs are kept
    rows = pool_rows(rows, args.out, "closed_loop", args.merge, vars(args), ("budget", "seed"),
                     finished=lambda r: "plan_per_step_s" in r and r["method"] in args.methods, source_key="from")
    for scene_name in [] if args.report_only else args.scenes:
        try:
            scene = sim.make_scene(scene_name)
        except ImportError as e:
            print(f"skipping {scene_name}: {e}")
            continue
        for method in args.methods:
            if any(r["scene"] == scene_name and r["method"] == method for r in rows):
                continue
            res, ex = run_one(scene, scene_name, method, args)
            rows.append(res)
            save_run(run_dir(args, scene_name, method), ex, res)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()
                              if k != "contacts"}), flush=True)
            write_json(path, rows, args)
            write_table(rows, args)
    write_json(path, rows, args)
    write_table(rows, args)
    plot(rows, args)


def _config_key(cfg) -> str:
    """``repr(cfg)`` without ``capacity``, the map's first size (session 16): a resumed run's
    arrays carry their own, and checkpoints made before the field resume as before."""
    fields = [f for f in dataclasses.fields(cfg) if f.repr and f.name != "capacity"]
    return f"{type(cfg).__name__}(" + ", ".join(f"{f.name}={getattr(cfg, f.name)!r}" for f in fields) + ")"


def save_run(folder, ex, row) -> None:
    """A finished run's top-down plot, its row (metrics.json, with the scene and seed), path
    (trajectory.csv) and map (map.ply, git-ignored: ~10 MB), as ``rtguide explore`` writes them, so
    that ``rtguide evaluate FOLDER`` can recompute its metrics."""
    os.makedirs(folder, exist_ok=True)
    report.write_map_files(folder, ex, {**row, "seed": ex.seed, "scene_file": report.scene_file(ex.scene)})


def run_dir(args, scene_name, method) -> str:
    return os.path.join(args.out, "closed_loop_runs", f"{scene_name}_{method}")


def run_one(scene, scene_name, method, args, cfg=None):
    """One run of ``method`` on ``scene`` to ``args.budget``; returns its row and the explorer.

    With ``args.checkpoint_every`` > 0 the run is checkpointed every that many steps (the CLI's
    format: arrays and JSON, written atomically) under closed_loop_runs/SCENE_METHOD/checkpoint,
    and a run interrupted there (a kill, the end of a session) goes on from its last checkpoint
    the next time it is asked for, if that was made with the same scene, method, configuration,
    budget and seed (else it starts afresh, and says so).  The folder goes once the row is
    written.  A resumed row's seconds per step are those of the machines it ran on (each step's
    wall time is kept in the history); its wall_time_s adds up the processes' times.
    """
    cfg = cfg or explore.ExploreConfig(**{**METHODS[method], "devices": getattr(args, "devices", 1)})
    ckpt = os.path.join(run_dir(args, scene_name, method), "checkpoint")
    key = {"scene": scene_name, "method": method, "budget": args.budget, "seed": args.seed, "config": _config_key(cfg)}
    every = getattr(args, "checkpoint_every", 0)
    t0 = time.perf_counter()
    ex = explore.Explorer(scene, cfg, seed=args.seed)
    spent = 0.0
    if every > 0 and os.path.exists(os.path.join(ckpt, "state.json")):
        arrays, meta = rio.load_checkpoint(ckpt)
        if meta.get("closed_loop") == key:
            ex.load_state_dict(arrays, meta)
            spent = float(meta["closed_loop_wall_s"])
            print(f"{scene_name} {method}: resumed at step {ex.step_count} ({ex.sim_time:.0f} sim s) from {ckpt}",
                  flush=True)
        else:
            print(f"{scene_name} {method}: the checkpoint in {ckpt} was made with other settings; starting afresh",
                  flush=True)

    def save(ex):
        if every > 0 and ex.step_count % every == 0 and ex.sim_time < args.budget:
            arrays, meta = ex.state_dict()
            meta.update(closed_loop=key, closed_loop_wall_s=spent + time.perf_counter() - t0)
            rio.save_checkpoint(ckpt, arrays, meta)

    with tqdm(total=args.budget, initial=min(ex.sim_time, args.budget), desc=f"{scene_name} {method}", unit="sim s",
              bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]{postfix}") as bar:
        def progress(row, bar=bar):
            bar.update(min(row["sim_time_s"], args.budget) - bar.n)
            bar.set_postfix(step=row["step"], gaussians=row["n_gaussians"], s_per_step=f"{row['wall_s']:.1f}")
        ex.run(args.budget, callback=progress, checkpoint=save)
    res, _ = ex.evaluate()
    res.update(scene=scene_name, method=method, wall_time_s=spent + time.perf_counter() - t0,
               compute_per_step_s=float(np.median([h["wall_s"] for h in ex.history])),
               plan_per_step_s=float(np.median([h["plan_s"] for h in ex.history])),
               map_per_frame_s=float(np.sum([h["map_s"] for h in ex.history]) /
                                     max(1, np.sum([h["frames"] for h in ex.history]))),
               frames_per_step=float(np.mean([h["frames"] for h in ex.history])),
               # the iterations' pair buffer: median and largest over the steps
               pairs_median=float(np.median([h.get("max_pairs", 0) for h in ex.history])),
               pairs_max=int(np.max([h.get("max_pairs", 0) for h in ex.history])),
               # wall time of the whole loop per simulated second (1 or less: real time)
               compute_per_sim_s=float(np.sum([h["wall_s"] for h in ex.history]) / max(ex.sim_time, 1e-9)),
               survey_done_at_s=ex.survey_done_at, contacts=ex.contacts, devices=cfg.devices)
    if spent:
        res["resumed"] = True
    shutil.rmtree(ckpt, ignore_errors=True)
    return res, ex


def write_json(path, rows, args):
    """The rows (pooled ones name their tag under "from"; their machine is that JSON's) and the
    targets of :func:`targets`."""
    with open(path, "w") as f:
        json.dump({"machine": machine_info(),
                   "settings": vars(args), "rows": rows, "targets": targets(rows, args)}, f, indent=2)


def table_methods(rows, args) -> list[str]:
    """The methods with rows: those of --methods in its order, then the others as they come."""
    present = list(dict.fromkeys(r["method"] for r in rows))
    return [m for m in args.methods if m in present] + [m for m in present if m not in args.methods]


def write_table(rows, args):
    """Table III: per scene and the mean over scenes (rewritten after every run), and the
    issue's targets for the primary RT-GuIDE method."""
    methods = table_methods(rows, args)
    source = any("from" in r for r in rows)
    lines = ["| scene | method | " + " | ".join(c[1] for c in COLUMNS) + (" | from |" if source else " |"),
             "|---|---|" + "---|" * (len(COLUMNS) + source)]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['method']} | " + " | ".join(f"{r.get(k, np.nan):.3f}" if isinstance(r.get(k, np.nan), float) else str(r[k]) for k, _ in COLUMNS) + " |"
                     + (f" {r.get('from', args.tag) or '(this run)'} |" if source else ""))
    for m in methods:
        rs = [r for r in rows if r["method"] == m]
        lines.append(f"| **mean ({len(rs)})** | **{m}** | " + " | ".join(f"{np.mean([r.get(k, np.nan) for r in rs]):.3f}" for k, _ in COLUMNS) + " |"
                     + (" |" if source else ""))
    with open(os.path.join(args.out, f"closed_loop{args.tag}.md"), "w") as f:
        f.write(f"Closed loop, budget {args.budget:g} simulated s, seed {args.seed}; s/step is the median wall time "
                f"of a step (plan + mapping of its frames), s/sim s the loop's wall time per simulated second, plan s/step the planner's part, map s/frame the "
                f"mapper's time per frame; collisions counts primitives stopped by a contact, unmapped those whose "
                f"obstacle was not in the planner's map; mean (n): over the n scenes the method has"
                + ("; from: the tag of the JSON the row was pooled from (--merge)" if source else "") + "\n\n"
                + "\n".join(lines) + "\n" + survey_note(rows, args) + targets_note(rows, args))
    print("\n".join(lines))


# The targets (Table III): RT-GuIDE above both explorers in PSNR (the paper: by >= 0.8 dB),
# coverage >= 0.90 on every scene within the budget, no collision, <= 2 s of compute per step.
PSNR_MARGIN, COVERAGE, SECONDS_PER_STEP = 0.8, 0.90, 2.0


def _policy(method: str) -> str | None:
    """The explorer policy a method runs (its METHODS spec), None for a method no longer listed."""
    return METHODS.get(method, {}).get("policy")


def targets(rows, args) -> dict | None:
    """Per scene of the primary method: its PSNR margin over the best row of a Frontier or
    FisherRF policy (any of their variants, e.g. fisherrf_d8), coverage, collisions and s/step
    against the targets; None without a primary method's row."""
    primary = args.primary or next((m for m in table_methods(rows, args) if _policy(m) == "rtguide"), None)
    mine = [r for r in rows if r["method"] == primary]
    if not mine:
        return None
    scenes = {}
    for r in mine:
        base = {q["method"]: q["psnr"] for q in rows
                if q["scene"] == r["scene"] and _policy(q["method"]) in ("frontier", "fisherrf")}
        margin = r["psnr"] - max(base.values()) if base else None
        scenes[r["scene"]] = dict(psnr_margin=margin, baselines=sorted(base), coverage=r["coverage"],
                                  collisions=r["collisions"], s_per_step=r["compute_per_step_s"],
                                  met=dict(psnr=None if margin is None else bool(margin >= PSNR_MARGIN),
                                           coverage=bool(r["coverage"] >= COVERAGE), collisions=r["collisions"] == 0,
                                           s_per_step=bool(r["compute_per_step_s"] <= SECONDS_PER_STEP)))
    return dict(primary=primary, scenes=scenes)


def targets_note(rows, args) -> str:
    t = targets(rows, args)
    if t is None:
        return ""
    out = [f"\nTargets for {t['primary']} (s/step depends on the machine and on what else it ran):\n"]
    for sc, v in t["scenes"].items():
        psnr = ("no baseline rows" if v["psnr_margin"] is None else
                f"{v['psnr_margin']:+.2f} dB over the better of {' / '.join(v['baselines'])}")
        out.append(f"- {sc}: PSNR {psnr}; coverage {v['coverage']:.3f}; {v['collisions']} collisions; "
                   f"{v['s_per_step']:.2f} s/step")
    for key, what in (("psnr", f"PSNR >= {PSNR_MARGIN:g} dB above Frontier and FisherRF"),
                      ("coverage", f"coverage >= {COVERAGE:g}"), ("collisions", "no collision"),
                      ("s_per_step", f"<= {SECONDS_PER_STEP:g} s per step")):
        got = [v["met"][key] for v in t["scenes"].values() if v["met"][key] is not None]
        out.append(f"- {what}: met on {sum(got)} of {len(got)} scenes")
    return "\n".join(out) + "\n"


def survey_note(rows, args) -> str:
    """When the GT survey finished its path in each scene (issue 6 sizes the budget by it)."""
    done = [(r["scene"], r.get("survey_done_at_s")) for r in rows if r["method"].startswith("gt")]
    if not done:
        return ""
    parts = [f"{sc} {'not within the budget' if t is None else f'{t:.0f} s'}" for sc, t in done]
    return f"\nGT survey path finished at (simulated): {', '.join(parts)}; budget {args.budget:g} s.\n"


def plot(rows, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for ax, (key, label) in zip(axes, [("psnr", "PSNR [dB]"), ("coverage", "coverage"), ("depth_rmse", "depth RMSE [m]")]):
        scenes = sorted({r["scene"] for r in rows})
        methods = table_methods(rows, args)
        for i, m in enumerate(methods):
            vals = [next((r[key] for r in rows if r["method"] == m and r["scene"] == sc), np.nan) for sc in scenes]
            ax.bar(np.arange(len(vals)) + i * 0.8 / len(methods), vals, width=0.8 / len(methods), label=m)
        ax.set_xticks(np.arange(len(scenes)) + 0.4 - 0.4 / len(methods), scenes, fontsize=8)
        ax.set_title(label)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, f"closed_loop{args.tag}.png"), dpi=120)


if __name__ == "__main__":
    main()
