"""A/B timing of compositing implementations on the mapper's own views (issue 3).

Maps the first ``--frames`` frames of the apartment survey (``map_survey.py``'s path, 10
iterations, stride 2), then times the composite forward and its gradient on the last 8 survey
views, for each implementation given: the current one (``current``) and any file holding an
older ``_composite.py``, e.g.

    git show 5d2b059:rtguide_jax/render/_composite.py > /tmp/composite_old.py
    python experiments/composite_ab.py /tmp/composite_old.py

Implementations run interleaved (view by view, repetition by repetition) so that the machine's
drift hits them alike; reported are the per-view medians (summed over the views), the minima
and the process CPU time.  ``--chunks 16 32`` times each implementation at several chunk
lengths (Gaussians composited per loop step), ``--t-stops 0 0.01`` at several early-stop
transmittances (the renderer's ``t_stop``).  The gradients of every implementation are
checked against the first.
Writes experiments/results/composite_ab[_TAG].json.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import rtguide_jax as rg
from rtguide_jax import mapping, sim
from rtguide_jax.render import _composite
from rtguide_jax.render._binning import bin_gaussians
from rtguide_jax.render._project import project

sys.path.insert(0, os.path.dirname(__file__))
from map_survey import survey_poses  # noqa: E402


def load(path):
    if path == "current":
        return _composite
    spec = importlib.util.spec_from_file_location(f"composite_{abs(hash(path))}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("impls", nargs="*", help="files holding a _composite.py ('current' is always first)")
    ap.add_argument("--scene", default="apartment0")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--reps", type=int, default=11)
    ap.add_argument("--chunks", nargs="+", type=int, default=[16], help="chunk lengths to time each implementation at")
    ap.add_argument("--t-stops", nargs="+", type=float, default=[0.0],
                    help="early-stop transmittances (render t_stop) to time each implementation at")
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    files = ["current"] + list(args.impls)
    pairs = [(f, c, t) for f in files for c in args.chunks for t in args.t_stops]
    names = [f + ("" if len(args.chunks) == 1 else f" chunk {c}") + ("" if len(args.t_stops) == 1 else f" t_stop {t:g}")
             for f, c, t in pairs]
    mods = [(load(f), c, t) for f, c, t in pairs]
    intr = rg.Intrinsics.from_fov(160, 120, 90.0)
    scene = sim.make_scene(args.scene)
    m = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=10, densify_stride=2))
    poses = []
    for x, y, th in survey_poses(scene, 1.25, 8)[: args.frames]:
        pose = rg.camera_pose(x, y, th, 0.5)
        m.add_frame(*scene.render(intr, pose), pose)
        poses.append(pose)
    g = m.gaussians
    pixels = _composite.tile_pixels(intr.width, intr.height, 8)
    views = []
    for pose in poses[-8:]:
        proj = project(g, intr, pose)
        tl = bin_gaussians(proj, intr.width, intr.height, tile_size=8, tile_capacity=1024, max_pairs=m.max_pairs)
        params = (proj.means2d, proj.radii2d, proj.alphas, proj.colors, proj.depths)
        views.append((params, tl.ids, jnp.minimum(jnp.max(tl.counts), 1024), int(tl.pairs)))
    fns = []
    for mod, chunk, t_stop in mods:
        def f(p, ids, longest, mod=mod, chunk=chunk, t_stop=t_stop):
            n_steps = (longest + chunk - 1) // chunk
            extra = (t_stop,) if t_stop > 0 else ()  # older implementations have no early stop
            col, dep, sil = mod.composite(*p, ids, n_steps, chunk, pixels, *extra)
            return jnp.sum(col * jnp.arange(1.0, 4.0)) + jnp.sum(dep) + 0.5 * jnp.sum(sil)
        fns.append((jax.jit(f), jax.jit(jax.grad(f))))
    grad_rel_diff = {}
    for (fw, gr), name in zip(fns, names):
        diffs = []
        for p, ids, n_steps, _ in views:
            ref = fns[0][1](p, ids, n_steps)
            out = gr(p, ids, n_steps)
            diffs += [float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(a)) + 1e-12)) for a, b in zip(ref, out)]
            jax.block_until_ready(fw(p, ids, n_steps))
        grad_rel_diff[name] = max(diffs)
    wall = np.zeros((len(fns), 2, len(views), args.reps))
    cpu = np.zeros_like(wall)
    for rep in range(args.reps):
        for vi, (p, ids, n_steps, _) in enumerate(views):
            for mi, pair in enumerate(fns):
                for k, f in enumerate(pair):
                    c0, t0 = time.process_time(), time.perf_counter()
                    jax.block_until_ready(f(p, ids, n_steps))
                    wall[mi, k, vi, rep] = time.perf_counter() - t0
                    cpu[mi, k, vi, rep] = time.process_time() - c0
    rows = []
    for mi, name in enumerate(names):
        row = {"impl": name, "grad_max_rel_diff_vs_current": grad_rel_diff[name]}
        for k, part in enumerate(("forward", "gradient")):
            row[f"{part}_median_sum_ms"] = round(1e3 * float(np.median(wall[mi, k], -1).sum()), 1)
            row[f"{part}_min_sum_ms"] = round(1e3 * float(np.min(wall[mi, k], -1).sum()), 1)
            row[f"{part}_cpu_median_sum_ms"] = round(1e3 * float(np.median(cpu[mi, k], -1).sum()), 1)
            row[f"{part}_median_per_view_ms"] = [round(1e3 * float(x), 1) for x in np.median(wall[mi, k], -1)]
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if "per_view" not in k}), flush=True)
    out = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                       "backend": jax.default_backend()},
           "settings": {k: v for k, v in vars(args).items() if k != "out"},
           "gaussians": int(np.asarray(g.num_active())), "pairs_per_view": [v[3] for v in views], "rows": rows}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"composite_ab{args.tag}.json"), "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
