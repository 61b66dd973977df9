"""Command line: ``rtguide``.

Drivers own loops, seeds, files and progress output; the library prints nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _fail(msg: str) -> int:
    print(f"rtguide: error: {msg}", file=sys.stderr)
    return 2


def _demo_map(n: int, seed: int):
    """Gaussians on the inner faces of a 6 x 6 x 3 m room with a coloured texture."""
    import numpy as np

    import rtguide_jax as rg

    rng = np.random.default_rng(seed)
    size = np.array([6.0, 6.0, 3.0])
    areas = np.array([36.0, 36.0, 18.0, 18.0, 18.0, 18.0])
    face = rng.choice(6, n, p=areas / areas.sum())
    uv = rng.uniform(0.0, 1.0, (n, 2))
    pts = np.zeros((n, 3))
    axes = [(0, 1, 2, 0.0), (0, 1, 2, 1.0), (0, 2, 1, 0.0), (0, 2, 1, 1.0), (1, 2, 0, 0.0), (1, 2, 0, 1.0)]
    for f, (a, b, c, side) in enumerate(axes):
        m = face == f
        pts[m, a] = uv[m, 0] * size[a]
        pts[m, b] = uv[m, 1] * size[b]
        pts[m, c] = side * size[c]
    stripes = 0.5 + 0.5 * np.sin(pts @ np.array([3.1, 2.3, 4.7]))[:, None]
    colors = np.clip(0.25 + 0.6 * stripes * rng.uniform(0.3, 1.0, (1, 3)) + 0.1 * face[:, None] / 6, 0, 1)
    spacing = np.sqrt(areas.sum() / n)
    return rg.Gaussians.create(pts, np.full(n, 0.8 * spacing), colors, np.full(n, 0.9))


def cmd_render(args) -> int:
    if args.gaussians <= 0:
        return _fail("--gaussians must be positive")
    if args.width <= 0 or args.height <= 0:
        return _fail("--width and --height must be positive")
    try:
        os.makedirs(args.out, exist_ok=True)
        probe = os.path.join(args.out, ".rtguide_write_test")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        return _fail(f"cannot write to {args.out!r}: {e.strerror or e}")

    import jax
    import numpy as np

    import rtguide_jax as rg
    from rtguide_jax import io as rio

    g = _demo_map(args.gaussians, args.seed)
    intr = rg.Intrinsics.from_fov(args.width, args.height, 90.0)
    pose = rg.look_at([1.0, 1.2, 1.4], [6.0, 4.0, 1.0])
    out = rg.render.render(g, intr, pose)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    out = rg.render.render(g, intr, pose)
    jax.block_until_ready(out)
    elapsed = time.perf_counter() - t0
    path = os.path.join(args.out, "render.png")
    rio.save_render_png(path, np.asarray(out.color), np.asarray(out.depth), np.asarray(out.silhouette))
    summary = {
        "gaussians": args.gaussians,
        "width": args.width,
        "height": args.height,
        "render_ms": round(elapsed * 1e3, 3),
        "overflowed_tiles": int(out.overflowed_tiles),
        "png": path,
    }
    with open(os.path.join(args.out, "render.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(json.dumps(summary))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtguide", description="RT-GuIDE in JAX")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a demo map (Gaussians on the walls of a room) to a PNG")
    r.add_argument("--gaussians", type=int, default=50_000)
    r.add_argument("--width", type=int, default=320)
    r.add_argument("--height", type=int, default=240)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", default="out")
    r.set_defaults(func=cmd_render)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
