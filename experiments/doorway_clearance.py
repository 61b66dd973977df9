"""How wide a doorway is to the planner after mapping it from a given distance, at a given image
size: the explorer's map of one warehouse0 shop door (1.2 m), built from ``--frames`` frames at
a fixed pose facing the door from ``d`` metres in front of it (a fresh map for each d and image
size; besides, from afar and then from close by, and from one oblique pose), and across the door the width the planning map (``PlanningMap.collides``: r_robot plus
lambda_g times each Gaussian's radius, the explorer's settings) leaves free for the robot's
centre: on the wall's line, and as straight lanes through the wall's whole band (every
check point from ``BAND`` before the wall to ``BAND`` behind it free).  With it the radii of the
Gaussians at the door's edges.  The ground truth leaves the door's width minus the robot's
diameter (0.8 m at r_robot 0.2 m).

Whether the A* gets through what is left: from each map, searches from ``--starts`` poses on an
arc ``START_DISTANCE`` in front of the door (facing it) to a goal ``GOAL_BEHIND`` behind it,
against the planning map and, as the reference, against the ground truth's free space (same
robot radius), with the explorer's primitive lattice and closed set and with a finer one
(``FINE``); the explorer's expansion limit, no time limit.

For the large-scene runs' doorways: the planner's margin r_robot + 3 r closes a 1.2 m door
whenever the Gaussians at its edges are wider than (0.6 - r_robot) / 3 = 0.13 m.

    python experiments/doorway_clearance.py [--distances 1 2 3 4 5] [--sizes 80x60 80x60:1 160x120] [--frames 10] \
        [--far-near 5 1] [--near-frames 30] [--oblique 3.5 60] [--starts 5] [--set PATH=VALUE ...] [--tag _NAME]
    -> experiments/results/doorway_clearance_warehouse0{tag}.json, .png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os

import numpy as np

import common  # beside this script
from rtguide_jax import explore, sim
from rtguide_jax.plan import search

SCENE = "warehouse0"
WALL_Y = 24.0  # the shops' front wall of warehouse0 (size 50 x 30 m, shop_depth 6 m)
DOOR = (12.29, 13.49)  # a doorway of that wall (procedural.make_warehouse, seed 0)
BAND = 0.5  # metres each side of the wall a lane must be free
STEP = 0.025  # metres between check points across the door
START_DISTANCE = 2.5  # metres from the door's centre to the searches' starts
START_SPREAD = math.radians(60)  # the starts' arc: +- this from the wall's normal
GOAL_BEHIND = 1.5  # metres behind the wall: the searches' goal
# A finer lattice than the explorer's: 9 turn rates instead of 5, a closed set of 5 cm and 64
# headings instead of 20 cm and 16, and ten times the expansions.
FINE = {"n_omega": 9, "resolution": (0.05, 2 * math.pi / 64), "max_expansions": 12000}


def door_opening(scene) -> tuple[float, float]:
    """The doorway of the front wall around DOOR, from the scene's free space at the wall's
    line (a body of 1 mm: the wall's faces count as free at radius 0): (x0, x1)."""
    xs = np.arange(DOOR[0] - 0.5, DOOR[1] + 0.5, 0.005)
    free = np.asarray(scene.is_free(np.c_[xs, np.full_like(xs, WALL_Y)], 1e-3))
    return float(xs[free].min()), float(xs[free].max())


def widest_run(free: np.ndarray, step: float) -> float:
    """Metres of the longest run of True in ``free`` (points ``step`` apart; one point: 0)."""
    best = run = 0
    for f in free:
        run = run + 1 if f else 0
        best = max(best, run)
    return max(best - 1, 0) * step


def clearance(ex, door) -> dict:
    """The planning map's free width across ``door`` (x0, x1) and its edges' Gaussian radii."""
    pmap = ex.planning_map()
    xs = np.arange(door[0] - 0.3, door[1] + 0.3 + 1e-9, STEP)
    ys = np.arange(WALL_Y - BAND, WALL_Y + BAND + 1e-9, STEP)
    h = pmap.planner.check_heights[0]
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, h)].astype(np.float32)
    hit = np.asarray(pmap.collides(pts)).reshape(gx.shape)
    on_line = ~hit[:, int(np.argmin(np.abs(ys - WALL_Y)))]
    lanes = ~hit.any(axis=1)
    g = ex.mapper.gaussians
    m, r, a = np.asarray(g.means), np.asarray(g.radii), np.asarray(g.active) > 0.5
    edge = a & (np.abs(m[:, 1] - WALL_Y) < 0.3) & (m[:, 2] > ex.cfg.ground_band) & (m[:, 2] < 1.0) & (
        (np.abs(m[:, 0] - door[0]) < 0.4) | (np.abs(m[:, 0] - door[1]) < 0.4))
    q = np.quantile(r[edge], [0.5, 0.9]) if edge.any() else [math.nan, math.nan]
    return {"free_on_wall_line_m": widest_run(on_line, STEP), "free_lane_m": widest_run(lanes, STEP),
            "edge_gaussians": int(edge.sum()), "edge_radius_median_m": float(q[0]), "edge_radius_p90_m": float(q[1])}


def facing(door, distance, angle) -> np.ndarray:
    """Poses (..., 3) ``distance`` metres in front of the door's centre, ``angle`` radians off
    the wall's normal (arrays broadcast), each facing the centre."""
    cx = 0.5 * (door[0] + door[1])
    x, y = cx + distance * np.sin(angle), WALL_Y - distance * np.cos(angle)
    return np.stack(np.broadcast_arrays(x, y, np.arctan2(WALL_Y - y, cx - x)), -1).astype(np.float64)


def starts(door, n: int) -> np.ndarray:
    """``n`` poses on an arc START_DISTANCE in front of the door's centre, each facing it, spread
    over +- START_SPREAD from the wall's normal (one: straight in front)."""
    return facing(door, START_DISTANCE, np.linspace(-START_SPREAD, START_SPREAD, n) if n > 1 else np.zeros(1))


def lattices(planner) -> dict:
    return {"explorer": planner, "fine": dataclasses.replace(planner, **FINE)}


def passage(ex, scene, door, n_starts: int) -> dict:
    """A* from each start to the goal behind the door, per lattice, against the planning map and
    against the ground truth: the statuses, expansions and whether the path crosses the wall."""
    pmap = ex.planning_map()
    goal = np.array([0.5 * (door[0] + door[1]), WALL_Y + GOAL_BEHIND])
    r = pmap.planner.robot_radius
    worlds = {"map": pmap.collides, "ground_truth": lambda pts: ~np.asarray(scene.is_free(np.asarray(pts)[:, :2], r))}
    out = {}
    for name, planner in lattices(pmap.planner).items():
        planner = dataclasses.replace(planner, time_limit=math.inf)
        for world, collides in worlds.items():
            rows = []
            for s in starts(door, n_starts):
                res = search.plan(s, goal, collides, None, planner)
                crossed = res.chosen is not None and bool(np.any(res.chosen.states[:, 1] > WALL_Y + BAND))
                rows.append({"start": [float(v) for v in s], "status": res.status, "expansions": res.expansions,
                             "crossed": crossed and res.status == "ok"})
            out[f"{name}/{world}"] = rows
    return out


def measure(size: tuple[int, int, int], schedule, seed: int, n_starts: int, settings: dict | None = None) -> dict:
    """A fresh map of ``size`` (width, height, densify stride) built along ``schedule``,
    [(distance, frames, angle), ...] (the pose ``distance`` from the door's centre, ``angle``
    degrees off the wall's normal, facing the door's centre): the clearance after every frame, and the A*'s passage through the
    door on the final map (``n_starts`` starts; 0: none).  ``settings``: dotted settings over
    the explorer's (``--set``)."""
    w, h, stride = size
    cfg = common.method_config("rtguide_boundary", settings={**(settings or {}), "camera.width": w, "camera.height": h,
                                                             "mapper.densify_stride": stride})
    scene = sim.make_scene(SCENE)
    door = door_opening(scene)
    ex = explore.Explorer(scene, cfg, seed=seed)
    rows = []
    for d, frames, angle in schedule:
        ex.state = facing(door, d, math.radians(angle))
        for _ in range(frames):
            ex.observe()
            rows.append(dict(frame=len(rows) + 1, distance_m=d, **clearance(ex, door)))
    return {"width": w, "height": h, "densify_stride": stride, "distance_m": schedule[0][0], "schedule": [list(s) for s in schedule],
            "door": list(door), "frames": rows, "passage": passage(ex, scene, door, n_starts) if n_starts else {}}


def crossings(run, which: str) -> int:
    """How many of a run's searches (``which``: "lattice/world") crossed the door."""
    return sum(r["crossed"] for r in run["passage"].get(which, []))


def key(run) -> tuple[int, int, int]:
    return run["width"], run["height"], run["densify_stride"]


def label(size) -> str:
    return f"{size[0]}x{size[1]}, stride {size[2]}"


def parse_size(text: str) -> tuple[int, int, int]:
    """"WxH" (the explorer's densify stride) or "WxH:S" -> (W, H, S)."""
    dims, _, stride = text.lower().partition(":")
    w, h = (int(v) for v in dims.split("x"))
    return w, h, int(stride) if stride else common.method_config("rtguide_boundary").mapper.densify_stride


def plot(path, runs, robot_radius):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_passage = any(r["passage"] for r in runs)
    fig, ax = plt.subplots(1, 4 if with_passage else 3, figsize=(21 if with_passage else 16, 4))
    single = [r for r in runs if len(r["schedule"]) == 1 and r["schedule"][0][2] == 0]
    for size in sorted({key(r) for r in single}):
        rs = sorted((r for r in single if key(r) == size), key=lambda r: r["distance_m"])
        d = [r["distance_m"] for r in rs]
        lab = label(size)
        ax[0].plot(d, [r["frames"][-1]["free_lane_m"] for r in rs], "o-", label=f"{lab}: free lane")
        ax[0].plot(d, [r["frames"][-1]["free_on_wall_line_m"] for r in rs], "x--", label=f"{lab}: free on the wall's line")
        ax[1].plot(d, [r["frames"][-1]["edge_radius_median_m"] for r in rs], "o-", label=f"{lab}: median")
        ax[1].plot(d, [r["frames"][-1]["edge_radius_p90_m"] for r in rs], "x--", label=f"{lab}: 90%")
    door = runs[0]["door"]
    ax[0].axhline(door[1] - door[0] - 2 * robot_radius, color="k", lw=0.8, label="ground truth")
    ax[0].set_xlabel("distance of the views from the door [m]"); ax[0].set_ylabel("width free for the robot's centre [m]")
    ax[0].legend(fontsize=7); ax[0].grid(alpha=0.3)
    ax[1].axhline((0.5 * (door[1] - door[0]) - robot_radius) / 3, color="k", lw=0.8,
                  label="(half door - r_robot) / lambda_g")
    ax[1].set_xlabel("distance of the views from the door [m]"); ax[1].set_ylabel("radius of the door edges' Gaussians [m]")
    ax[1].legend(fontsize=7); ax[1].grid(alpha=0.3)
    for r in runs:
        if len(r["schedule"]) > 1 or r["schedule"][0][2] != 0:
            f = r["frames"]
            ax[2].plot([x["frame"] for x in f], [x["free_lane_m"] for x in f], "o-", ms=3,
                       label=f"{label(key(r))}: " + ", then ".join(f"{n} at {d:g} m, {a:g} deg" for d, n, a in r["schedule"]))
    ax[2].axhline(door[1] - door[0] - 2 * robot_radius, color="k", lw=0.8, label="ground truth")
    ax[2].set_xlabel("frame"); ax[2].set_ylabel("free lane [m]"); ax[2].legend(fontsize=7); ax[2].grid(alpha=0.3)
    ax[2].set_title("seen from afar first, then from close by; seen obliquely", fontsize=8)
    if with_passage:
        names = [f"{label(key(r))}\n" + " + ".join(f"{n}@{d:g}m/{a:g}deg" for d, n, a in r["schedule"]) for r in runs]
        which = sorted(runs[0]["passage"])
        width = 0.8 / len(which)
        for k, w in enumerate(which):
            ax[3].bar(np.arange(len(runs)) + (k - (len(which) - 1) / 2) * width,
                      [crossings(r, w) / max(len(r["passage"][w]), 1) for r in runs], width, label=w.replace("/", ", "))
        ax[3].set_xticks(np.arange(len(runs)), names, fontsize=5, rotation=90)
        ax[3].set_ylabel("searches through the door"); ax[3].set_ylim(0, 1.35)
        ax[3].legend(fontsize=7, ncol=2, loc="upper center")
        n = len(runs[0]["passage"][which[0]])
        ax[3].set_title(f"A* from {n} starts {START_DISTANCE:g} m in front to {GOAL_BEHIND:g} m behind the wall", fontsize=8)
    fig.suptitle(f"A {door[1] - door[0]:.1f} m doorway of {SCENE} in the planning map, after "
                 f"{single[0]['frames'][-1]['frame'] if single else '?'} frames from one pose", fontsize=9)
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--distances", nargs="+", type=float, default=[1.0, 2.0, 3.0, 4.0, 5.0])
    ap.add_argument("--sizes", nargs="+", default=["80x60", "80x60:1", "160x120"],
                    help="image sizes, WxH (the explorer's densify stride, 2) or WxH:STRIDE")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--far-near", nargs=2, type=float, default=[5.0, 1.0], metavar=("FAR", "NEAR"),
                    help="besides, a map built from FAR (--frames frames), then from NEAR (--near-frames); 0 0: none")
    ap.add_argument("--near-frames", type=int, default=30)
    ap.add_argument("--oblique", nargs=2, type=float, default=[3.5, 60.0], metavar=("DISTANCE", "ANGLE"),
                    help="besides, a map built from DISTANCE, ANGLE degrees off the wall's normal (--frames frames); 0 0: none")
    ap.add_argument("--starts", type=int, default=5, help="A* starts in front of the door on each final map (0: no searches)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], metavar="PATH=VALUE",
                    help="settings over the explorer's (e.g. mapper.retire_coarse=2)")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    args = ap.parse_args(argv)
    sizes = [parse_size(s) for s in args.sizes]
    settings = common.parse_settings(args.set)
    from tqdm import tqdm

    schedules = [[(d, args.frames, 0.0)] for d in args.distances]
    if args.far_near[0] > 0:
        schedules.append([(args.far_near[0], args.frames, 0.0), (args.far_near[1], args.near_frames, 0.0)])
    if args.oblique[0] > 0:
        schedules.append([(args.oblique[0], args.frames, args.oblique[1])])
    runs = [measure(s, sch, args.seed, args.starts, settings) for s in sizes for sch in tqdm(schedules, desc=label(s))]
    cfg = common.method_config("rtguide_boundary")
    out = {"scene": SCENE, "frames": args.frames, "seed": args.seed, "robot_radius": cfg.planner.robot_radius,
           "radius_scale": cfg.planner.radius_scale, "band_m": BAND, "start_distance_m": START_DISTANCE,
           "settings": settings, "start_spread_deg": math.degrees(START_SPREAD), "goal_behind_m": GOAL_BEHIND, "fine_lattice": FINE, "runs": runs,
           **common.provenance("", __file__)}
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"doorway_clearance_{SCENE}{args.tag}")
    with open(stem + ".json", "w") as f:
        json.dump(out, f, indent=1)
    plot(stem + ".png", runs, cfg.planner.robot_radius)
    for r in runs:
        last = r["frames"][-1]
        print(f"{label(key(r))} {r['schedule']}: lane {last['free_lane_m']:.3f} m, "
              f"wall line {last['free_on_wall_line_m']:.3f} m, edge radii {last['edge_radius_median_m']:.3f} / "
              f"{last['edge_radius_p90_m']:.3f} m; through the door: "
              + ", ".join(f"{w} {crossings(r, w)}/{len(v)}" for w, v in sorted(r["passage"].items())))


if __name__ == "__main__":
    main()
