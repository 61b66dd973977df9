"""Table III (closed-loop exploration): every (scene, method, seed) cell, resumable, on local
worker processes or a Ray cluster.

    python experiments/table3.py                       # the grid GRIDS["table3"], 1 worker per 2 cores
    python experiments/table3.py --scenes room0:300 --methods rtguide frontier --seeds 0 1 2
    python experiments/table3.py --workers 2           # two cells at a time on this machine
    python experiments/table3.py --ray auto            # the cells as Ray tasks on a running cluster
    python experiments/table3.py --report-only         # the table from the finished cells only

Each cell is one run of ``common.run_one`` (A* bounded by expansions, never by wall time, so a
cell gives the same row on any machine), checkpointed every ``--checkpoint-every`` steps under
OUT/table3_runs/SCENE_METHOD_sSEED/checkpoint; a cell interrupted anywhere goes on from its
checkpoint when the command is run again, and a finished cell (its row.json, made by the same
commit of the code) is not run again.  With Ray, OUT must be a folder every node sees (a shared
file system) for the checkpoints to follow a cell to another node; rows come back to the driver.

Writes, under OUT (default experiments/results):
* table3_closed_loop{TAG}.json: the grid, the commit, every cell's row without its wall-time
  fields, the mean +- standard error over seeds per (scene, method), and RT-GuIDE's paired
  differences to each baseline (per scene and over all cells; same scene and seed = one pair).
  It depends on nothing but the code and the grid: two runs write the same file.
* table3_closed_loop{TAG}_timing.json: the machine, the date, each cell's wall-time fields.
* table3_closed_loop{TAG}.md: the table (mean +- s.e. per scene and method), the paired
  differences, the targets (recovery <= 10% of the steps, no collision), what is missing.
* table3_closed_loop{TAG}.png: bars with error bars, and the trajectories of every method on the
  first scene (first seed) side by side on its walkable floor.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
import multiprocessing

import numpy as np

from common import METHODS, TIMING_FIELDS, code_commit, machine_info, parse_settings, write_json  # beside this script

HERE = os.path.dirname(os.path.abspath(__file__))
PREFIX = "table3_closed_loop"

# The grids: (scene, budget in simulated s) x methods x seeds.  "table3": the mesh apartment at
# 800 s (about 5x its GT survey, as the paper sizes its budgets) and three procedural scenes at
# 300 s (two rooms and a multi-room apartment).  "tiny": a smoke grid (tests, a first look).
GRIDS = {
    "table3": dict(scenes=[("apartment", 800.0), ("room0", 300.0), ("room1", 300.0), ("apartment0", 300.0)],
                   methods=["rtguide", "frontier", "fisherrf", "ensemble", "gt"], seeds=[0, 1, 2]),
    "procedural": dict(scenes=[("room0", 300.0), ("room1", 300.0), ("apartment0", 300.0)],
                       methods=["rtguide", "frontier", "fisherrf", "ensemble", "gt"], seeds=[0, 1, 2]),
    "tiny": dict(scenes=[("box_room", 6.0)], methods=["rtguide", "frontier"], seeds=[0]),
    # The large procedural scenes (issue: the paper's outdoor sizes): a 500 m^2 plaza and a
    # 1500 m^2 warehouse at 900 s, RT-GuIDE with viewpoints on the known space's boundary against
    # Frontier; the coverage of 2000 samples every 10 steps, for the coverage-over-time plot of
    # experiments/scaling_scenes.py --closed-loop.  At 80 x 60 and a Gaussian per pixel (densify
    # stride 1): plaza0 RT-GuIDE at stride 2 covered 0.477 against 0.841 at stride 1 (60faa29).
    "large": dict(scenes=[("plaza0", 900.0), ("warehouse0", 900.0)], methods=["rtguide_boundary", "frontier"],
                  seeds=[0, 1, 2], primary="rtguide_boundary", coverage_every=10,
                  settings={"camera.height": 60, "camera.width": 80, "mapper.densify_stride": 1}),
}
JSON = dict(indent=1, sort_keys=True)  # how the rows and tables are written (diff-friendly)
PRIMARY = "rtguide"  # the method the paired differences are taken from (a grid may name another)
# The metrics of the table: (field, label, digits, better: +1 higher, -1 lower).
METRICS = [("psnr", "PSNR [dB]", 2, 1), ("ssim", "SSIM", 3, 1), ("lpips", "LPIPS", 3, -1),
           ("depth_rmse", "depth RMSE [m]", 3, -1), ("coverage", "coverage", 3, 1),
           ("collisions", "collisions", 1, -1), ("recovery_fraction", "recovery", 3, -1)]
RECOVERY_TARGET = 0.10  # no run spends more than this fraction of its steps in recovery


def cell_name(scene: str, method: str, seed: int) -> str:
    return f"{scene}_{method}_s{seed}"


def cells_of(grid: dict) -> list[dict]:
    """The cells in running order: scene by scene, each seed's methods together (a partial grid
    holds whole (scene, seed) blocks, the pairs of the paired differences)."""
    return [dict(scene=sc, budget=float(b), method=m, seed=int(s))
            for sc, b in grid["scenes"] for s in grid["seeds"] for m in grid["methods"]]


def run_cell(cell: dict, out: str, commit: str, checkpoint_every: int, cache_dir: str | None,
             settings: dict | None = None, coverage_every: int = 0) -> dict:
    """One cell, in whatever process it lands in (a local worker, a Ray worker): resumes from its
    checkpoint, writes its row.json, trajectory.csv and top-down plot, and returns the row."""
    if cache_dir:
        from rtguide_jax.cli import use_compile_cache

        use_compile_cache(cache_dir)
    from rtguide_jax import sim
    from common import method_config, run_one, save_run

    folder = os.path.join(out, "table3_runs", cell_name(cell["scene"], cell["method"], cell["seed"]))
    os.makedirs(folder, exist_ok=True)
    scene = sim.make_scene(cell["scene"])
    row, ex = run_one(scene, cell["scene"], cell["method"], budget=cell["budget"], seed=cell["seed"], folder=folder,
                      checkpoint_every=checkpoint_every, progress=sys.stderr.isatty(),
                      cfg=method_config(cell["method"], settings=settings), commit=commit,
                      coverage_every=coverage_every)
    row = json.loads(json.dumps(row, default=float))  # plain JSON types
    row.update(budget=cell["budget"], commit=commit, settings=settings or {}, coverage_every=coverage_every)
    save_run(folder, ex, row)
    write_json(os.path.join(folder, "row.json"), row, **JSON)
    return row


def finished_row(out: str, cell: dict, commit: str, any_commit: bool, settings: dict,
                 coverage_every: int = 0) -> dict | None:
    path = os.path.join(out, "table3_runs", cell_name(cell["scene"], cell["method"], cell["seed"]), "row.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        row = json.load(f)
    if (row.get("budget") != cell["budget"] or row.get("settings", {}) != settings
            or row.get("coverage_every", 0) != coverage_every
            or (not any_commit and row.get("commit") != commit)):
        return None
    return row


def run_cells(todo: list[dict], args, commit: str, settings: dict, coverage_every: int = 0) -> None:
    """The cells not yet finished, on local worker processes (spawned: JAX does not survive a fork)
    or as Ray tasks; each row is on disk as soon as its cell ends."""
    if not todo:
        return
    from rtguide_jax.cli import compile_cache_dir

    cache = None if args.no_compile_cache else (args.compile_cache or compile_cache_dir())
    call = (args.out, commit, args.checkpoint_every, cache, settings, coverage_every)
    if args.ray:
        import ray

        ray.init(address=None if args.ray == "local" else args.ray, include_dashboard=False,
                 runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([HERE, os.environ.get("PYTHONPATH", "")])}},
                 **({"num_cpus": args.workers} if args.ray == "local" else {}))
        task = ray.remote(num_cpus=1, max_retries=2)(run_cell)
        refs = {task.remote(c, *call): c for c in todo}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in done:
                ray.get(r)
                print(f"done: {cell_name(**{k: refs[r][k] for k in ('scene', 'method', 'seed')})}", flush=True)
        ray.shutdown()
        return
    if args.workers == 1:
        for c in todo:
            run_cell(c, *call)
        return
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_cell, c, *call): c for c in todo}
        for f in as_completed(futures):
            f.result()
            c = futures[f]
            print(f"done: {cell_name(c['scene'], c['method'], c['seed'])}", flush=True)


def mean_se(values) -> tuple[float, float, int]:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], np.float64)
    if len(v) == 0:
        return math.nan, math.nan, 0
    se = float(np.std(v, ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan
    return float(np.mean(v)), se, len(v)


def summarise(rows: list[dict], grid: dict) -> dict:
    """Per (scene, method): mean, standard error and n over seeds of each metric; RT-GuIDE's
    paired differences (primary - baseline on the same scene and seed) per scene and pooled."""
    summary, paired = {}, {}
    for sc, _ in grid["scenes"]:
        for m in grid["methods"]:
            rs = [r for r in rows if r["scene"] == sc and r["method"] == m]
            if rs:
                summary[f"{sc}/{m}"] = {k: dict(zip(("mean", "se", "n"), mean_se([r.get(k) for r in rs])))
                                        for k, *_ in METRICS}
    first = grid.get("primary", PRIMARY)
    primary = {(r["scene"], r["seed"]): r for r in rows if r["method"] == first}
    for m in grid["methods"]:
        if m == first:
            continue
        pairs = [(primary[(r["scene"], r["seed"])], r) for r in rows
                 if r["method"] == m and (r["scene"], r["seed"]) in primary]
        if not pairs:
            continue
        entry = {}
        for scope in [sc for sc, _ in grid["scenes"]] + ["all"]:
            ps = [(a, b) for a, b in pairs if scope in ("all", a["scene"])]
            if ps:
                entry[scope] = {k: dict(zip(("mean", "se", "n"), mean_se(
                    [a[k] - b[k] for a, b in ps if a.get(k) is not None and b.get(k) is not None])))
                    for k, *_ in METRICS}
        paired[m] = entry
    return dict(summary=summary, paired=paired)


def targets(rows: list[dict]) -> dict:
    """Recovery <= RECOVERY_TARGET, every room of the reachable floor visited and no collision on
    every cell: the cells that miss each."""
    return dict(recovery_over=[cell_name(r["scene"], r["method"], r["seed"]) for r in rows
                               if (r.get("recovery_fraction") or 0.0) > RECOVERY_TARGET],
                rooms_missed=[cell_name(r["scene"], r["method"], r["seed"]) for r in rows
                              if r.get("rooms_visited", 0) < r.get("rooms", 0)],
                collided=[cell_name(r["scene"], r["method"], r["seed"]) for r in rows if r.get("collisions", 0) > 0])


def add_rooms(rows: list[dict], out: str, settings: dict) -> None:
    """Each row's ``rooms`` and ``rooms_visited`` (``sim.floor.rooms_visited``), from its cell's
    trajectory.csv: the same for a row of any commit, and filled in for rows made before the
    explorer recorded them."""
    from rtguide_jax import sim
    from rtguide_jax.sim import floor
    from common import method_config

    scenes = {}
    for r in rows:
        folder = os.path.join(out, "table3_runs", cell_name(r["scene"], r["method"], r["seed"]))
        xy = trajectory(folder)
        if not len(xy):
            continue
        if r["scene"] not in scenes:
            scenes[r["scene"]] = sim.make_scene(r["scene"])
        scene = scenes[r["scene"]]
        v = floor.rooms_visited(scene, xy, method_config(r["method"], settings=settings).robot_radius)
        r.update(rooms=v["rooms"], rooms_visited=v["visited"])


def report(args, grid: dict, commit: str) -> None:
    cells = cells_of(grid)
    rows, missing = [], []
    for c in cells:
        r = finished_row(args.out, c, commit, args.any_commit, grid["settings"], grid.get("coverage_every", 0))
        (rows.append(r) if r is not None else missing.append(cell_name(c["scene"], c["method"], c["seed"])))
    commits = sorted({r["commit"] for r in rows})
    add_rooms(rows, args.out, grid["settings"])
    det = [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rows]
    stats = summarise(det, grid)
    base = os.path.join(args.out, f"{PREFIX}{args.tag}")
    write_json(base + ".json", dict(grid=grid, commits=commits, primary=grid.get("primary", PRIMARY), rows=det, missing=missing,
                                    targets=targets(det), **stats), **JSON)
    write_json(base + "_timing.json", dict(
        machine=machine_info(), date=datetime.date.today().isoformat(),
        rows=[{"cell": cell_name(r["scene"], r["method"], r["seed"]), **{k: r[k] for k in TIMING_FIELDS if k in r}}
              for r in rows]), **JSON)
    write_markdown(base + ".md", det, grid, stats, missing, commits)
    if rows:
        plot(base + ".png", det, grid, stats, args.out)
    with open(base + ".md") as f:
        print(f.read())


def _fmt(d: dict, digits: int) -> str:
    if not d or d["n"] == 0:
        return "-"
    se = "" if not np.isfinite(d["se"]) else f" ± {d['se']:.{digits}f}"
    return f"{d['mean']:.{digits}f}{se}"


def write_markdown(path, rows, grid, stats, missing, commits) -> None:
    budgets = ", ".join(f"{sc} {b:g} s" for sc, b in grid["scenes"])
    settings = ", ".join(f"{k} = {v}" for k, v in grid["settings"].items())
    lines = ["# Table III: closed-loop exploration\n",
             f"Commit {' + '.join(commits) or '-'}; budgets (simulated): {budgets}; seeds {grid['seeds']}; "
             "mean ± standard error over the seeds (n: cells). Every method at the explorer's defaults"
             + (f" but {settings}" if settings else " (160 x 120 images)")
             + "; the A* is bounded by expansions only. recovery: the fraction of steps turning in place for "
             "want of a plan (over the exploring steps); finished at: when a method said it had nothing left to "
             "do, per seed (its run ends there, its map as it was then, unless the settings say after_finish = "
             "refine); rooms visited: per seed, the rooms of the reachable floor (sim.floor.rooms) the robot "
             "entered.\n"]
    if len(commits) > 1:
        lines.append(f"**The rows come from {len(commits)} commits: not one table.**\n")
    head = "| scene | method | n | " + " | ".join(lab for _, lab, *_ in METRICS) + " | rooms visited | finished at [s] |"
    lines += [head, "|" + "---|" * (5 + len(METRICS))]
    for sc, _ in grid["scenes"]:
        for m in grid["methods"]:
            s = stats["summary"].get(f"{sc}/{m}")
            if s is None:
                continue
            fin = [r.get("finished_at_s") for r in rows if r["scene"] == sc and r["method"] == m]
            fin_s = ", ".join("-" if t is None else f"{t:.0f}" for t in fin)
            rooms = ", ".join(f"{r['rooms_visited']}/{r['rooms']}" if "rooms" in r else "-"
                              for r in rows if r["scene"] == sc and r["method"] == m)
            n = max(v["n"] for v in s.values())
            lines.append(f"| {sc} | {m} | {n} | " + " | ".join(_fmt(s[k], d) for k, _, d, _ in METRICS)
                         + f" | {rooms} | {fin_s} |")
    if stats["paired"]:
        lines += ["", f"## Paired differences: {grid.get('primary', PRIMARY)} minus each baseline (same scene and seed)\n",
                  "| baseline | scope | n | " + " | ".join(lab for _, lab, *_ in METRICS) + " |",
                  "|" + "---|" * (3 + len(METRICS))]
        for m, entry in stats["paired"].items():
            for scope, d in entry.items():
                n = max(v["n"] for v in d.values())
                lines.append(f"| {m} | {scope} | {n} | " + " | ".join(_fmt(d[k], dg) for k, _, dg, _ in METRICS) + " |")
    t = targets(rows)
    lines += ["", "## Targets\n",
              f"- recovery <= {RECOVERY_TARGET:.0%} of the steps: missed by "
              + (", ".join(t["recovery_over"]) or "no cell"),
              "- every room of the reachable floor visited (sim.floor.rooms, the robot's logged positions): missed by "
              + (", ".join(t["rooms_missed"]) or "no cell"),
              "- no collision: missed by " + (", ".join(t["collided"]) or "no cell")]
    if missing:
        lines += ["", f"Cells not yet run ({len(missing)} of {len(missing) + len(rows)}): " + ", ".join(missing)]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def trajectory(folder: str, columns=("x", "y")) -> np.ndarray:
    """(T, len(columns)) of a cell's trajectory.csv (no rows without the file)."""
    path = os.path.join(folder, "trajectory.csv")
    if not os.path.exists(path):
        return np.zeros((0, len(columns)))
    rows = np.atleast_1d(np.genfromtxt(path, delimiter=",", names=True, usecols=columns))
    return np.stack([rows[c] for c in columns], axis=1).reshape(-1, len(columns))


def plot(path, rows, grid, stats, out) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rtguide_jax import sim
    from rtguide_jax.sim import floor

    methods = [m for m in grid["methods"] if any(r["method"] == m for r in rows)]
    scenes = [sc for sc, _ in grid["scenes"] if any(r["scene"] == sc for r in rows)]
    fig = plt.figure(figsize=(4 * max(3, len(methods)), 7.5))
    top = fig.subfigures(2, 1, height_ratios=[1, 1.2])
    axes = top[0].subplots(1, 3)
    width = 0.8 / max(1, len(methods))
    for ax, (key, label) in zip(axes, [("psnr", "PSNR [dB]"), ("coverage", "coverage"), ("depth_rmse", "depth RMSE [m]")]):
        for i, m in enumerate(methods):
            s = [stats["summary"].get(f"{sc}/{m}", {}).get(key, {"mean": np.nan, "se": np.nan}) for sc in scenes]
            ax.bar(np.arange(len(scenes)) + i * width, [v["mean"] for v in s], width=width, label=m,
                   yerr=[0 if not np.isfinite(v["se"]) else v["se"] for v in s], capsize=2)
        ax.set_xticks(np.arange(len(scenes)) + 0.4 - width / 2, scenes, fontsize=8)
        ax.set_title(label + " (mean ± s.e. over seeds)", fontsize=9)
    axes[0].legend(fontsize=7)
    scene_name, seed = scenes[0], grid["seeds"][0]
    scene = sim.make_scene(scene_name)
    lo, res, walk = floor.walkable_grid(scene, 0.2)
    tax = top[1].subplots(1, len(methods), squeeze=False)[0]
    for ax, m in zip(tax, methods):
        ax.imshow(walk.T, origin="lower", cmap="Greys", alpha=0.35,
                  extent=(lo[0], lo[0] + res * walk.shape[0], lo[1], lo[1] + res * walk.shape[1]))
        xy = trajectory(os.path.join(out, "table3_runs", cell_name(scene_name, m, seed)))
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], "r-", lw=0.8)
            ax.plot(*xy[0], "go", ms=4)
        r = next((r for r in rows if r["scene"] == scene_name and r["method"] == m and r["seed"] == seed), None)
        ax.set_title(f"{m}" + ("" if r is None else f": {r['psnr']:.1f} dB, cov {r['coverage']:.2f}"), fontsize=9)
        ax.set_aspect("equal")
        ax.set_xticks([]), ax.set_yticks([])
    top[1].suptitle(f"trajectories on {scene_name}, seed {seed} (grey: the walkable floor)", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_scenes(items) -> list[tuple[str, float]]:
    out = []
    for item in items:
        name, _, budget = item.partition(":")
        try:
            b = float(budget) if budget else 300.0
        except ValueError:
            raise SystemExit(f"--scenes {item}: the budget after ':' must be a number of simulated seconds")
        if not (b > 0 and math.isfinite(b)):
            raise SystemExit(f"--scenes {item}: the budget must be a positive finite number of seconds")
        out.append((name, b))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="table3", choices=list(GRIDS), help="the grid of cells (default: table3)")
    ap.add_argument("--scenes", nargs="+", metavar="SCENE[:BUDGET]", help="instead of the grid's (budget default 300)")
    ap.add_argument("--methods", nargs="+", choices=list(METHODS), help="instead of the grid's")
    ap.add_argument("--seeds", nargs="+", type=int, help="instead of the grid's")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) // 2),
                    help="cells run at once (local processes, or Ray CPUs with --ray local); default: a cell per 2 cores")
    ap.add_argument("--ray", default=None, metavar="ADDRESS",
                    help="run the cells as Ray tasks: 'auto' (a running cluster), an address, or 'local' (a new local instance)")
    ap.add_argument("--set", nargs="+", default=[], metavar="PATH=VALUE", dest="settings",
                    help="settings of every method's ExploreConfig (dotted paths, JSON values), e.g. camera.width=80 "
                         "camera.height=60, over the grid's own (the grid 'large' has 80 x 60 and densify stride 1); "
                         "recorded in the table")
    ap.add_argument("--checkpoint-every", type=int, default=10, metavar="STEPS")
    ap.add_argument("--coverage-every", type=int, default=None, metavar="STEPS",
                    help="record the coverage of 2000 samples every STEPS steps in each row (coverage_over_time); "
                         "default: the grid's (0: off)")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--report-only", action="store_true", help="run nothing; the table from the finished cells")
    ap.add_argument("--any-commit", action="store_true",
                    help="take finished cells made by another commit of the code too (the table says which)")
    ap.add_argument("--compile-cache", default=None, metavar="DIR",
                    help="JAX's persistent compilation cache for the workers (default: the CLI's, "
                         "$RTGUIDE_CACHE_DIR or ~/.cache/rtguide_jax/jax)")
    ap.add_argument("--no-compile-cache", action="store_true")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error("--workers must be at least 1")
    grid = dict(GRIDS[args.grid])
    if args.scenes:
        grid["scenes"] = parse_scenes(args.scenes)
    if args.methods:
        grid["methods"] = list(args.methods)
    if args.seeds:
        grid["seeds"] = sorted(set(args.seeds))
    grid["scenes"] = [(sc, float(b)) for sc, b in grid["scenes"]]
    if args.coverage_every is not None:
        if args.coverage_every < 0:
            ap.error("--coverage-every must be >= 0")
        grid["coverage_every"] = args.coverage_every
    try:
        grid["settings"] = dict(sorted({**grid.get("settings", {}), **parse_settings(args.settings)}.items()))
        from common import method_config

        method_config(grid["methods"][0], settings=grid["settings"])  # an unknown setting is an error here
    except ValueError as e:
        ap.error(f"--set: {e}")
    from rtguide_jax import sim  # the scene names are checked before anything runs

    known = ["box_room", *sim.SCENES, "apartment"]
    bad = [sc for sc, _ in grid["scenes"] if sc not in known]
    if bad:
        ap.error(f"unknown scene(s) {', '.join(bad)}; built-in scenes: {', '.join(known)}")
    os.makedirs(args.out, exist_ok=True)
    commit = code_commit(__file__, length=12)  # the cells record it; a changed library marks it +dirty
    if not args.report_only:
        every = grid.get("coverage_every", 0)
        todo = [c for c in cells_of(grid)
                if finished_row(args.out, c, commit, args.any_commit, grid["settings"], every) is None]
        print(f"{len(todo)} of {len(cells_of(grid))} cells to run (commit {commit})", flush=True)
        run_cells(todo, args, commit, grid["settings"], every)
    report(args, grid, commit)


if __name__ == "__main__":
    main()
