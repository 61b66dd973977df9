"""View utility at the planner's scale: P = 1024 candidate poses x N Gaussians.

Maps: N Gaussians on the surfaces of a procedural apartment (``apartment0``, 10 x 8 m) and of
the warehouse (``warehouse0``, 50 x 30 m); radii log-normal (median 3 cm), opacities uniform in
[0.3, 0.99], u log-normal (sigma 1: H and L then hold about 45% of the Gaussians).  Poses: robot
states on the free floor, yaws uniform, the camera 0.5 m up, 160 x 120 px, 90 degrees.

Timed in the same run, as medians after a warm-up:

* ``culled``: ``info.view_utility`` (occlusion off, as the planner calls it): blocks of nearby
  Gaussians tested against each pose's frustum, only the blocks it cuts Gaussian by Gaussian;
  with its split (classes; blocks and box tests; the cut pairs);
* ``dense``: ``info.view_utility(culled=False)``: every Gaussian for every pose, the same test
  (the reference the culled answers must equal);
* ``plain``: a plain vmapped dense count (the baseline of the ratios): every Gaussian's centre
  projected for every pose (u = fx x / z + cx), compared with the image bounds and the 5 m
  range, |H| - |L| counted.  It tests centres, not footprints, so its answers differ a little;
  the fraction of poses where it agrees is reported.

    python experiments/bench_utility.py [--sizes 1e4 1e5 1e6] [--scenes apartment0 warehouse0] [--reps 3]
    -> experiments/results/bench_utility.json, .png (machine, date and commit in the JSON)
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import common  # beside this script
import rtguide_jax as rg
from rtguide_jax import info, sim

POSES = 1024
INTR = rg.Intrinsics.from_fov(160, 120, 90.0)
MAX_RANGE = 5.0


def make_case(scene_name: str, n: int, seed: int = 0):
    scene = sim.make_scene(scene_name)
    rng = np.random.default_rng(seed)
    pts = scene.surface_samples(n, seed=seed)[:, :3]
    capacity = 1 << (n - 1).bit_length()
    g = rg.Gaussians.create(pts, rng.lognormal(np.log(0.03), 0.4, n), rng.uniform(0, 1, (n, 3)),
                            rng.uniform(0.3, 0.99, n), capacity=capacity)
    u = jnp.asarray(np.r_[rng.lognormal(0.0, 1.0, n), np.zeros(capacity - n)], jnp.float32)
    xy = scene.sample_free(POSES, rng, 0.25)
    poses = rg.camera_pose(xy[:, 0], xy[:, 1], rng.uniform(-np.pi, np.pi, POSES), 0.5)
    return g, u, poses


@jax.jit
def plain_count(g, u, R, t):
    """The baseline: every centre projected for every pose, in the image and in range, H - L."""
    cls = info.classify(u, info.planning_mask(g))
    high, low = cls == info.HIGH, cls == info.LOW

    def one(R, t):
        d = g.means - t
        x = d[:, 0] * R[0, 0] + d[:, 1] * R[1, 0] + d[:, 2] * R[2, 0]
        y = d[:, 0] * R[0, 1] + d[:, 1] * R[1, 1] + d[:, 2] * R[2, 1]
        z = d[:, 0] * R[0, 2] + d[:, 1] * R[1, 2] + d[:, 2] * R[2, 2]
        safe = jnp.where(z > 0.01, z, 1.0)
        px, py = INTR.fx * x / safe + INTR.cx, INTR.fy * y / safe + INTR.cy
        vis = (z > 0.01) & (z <= MAX_RANGE) & (px >= 0) & (px < INTR.width) & (py >= 0) & (py < INTR.height)
        return jnp.sum(vis & high).astype(jnp.float32) - jnp.sum(vis & low).astype(jnp.float32)

    return jax.vmap(one)(R, t)


def split_times(g, u, poses, reps):
    """Median seconds of each step of the culled path (``info.culled_view_utility``'s ``clock``),
    over ``reps`` calls after one warm-up, and the sizes of its passes."""
    call = lambda clock: info.culled_view_utility(g, u, INTR, poses, jnp.float32(1.0), "count", MAX_RANGE, 0.1,  # noqa: E731
                                                  clock=clock)
    call({})
    clocks = [{} for _ in range(reps)]
    for c in clocks:
        call(c)
    steps = ("classes_s", "sort_s", "blocks_and_box_tests_s", "pair_list_s", "pairs_s")
    out = {k: float(np.median([c[k] for c in clocks])) for k in steps}
    out.update({k: clocks[0][k] for k in ("counted", "blocks", "cut_pairs")})
    out["tested_per_pose"] = out["cut_pairs"] * info.BLOCK / POSES
    return out


def measure(scene_name, n, reps):
    g, u, poses = make_case(scene_name, n)
    culled = lambda: info.view_utility(g, u, INTR, poses)  # noqa: E731
    dense = lambda: info.view_utility(g, u, INTR, poses, culled=False)  # noqa: E731
    plain = lambda: plain_count(g, u, poses.R, poses.t)  # noqa: E731
    a, b, c = (np.asarray(f()) for f in (culled, dense, plain))
    row = {"scene": scene_name, "n": n, "capacity": g.capacity, "poses": POSES,
           "culled_equals_dense": bool(np.array_equal(a, b)), "plain_agrees_fraction": float(np.mean(a == c)),
           "culled_s": common.median_time(culled, reps), "dense_s": common.median_time(dense, reps),
           "plain_s": common.median_time(plain, reps), **split_times(g, u, poses, reps)}
    row["speedup_vs_plain"] = row["plain_s"] / row["culled_s"]
    row["speedup_vs_dense"] = row["dense_s"] / row["culled_s"]
    print(f"{scene_name:11s} N={n:8d}  culled {row['culled_s']:.3f} s  dense {row['dense_s']:.3f} s  "
          f"plain {row['plain_s']:.3f} s  -> {row['speedup_vs_plain']:.1f}x plain, {row['speedup_vs_dense']:.1f}x dense; "
          f"equal {row['culled_equals_dense']}; {row['tested_per_pose']:.0f} Gaussians tested per pose", flush=True)
    return row


def plot(rows, machine, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted({r["scene"] for r in rows})
    fig, axes = plt.subplots(1, len(scenes), figsize=(5.5 * len(scenes), 4), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        rs = sorted((r for r in rows if r["scene"] == scene), key=lambda r: r["n"])
        n = [r["n"] for r in rs]
        for key, label in (("plain_s", "plain dense count (centres)"), ("dense_s", "dense (every Gaussian, footprints)"),
                           ("culled_s", "culled blocks (default)")):
            ax.loglog(n, [r[key] for r in rs], "o-", label=label)
        ax.axhline(0.5, color="grey", ls=":", lw=1)
        ax.set(xlabel="Gaussians N", ylabel=f"seconds for {POSES} poses", title=scene)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"view utility, {machine['backend']}, {machine['cpu_count']} cores, commit {machine['commit']}, "
                 f"{machine['date']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "bench_utility.png"), dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1e6])
    ap.add_argument("--scenes", nargs="+", default=["apartment0", "warehouse0"])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--note", default="", help="recorded with the machine (e.g. that other work shared it)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    if args.reps < 1:
        ap.error("--reps must be at least 1")
    os.makedirs(args.out, exist_ok=True)
    machine = common.provenance(args.note, __file__)
    t0 = time.perf_counter()
    rows = [measure(s, int(n), args.reps) for s in args.scenes for n in args.sizes]
    machine["load_average_end"] = list(os.getloadavg())
    main_row = next((r for r in rows if r["n"] == 100_000 and r["scene"] == "apartment0"), None)
    summary = None if main_row is None else {
        "apartment0_100k_culled_s": main_row["culled_s"], "apartment0_100k_speedup_vs_plain": main_row["speedup_vs_plain"],
        "targets": {"culled_s <= 0.5": main_row["culled_s"] <= 0.5, "speedup_vs_plain >= 10": main_row["speedup_vs_plain"] >= 10}}
    out = {"machine": machine, "block": info.BLOCK, "intrinsics": [INTR.width, INTR.height], "max_range": MAX_RANGE,
           "summary": summary, "all_equal": all(r["culled_equals_dense"] for r in rows), "rows": rows,
           "wall_s": time.perf_counter() - t0}
    with open(os.path.join(args.out, "bench_utility.json"), "w") as f:
        json.dump(out, f, indent=2)
    plot(rows, machine, args.out)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
