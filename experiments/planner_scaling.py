"""Planner scaling (the paper's Fig. 4): collision checks of a 5 m plan against N Gaussians.

A 5 m horizon of motion primitives gives 129 collision-checking points (16 primitives of 8
samples along the path plus the start), checked against N Gaussians, 1e4 to 3e6, of four maps
("mixes"):

* ``parking_lot``: the surfaces (floor, walls, pillars, parked cars) of a 40 m x 40 m x 3 m lot,
  one radius, half the spacing of the Gaussians (the paper's Fig. 4 scene);
* ``uniform``: centres uniform in the 40 x 40 x 3 m box, radii uniform in [0.005, 0.05] m;
* ``lognormal``: the same box, radii log-normal (median 0.02 m, sigma 0.8, at most 0.5 m);
* ``huge``: the uniform mix with 16 Gaussians of 0.5 to 2 m among them.

Timed in the same run, on the same points: a per-point NumPy loop (the paper's CPU planner, the
baseline of every ratio), the dense JAX kernel (``plan.collision.check``), the 3-D grid index
(``CollisionIndex.build(g, r)``) and the slab index at the check height
(``CollisionIndex.build(g, r, heights=(0.3,))``), with both indices' build times and the number
of (point, Gaussian) candidates each query tests; on the parking lot, a full primitive A* with
each index.  Every kernel's answers are compared with the loop's.  The JAX kernels run on JAX's
default backend (the NumPy loop on the CPU): a GPU run gives the GPU curve.

Usage:  python experiments/planner_scaling.py [--quick] [--mixes ...] [--sizes ...] [--note TEXT]
        -> experiments/results/planner_scaling.json, .png, .log (machine, date and commit in each)
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import rtguide_jax as rg
import common  # beside this script
from rtguide_jax.plan import collision, primitives, search

ROBOT_RADIUS = 0.3
BOX = (40.0, 40.0, 3.0)
MIXES = ("parking_lot", "uniform", "lognormal", "huge")
SIZES = (10_000, 30_000, 100_000, 300_000, 1_000_000, 3_000_000)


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
    return pts, np.full(n, 0.5 * spacing)


def make_map(mix, n, rng):
    """(means (n, 3), radii (n,)) of one mix (see the module docstring)."""
    if mix == "parking_lot":
        return parking_lot(n, rng)
    means = rng.uniform([0.0, 0.0, 0.0], BOX, (n, 3))
    if mix == "lognormal":
        return means, np.minimum(np.exp(rng.normal(np.log(0.02), 0.8, n)), 0.5)
    radii = rng.uniform(0.005, 0.05, n)
    if mix == "huge":
        radii[rng.choice(n, 16, replace=False)] = rng.uniform(0.5, 2.0, 16)
    return means, radii


def horizon_points():
    """129 points along a 5 m path of primitives through the lot's free space (start + 16 x 8)."""
    controls = primitives.control_set()
    state = np.array([3.0, 9.0, 0.0])
    pts = [np.array([3.0, 9.0, 0.3])]
    seq = [7, 7, 7, 8, 7, 6, 7, 7, 7, 8, 7, 7, 6, 7, 7, 7]  # (0.3 m/s, ...) ~ 5 m
    for c in seq:
        _, samples = primitives.expand(state, controls[c:c + 1], 1.0, 8)
        s = np.asarray(samples)[0]
        pts.extend(np.c_[s[:, :2], np.full(8, 0.3)])
        state = s[-1]
    return np.asarray(pts, np.float32)


def numpy_loop(points, means, reach, keep):
    """The per-point CPU planner: for each point, its distance to every Gaussian."""
    out = np.zeros(len(points), bool)
    for i, p in enumerate(points):
        out[i] = bool(np.any(keep & (np.linalg.norm(means - p, axis=1) < reach)))
    return out


def timed(fn, reps, warmup=1):
    ts = common.run_times(fn, reps, warmup)
    return {"median_s": float(np.median(ts)), "min_s": float(np.min(ts)), "max_s": float(np.max(ts))}


def candidates(idx, pts):
    """(point, Gaussian) pairs the index's query tests for ``pts``."""
    _, total = collision.query(idx.padded(pts)[0], *idx.query_arrays(), planar=idx.planar, column=idx.column)
    return int(total)


def measure(mix, n, pts, reps, log):
    """One row: every kernel's times on an ``n``-Gaussian map of ``mix``, their agreement."""
    rng = np.random.default_rng(0)
    means, radii = make_map(mix, n, rng)
    g = rg.Gaussians.create(means, radii, np.full((n, 3), 0.5), np.full(n, 0.8))
    means = np.asarray(g.means, np.float64)
    reach = ROBOT_RADIUS + 3.0 * np.asarray(g.radii, np.float64)
    keep = means[:, 2] > 0.1
    row = {"mix": mix, "n": n, "points": len(pts)}
    t0 = time.perf_counter()
    expected = numpy_loop(pts, means, reach, keep)
    first = time.perf_counter() - t0
    ts = [first] + list(common.run_times(lambda: numpy_loop(pts, means, reach, keep), max(reps - 1, 0), warmup=0))
    row["numpy_loop"] = {"median_s": float(np.median(ts)), "min_s": float(np.min(ts)), "max_s": float(np.max(ts))}
    row["dense_jax"] = timed(lambda: collision.check(pts, g, ROBOT_RADIUS), reps)
    dense_counts = np.asarray(collision.hit_counts(pts, g, ROBOT_RADIUS))
    row["dense_agrees"] = bool(np.array_equal(dense_counts > 0, expected))
    for key, kw in (("grid", {}), ("slab", {"heights": (0.3,)})):
        t0 = time.perf_counter()
        idx = collision.CollisionIndex.build(g, ROBOT_RADIUS, **kw)
        jax.block_until_ready(idx.order)
        row[f"{key}_build_first_s"] = time.perf_counter() - t0
        row[f"{key}_build"] = timed(lambda: collision.CollisionIndex.build(g, ROBOT_RADIUS, **kw).order, reps)
        row[f"{key}_query"] = timed(lambda: idx.check(pts), reps)
        counts = np.asarray(idx.hit_counts(pts))
        row[f"{key}_agrees"] = bool(np.array_equal(counts > 0, expected) and np.array_equal(counts, dense_counts))
        row[f"{key}_candidates"] = candidates(idx, pts)
        row[f"{key}_speedup_vs_numpy"] = row["numpy_loop"]["median_s"] / row[f"{key}_query"]["median_s"]
        if mix == "parking_lot":
            cfg = search.PlannerConfig(robot_radius=ROBOT_RADIUS, time_limit=10.0)
            start, goal = np.array([3.0, 9.0, 0.0]), np.array([7.5, 9.5])
            search.plan(start, goal, idx.check, None, cfg)  # compile
            res = search.plan(start, goal, idx.check, None, cfg)
            row[f"{key}_astar"] = {"status": res.status, "time_s": res.time_s, "expansions": res.expansions,
                                   "checked_points": res.checked_points}
    row["hits"] = int(dense_counts.sum())
    row["colliding_points"] = int(expected.sum())
    log(f"{mix:>11s} n={n:>8d}: numpy {row['numpy_loop']['median_s'] * 1e3:9.1f} ms"
        f"  dense {row['dense_jax']['median_s'] * 1e3:8.1f} ms"
        f"  | grid {row['grid_query']['median_s'] * 1e3:6.2f} ms (x{row['grid_speedup_vs_numpy']:.0f},"
        f" {row['grid_candidates']} cand.) build {row['grid_build']['median_s'] * 1e3:6.1f} ms"
        f"  | slab {row['slab_query']['median_s'] * 1e3:6.2f} ms (x{row['slab_speedup_vs_numpy']:.0f},"
        f" {row['slab_candidates']} cand.) build {row['slab_build']['median_s'] * 1e3:6.1f} ms"
        f"  | agree {row['dense_agrees']}/{row['grid_agrees']}/{row['slab_agrees']}")
    return row


def summarise(rows):
    """The largest map of each mix against the targets (>= 100x the loop, build < 1 s)."""
    out = {}
    for mix in dict.fromkeys(r["mix"] for r in rows):
        big = max((r for r in rows if r["mix"] == mix), key=lambda r: r["n"])
        s = {"n": big["n"], "numpy_loop_s": big["numpy_loop"]["median_s"]}
        for key in ("grid", "slab"):
            s.update({f"{key}_query_ms": big[f"{key}_query"]["median_s"] * 1e3,
                      f"{key}_speedup_vs_numpy": big[f"{key}_speedup_vs_numpy"],
                      f"{key}_build_s": big[f"{key}_build"]["median_s"], f"{key}_agrees": big[f"{key}_agrees"]})
        s["targets"] = {f"{key}_{t}": ok for key in ("grid", "slab") for t, ok in
                        (("speedup>=100", s[f"{key}_speedup_vs_numpy"] >= 100), ("build<1s", s[f"{key}_build_s"] < 1.0))}
        out[mix] = s
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="sizes up to 1e5")
    ap.add_argument("--sizes", type=float, nargs="+", default=None)
    ap.add_argument("--mixes", nargs="+", default=list(MIXES), choices=MIXES)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--note", default="", help="recorded with the machine (e.g. that other work shared it)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes] if args.sizes else [s for s in SIZES if not args.quick or s <= 100_000]
    os.makedirs(args.out, exist_ok=True)
    machine = common.provenance(args.note, __file__)
    lines = [f"# {machine['date']}, commit {machine['commit']}, {machine['backend']} ({', '.join(machine['devices'])}),"
             f" {machine['cpu_count']} cores, load {machine['load_average'][0]:.1f}" + (f"; {args.note}" if args.note else "")]
    print(lines[0], flush=True)

    def log(line):
        lines.append(line)
        print(line, flush=True)

    pts = horizon_points()
    rows = [measure(mix, n, pts, args.reps, log) for mix in args.mixes for n in sizes]
    machine["load_average_end"] = list(os.getloadavg())
    out = {"machine": machine, "robot_radius": ROBOT_RADIUS, "summary": summarise(rows), "rows": rows}
    with open(os.path.join(args.out, "planner_scaling.json"), "w") as f:
        json.dump(out, f, indent=2)
    with open(os.path.join(args.out, "planner_scaling.log"), "w") as f:
        f.write("\n".join(lines) + "\n")
    plot(rows, machine, args.out)
    print(json.dumps(out["summary"], indent=2))


def plot(rows, machine, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    colours = dict(zip(MIXES, ("C0", "C1", "C2", "C3")))
    for mix in dict.fromkeys(r["mix"] for r in rows):
        rs = [r for r in rows if r["mix"] == mix]
        ns = [r["n"] for r in rs]
        c = colours[mix]
        for key, style, label in (("numpy_loop", "o--", "NumPy loop"), ("dense_jax", "s:", "dense JAX"),
                                  ("grid_query", "^-", "grid index"), ("slab_query", "v-", "slab index")):
            axes[0].plot(ns, [r[key]["median_s"] * 1e3 for r in rs], style, color=c, label=f"{mix}: {label}", ms=4)
        axes[1].plot(ns, [r["grid_speedup_vs_numpy"] for r in rs], "^-", color=c, label=f"{mix}: grid")
        axes[1].plot(ns, [r["slab_speedup_vs_numpy"] for r in rs], "v--", color=c, label=f"{mix}: slab")
        axes[2].plot(ns, [r["grid_build"]["median_s"] * 1e3 for r in rs], "^-", color=c, label=f"{mix}: grid")
        axes[2].plot(ns, [r["slab_build"]["median_s"] * 1e3 for r in rs], "v--", color=c, label=f"{mix}: slab")
    axes[0].axhline(1000, color="k", ls="--", lw=1)
    axes[1].axhline(100, color="k", ls="--", lw=1, label="100x")
    axes[2].axhline(1000, color="k", ls="--", lw=1, label="1 s")
    for ax, ylabel in zip(axes, ("time for 129 collision points [ms]", "NumPy loop / index query",
                                 "index build [ms]")):
        ax.set_xscale("log"); ax.set_yscale("log")
        ax.set_xlabel("Gaussians"); ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=6, ncol=2)
    axes[1].legend(fontsize=6, ncol=2)
    axes[2].legend(fontsize=6, ncol=2)
    fig.suptitle(f"Collision checks of a 5 m plan: {machine['backend']} ({machine['devices'][0]}), "
                 f"{machine['cpu_count']} cores, commit {machine['commit']}, {machine['date']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "planner_scaling.png"), dpi=110)


if __name__ == "__main__":
    main()
