"""Command line: ``rtguide``.

Drivers own loops, seeds, files and progress output; the library prints nothing.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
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
    err = _writable(args.out)
    if err:
        return _fail(err)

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
    if err := _make_folder(args.out):
        return _fail(err)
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


def _writable(folder: str):
    """Why ``folder`` cannot be written (or made), or None; creates nothing."""
    path = os.path.abspath(folder)
    while not os.path.exists(path):  # the nearest existing ancestor decides whether it can be made
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    if not os.path.isdir(path):
        return f"cannot write to {folder!r}: {path!r} is not a folder"
    if not os.access(path, os.W_OK | os.X_OK):
        return f"cannot write to {folder!r}: permission denied"
    return None


def _make_folder(folder: str) -> str | None:
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        return f"cannot write to {folder!r}: {e.strerror or e}"
    return None


def _load_scene(args):
    from rtguide_jax import sim

    if args.scene_file:
        if not os.path.isfile(args.scene_file):
            raise ValueError(f"scene file not found: {args.scene_file}")
        try:
            return sim.load_scene_file(args.scene_file)
        except ImportError as e:
            raise ValueError(str(e)) from e
        except Exception as e:  # noqa: BLE001 - Panda3D's loader raises several kinds
            raise ValueError(f"cannot read scene file {args.scene_file}: {e}") from e
    try:
        return sim.make_scene(args.scene)
    except KeyError as e:
        raise ValueError(e.args[0]) from e
    except ImportError as e:
        raise ValueError(str(e)) from e


def _explore_config(args):
    """The run's ExploreConfig from the flags (explore.config.FLAGS and --shard)."""
    from rtguide_jax.explore import config

    return config.replace(config.from_flags(args), "shard", bool(args.shard))


def _resume_error(arrays, meta, cfg, seed) -> str | None:
    """Why the checkpoint (arrays, meta) cannot be resumed with ``cfg`` and ``seed`` (None if it can)."""
    from rtguide_jax.explore import checkpoint, config

    if "config" not in meta:
        return "cannot resume: not a checkpoint of an exploration run (it saves no settings)"
    try:
        _, meta_v2 = checkpoint.migrate({}, meta)
    except ValueError as e:
        return f"cannot resume: {e}"
    if meta_v2.get("seed") != seed:
        return f"checkpoint was made with --seed {meta_v2.get('seed')}, not {seed}"
    saved = config.flatten(meta_v2["config"])
    ours = config.flatten(config.to_dict(cfg))
    diff = config.differences(meta_v2["config"], cfg)
    if diff:
        return "checkpoint was made with " + ", ".join(
            f"{config.flag_of(p)} {saved.get(p)} (not {ours.get(p)})" for p in diff)
    try:
        checkpoint.check(arrays, meta)
    except ValueError as e:
        return f"cannot resume: {e}"
    return None


def _start_sinks(args):
    """The live view and the rerun recording the flags ask for."""
    sinks = []
    try:
        if args.viz:
            from rtguide_jax.viz import ViserView

            view = ViserView(args.viz_host, args.viz_port)
            sinks.append(view)
            print(f"rtguide: live view at http://{view.host}:{view.port}", file=sys.stderr)
        if args.rerun:
            from rtguide_jax.viz import RerunRecorder

            sinks.append(RerunRecorder(args.rerun))
    except (ImportError, OSError):
        for sink in sinks:
            sink.close()
        raise
    return sinks


def cmd_explore(args) -> int:
    clock = CompileClock()
    try:
        return _explore(args, clock)
    finally:
        clock.close()


def _explore(args, clock) -> int:
    if args.budget is not None and not (math.isfinite(args.budget) and args.budget > 0):
        return _fail("--budget must be a finite, positive number of simulated seconds")
    if args.devices < 1:
        return _fail(f"--devices must be >= 1, got {args.devices}")
    try:
        cfg = _explore_config(args)
    except ValueError as e:
        return _fail(str(e))
    out = args.resume or args.out
    ckpt_dir = os.path.join(out, "checkpoint")
    scene_name = args.scene_file or args.scene
    if args.resume and not os.path.exists(os.path.join(ckpt_dir, "state.json")):
        return _fail(f"no checkpoint to resume in {args.resume!r}")
    if err := _writable(out):
        return _fail(err)
    if args.rerun and (err := _writable(os.path.dirname(os.path.abspath(args.rerun)))):
        return _fail(err)
    from rtguide_jax import io as rio

    meta = None
    if args.resume:
        try:
            arrays, meta = rio.load_checkpoint(ckpt_dir)
        except (OSError, ValueError) as e:
            return _fail(f"cannot resume from {args.resume!r}: {e}")
        if err := _resume_error(arrays, meta, cfg, args.seed):
            return _fail(err)
        if meta.get("scene", scene_name) != scene_name:
            return _fail(f"checkpoint was made on scene {meta['scene']!r}, not {scene_name!r}")
    from rtguide_jax import parallel

    if args.devices > 1:  # before the scene's first array
        from rtguide_jax.explore import config

        cfg = config.replace(cfg, "mapper.devices", parallel.split_cpu(args.devices))
    try:
        scene = _load_scene(args)
    except ValueError as e:
        return _fail(str(e))
    from rtguide_jax import explore, report

    explorer = explore.Explorer(scene, cfg, seed=args.seed)
    budget = args.budget if args.budget is not None else DEFAULT_BUDGET
    if meta is not None:
        explorer.load_state_dict(arrays, meta)
        budget = meta.get("budget", budget) if args.budget is None else budget
    for folder in [out] + ([os.path.dirname(os.path.abspath(args.rerun))] if args.rerun else []):
        if err := _make_folder(folder):  # every input checked: the run starts writing here
            return _fail(err)
    try:
        sinks = _start_sinks(args)
    except (ImportError, OSError) as e:
        return _fail(str(e))
    t0 = time.perf_counter()
    _run_with_progress(explorer, budget, sinks, ckpt_dir, {"budget": budget, "scene": scene_name},
                       quiet=args.quiet)
    result = report.write_run(out, explorer, wall_time_s=time.perf_counter() - t0,
                              extra={"compile": clock.summary()})
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in result.items()}))
    print(_summary(result, out), file=sys.stderr)
    return 0


def _run_with_progress(explorer, budget, sinks, ckpt_dir, run_meta, *, quiet):
    """Runs the explorer to ``budget`` with a progress bar, the sinks and a checkpoint (with
    ``run_meta``) after each step."""
    from tqdm import tqdm

    from rtguide_jax import io as rio

    bar = tqdm(total=round(budget, 1), unit="sim s", desc="explore", disable=quiet)
    bar.update(round(min(explorer.sim_time, budget), 1))

    def progress(row):
        bar.update(round(min(row["sim_time_s"], budget) - bar.n, 1))
        cov = explorer.coverage(n=2000)["coverage"] if row["step"] % 5 == 0 else None
        if cov is not None:
            row["coverage"] = cov
        bar.set_postfix(step=row["step"], gaussians=row["n_gaussians"], collisions=row["collisions"],
                        **({"coverage": f"{cov:.2f}"} if cov is not None else {}))
        for sink in sinks:
            sink.update(explorer)

    def checkpoint(explorer):
        arrays, meta = explorer.state_dict()
        rio.save_checkpoint(ckpt_dir, arrays, {**meta, **run_meta})

    try:
        explorer.run(budget, callback=progress, checkpoint=checkpoint)
    finally:
        bar.close()
        for sink in sinks:
            sink.close()


def _summary(result: dict, out: str) -> str:
    """The run in a few lines for a person (the JSON line above is for scripts)."""
    return (f"rtguide: explored {result.get('scene')} for {result['sim_time_s']:.0f} simulated s in "
            f"{result['wall_time_s']:.0f} s of wall time ({result['steps']} steps, {result['n_gaussians']} Gaussians)\n"
            f"  PSNR {result['psnr']:.2f} dB, SSIM {result['ssim']:.3f}, depth RMSE {result['depth_rmse']:.3f} m, "
            f"coverage {result['coverage']:.3f}, collisions {result['collisions']}\n"
            f"  map, trajectory, metrics and plots in {out}/ (map.ply opens in 3DGS viewers)")


def cmd_evaluate(args) -> int:
    path = os.path.join(args.dir, "map.ply")
    if not os.path.isfile(path):
        return _fail(f"no map.ply in {args.dir!r}")
    try:
        with open(os.path.join(args.dir, "metrics.json")) as f:
            saved = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        return _fail(f"cannot read {args.dir}/metrics.json: {e}")
    from rtguide_jax import io as rio
    from rtguide_jax import report

    args.scene, args.scene_file = saved.get("scene", "apartment0"), saved.get("scene_file")
    try:
        ev = report.saved_evaluation_settings(saved)
    except (TypeError, ValueError, OverflowError) as e:
        return _fail(f"{args.dir}/metrics.json: {e}")
    try:
        scene = _load_scene(args)
        g = rio.read_ply(path)
    except ValueError as e:
        return _fail(str(e))
    path_xy, traj = None, os.path.join(args.dir, "trajectory.csv")
    if os.path.isfile(traj):  # the misses by distance to the path, and their plot
        with open(traj, newline="") as f:
            path_xy = [(float(r["x"]), float(r["y"])) for r in csv.DictReader(f)]
    result = report.evaluate_map(g, scene, seed=saved.get("seed", 0), n_views=ev["test_views"], width=ev["width"],
                                 height=ev["height"], hfov=ev["hfov"], coverage_samples=ev["coverage_samples"],
                                 accuracy_samples=ev["accuracy_samples"], lpips=ev["lpips"], path_xy=path_xy,
                                 misses_png=os.path.join(args.dir, "misses.png") if path_xy else None)
    result["evaluation_settings"] = ev
    with open(os.path.join(args.dir, "evaluation.json"), "w") as f:
        json.dump(result, f, indent=2)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in result.items() if k != "misses"}))
    if "misses" in result:  # where the coverage is lost, in one line (the rows are in evaluation.json)
        far = sum(r["share_of_misses"] for r in result["misses"]["by_path_distance"] if r["from_m"] >= 3.0)
        sparse = result["misses"]["by_gap"][0]["share_of_misses"]
        print(f"missed surface samples: {result['misses']['missed']} of {result['misses']['samples']}; "
              f"{far:.0%} of them >= 3 m from the robot's path, {sparse:.0%} within 10 cm of a Gaussian "
              f"(mapped too sparsely); plot: {os.path.join(args.dir, 'misses.png')}")
    return 0


def _floats(text: str, n: int, name: str):
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(map(math.isfinite, vals)):
        raise ValueError(f"{name} must be {n} comma-separated numbers, got {text!r}")
    return vals


def cmd_plan(args) -> int:
    """Plans in a saved map (any 3DGS PLY of the layout in docs/conventions.md): primitive A* to a goal."""
    try:
        start = _floats(args.start, 3, "--start")
        goal = _floats(args.goal, 2, "--goal")
    except ValueError as e:
        return _fail(str(e))
    if not args.robot_radius > 0:
        return _fail("--robot-radius must be positive")
    from rtguide_jax.explore import config

    if err := config.flag_error("--check-column", args.check_column):  # as rtguide explore checks it
        return _fail(err)
    if not os.path.isfile(args.map):
        return _fail(f"map file not found: {args.map}")
    if args.out:
        err = _writable(args.out)
        if err:
            return _fail(err)
    import numpy as np

    from rtguide_jax import io as rio
    from rtguide_jax.plan import collision, search

    try:
        g = rio.read_ply(args.map)
    except ValueError as e:
        return _fail(str(e))
    cfg = search.PlannerConfig(robot_radius=args.robot_radius, time_limit=args.time_limit,
                               max_expansions=args.max_expansions, goal_radius=args.goal_radius,
                               check_column=float(args.check_column))
    t0 = time.perf_counter()
    # A column is checked on a slab index at the check heights (plan.collision); a ball on the 3-D grid.
    idx = collision.CollisionIndex.build(g, cfg.robot_radius, cfg.radius_scale, ground_band=args.ground_band,
                                         heights=cfg.check_heights if cfg.check_column else None,
                                         column=cfg.check_column, footprint=cfg.footprint_reach)
    build_s = time.perf_counter() - t0
    res = search.plan(np.asarray(start), np.asarray(goal), idx.check, None, cfg)
    reached = res.chosen is not None and float(np.linalg.norm(res.chosen.states[-1][:2] - goal)) <= cfg.goal_radius
    out = {"status": res.status, "reached_goal": bool(reached), "gaussians": int(np.asarray(g.num_active())),
           "index_build_s": build_s, "plan_s": res.time_s, "expansions": res.expansions,
           "cost": None if res.chosen is None else res.chosen.cost,
           "controls": [] if res.chosen is None else np.asarray(res.chosen.controls).round(4).tolist(),
           "states": [] if res.chosen is None else np.asarray(res.chosen.states).round(4).tolist()}
    if args.out:
        if err := _make_folder(args.out):
            return _fail(err)
        with open(os.path.join(args.out, "plan.json"), "w") as f:
            json.dump(out, f, indent=2)
        from rtguide_jax import report

        report.plot_plan(os.path.join(args.out, "plan.png"), g, res, start, goal, ground_band=args.ground_band)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items() if k != "states"}))
    return 0 if reached else 1


# `rtguide explore` with no arguments (the quick start: a few minutes on a 2-core CPU): a two-room
# apartment for 30 simulated seconds.  The longer run: --scene apartment0 --budget 300.
QUICKSTART_SCENE = "apartment3"
DEFAULT_BUDGET = 30.0


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (``rtguide: error: ...``, exit 2) instead of the usage block."""

    def error(self, message):
        self.exit(2, f"rtguide: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="rtguide", description="RT-GuIDE in JAX")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache (default: kept in "
                        "$XDG_CACHE_HOME/rtguide_jax/jax, or $RTGUIDE_CACHE_DIR)")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a demo map (Gaussians on the walls of a room) to a PNG")
    r.add_argument("--gaussians", type=int, default=50_000)
    r.add_argument("--width", type=int, default=320)
    r.add_argument("--height", type=int, default=240)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", default="out")
    r.set_defaults(func=cmd_render)
    e = sub.add_parser("explore", help="explore a scene with RT-GuIDE and write the map and its metrics")
    src = e.add_mutually_exclusive_group()
    src.add_argument("--scene", default=QUICKSTART_SCENE,
                     help=f"built-in scene (box_room, apartment0..4, room0..4, apartment; default {QUICKSTART_SCENE})")
    src.add_argument("--scene-file", default=None, help="a mesh file Panda3D loads (extra 'mesh')")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--budget", type=float, default=None, help=f"simulated seconds (default {DEFAULT_BUDGET:g})")
    from rtguide_jax.explore import config

    config.add_flags(e)
    e.add_argument("--out", default="out")
    e.add_argument("--resume", default=None, metavar="DIR", help="continue the interrupted run in DIR")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.add_argument("--shard", action="store_true", help="spread collision checks and utilities over all devices")
    e.add_argument("--devices", type=int, default=1, metavar="N",
                   help="devices the mapper composites its tiles over; on a CPU, split into N (default 1)")
    e.add_argument("--viz", action="store_true", help="serve a live viser view of the run (extra 'viz')")
    e.add_argument("--viz-host", default="127.0.0.1", help="address the live view binds to (default 127.0.0.1)")
    e.add_argument("--viz-port", type=int, default=8080)
    e.add_argument("--rerun", default=None, metavar="FILE", help="record the run to a rerun .rrd file (extra 'viz')")
    e.set_defaults(func=cmd_explore)
    pl = sub.add_parser("plan", help="plan a collision-free primitive path in a saved 3DGS map (PLY)")
    pl.add_argument("--map", required=True, help="a 3DGS PLY (e.g. DIR/map.ply of rtguide explore)")
    pl.add_argument("--start", required=True, help="x,y,theta (metres, radians)")
    pl.add_argument("--goal", required=True, help="x,y (metres)")
    pl.add_argument("--robot-radius", type=float, default=0.2)
    pl.add_argument("--goal-radius", type=float, default=0.4)
    pl.add_argument("--ground-band", type=float, default=0.1, help="Gaussians below this height are floor")
    pl.add_argument("--check-column", type=float, default=0.0, metavar="H",
                    help="check the robot as a vertical capsule from 0.3 m up by H metres (0: a ball at 0.3 m)")
    pl.add_argument("--max-expansions", type=int, default=20000)
    pl.add_argument("--time-limit", type=float, default=30.0, help="seconds of search")
    pl.add_argument("--out", default=None, help="folder for plan.json and plan.png")
    pl.set_defaults(func=cmd_plan)
    v = sub.add_parser("evaluate", help="recompute the metrics of a saved map (DIR/map.ply); with DIR/trajectory.csv, "
                                        "also where its coverage is lost (evaluation.json's misses, misses.png)")
    v.add_argument("dir")
    v.set_defaults(func=cmd_evaluate)
    return p


def compile_cache_dir() -> str:
    """Where the CLI keeps JAX's persistent compilation cache: $RTGUIDE_CACHE_DIR, else
    $XDG_CACHE_HOME/rtguide_jax/jax (default ~/.cache/rtguide_jax/jax)."""
    if os.environ.get("RTGUIDE_CACHE_DIR"):
        return os.environ["RTGUIDE_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "rtguide_jax", "jax")


def use_compile_cache(directory: str | None = None) -> None:
    """Turns on JAX's persistent compilation cache in ``directory`` (default :func:`compile_cache_dir`),
    so a second run skips most compilation."""
    import jax

    jax.config.update("jax_compilation_cache_dir", directory or compile_cache_dir())
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


class CompileClock:
    """Seconds this process spent in JAX's tracing, lowering and backend compilation (the last
    includes reading kernels from the persistent cache), and the cache's hits and misses, from
    ``jax.monitoring``'s events, in total and for the 12 functions that took longest
    (``by_function``: kernels compiled or read, seconds per phase); ``rtguide explore`` writes
    them to metrics.json as ``compile``."""

    EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
              "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
              "/jax/core/compile/backend_compile_duration": "backend_s"}
    COUNTS = {"/jax/compilation_cache/cache_hits": "cache_hits",
              "/jax/compilation_cache/cache_misses": "cache_misses"}

    def __init__(self):
        import jax

        self.totals = {**dict.fromkeys(self.EVENTS.values(), 0.0), **dict.fromkeys(self.COUNTS.values(), 0)}
        # Per function: backend compilations (or cache reads) and the seconds of each phase.
        self.by_function: dict[str, dict] = {}
        jax.monitoring.register_event_duration_secs_listener(self._duration)
        jax.monitoring.register_event_listener(self._event)

    def _duration(self, event, duration, **kwargs):
        key = self.EVENTS.get(event)
        if key is None:
            return
        self.totals[key] += float(duration)
        name = kwargs.get("fun_name", "?")
        if name.startswith("jit(") and name.endswith(")"):  # lowering and compiling say jit(f), tracing f
            name = name[4:-1]
        entry = self.by_function.setdefault(name, {"kernels": 0, **dict.fromkeys(self.EVENTS.values(), 0.0)})
        entry[key] += float(duration)
        entry["kernels"] += key == "backend_s"

    def _event(self, event, **kwargs):
        if event in self.COUNTS:
            self.totals[self.COUNTS[event]] += 1

    def close(self) -> None:
        import jax

        jax.monitoring.unregister_event_duration_listener(self._duration)
        jax.monitoring.unregister_event_listener(self._event)

    def summary(self) -> dict:
        out = {k: round(v, 3) if isinstance(v, float) else v for k, v in self.totals.items()}
        out["total_s"] = round(self.totals["trace_s"] + self.totals["lower_s"] + self.totals["backend_s"], 3)
        def total(e):
            return sum(e[k] for k in self.EVENTS.values())

        top = sorted(self.by_function.items(), key=lambda kv: -total(kv[1]))[:12]
        out["by_function"] = {name: {k: round(v, 3) if isinstance(v, float) else v for k, v in e.items()}
                              for name, e in top}
        return out


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: usage errors exit 2 with its one-line message
        return int(e.code or 0)
    if not args.no_compile_cache:
        use_compile_cache()
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("rtguide: interrupted (resume with --resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
