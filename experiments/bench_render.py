"""Renderer benchmark: forward and forward+backward time, memory and dropped pairs.

Scenes:
  surface  Gaussians on the inner faces of a 6 x 6 x 3 m room seen from its centre
           (what a map looks like: radius 1.5 px at 3 m at 160x120).
  cloud    Gaussians filling a volume in front of the camera (depth-complexity stress).

Baselines measured in the same run:
  dense    the NumPy dense reference (render.reference, every Gaussian at every pixel), small N.
  topk     a plain JAX tile renderer: each tile picks its Gaussians by ``lax.top_k`` over all
           Gaussians, composites them densely (cumprod) and differentiates by plain autodiff,
           with a capacity large enough to drop nothing.

Usage:  python experiments/bench_render.py [--quick] [--out experiments/results]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

import rtguide_jax as rg  # noqa: E402
import common  # noqa: E402  (beside this script)
from rtguide_jax.render.binning import tile_grid  # noqa: E402
from rtguide_jax.render.compositing import tile_pixels, untile  # noqa: E402
from rtguide_jax.render.projection import ALPHA_MAX, ALPHA_MIN, project  # noqa: E402
from rtguide_jax.render.reference import render_dense  # noqa: E402
from rtguide_jax.render.renderer import default_max_pairs  # noqa: E402

RESOLUTIONS = [(160, 120), (320, 240), (640, 480)]
SIZES = [1_000, 10_000, 50_000, 200_000, 1_000_000]
HFOV = 90.0


def surface_scene(n, rng):
    size = np.array([6.0, 6.0, 3.0])
    areas = np.array([36.0, 36.0, 18.0, 18.0, 18.0, 18.0])
    face = rng.choice(6, n, p=areas / areas.sum())
    uv = rng.uniform(0.0, 1.0, (n, 2))
    pts = np.zeros((n, 3))
    for f, (a, b, c, side) in enumerate(
        [(0, 1, 2, 0.0), (0, 1, 2, 1.0), (0, 2, 1, 0.0), (0, 2, 1, 1.0), (1, 2, 0, 0.0), (1, 2, 0, 1.0)]
    ):
        m = face == f
        pts[m, a], pts[m, b], pts[m, c] = uv[m, 0] * size[a], uv[m, 1] * size[b], side * size[c]
    fx160 = 0.5 * 160 / np.tan(np.radians(HFOV) / 2)
    radius = 1.5 * 3.0 / fx160  # 1.5 px at 3 m at 160x120
    g = rg.Gaussians.create(pts, np.full(n, radius), rng.uniform(0, 1, (n, 3)), np.full(n, 0.8))
    pose = rg.look_at([3.0, 3.0, 1.5], [6.0, 3.6, 1.3])
    return g, pose


def cloud_scene(n, rng):
    pts = rng.uniform([-2.0, -1.5, 1.0], [2.0, 1.5, 6.0], (n, 3))
    g = rg.Gaussians.create(pts, rng.uniform(0.02, 0.05, n), rng.uniform(0, 1, (n, 3)), np.full(n, 0.5))
    return g, rg.Pose(np.eye(3), np.zeros(3))


SCENES = {"surface": surface_scene, "cloud": cloud_scene}


# ----------------------------------------------------------------- baseline

def make_topk_renderer(intr, tile_size, capacity):
    """Plain JAX tiles: top_k over all Gaussians per tile, dense blend, plain autodiff."""
    ntx, nty = tile_grid(intr.width, intr.height, tile_size)
    pixels = tile_pixels(intr.width, intr.height, tile_size)  # (T, P, 2)
    lo = jnp.stack(
        jnp.meshgrid(jnp.arange(ntx) * tile_size + 0.5, jnp.arange(nty) * tile_size + 0.5), -1
    ).reshape(-1, 2)
    hi = jnp.minimum(lo + tile_size - 1, jnp.array([intr.width - 0.5, intr.height - 0.5]))

    def render(g, pose):
        pr = project(g, intr, pose)
        # Footprint / tile intersection for every (tile, Gaussian): (T, N).
        d = jnp.maximum(jnp.maximum(lo[:, None] - pr.means2d[None], pr.means2d[None] - hi[:, None]), 0.0)
        d = d / pr.radii2d[None]
        hit = (jnp.sum(d * d, -1) <= pr.footprint[None] ** 2) & pr.visible[None]
        key = jnp.where(hit, -pr.depths[None], -jnp.inf)
        vals, idx = jax.lax.top_k(key, capacity)  # nearest first
        ok = jnp.isfinite(vals)
        m2, r2 = pr.means2d[idx], pr.radii2d[idx]  # (T, K, 2)
        z = (pixels[:, :, None, :] - m2[:, None]) / r2[:, None]
        raw = pr.alphas[idx][:, None] * jnp.exp(-0.5 * jnp.sum(z * z, -1))  # (T, P, K)
        a = jnp.where(ok[:, None] & (raw >= ALPHA_MIN), jnp.minimum(raw, ALPHA_MAX), 0.0)
        T_after = jnp.cumprod(1.0 - a, axis=-1)
        T_before = T_after / (1.0 - a)
        w = jnp.where(T_after >= 1e-4, a * T_before, 0.0)
        col = jnp.einsum("tpk,tkc->tpc", w, pr.colors[idx])
        dep = jnp.einsum("tpk,tk->tp", w, pr.depths[idx])
        return untile(col, intr.width, intr.height, tile_size), untile(dep, intr.width, intr.height, tile_size)

    return render


# ------------------------------------------------------------------ timing

def median_time(fn, *args, reps=5):
    times = common.run_times(lambda: fn(*args), reps)  # after one warm-up (compile)
    return float(np.median(times)), float(np.min(times)), float(np.max(times))


def memory_bytes(jitted, *args):
    try:
        m = jitted.lower(*args).compile().memory_analysis()
        return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def mapping_loss(color, depth):
    return jnp.mean(jnp.abs(color - 0.5)) + jnp.mean(jnp.abs(depth - 2.0))


def bench_config(scene, n, res, reps, baselines):
    rng = np.random.default_rng(0)
    g, pose = SCENES[scene](n, rng)
    intr = rg.Intrinsics.from_fov(res[0], res[1], HFOV)
    # The candidate buffer the automatic mode would settle on: the default, doubled until
    # every candidate is examined (fixed here so that jit sees one static size).
    ntiles = int(np.prod(tile_grid(res[0], res[1], 8)))
    max_pairs = default_max_pairs(g.capacity, ntiles, 1024)
    while int(rg.render.render(g, intr, pose, max_pairs=max_pairs).candidates_unexamined) > 0:
        max_pairs *= 2
    fwd = jax.jit(lambda g, p: rg.render.render(g, intr, p, max_pairs=max_pairs))
    out = fwd(g, pose)
    pairs, dropped = int(out.pairs), int(out.pairs_dropped)

    def loss(g, p):
        o = rg.render.render(g, intr, p, max_pairs=max_pairs)
        return mapping_loss(o.color, o.depth)

    vg = jax.jit(jax.value_and_grad(loss))
    row = {
        "scene": scene, "n": n, "width": res[0], "height": res[1],
        "pairs": pairs, "pairs_dropped": dropped, "dropped_fraction": dropped / max(pairs, 1),
        "overflowed_tiles": int(out.overflowed_tiles), "max_pairs": max_pairs,
        "candidates_unexamined": int(out.candidates_unexamined),
    }
    row["fwd_s"], row["fwd_min_s"], row["fwd_max_s"] = median_time(fwd, g, pose, reps=reps)
    row["fwd_bwd_s"], row["fwd_bwd_min_s"], row["fwd_bwd_max_s"] = median_time(vg, g, pose, reps=reps)
    row["fwd_bytes"] = memory_bytes(fwd, g, pose)
    row["fwd_bwd_bytes"] = memory_bytes(vg, g, pose)
    if baselines and "topk" in baselines:
        cap = int(min(n, 1 << int(np.ceil(np.log2(max(8, 4 * pairs / ntiles + 64))))))
        topk = make_topk_renderer(intr, 8, cap)
        tf = jax.jit(topk)
        tc, _ = tf(g, pose)
        tvg = jax.jit(jax.value_and_grad(lambda g, p: mapping_loss(*topk(g, p))))
        row["topk_capacity"] = cap
        row["topk_max_abs_diff"] = float(jnp.abs(tc - out.color).max())
        row["topk_fwd_s"] = median_time(tf, g, pose, reps=reps)[0]
        row["topk_fwd_bwd_s"] = median_time(tvg, g, pose, reps=reps)[0]
        row["topk_fwd_bwd_bytes"] = memory_bytes(tvg, g, pose)
    if baselines and "dense" in baselines:
        args = (g.means, g.colors, g.log_radii, g.logit_opacities, g.active, intr, pose.R, pose.t)
        t0 = time.perf_counter()
        c, _, _ = render_dense(*args)
        row["dense_fwd_s"] = time.perf_counter() - t0
        row["dense_max_abs_diff"] = float(np.abs(c - np.asarray(out.color)).max())
    return row


def machine():
    """What the figures were measured on, with the date and commit (``common.provenance``)."""
    return dict(common.provenance("", __file__), processor=platform.processor() or platform.machine(),
                device=str(jax.devices()[0]))


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, scene in zip(axes, SCENES):
        for res, color in zip(RESOLUTIONS, ["C0", "C1", "C2"]):
            rs = sorted([r for r in rows if r["scene"] == scene and (r["width"], r["height"]) == res], key=lambda r: r["n"])
            if not rs:
                continue
            n = [r["n"] for r in rs]
            ax.plot(n, [r["fwd_s"] * 1e3 for r in rs], "o-", color=color, label=f"{res[0]}x{res[1]} fwd")
            ax.plot(n, [r["fwd_bwd_s"] * 1e3 for r in rs], "s--", color=color, label=f"{res[0]}x{res[1]} fwd+bwd")
            tk = [r for r in rs if "topk_fwd_s" in r]
            if tk:
                ax.plot([r["n"] for r in tk], [r["topk_fwd_bwd_s"] * 1e3 for r in tk], "x:", color=color, label=f"{res[0]}x{res[1]} top_k fwd+bwd")
            dn = [r for r in rs if "dense_fwd_s" in r]
            if dn:
                ax.plot([r["n"] for r in dn], [r["dense_fwd_s"] * 1e3 for r in dn], "^:", color="gray", label="dense NumPy fwd" if res == RESOLUTIONS[0] else None)
        ax.axhline(20, color="k", lw=0.5, ls=":")
        ax.axhline(60, color="k", lw=0.5, ls="-.")
        ax.set_xscale("log"); ax.set_yscale("log"); ax.set_xlabel("Gaussians"); ax.set_title(scene)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("time [ms]")
    axes[1].legend(fontsize=7, loc="upper left")
    fig.suptitle(f"rtguide_jax renderer ({jax.default_backend()}, {os.cpu_count()} cores)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="160x120 and N <= 5e4 only")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--tag", default="", help="suffix for the result files (e.g. _gpu)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    rows = []
    configs = [(s, n, r) for s in SCENES for r in RESOLUTIONS for n in SIZES]
    if args.quick:
        configs = [c for c in configs if c[2] == (160, 120) and c[1] <= 50_000]
    for scene, n, res in configs:
        baselines = []
        if res == (160, 120) and n <= 50_000:
            baselines.append("topk")
        if res == (160, 120) and n <= 10_000:
            baselines.append("dense")
        t0 = time.perf_counter()
        row = bench_config(scene, n, res, args.reps, baselines)
        rows.append(row)
        msg = f"{scene:8s} n={n:>8d} {res[0]}x{res[1]}: fwd {row['fwd_s']*1e3:8.2f} ms  fwd+bwd {row['fwd_bwd_s']*1e3:8.2f} ms  dropped {row['dropped_fraction']:.4f}"
        if "topk_fwd_bwd_s" in row:
            msg += f"  top_k x{row['topk_fwd_s']/row['fwd_s']:.1f} fwd, x{row['topk_fwd_bwd_s']/row['fwd_bwd_s']:.1f} fwd+bwd"
        print(msg + f"  ({time.perf_counter()-t0:.0f} s)", flush=True)
    target = next((r for r in rows if r["scene"] == "surface" and r["n"] == 50_000 and r["width"] == 160), None)
    summary = None
    if target:
        summary = {
            "fwd_ms": target["fwd_s"] * 1e3, "fwd_bwd_ms": target["fwd_bwd_s"] * 1e3,
            "dropped": target["pairs_dropped"],
            "speedup_vs_topk_fwd": target["topk_fwd_s"] / target["fwd_s"],
            "speedup_vs_topk_fwd_bwd": target["topk_fwd_bwd_s"] / target["fwd_bwd_s"],
            "targets": {"fwd_ms<=20": target["fwd_s"] <= 0.020, "fwd_bwd_ms<=60": target["fwd_bwd_s"] <= 0.060,
                        "speedup>=5": min(target["topk_fwd_s"] / target["fwd_s"], target["topk_fwd_bwd_s"] / target["fwd_bwd_s"]) >= 5},
        }
    big = next((r for r in rows if r["n"] == 1_000_000 and r["width"] == 320 and r["scene"] == "surface"), None)
    if big and summary is not None:
        summary["1e6_at_320x240_fwd_bwd_bytes"] = big["fwd_bwd_bytes"]
    result = {"machine": machine(), "defaults": {"tile_size": 8, "tile_capacity": 1024, "chunk": 16}, "summary": summary, "rows": rows}
    path = os.path.join(args.out, f"bench_render{args.tag}.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=2)
    plot(rows, os.path.join(args.out, f"bench_render{args.tag}.png"))
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
