"""Planner scaling (the paper's Fig. 4): collision checks of a 5 m plan against N Gaussians.

A 40 m x 40 m x 3 m "parking lot" (walls, pillars, parked cars, floor) is covered with N
Gaussians, 1e4 to 3e6.  A 5 m horizon of motion primitives gives 129 collision-checking points
(16 primitives of 8 samples along the path plus the start).  Three implementations are timed in
the same run: a per-point NumPy loop (the paper's CPU planner), the dense JAX kernel
(``plan.collision.check``), the grid-culled JAX kernel (``CollisionIndex``) and its slab variant
(``CollisionIndex.build(..., heights=(0.3,))``, what the explorer uses), with the indices' build
times beside them, and a full primitive A* plan with each index.

Usage:  python experiments/planner_scaling.py [--quick] -> experiments/results/planner_scaling.json + .png
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import rtguide_jax as rg
import common  # beside this script
from rtguide_jax.plan import collision, primitives, search

ROBOT_RADIUS = 0.25


def parking_lot(n, rng):
    """Gaussians on the surfaces of a 40 x 40 x 3 m lot: floor, outer walls, pillars and cars."""
    boxes = [((-0.2, -0.2, 0.0), (0.0, 40.2, 3.0)), ((40.0, -0.2, 0.0), (40.2, 40.2, 3.0)),
             ((0.0, -0.2, 0.0), (40.0, 0.0, 3.0)), ((0.0, 40.0, 0.0), (40.0, 40.2, 3.0))]
    for x in np.arange(5.0, 40.0, 8.0):
        for y in np.arange(5.0, 40.0, 8.0):
            boxes.append(((x - 0.3, y - 0.3, 0.0), (x + 0.3, y + 0.3, 3.0)))  # pillars
            boxes.append(((x + 1.0, y - 1.0, 0.0), (x + 2.8, y + 3.5, 1.5)))  # a car
    lo = np.array([b[0] for b in boxes])
    hi = np.array([b[1] for b in boxes])
    ext = hi - lo
    faces = ext[:, [1, 0, 0]] * ext[:, [2, 2, 1]]  # areas of the x, y, z faces
    area = np.concatenate([faces.ravel(), [1600.0]])
    pick = rng.choice(len(area), n, p=area / area.sum())
    pts = np.zeros((n, 3))
    floor = pick == len(area) - 1
    pts[floor] = np.c_[rng.uniform(0, 40, (floor.sum(), 2)), np.zeros(floor.sum())]
    box, axis = pick[~floor] // 3, pick[~floor] % 3
    u = rng.uniform(0, 1, (len(box), 3))
    p = lo[box] + u * ext[box]
    side = rng.integers(0, 2, len(box))
    p[np.arange(len(box)), axis] = np.where(side == 1, hi[box, axis], lo[box, axis])
    pts[~floor] = p
    spacing = np.sqrt(area.sum() / n)
    return rg.Gaussians.create(pts, np.full(n, 0.5 * spacing), np.full((n, 3), 0.5), np.full(n, 0.8))


def horizon_points():
    """129 points along a 5 m path of primitives through free space (start + 16 x 8 samples)."""
    controls = primitives.control_set()
    state = jnp.array([3.0, 9.0, 0.0])
    pts = [np.array([3.0, 9.0, 0.3])]
    seq = [7, 7, 7, 8, 7, 6, 7, 7, 7, 8, 7, 7, 6, 7, 7, 7]  # (0.3 m/s, ...) ~ 5 m
    for c in seq:
        _, samples = primitives.expand(state, controls[c:c + 1], 1.0, 8)
        s = np.asarray(samples)[0]
        pts.extend(np.c_[s[:, :2], np.full(8, 0.3)])
        state = jnp.asarray(s[-1])
    return np.asarray(pts, np.float32)


def numpy_loop(points, means, reach_sq, keep):
    """The per-point CPU planner: for each point, its distance to every Gaussian."""
    out = np.zeros(len(points), bool)
    for i, p in enumerate(points):
        d2 = np.sum((means - p) ** 2, axis=1)
        out[i] = bool(np.any(keep & (d2 < reach_sq)))
    return out


def timed(fn, reps):
    ts = common.run_times(fn, reps)
    return {"median_s": float(np.median(ts)), "min_s": float(np.min(ts)), "max_s": float(np.max(ts))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    sizes = [10_000, 30_000, 100_000, 300_000, 1_000_000, 3_000_000]
    if args.quick:
        sizes = sizes[:3]
    pts = horizon_points()
    rows = [measure_size(n, pts, args.reps) for n in sizes]
    summary = summarise(rows[-1])
    out = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                       "backend": jax.default_backend()}, "summary": summary, "rows": rows}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "planner_scaling.json"), "w") as f:
        json.dump(out, f, indent=2)
    plot(rows, args.out)
    print(json.dumps(summary, indent=2))


def measure_size(n, pts, reps):
    """One row: every kernel's times on an ``n``-Gaussian parking lot, their agreement, the A*."""
    rng = np.random.default_rng(0)
    g = parking_lot(n, rng)
    means = np.asarray(g.means, np.float64)
    reach_sq = (ROBOT_RADIUS + 3.0 * np.asarray(g.radii, np.float64)) ** 2
    keep = means[:, 2] > 0.1
    row = {"n": n, "points": len(pts)}
    reps_np = 3 if n >= 1_000_000 else reps
    row["numpy_loop"] = timed(lambda: numpy_loop(pts, means, reach_sq, keep), reps_np)
    row["dense_jax"] = timed(lambda: collision.check(pts, g, ROBOT_RADIUS), reps)
    t0 = time.perf_counter()
    idx = collision.CollisionIndex.build(g, ROBOT_RADIUS)
    jax.block_until_ready(idx.order)
    row["index_build_first_s"] = time.perf_counter() - t0
    row["index_build"] = timed(lambda: collision.CollisionIndex.build(g, ROBOT_RADIUS).order, 3)
    row["culled_jax"] = timed(lambda: idx.check(pts), reps)
    expected = numpy_loop(pts, means, reach_sq, keep)
    row["dense_agrees"] = bool(np.array_equal(np.asarray(collision.check(pts, g, ROBOT_RADIUS)), expected))
    row["culled_agrees"] = bool(np.array_equal(np.asarray(idx.check(pts)), expected))
    slab = collision.CollisionIndex.build(g, ROBOT_RADIUS, heights=(0.3,))
    row["slab_build"] = timed(lambda: collision.CollisionIndex.build(g, ROBOT_RADIUS, heights=(0.3,)).order, 3)
    row["slab_jax"] = timed(lambda: slab.check(pts), reps)
    row["slab_agrees"] = bool(np.array_equal(np.asarray(slab.check(pts)), expected))
    row["collisions"] = int(expected.sum())
    row["cell_capacity"] = idx.capacity
    cfg = search.PlannerConfig(time_limit=10.0)
    search.plan(np.array([3.0, 9.0, 0.0]), np.array([7.5, 9.5]), idx.check, None, cfg)  # compile
    res = search.plan(np.array([3.0, 9.0, 0.0]), np.array([7.5, 9.5]), idx.check, None, cfg)
    row["astar"] = {"status": res.status, "time_s": res.time_s, "expansions": res.expansions,
                    "checked_points": res.checked_points}
    search.plan(np.array([3.0, 9.0, 0.0]), np.array([7.5, 9.5]), slab.check, None, cfg)  # compile
    res = search.plan(np.array([3.0, 9.0, 0.0]), np.array([7.5, 9.5]), slab.check, None, cfg)
    row["astar_slab"] = {"status": res.status, "time_s": res.time_s, "expansions": res.expansions,
                         "checked_points": res.checked_points}
    row["speedup_culled_vs_numpy"] = row["numpy_loop"]["median_s"] / row["culled_jax"]["median_s"]
    row["speedup_dense_vs_numpy"] = row["numpy_loop"]["median_s"] / row["dense_jax"]["median_s"]
    print(f"n={n:>8d}: numpy {row['numpy_loop']['median_s']*1e3:9.2f} ms  dense {row['dense_jax']['median_s']*1e3:8.2f} ms"
          f"  culled {row['culled_jax']['median_s']*1e3:7.3f} ms (x{row['speedup_culled_vs_numpy']:.0f})"
          f"  build {row['index_build']['median_s']*1e3:7.1f} ms  A* {res.status} {res.time_s*1e3:.0f} ms"
          f"  agree {row['dense_agrees']}/{row['culled_agrees']}"
          f"  | slab {row['slab_jax']['median_s']*1e3:7.3f} ms build {row['slab_build']['median_s']*1e3:7.1f} ms"
          f"  A* {row['astar_slab']['time_s']*1e3:.0f} ms agree {row['slab_agrees']}", flush=True)
    return row


def summarise(big):
    """The largest map's figures against the targets."""
    return {"n": big["n"], "culled_ms": big["culled_jax"]["median_s"] * 1e3,
            "slab_ms": big["slab_jax"]["median_s"] * 1e3, "slab_build_s": big["slab_build"]["median_s"],
            "astar_s": big["astar"]["time_s"], "astar_slab_s": big["astar_slab"]["time_s"],
            "speedup_vs_numpy": big["speedup_culled_vs_numpy"], "index_build_s": big["index_build"]["median_s"],
            "targets": {"speedup>=100": big["speedup_culled_vs_numpy"] >= 100,
                        "plan_query<100ms": big["culled_jax"]["median_s"] < 0.1,
                        "index_build<1s": big["index_build"]["median_s"] < 1.0}}


def plot(rows, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    ns = [r["n"] for r in rows]
    for key, label, style in [("numpy_loop", "NumPy per-point loop (CPU planner)", "o--"),
                              ("dense_jax", "dense JAX kernel", "s-"), ("culled_jax", "culled JAX kernel", "^-"),
                              ("index_build", "index build (once per map update)", "x:"),
                              ("slab_jax", "slab index kernel (check heights only)", "v-"),
                              ("slab_build", "slab index build", "+:")]:
        med = np.array([r[key]["median_s"] for r in rows]) * 1e3
        lo = med - np.array([r[key]["min_s"] for r in rows]) * 1e3
        hi = np.array([r[key]["max_s"] for r in rows]) * 1e3 - med
        ax.errorbar(ns, med, yerr=[lo, hi], fmt=style, capsize=3, label=label)
    ax.axhline(1000, color="k", ls="--", lw=1, label="1 s (desired latency)")
    ax.set_xscale("log"); ax.set_yscale("log")
    ax.set_xlabel("Gaussians"); ax.set_ylabel("time for 129 collision points [ms]")
    ax.grid(True, which="both", alpha=0.3); ax.legend(fontsize=8)
    ax.set_title(f"Collision checks of a 5 m plan ({jax.default_backend()}, {os.cpu_count()} cores)")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "planner_scaling.png"), dpi=120)


if __name__ == "__main__":
    main()
