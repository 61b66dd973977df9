"""Helpers shared by the experiment scripts: wall-time medians, the machine record, pooled rows.

Import it from a script in this folder (``from common import median_time``); Python puts the
script's own folder on ``sys.path``.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import shutil
import subprocess
import tempfile
import time

import jax
import numpy as np


def run_times(fn, reps: int, warmup: int = 1) -> np.ndarray:
    """Seconds of each of ``reps`` calls of ``fn`` (its result blocked on), after ``warmup``
    untimed calls (the first compiles)."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return np.asarray(ts)


def median_time(fn, reps: int, warmup: int = 1) -> float:
    """The median of :func:`run_times`."""
    return float(np.median(run_times(fn, reps, warmup)))


def machine_info() -> dict:
    """What the figures of a result file were measured on."""
    return {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
            "backend": jax.default_backend()}


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository's root


def code_commit(*scripts: str, length: int | None = None) -> str:
    """HEAD's abbreviated hash (``length`` digits; git's default when None), with "+dirty" where
    the package, this module or one of ``scripts`` differ from it; git asked from the
    repository's root, so the paths match wherever the script runs from; "unknown" without git."""
    def git(*a):
        try:
            return subprocess.run(["git", *a], capture_output=True, text=True, timeout=10, cwd=ROOT).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    head = git("rev-parse", "--short" if length is None else f"--short={length}", "HEAD") or "unknown"
    paths = ["rtguide_jax", "experiments/common.py"] + [os.path.relpath(os.path.abspath(s), ROOT) for s in scripts]
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", *paths)
    return head + ("+dirty" if dirty else "")


def write_json(path: str, obj, **dump) -> None:
    """``obj`` as JSON (``json.dump``'s keyword arguments ``dump``) and a newline, written whole or
    not at all: a temp file beside ``path`` renamed over it."""
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, **dump)
        f.write("\n")
    os.replace(tmp, path)


def provenance(note: str, script: str) -> dict:
    """:func:`machine_info` with the devices, the date, the commit (:func:`code_commit` of
    ``script``), the load average and ``note``."""
    out = dict(machine_info(), devices=[str(d) for d in jax.devices()],
               date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
               commit=code_commit(script), load_average=list(os.getloadavg()))
    if note:
        out["note"] = note
    return out


def pool_rows(rows: list[dict], out: str, prefix: str, tags, settings: dict, keep, *,
              finished=lambda r: True, source_key: str | None = None) -> list[dict]:
    """``rows`` followed by the finished rows of ``out/PREFIX{tag}.json`` for each tag in order,
    the first row of a (scene, method) winning (``--merge TAG...`` of the drivers: runs made in
    parallel each write their own JSON, and one report takes them all).

    Raises SystemExit naming the tag and the keys when a JSON's settings differ from
    ``settings`` in any of ``keep``.  With ``source_key``, each pooled row records its tag there
    (the rows already in ``rows`` are left as they are)."""
    rows = list(rows)
    for tag in tags:
        with open(os.path.join(out, f"{prefix}{tag}.json")) as f:
            old = json.load(f)
        diff = [k for k in keep if old["settings"].get(k) != settings[k]]
        if diff:
            raise SystemExit(f"--merge {tag}: its settings differ in {', '.join(diff)}")
        for r in old["rows"]:
            if finished(r) and not any(q["scene"] == r["scene"] and q["method"] == r["method"] for q in rows):
                rows.append(dict(r, **{source_key: tag}) if source_key else r)
    return rows


# The closed-loop methods (Table III): settings (dotted paths of explore.ExploreConfig) over the
# defaults.  "rtguide" is the explorer's default; "rtguide_paper" the paper's choices where ours
# differ (the displacement rule, a fresh target at each replanning, straight guidance links,
# Omega / e^d with d in metres).
METHODS = {
    "rtguide": {},
    "rtguide_paper": {"uncertainty.rule": "displacement", "commitment.hysteresis": 0.0, "guidance.links": "straight",
                      "guidance.distance_scale": 1.0},
    # RT-GuIDE with viewpoints also on the known space's boundary (guidance.boundary_viewpoints):
    # in open space it keeps going outward (the large scenes).
    "rtguide_boundary": {"guidance.boundary_viewpoints": True},
    "frontier": {"policy": "frontier"},
    "fisherrf": {"policy": "fisherrf"},
    "ensemble": {"policy": "ensemble"},
    "gt": {"policy": "gt"},
}

# The fields of a closed-loop row that follow the machine (wall time); the others are the same on
# any machine for the same commit, scene, method, budget and seed.
TIMING_FIELDS = ("wall_time_s", "compute_per_step_s", "plan_per_step_s", "map_per_frame_s", "compute_per_sim_s",
                 "resumed")


def parse_settings(items) -> dict:
    """``--set PATH=VALUE ...`` as {path: value} in path order, each value read as JSON (else as
    text); raises ValueError for an item without a path or a value."""
    out = {}
    for item in items:
        path, eq, text = item.partition("=")
        if not eq or not path or not text:
            raise ValueError(f"{item!r} is not PATH=VALUE")
        try:
            out[path] = json.loads(text)
        except json.JSONDecodeError:
            out[path] = text
    return dict(sorted(out.items()))


def method_config(method: str, devices: int = 1, settings: dict | None = None):
    """The ExploreConfig of ``method`` (METHODS), with the mapper on ``devices`` devices and the
    dotted ``settings`` (e.g. {"camera.width": 80}) over it.  The A* is bounded by expansions only
    (no wall-time limit), so a run's path does not follow the machine."""
    from rtguide_jax import explore
    from rtguide_jax.explore import config

    cfg = config.replace(explore.ExploreConfig(), "planner.time_limit", math.inf)
    for path, value in {**METHODS[method], "mapper.devices": devices}.items():
        cfg = config.replace(cfg, path, value)
    return config.from_dict(settings or {}, base=cfg)  # dotted paths flatten to themselves


def run_one(scene, scene_name: str, method: str, *, budget: float, seed: int, folder: str, checkpoint_every: int = 0,
            devices: int = 1, cfg=None, progress: bool = True, commit: str | None = None, coverage_every: int = 0):
    """One run of ``method`` on ``scene`` to ``budget`` simulated seconds; returns its row and the
    explorer.

    With ``checkpoint_every`` > 0 the run is checkpointed every that many steps (the CLI's format:
    arrays and JSON, written atomically) under FOLDER/checkpoint, and a run interrupted there (a
    kill, a lost machine) goes on from its last checkpoint the next time it is asked for, if that
    was made with the same scene, method, configuration, budget and seed, and by the same ``commit``
    of the code where one is named (else it starts afresh, and says so).  The checkpoint goes once the row is made.  A resumed row's seconds per step are those
    of the machines it ran on (each step's wall time is kept in the history); its wall_time_s adds
    up the processes' times.

    ``coverage_every`` > 0: every that many steps the coverage of 2000 observable surface samples
    (``Explorer.coverage(2000)``) is recorded with the simulated time, kept in the checkpoints,
    and returned as the row's ``coverage_over_time`` [(t, coverage)].
    """
    from tqdm import tqdm

    from rtguide_jax import explore, io as rio
    from rtguide_jax.explore import config

    cfg = cfg or method_config(method, devices)
    ckpt = os.path.join(folder, "checkpoint")
    key = {"scene": scene_name, "method": method, "budget": budget, "seed": seed, "config": config.run_key(cfg),
           **({"commit": commit} if commit else {}), **({"coverage_every": coverage_every} if coverage_every else {})}
    over_time: list = []
    t0 = time.perf_counter()
    ex = explore.Explorer(scene, cfg, seed=seed)
    spent = 0.0
    if checkpoint_every > 0 and os.path.exists(os.path.join(ckpt, "state.json")):
        arrays, meta = rio.load_checkpoint(ckpt)
        if meta.get("closed_loop") == key:
            ex.load_state_dict(arrays, meta)
            spent = float(meta["closed_loop_wall_s"])
            over_time = list(meta.get("coverage_over_time", []))
            print(f"{scene_name} {method} seed {seed}: resumed at step {ex.step_count} ({ex.sim_time:.0f} sim s) "
                  f"from {ckpt}", flush=True)
        else:
            print(f"{scene_name} {method} seed {seed}: the checkpoint in {ckpt} was made with other settings "
                  "or code; starting afresh", flush=True)

    def save(ex):
        if checkpoint_every > 0 and ex.step_count % checkpoint_every == 0 and ex.sim_time < budget:
            arrays, meta = ex.state_dict()
            meta.update(closed_loop=key, closed_loop_wall_s=spent + time.perf_counter() - t0,
                        coverage_over_time=over_time)
            rio.save_checkpoint(ckpt, arrays, meta)

    with tqdm(total=budget, initial=min(ex.sim_time, budget), desc=f"{scene_name} {method} s{seed}", unit="sim s",
              disable=not progress,
              bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]{postfix}") as bar:
        def step_done(row, bar=bar):
            if coverage_every > 0 and row["step"] % coverage_every == 0:
                over_time.append([row["sim_time_s"], float(ex.coverage(2000)["coverage"])])
            bar.update(min(row["sim_time_s"], budget) - bar.n)
            bar.set_postfix(step=row["step"], gaussians=row["n_gaussians"], s_per_step=f"{row['wall_s']:.1f}")
        ex.run(budget, callback=step_done, checkpoint=save)
    res, _ = ex.evaluate()
    hist = ex.history
    res.update(scene=scene_name, method=method, seed=seed, wall_time_s=spent + time.perf_counter() - t0,
               compute_per_step_s=float(np.median([h["wall_s"] for h in hist])),
               plan_per_step_s=float(np.median([h["plan_s"] for h in hist])),
               map_per_frame_s=float(np.sum([h["map_s"] for h in hist]) / max(1, np.sum([h["frames"] for h in hist]))),
               frames_per_step=float(np.mean([h["frames"] for h in hist])),
               # the iterations' pair buffer: median and largest over the steps
               pairs_median=float(np.median([h.get("max_pairs", 0) for h in hist])),
               pairs_max=int(np.max([h.get("max_pairs", 0) for h in hist])),
               # wall time of the whole loop per simulated second (1 or less: real time)
               compute_per_sim_s=float(np.sum([h["wall_s"] for h in hist]) / max(ex.sim_time, 1e-9)),
               contacts=ex.contacts, devices=cfg.mapper.devices)
    if coverage_every > 0:
        res["coverage_over_time"] = over_time
    if spent:
        res["resumed"] = True
    shutil.rmtree(ckpt, ignore_errors=True)
    return res, ex


def save_run(folder, ex, row) -> None:
    """A finished run's top-down plot, its row (metrics.json, with the scene and seed), path
    (trajectory.csv) and map (map.ply, git-ignored: ~10 MB), as ``rtguide explore`` writes them, so
    that ``rtguide evaluate FOLDER`` can recompute its metrics."""
    from rtguide_jax import report

    os.makedirs(folder, exist_ok=True)
    report.write_map_files(folder, ex, {**row, "seed": ex.seed, "scene_file": report.scene_file(ex.scene)})
