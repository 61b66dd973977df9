"""What each step of a closed-loop run did: one method on one scene, every step's branch, the
policy's target (RT-GuIDE: the committed viewpoint, whether it lies on the known space's
boundary, how many region and boundary viewpoints were candidates and how many region viewpoints
were just taken, the blacklist's size), the
A*'s goal and first control, and how far the robot moved; with a plot of the trajectory coloured
by the target's kind and a timeline of target changes and distance moved.  For diagnosing a
method that explores badly (which steps stall, what it was heading for).

    python experiments/step_trace.py --scene warehouse0 --method rtguide_boundary --budget 300 \
        [--seed 0] [--set camera.width=80 camera.height=60] [--tag _NAME]
    -> experiments/results/step_trace_{scene}_{method}_s{seed}{tag}.json, .png
"""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np

import common  # beside this script
from rtguide_jax import explore, sim


def target_of(policy):
    """(x, y, yaw, boundary, best travel distance, steps without progress, failed searches in a
    row) of a Commitment's held target, or None.  Frontier holds a cluster's centroid (x, y)
    alone: its yaw and travel distance are NaN, its steps without progress 0."""
    t = getattr(policy, "target", None)
    if t is None:
        return None
    t = list(t)
    return [float(t[0]), float(t[1]), float(t[2]) if len(t) > 2 else math.nan,
            bool(getattr(policy, "target_boundary", False)), float(t[4]) if len(t) > 4 else math.nan,
            int(t[5]) if len(t) > 5 else 0, int(getattr(policy, "failed", 0))]


def trace(ex, budget: float, progress: bool = True) -> list[dict]:
    """Runs ``ex`` to ``budget`` simulated seconds; one row per step."""
    from tqdm import tqdm

    inner = getattr(ex.policy, "inner", ex.policy)
    counts = {}
    if hasattr(inner, "candidates"):  # RT-GuIDE: count the candidates of each step
        orig = inner.candidates

        def candidates(world, pmap):
            c = orig(world, pmap)
            b = np.zeros(len(c.viewpoints), bool) if c.boundary is None else np.asarray(c.boundary, bool)
            taken = np.zeros(len(c.viewpoints), bool) if getattr(c, "taken", None) is None else np.asarray(c.taken, bool)
            counts.update(region=int((~b & ~taken).sum()), boundary=int(b.sum()), taken=int(taken.sum()))
            return c

        inner.candidates = candidates
    rows = []
    with tqdm(total=budget, disable=not progress, unit="sim s") as bar:
        while ex.running(budget):
            before = ex.state.copy()
            counts.clear()
            h = ex.step()
            d = ex.last_decision
            res = ex.last_plan
            ctrl = None
            if res is not None and res.chosen is not None and len(res.chosen.controls):
                ctrl = [float(c) for c in np.asarray(res.chosen.controls[0])]
            rows.append({
                "step": h["step"], "t": h["sim_time_s"], "state": [float(v) for v in before],
                "moved": float(math.hypot(*(ex.state[:2] - before[:2]))), "branch": h["branch"],
                "status": h["status"], "expansions": h["expansions"],
                "goal": None if d is None or d.goal is None else [float(v) for v in np.asarray(d.goal)[:2]],
                "control": ctrl, "target": target_of(ex.policy), **{f"n_{k}": v for k, v in counts.items()},
                "blacklist": len(getattr(inner, "boundary_done", []) or []),
            })
            bar.update(min(h["sim_time_s"], budget) - bar.n)
    return rows


def target_changes(rows) -> list[float]:
    """The simulated times of the steps whose held target (its x, y) differs from the step before's."""
    xy = [None if r["target"] is None else tuple(r["target"][:2]) for r in rows]
    return [r["t"] for r, a, b in zip(rows[1:], xy, xy[1:]) if a != b]


def summary(rows) -> dict:
    moved = np.array([r["moved"] for r in rows])
    ctrl = [r["control"] for r in rows if r["control"]]
    turn = sum(abs(c[0]) < 1e-6 for c in ctrl)
    held = [r for r in rows if r["target"]]
    return {"steps": len(rows), "path_m": float(moved.sum()), "moved_lt_0.15m": int((moved < 0.15).sum()),
            "branches": {b: sum(r["branch"] == b for r in rows) for b in sorted({r["branch"] for r in rows})},
            "target_changes": len(target_changes(rows)), "turn_in_place_controls": int(turn), "controls": len(ctrl),
            "steps_with_boundary_target": sum(r["target"][3] for r in held), "steps_with_region_target":
            sum(not r["target"][3] for r in held), "blacklist_final": rows[-1]["blacklist"] if rows else 0}


def plot(path, rows, scene, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(15, 6), gridspec_kw={"width_ratios": [1.3, 1]})
    xy = np.array([r["state"][:2] for r in rows])
    kind = np.array([-1 if not r["target"] else int(r["target"][3]) for r in rows])
    lo, hi = scene.bounds
    a = ax[0]
    a.plot(xy[:, 0], xy[:, 1], "-", color="0.7", lw=0.8, zorder=1)
    for k, c, lab in ((-1, "tab:gray", "no target"), (0, "tab:blue", "region target"), (1, "tab:red", "boundary target")):
        m = kind == k
        a.scatter(xy[m, 0], xy[m, 1], s=6, c=c, label=f"{lab} ({int(m.sum())} steps)", zorder=2)
    tg = np.array([r["target"][:2] for r in rows if r["target"]]).reshape(-1, 2)
    a.scatter(tg[:, 0], tg[:, 1], marker="x", s=14, c="k", lw=0.6, label="targets held", zorder=3)
    a.plot(*xy[0], "go", ms=8, label="start")
    a.set_xlim(lo[0], hi[0]); a.set_ylim(lo[1], hi[1]); a.set_aspect("equal")
    a.legend(fontsize=7, loc="upper right"); a.set_title(title, fontsize=9)
    a = ax[1]
    t = np.array([r["t"] for r in rows])
    a.plot(t, np.cumsum([r["moved"] for r in rows]), label="path length [m]")
    far = np.maximum.accumulate(np.hypot(*(xy - xy[0]).T))
    a.plot(t, far, label="farthest from start [m]")
    changes = target_changes(rows)
    a.vlines(changes, 0, 2, color="k", lw=0.4, label=f"target changes ({len(changes)})")
    a.plot(t, [r["blacklist"] for r in rows], label="blacklisted boundary viewpoints")
    a.set_xlabel("simulated time [s]"); a.legend(fontsize=7); a.grid(alpha=0.3)
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="warehouse0")
    ap.add_argument("--method", default="rtguide_boundary", choices=sorted(common.METHODS))
    ap.add_argument("--budget", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], metavar="PATH=VALUE", help="settings over the method's")
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    args = ap.parse_args(argv)
    settings = common.parse_settings(args.set)
    cfg = common.method_config(args.method, settings=settings)
    scene = sim.make_scene(args.scene)
    ex = explore.Explorer(scene, cfg, seed=args.seed)
    rows = trace(ex, args.budget)
    s = summary(rows)
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"step_trace_{args.scene}_{args.method}_s{args.seed}{args.tag}")
    out = {"scene": args.scene, "method": args.method, "seed": args.seed, "budget": args.budget,
           "settings": settings, "summary": s, "steps": rows, **common.provenance("", __file__)}
    with open(stem + ".json", "w") as f:
        json.dump(out, f, indent=0)
    plot(stem + ".png", rows, scene, f"{args.scene} {args.method} seed {args.seed}, {args.budget:.0f} s")
    print(json.dumps(s, indent=1))


if __name__ == "__main__":
    main()
