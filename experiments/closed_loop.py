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
import os

import numpy as np

from rtguide_jax import parallel, sim
from common import METHODS, machine_info, pool_rows, run_one, save_run  # beside this script

# The result files: PREFIX{--tag}.json / .md / .png.
PREFIX = "table3_closed_loop"

COLUMNS = [("psnr", "PSNR [dB]"), ("ssim", "SSIM"), ("lpips", "LPIPS"), ("depth_rmse", "RMSE [m]"),
           ("coverage", "coverage"), ("collisions", "collisions"),
           ("collisions_unmapped", "unmapped"), ("compute_per_step_s", "s/step"),
           ("plan_per_step_s", "plan s/step"), ("map_per_frame_s", "map s/frame"), ("frames_per_step", "frames/step"),
           ("compute_per_sim_s", "s/sim s")]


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
            res, ex = run_one(scene, scene_name, method, budget=args.budget, seed=args.seed,
                              folder=run_dir(args, scene_name, method), checkpoint_every=args.checkpoint_every,
                              devices=args.devices)
            rows.append(res)
            save_run(run_dir(args, scene_name, method), ex, res)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()
                              if k != "contacts"}), flush=True)
            write_json(path, rows, args)
            write_table(rows, args)
    write_json(path, rows, args)
    write_table(rows, args)
    plot(rows, args)


def run_dir(args, scene_name, method) -> str:
    return os.path.join(args.out, "closed_loop_runs", f"{scene_name}_{method}")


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
