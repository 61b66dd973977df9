"""Sharded kernels (rtguide_jax.parallel) against the single-device path, same run, same inputs.

On this CPU the 4 devices are fake (``--xla_force_host_platform_device_count``): they share the
machine's cores, so the figure is about correctness and the overhead of sharding; on a machine
with several accelerators it is about speed.  Every sharded answer is checked against the
single-device one before it is timed.

Kernels: dense collision counts (points x Gaussians, the Gaussian axis sharded), the culled
CollisionIndex query (points sharded), view utility of candidate poses (poses x Gaussians),
exact trace of candidate poses (poses sharded).

Usage:  python experiments/bench_sharding.py [--devices 4] [--quick]
        -> experiments/results/bench_sharding.json + .png
"""

from __future__ import annotations

import argparse
import os
import sys


def _args():
    ap = argparse.ArgumentParser()
    ap.add_argument("--devices", type=int, default=4, help="fake CPU devices when no accelerator is present")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--note", default="", help="recorded in the JSON (e.g. what else ran on the machine)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    return ap.parse_args()


ARGS = _args() if __name__ == "__main__" else None
if ARGS is not None and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               f" --xla_force_host_platform_device_count={ARGS.devices}").strip()

import json  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import common  # noqa: E402
import rtguide_jax as rg  # noqa: E402
from rtguide_jax import info, parallel  # noqa: E402
from rtguide_jax.plan import collision  # noqa: E402


def median_time(fn, repeats):
    return common.median_time(fn, repeats, warmup=2)  # compile + one more warm-up


def room_map(n, rng):
    """Gaussians on the walls and boxes of a 20 m x 20 m hall."""
    means = np.c_[rng.uniform(0, 20, (n, 2)), rng.uniform(0, 2.5, n)]
    snap = rng.integers(0, 2, n)
    means[np.arange(n), snap] = np.round(means[np.arange(n), snap] / 2.0) * 2.0  # walls every 2 m
    return rg.Gaussians.create(means, rng.uniform(0.01, 0.05, n), rng.uniform(0, 1, (n, 3)), rng.uniform(0.3, 0.9, n))


def main():
    args = ARGS
    rng = np.random.default_rng(0)
    mesh = parallel.make_mesh()  # all devices on the Gaussian axis
    mesh_c = parallel.make_mesh(len(jax.devices()))  # all devices on the candidate axis
    sizes = [10_000, 100_000] if args.quick else [10_000, 100_000, 1_000_000]
    rows = []
    for n in sizes:
        g = room_map(n, rng)
        pts = np.c_[rng.uniform(0, 20, (1024, 2)), np.full(1024, 0.3)].astype(np.float32)
        ref = np.asarray(collision.hit_counts(pts, g, 0.15))
        assert np.array_equal(np.asarray(parallel.hit_counts(pts, g, 0.15, mesh=mesh)), ref)
        single = median_time(lambda: collision.hit_counts(pts, g, 0.15), args.repeats)
        sharded = median_time(lambda: parallel.hit_counts(pts, g, 0.15, mesh=mesh), args.repeats)
        rows.append(dict(kernel="dense collision (1024 points)", n=n, single_s=single, sharded_s=sharded))
        idx = collision.CollisionIndex.build(g, 0.15)
        assert np.array_equal(np.asarray(parallel.index_hit_counts(idx, pts, mesh=mesh_c)), ref)
        single = median_time(lambda: idx.hit_counts(pts), args.repeats)
        sharded = median_time(lambda: parallel.index_hit_counts(idx, pts, mesh=mesh_c), args.repeats)
        rows.append(dict(kernel="culled collision (1024 points)", n=n, single_s=single, sharded_s=sharded))
        u = rng.exponential(1.0, g.capacity).astype(np.float32)
        intr = rg.Intrinsics.from_fov(160, 120, 90.0)
        poses = [rg.look_at(np.array([*rng.uniform(1, 19, 2), 0.5]), np.array([*rng.uniform(1, 19, 2), 0.5]))
                 for _ in range(64)]
        poses = rg.Pose(np.stack([p.R for p in poses]), np.stack([p.t for p in poses]))
        ref = np.asarray(info.view_utility(g, u, intr, poses))
        np.testing.assert_allclose(np.asarray(parallel.view_utility(g, u, intr, poses, mesh=mesh)), ref, atol=1e-3)
        single = median_time(lambda: info.view_utility(g, u, intr, poses), args.repeats)
        sharded = median_time(lambda: parallel.view_utility(g, u, intr, poses, mesh=mesh), args.repeats)
        rows.append(dict(kernel="view utility (64 poses)", n=n, single_s=single, sharded_s=sharded))
        print(json.dumps(rows[-3:]), flush=True)
    # Exact trace: candidate poses sharded (a 64x48 image, a 20k map, 16 poses).
    g = room_map(20_000, rng)
    intr = rg.Intrinsics.from_fov(64, 48, 90.0)
    var = info.variance_from_uncertainty(g, rng.exponential(0.01, g.capacity).astype(np.float32))
    k = 8 if args.quick else 16
    ps = [rg.look_at(np.array([*rng.uniform(1, 19, 2), 0.5]), np.array([*rng.uniform(1, 19, 2), 0.5])) for _ in range(k)]
    poses = rg.Pose(np.stack([p.R for p in ps]), np.stack([p.t for p in ps]))
    ref = np.array([float(info.exact_trace(g, var, intr, p)) for p in ps])
    np.testing.assert_allclose(np.asarray(parallel.information_scores(g, var, intr, poses, mesh=mesh_c)), ref, rtol=1e-4)
    single = median_time(lambda: [info.exact_trace(g, var, intr, p) for p in ps], max(3, args.repeats // 2))
    sharded = median_time(lambda: parallel.information_scores(g, var, intr, poses, mesh=mesh_c), max(3, args.repeats // 2))
    rows.append(dict(kernel=f"exact trace ({k} poses, 64x48)", n=20_000, single_s=single, sharded_s=sharded))
    print(json.dumps(rows[-1]), flush=True)
    for r in rows:
        r["ratio_single_over_sharded"] = r["single_s"] / r["sharded_s"]
    os.makedirs(args.out, exist_ok=True)
    note = "fake CPU devices share the cores: the ratio measures sharding overhead, not speed-up"
    out = dict(machine=common.provenance(note + (f"; {args.note}" if args.note else ""), __file__), note=note,
               rows=rows)
    with open(os.path.join(args.out, "bench_sharding.json"), "w") as f:
        json.dump(out, f, indent=2)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kernels = sorted({r["kernel"] for r in rows}, key=[r["kernel"] for r in rows].index)
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(len(sizes), 1)
    for i, kern in enumerate(kernels):
        sel = [r for r in rows if r["kernel"] == kern]
        for j, r in enumerate(sel):
            ax.bar(i + j * width, r["ratio_single_over_sharded"], width, color=f"C{j}",
                   label=f"N={r['n']:,}" if i == 0 or (kern.startswith("exact") and j == 0 and i == len(kernels) - 1) else None)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(kernels)) + 0.3, kernels, rotation=15, fontsize=8)
    ax.set_ylabel("single-device time / sharded time")
    ax.set_title(f"{len(jax.devices())} devices ({jax.devices()[0].platform})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "bench_sharding.png"), dpi=120)
    print(json.dumps(out["rows"], indent=1))


if __name__ == "__main__":
    main()
