"""The paper's closed-loop table (Table III) on our scenes: RT-GuIDE against the baselines.

Methods (METHODS): rtguide (the explorer's defaults), rtguide_paper (the paper's choices where
ours differ), frontier (frontier-based exploration on a 5 cm grid), fisherrf (frontier targets
scored by FisherRF's information), gt (a uniform survey path planned on the ground truth).
Each runs for the same simulated-time budget from the same start; metrics on held-out test
views (PSNR, SSIM, LPIPS, depth RMSE), coverage of observable surfaces, collisions and compute
per step.

Usage:  python experiments/closed_loop.py [--scenes ...] [--methods ...] [--budget 150] [--tag _NAME]
Writes experiments/results/table3_closed_loop[_NAME].json, .md (a Table III with the targets
checked) and .png, and per run closed_loop_runs/SCENE_METHOD/ (metrics.json, trajectory.csv,
topdown.png and the git-ignored map.ply, which ``rtguide evaluate`` reads).
Each run is checkpointed every 20 steps (--checkpoint-every); run the same command again after
an interruption and it goes on from there (run_one).
One Table III from runs made separately (each its own --tag), with the targets checked:
        python experiments/closed_loop.py --report-only --budget 300 --tag _NAME --merge TAG... \
            --methods METHOD... [--primary METHOD]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import time

import numpy as np
from tqdm import tqdm

from rtguide_jax import explore, io as rio, parallel, report, sim
from rtguide_jax.explore import config
from common import machine_info, pool_rows  # beside this script

# The result files: PREFIX{--tag}.json / .md / .png.
PREFIX = "table3_closed_loop"

COLUMNS = [("psnr", "PSNR [dB]"), ("ssim", "SSIM"), ("lpips", "LPIPS"), ("depth_rmse", "RMSE [m]"),
           ("coverage", "coverage"), ("collisions", "collisions"),
           ("collisions_unmapped", "unmapped"), ("compute_per_step_s", "s/step"),
           ("plan_per_step_s", "plan s/step"), ("map_per_frame_s", "map s/frame"), ("frames_per_step", "frames/step"),
           ("compute_per_sim_s", "s/sim s")]


# Methods: settings (dotted paths of explore.ExploreConfig) over the defaults.  "rtguide" is the
# explorer's default; "rtguide_paper" the paper's choices where ours differ (the displacement rule,
# a fresh target at each replanning, straight guidance links, Omega / e^d with d in metres).
METHODS = {
    "rtguide": {},
    "rtguide_paper": {"uncertainty.rule": "displacement", "commitment.hysteresis": 0.0, "guidance.links": "straight",
                      "guidance.distance_scale": 1.0},
    "frontier": {"policy": "frontier"},
    "fisherrf": {"policy": "fisherrf"},
    "gt": {"policy": "gt"},
}


def method_config(method: str, devices: int = 1):
    """The ExploreConfig of ``method`` (METHODS), with the mapper on ``devices`` devices.  The A* is
    bounded by expansions only (no wall-time limit), so a run's path does not follow the machine."""
    cfg = config.replace(explore.ExploreConfig(), "planner.time_limit", math.inf)
    for path, value in {**METHODS[method], "mapper.devices": devices}.items():
        cfg = config.replace(cfg, path, value)
    return cfg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["apartment0", "apartment1", "apartment2"])
    ap.add_argument("--methods", nargs="+", default=["rtguide", "frontier", "fisherrf", "gt"],
                    choices=list(METHODS))
    ap.add_argument("--budget", type=float, default=150.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--fresh", action="store_true", help="ignore finished runs in the JSON")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: rewrite the table, targets and plot from the finished rows (and --merge)")
    ap.add_argument("--merge", nargs="+", default=[], metavar="TAG",
                    help="first take the finished rows of --methods from these tags' JSONs (same budget and seed; the "
                         "first row of a (scene, method) wins), e.g. one Table III from runs made separately")
    ap.add_argument("--primary", default=None, choices=list(METHODS),
                    help="the RT-GuIDE method the targets are checked for (default: the first rtguide* of "
                         "--methods that has rows)")
    ap.add_argument("--devices", type=int, default=1, metavar="N",
                    help="devices the mapper composites over (MapperConfig.devices); on a CPU split into N "
                         "(parallel.split_cpu); 1: one device")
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
    path = os.path.join(args.out, f"{PREFIX}{args.tag}.json")
    if os.path.exists(path) and not args.fresh:
        with open(path) as f:
            old = json.load(f)
        if old["settings"].get("budget") == args.budget and old["settings"].get("seed") == args.seed:
            rows = [r for r in old["rows"] if "plan_per_step_s" in r]  # finished runs are kept
    rows = pool_rows(rows, args.out, PREFIX, args.merge, vars(args), ("budget", "seed"),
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
    and a run interrupted there (a kill, a lost machine) goes on from its last checkpoint
    the next time it is asked for, if that was made with the same scene, method, configuration,
    budget and seed (else it starts afresh, and says so).  The folder goes once the row is
    written.  A resumed row's seconds per step are those of the machines it ran on (each step's
    wall time is kept in the history); its wall_time_s adds up the processes' times.
    """
    cfg = cfg or method_config(method, getattr(args, "devices", 1))
    ckpt = os.path.join(run_dir(args, scene_name, method), "checkpoint")
    key = {"scene": scene_name, "method": method, "budget": args.budget, "seed": args.seed, "config": config.run_key(cfg)}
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
               contacts=ex.contacts, devices=cfg.mapper.devices)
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
    targets for the primary RT-GuIDE method."""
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
    with open(os.path.join(args.out, f"{PREFIX}{args.tag}.md"), "w") as f:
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
    return METHODS[method].get("policy", "rtguide") if method in METHODS else None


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
    """When the GT survey finished its path in each scene (the budget is sized by it)."""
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
    fig.savefig(os.path.join(args.out, f"{PREFIX}{args.tag}.png"), dpi=120)


if __name__ == "__main__":
    main()
