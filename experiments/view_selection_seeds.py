"""Viewpoint selection over several seeds: means with standard errors and paired differences.

One run of ``view_selection.py`` is one seed (start view, random tie breaks, depth noise and
test views all follow ``--seed``), and on five rooms the per-room spread between methods is
+-2 dB, larger than the differences the tables are about.  This script pools the rows of
several such runs (one JSON per seed, same steps / iterations / image size) and reports, per
method, the mean PSNR / SSIM / LPIPS / depth RMSE over every (scene, seed) with its standard
error, and for chosen pairs of methods the mean paired PSNR difference over the (scene, seed)
runs both finished, with its standard error and how many of the runs the first one won.

Usage:  python experiments/view_selection_seeds.py --inputs results/view_selection_s9_seed0.json ...
        [--pairs rtguide_per_step_occluded:random ...] [--tag _s9]
Writes experiments/results/view_selection_seeds[_TAG].json / .md / .png.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from view_selection import METHODS  # noqa: E402 - experiments/ is the working directory's sibling

DEFAULT_PAIRS = (
    "rtguide_per_step_occluded:random", "rtguide_per_step:random", "rtguide:random",
    "rtguide_per_step_occluded:rtguide_per_step", "rtguide:rtguide_sum", "rtguide_per_step_occluded:rtguide_sum",
    "rtguide:rtguide_sq", "rtguide:rtguide_noise", "rtguide_sq:rtguide_sq_noise",
)
KEYS = (("psnr", "PSNR [dB]", "%.2f"), ("ssim", "SSIM", "%.3f"), ("lpips", "LPIPS", "%.3f"),
        ("depth_rmse", "RMSE [m]", "%.3f"))


def load(paths):
    """Rows of every input, each tagged with its seed; the settings must agree except the seed."""
    rows, settings = {}, None  # (scene, method, seed) -> row
    for p in paths:
        with open(p) as f:
            d = json.load(f)
        s = {k: v for k, v in d["settings"].items() if k not in ("seed", "tag", "methods", "scenes", "quick")}
        if settings is None:
            settings = s
        elif s != settings:
            raise SystemExit(f"{p}: settings {s} differ from the first input's {settings}")
        for r in d["rows"]:
            r = {**r, "seed": d["settings"]["seed"], "source": os.path.basename(p)}
            twin = rows.setdefault((r["scene"], r["method"], r["seed"]), r)
            if abs(twin["psnr"] - r["psnr"]) > 1e-6:  # a rerun must reproduce, else which one counts?
                raise SystemExit(f"{r['scene']} {r['method']} seed {r['seed']}: {twin['source']} and {r['source']} "
                                 f"disagree ({twin['psnr']:.4f} vs {r['psnr']:.4f} dB)")
    return list(rows.values()), settings


def mean_se(x):
    x = np.asarray(x, np.float64)
    if len(x) == 0:
        return float("nan"), float("nan")
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def summarise(rows, pairs):
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    per_method = {}
    for m in methods:
        sel = [r for r in rows if r["method"] == m]
        per_method[m] = {"runs": len(sel), "seeds": sorted({r["seed"] for r in sel}),
                         **{k: dict(zip(("mean", "se"), mean_se([r[k] for r in sel]))) for k, _, _ in KEYS}}
    paired = {}
    index = {(r["scene"], r["method"], r["seed"]): r for r in rows}
    for pair in pairs:
        a, b = pair.split(":")
        runs = sorted({(s, sd) for (s, m, sd) in index if m == a} & {(s, sd) for (s, m, sd) in index if m == b})
        if not runs:
            continue
        d = [index[(s, a, sd)]["psnr"] - index[(s, b, sd)]["psnr"] for s, sd in runs]
        mu, se = mean_se(d)
        paired[pair] = {"runs": len(runs), "mean_psnr_difference": mu, "se": se,
                        "wins": int(np.sum(np.asarray(d) > 0)),
                        "per_run": {f"{s} seed {sd}": float(v) for (s, sd), v in zip(runs, d)}}
    return per_method, paired


def write(out, tag, payload):
    base = os.path.join(out, f"view_selection_seeds{tag}")
    with open(base + ".json", "w") as f:
        json.dump(payload, f, indent=2)
    s = payload["settings"]
    md = [f"# Viewpoint selection over seeds ({s['steps']} steps, {s['iterations']} mapping iterations, "
          f"{s['width']}x{s['height']} images)", "", "Inputs: " + ", ".join(payload["inputs"]), "",
          "## Per method: mean over (scene, seed) runs +- standard error", "",
          "| method | runs | seeds | " + " | ".join(k[1] for k in KEYS) + " |", "|---" * (len(KEYS) + 3) + "|"]
    for m, v in payload["per_method"].items():
        cells = [(fmt % v[k]["mean"]) + " +- " + (fmt % v[k]["se"]) for k, _, fmt in KEYS]
        md.append(f"| {METHODS[m]['label']} | {v['runs']} | {','.join(map(str, v['seeds']))} | " + " | ".join(cells) + " |")
    md += ["", "## Paired PSNR differences (first minus second, over the runs both finished)", "",
           "| first | second | runs | mean difference [dB] | s.e. | first better in |", "|---|---|---|---|---|---|"]
    for pair, v in payload["paired"].items():
        a, b = pair.split(":")
        md.append(f"| {METHODS[a]['label']} | {METHODS[b]['label']} | {v['runs']} | {v['mean_psnr_difference']:+.2f} | "
                  f"{v['se']:.2f} | {v['wins']} of {v['runs']} |")
    with open(base + ".md", "w") as f:
        f.write("\n".join(md) + "\n")
    plot(base + ".png", payload)


def plot(path, payload):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    pm = payload["per_method"]
    names = list(pm)
    axes[0].bar(range(len(names)), [pm[m]["psnr"]["mean"] for m in names],
                yerr=[pm[m]["psnr"]["se"] for m in names], capsize=3, color=[f"C{k}" for k in range(len(names))])
    axes[0].set_xticks(range(len(names)), [METHODS[m]["label"] for m in names], rotation=30, fontsize=7, ha="right")
    lo = min(pm[m]["psnr"]["mean"] for m in names)
    axes[0].set_ylim(lo - 2, None)
    axes[0].set_ylabel("PSNR on test views [dB], mean +- s.e.")
    pr = payload["paired"]
    pairs = list(pr)
    axes[1].barh(range(len(pairs)), [pr[p]["mean_psnr_difference"] for p in pairs],
                 xerr=[pr[p]["se"] for p in pairs], capsize=3)
    for k, p in enumerate(pairs):
        axes[1].scatter(list(pr[p]["per_run"].values()), [k] * len(pr[p]["per_run"]), s=6, c="k", zorder=3)
    axes[1].set_yticks(range(len(pairs)), [p.replace(":", " - ") for p in pairs], fontsize=7)
    axes[1].axvline(0, color="k", lw=0.8)
    axes[1].set_xlabel("paired PSNR difference [dB] (bar: mean +- s.e.; dots: runs)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--inputs", nargs="+", required=True, help="view_selection JSON files, one per seed")
    ap.add_argument("--pairs", nargs="+", default=list(DEFAULT_PAIRS), help="first:second method names")
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    for pair in args.pairs:
        for m in pair.split(":"):
            if m not in METHODS:
                raise SystemExit(f"unknown method {m!r} in --pairs; known: {', '.join(METHODS)}")
    rows, settings = load(args.inputs)
    per_method, paired = summarise(rows, args.pairs)
    write(args.out, args.tag, {"inputs": [os.path.basename(p) for p in args.inputs], "settings": settings,
                               "per_method": per_method, "paired": paired})
    print(json.dumps(paired, indent=1))


if __name__ == "__main__":
    main()
