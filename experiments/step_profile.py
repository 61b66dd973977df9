"""Where a closed-loop step's compute goes: one RT-GuIDE run, each step's wall time split into
mapping, the simulator's render, the uncertainty update, the planning map, the guidance, the A*
search (with the utility of its candidates) and the rest (``explore.loop.STEP_PARTS``), measured
in the same run.  The target: <= 1 s of compute per step (the paper's 1 Hz) on the procedural
apartments; the simulator's render is the world's, not the robot's, and is left out of compute.

    python experiments/step_profile.py [--scene apartment0] [--budget 60] [--set camera.width=80 ...]
    -> experiments/results/step_profile_{scene}{tag}.json, .png

With ``--baseline DIR`` (a checkout of another commit of this repository, e.g. ``git worktree
add /tmp/base 0eed103``) the same profile runs ``--rounds`` times for each version, alternating
(baseline, this, this, baseline, ...: a drift of the machine's speed cancels), each in its own process with its own library and its own
copy of this script; the JSON is this version's last run with an ``ab`` entry: every round's
median compute per step of both, and their ratio (this / baseline, medians over the rounds).
On a machine whose speed drifts by a quarter from one run to the next, the ratio is the
measurement; the absolute figures are the machine's of that hour.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

import common  # beside this script
from rtguide_jax import sim
from rtguide_jax.explore.loop import STEP_PARTS

PARTS = ("map_s",) + STEP_PARTS + ("bookkeeping_s",)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="apartment0")
    ap.add_argument("--budget", type=float, default=60.0, help="simulated seconds (default 60)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip", type=int, default=5, help="first steps left out of the medians (they compile)")
    ap.add_argument("--set", nargs="*", default=[], metavar="PATH=VALUE", help="explorer settings, e.g. camera.width=80")
    ap.add_argument("--tag", default="")
    ap.add_argument("--note", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--baseline", default=None, metavar="DIR",
                    help="a checkout of another commit: profile both, alternating, and record the ratio")
    ap.add_argument("--rounds", type=int, default=2, help="runs of each version with --baseline (default 2)")
    args = ap.parse_args()
    if args.baseline is not None:
        return ab(args)
    try:
        settings = common.parse_settings(args.set)
    except ValueError as e:
        ap.error(f"--set: {e}")
    machine = common.provenance(args.note, __file__)
    cfg = common.method_config("rtguide", settings=settings)
    row, ex = common.run_one(sim.make_scene(args.scene), args.scene, "rtguide", budget=args.budget, seed=args.seed,
                             folder=os.path.join(args.out, "_step_profile_tmp"), cfg=cfg)
    hist = ex.history[args.skip:]
    if not hist:
        raise SystemExit(f"the run made {len(ex.history)} steps, none left after --skip {args.skip}")
    medians = {k: float(np.median([h[k] for h in hist])) for k in PARTS + ("wall_s", "plan_s")}
    means = {k: float(np.mean([h[k] for h in hist])) for k in PARTS + ("wall_s",)}
    compute = [h["wall_s"] - h["sim_s"] for h in hist]
    out = {"machine": machine, "scene": args.scene, "budget": args.budget, "seed": args.seed, "settings": settings,
           "camera": [cfg.camera.width, cfg.camera.height], "steps": len(ex.history), "skipped": args.skip,
           "median_s": medians, "mean_s": means, "compute_per_step_median_s": float(np.median(compute)),
           "compute_per_step_mean_s": float(np.mean(compute)),
           "target": {"compute_per_step_median_s <= 1": float(np.median(compute)) <= 1.0},
           "frames_per_step": float(np.mean([h["frames"] for h in hist])),
           "n_gaussians_end": ex.history[-1]["n_gaussians"],
           "run": {k: row[k] for k in ("psnr", "coverage", "collisions", "recovery_fraction")}}
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"step_profile_{args.scene}{args.tag}")
    with open(stem + ".json", "w") as f:
        json.dump(out, f, indent=2)
    plot(ex.history, stem + ".png", out)
    shutil.rmtree(os.path.join(args.out, "_step_profile_tmp"), ignore_errors=True)
    print(json.dumps({k: out[k] for k in ("median_s", "compute_per_step_median_s", "target")}, indent=2))


def ab(args):
    """``--baseline``: ``--rounds`` profiles of each version, alternating, each in a process of
    its own; this version's last JSON and PNG, with the ``ab`` entry (see the module docstring)."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    base = os.path.abspath(args.baseline)
    if not os.path.isfile(os.path.join(base, "experiments", "step_profile.py")):
        raise SystemExit(f"--baseline {args.baseline}: no experiments/step_profile.py there (a checkout of this repository?)")
    if args.rounds < 1:
        raise SystemExit(f"--rounds must be >= 1, got {args.rounds}")
    common_args = ["--scene", args.scene, "--budget", str(args.budget), "--seed", str(args.seed),
                   "--skip", str(args.skip), "--tag", args.tag, "--note", args.note]
    if args.set:
        common_args += ["--set", *args.set]
    rounds = {"baseline": [], "this": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            pair = (("baseline", base), ("this", here))
            for label, root in (pair if r % 2 == 0 else pair[::-1]):  # ABBA: a drift of the machine cancels
                out = os.path.join(tmp, f"{label}_{r}")
                env = dict(os.environ, PYTHONPATH=root)
                print(f"round {r + 1}/{args.rounds}: {label} ({root})", flush=True)
                subprocess.run([sys.executable, os.path.join(root, "experiments", "step_profile.py"), *common_args,
                                "--out", out], env=env, check=True, stdout=subprocess.DEVNULL)
                with open(os.path.join(out, f"step_profile_{args.scene}{args.tag}.json")) as f:
                    rounds[label].append(json.load(f))
        last = rounds["this"][-1]
        summary = {label: {"commit": runs[0]["machine"]["commit"],
                           "compute_per_step_median_s": [r["compute_per_step_median_s"] for r in runs],
                           "compute_per_step_mean_s": [r["compute_per_step_mean_s"] for r in runs],
                           "median_s": [r["median_s"] for r in runs],
                           "run": [r["run"] for r in runs]}
                   for label, runs in rounds.items()}
        med = {label: float(np.median(v["compute_per_step_median_s"])) for label, v in summary.items()}
        summary["order"] = "baseline then this in even rounds, this then baseline in odd ones (ABBA)"
        summary["ratio_compute_per_step_median"] = med["this"] / med["baseline"]
        summary["same_runs"] = all(a == b for a, b in zip(summary["this"]["run"], summary["baseline"]["run"]))
        last["ab"] = summary
        os.makedirs(args.out, exist_ok=True)
        stem = os.path.join(args.out, f"step_profile_{args.scene}{args.tag}")
        with open(stem + ".json", "w") as f:
            json.dump(last, f, indent=2)
        shutil.copy(os.path.join(tmp, f"this_{args.rounds - 1}", f"step_profile_{args.scene}{args.tag}.png"),
                    stem + ".png")
    print(json.dumps({k: summary[k] for k in ("ratio_compute_per_step_median", "same_runs")}
                     | {label: summary[label]["compute_per_step_median_s"] for label in ("baseline", "this")}, indent=2))


def plot(history, path, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.arange(1, len(history) + 1)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    bottom = np.zeros(len(history))
    for k in PARTS:
        v = np.asarray([h[k] for h in history])
        ax.bar(steps, v, bottom=bottom, width=1.0, label=k[:-2].replace("_", " "))
        bottom += v
    ax.axhline(1.0, color="k", ls=":", lw=1)
    ax.set(xlabel="step", ylabel="wall seconds", ylim=(0, float(np.percentile(bottom, 98)) * 1.1),
           title=f"{out['scene']}, {out['camera'][0]}x{out['camera'][1]}: median compute "
                 f"{out['compute_per_step_median_s']:.2f} s per step ({out['machine']['commit']}, {out['machine']['date']})")
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
