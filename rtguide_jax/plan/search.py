"""Motion-primitive A* (paper Sec. IV-B, low level) and information maximisation (eq. 11).

Cost of a trajectory: lambda_t tau + integral of u^T u; heuristic lambda_t |p_goal - p| / v_max
(the paper's minimum-time heuristic, scaled by lambda_t so it stays admissible for any
lambda_t), or with ``travel`` a floor grid's travel distance around the obstacles in place of
the straight |p_goal - p| where larger (Hybrid A*'s "holonomic with obstacles" heuristic).  Each
expansion collision-checks all children of the node in one batched call.  The first ``n_traj``
goal-reaching trajectories are kept; the one with the largest sum of xi over its segment end
states (all candidates' states scored in one ``view_utility`` call) is chosen.  A
time or expansion limit returns the best partial answer; no path is a status, not an exception.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax.plan import primitives


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    n_v: int = 3
    v_max: float = 0.6
    n_omega: int = 5
    omega_max: float = 0.9
    dt: float = 1.0
    samples_per_primitive: int = 8
    time_weight: float = 1.0  # lambda_t
    goal_radius: float = 0.4
    horizon: float = 5.0  # R_H
    n_traj: int = 3
    max_expansions: int = 3000
    time_limit: float = 2.0  # seconds of wall time
    robot_radius: float = 0.25
    radius_scale: float = 3.0  # lambda_g
    # Each Gaussian's reach ends where it is visible at all (alpha exp(-d^2 / 2 r^2) >= 1/255;
    # plan.collision.obstacles): opaque Gaussians keep lambda_g, nearly transparent ones block
    # only where they show, and those the renderer culls (alpha <= 1/255) not at all (ours;
    # GS-Planner's test, lambda_g r for every Gaussian, is False).
    footprint_reach: bool = True
    check_heights: tuple = (0.3,)
    # > 0: the robot is checked as a vertical capsule from each check height up by this much (one
    # query per point for the whole body, see plan.collision); 0: a ball at each check height.
    check_column: float = 0.0
    resolution: tuple | None = (0.1, 2 * math.pi / 32)  # closed-set cells (x/y metres, yaw); None: no closed set
    # "min_time": the paper's lambda_t |p_goal - p| / v_max.  "min_cost": |p_goal - p| times the
    # least cost per metre of any control, min_v (lambda_t + v^2) / v; also admissible (same optimum),
    # tighter, so A* expands fewer nodes.
    heuristic: str = "min_cost"
    batch: int = 16  # nodes expanded per batched collision call


class Trajectory(NamedTuple):
    controls: np.ndarray  # (L, 2)
    states: np.ndarray  # (L + 1, 3) segment end states, start first
    cost: float


class PlanResult(NamedTuple):
    status: str  # "ok", "timeout", "no_path", "start_in_collision"
    chosen: Trajectory | None
    candidates: list  # [Trajectory]
    utilities: np.ndarray  # (len(candidates),) sum of xi
    expansions: int
    time_s: float
    checked_points: int


@jax.jit
def _expand(states, controls, duration, like):
    return jax.vmap(lambda s: primitives.expand(s, controls, duration, like.shape[0]))(states)


def _children(states, controls, cfg: PlannerConfig):
    """End states (B, K, 3) and samples (B, K, S, 3) of the children of B states, one compiled call."""
    like = jnp.zeros((cfg.samples_per_primitive,))
    padded = np.zeros((cfg.batch, 3), np.float32)
    padded[: len(states)] = states
    padded[len(states):] = states[-1]
    ends, samples = _expand(jnp.asarray(padded), jnp.asarray(controls), jnp.float32(cfg.dt), like)
    return np.asarray(ends)[: len(states)], np.asarray(samples)[: len(states)]


def cost_per_metre(cfg: PlannerConfig) -> float:
    """Least cost of one metre of travel under the controls' bounds (for the min-cost heuristic)."""
    if cfg.heuristic == "min_time":
        return cfg.time_weight / cfg.v_max
    v = min(cfg.v_max, math.sqrt(cfg.time_weight))  # argmin of (lambda_t + v^2) / v on (0, v_max]
    return (cfg.time_weight + v * v) / v


def sample_points(samples, heights):
    """(K, S, 3) states -> (K * S * len(heights), 3) collision-check points."""
    k, s = samples.shape[:2]
    xy = np.repeat(samples[:, :, None, :2], len(heights), axis=2)
    z = np.broadcast_to(np.asarray(heights, np.float32)[None, None, :, None], (k, s, len(heights), 1))
    return np.concatenate([xy, z], -1).reshape(-1, 3)


class _Search:
    """The A*'s open list, closed set and node store (nodes: (state, g, parent, control))."""

    def __init__(self, start, goal_xy, cfg: PlannerConfig, travel: Callable | None = None):
        if cfg.heuristic not in ("min_time", "min_cost"):
            raise ValueError(f"unknown heuristic {cfg.heuristic!r}")
        self.cfg = cfg
        self.controls = primitives.control_set(cfg.n_v, cfg.v_max, cfg.n_omega, cfg.omega_max)
        self.costs = np.asarray(primitives.control_cost(self.controls, cfg.dt, cfg.time_weight))
        self.goal = np.asarray(goal_xy, np.float64)[:2]
        self.h_scale = cost_per_metre(cfg)
        self.travel = travel
        self.nodes = [(start, 0.0, -1, -1)]
        # Nodes the start reaches by turning in place alone (the start itself excluded): a segment
        # from one of them may be the next one the robot executes, after the turn.
        self.turned: set = set()
        self.heap = [(self.h(start), 0, 0)]
        self.closed: set = set()
        self.found: list[int] = []
        self.best_partial, self.best_h = 0, self.h(start)
        self.tie = 1

    def h(self, s) -> float:
        return float(self.hs(np.asarray(s)[None])[0])

    def hs(self, states) -> np.ndarray:
        """(N,) heuristic of (N, >= 2) states: the cost per metre times the distance to the goal
        region, the straight one or, with ``travel``, the larger of it and ``travel``'s (where
        finite)."""
        d = np.linalg.norm(states[:, :2] - self.goal, axis=1)
        if self.travel is not None:
            t = np.asarray(self.travel(states[:, :2]), np.float64)
            d = np.where(np.isfinite(t), np.maximum(d, t), d)
        return self.h_scale * np.maximum(0.0, d - self.cfg.goal_radius)

    def key(self, s):
        if self.cfg.resolution is None:
            return None
        r, a = self.cfg.resolution
        return (int(math.floor(s[0] / r)), int(math.floor(s[1] / r)), int(math.floor((s[2] % (2 * math.pi)) / a)))

    def pop_batch(self) -> tuple[list[int], bool]:
        """Up to ``batch`` nodes in f order, and whether a goal node was accepted instead.  A goal
        node is accepted only when it is the first of its batch (nothing popped before it could
        lead to a cheaper goal); otherwise it goes back and the batch ends, so batching never
        changes the optimum."""
        batch = []
        while self.heap and len(batch) < self.cfg.batch:
            item = heapq.heappop(self.heap)
            idx = item[2]
            state = self.nodes[idx][0]
            if np.linalg.norm(state[:2] - self.goal) <= self.cfg.goal_radius:
                if batch:
                    heapq.heappush(self.heap, item)
                    break
                self.found.append(idx)
                return [], True
            k = self.key(state)
            if k is not None:
                if k in self.closed:
                    continue
                self.closed.add(k)
            batch.append(idx)
        return batch, False

    def expand(self, batch: list[int], collides: Callable, first: Callable | None = None,
               turned: Callable | None = None) -> int:
        """Pushes the collision-free moving children of ``batch`` (one batched check); returns the
        points checked.  ``first(samples (K, S, 3)) -> (K,) bool``, where given, also has to pass
        for the children of the start node (the segment the robot executes); ``turned`` likewise
        for the children of the nodes the start reaches by turning in place alone."""
        cfg, controls = self.cfg, self.controls
        ends, samples = _children(np.stack([self.nodes[i][0] for i in batch]).astype(np.float32), controls, cfg)
        points = sample_points(samples.reshape((-1,) + samples.shape[2:]), cfg.check_heights)
        # One shape per planner configuration: a partial batch is padded (no recompilation).
        full = cfg.batch * len(controls) * cfg.samples_per_primitive * len(cfg.check_heights)
        padded = np.concatenate([points, np.repeat(points[:1], full - len(points), 0)])
        hit = np.asarray(collides(padded))[: len(points)].reshape(len(batch), len(controls), -1).any(axis=-1)
        for b, idx in enumerate(batch):
            test = first if idx == 0 else turned if idx in self.turned else None
            if test is not None:
                hit[b] |= ~np.asarray(test(samples[b]), bool)
        hcs = self.hs(ends.reshape(-1, 3).astype(np.float64)).reshape(hit.shape)
        for b, idx in enumerate(batch):
            g_cost = self.nodes[idx][1]
            for c in range(len(controls)):
                if hit[b, c] or (controls[c, 0] == 0.0 and controls[c, 1] == 0.0):
                    continue  # in collision, or standing still (never helps a shortest path)
                child = ends[b, c].astype(np.float64)
                ck = self.key(child)
                if ck is not None and ck in self.closed:
                    continue
                g_child = g_cost + float(self.costs[c])
                self.nodes.append((child, g_child, idx, c))
                if controls[c, 0] == 0.0 and (idx == 0 or idx in self.turned):
                    self.turned.add(len(self.nodes) - 1)
                hc = float(hcs[b, c])
                heapq.heappush(self.heap, (g_child + hc, self.tie, len(self.nodes) - 1))
                self.tie += 1
                if hc < self.best_h:
                    self.best_partial, self.best_h = len(self.nodes) - 1, hc
        return len(points)

    def unwind(self, i: int) -> Trajectory:
        ctrl, states = [], []
        cost = self.nodes[i][1]
        while i >= 0:
            s, _, parent, c = self.nodes[i]
            states.append(s)
            if c >= 0:
                ctrl.append(self.controls[c])
            i = parent
        return Trajectory(np.asarray(ctrl[::-1], np.float32).reshape(-1, 2), np.asarray(states[::-1]), float(cost))


def astar(start, goal_xy, collides: Callable, cfg: PlannerConfig = PlannerConfig(), first: Callable | None = None,
          turned: Callable | None = None, travel: Callable | None = None):
    """A* over the primitive tree.  ``collides(points (M, 3)) -> (M,) bool``; ``first(samples
    (K, S, 3)) -> (K,) bool``, where given, is a second test for the primitives from the start
    (e.g. that the segment the robot executes before its next frame lies in space seen free);
    ``turned``, where given, the test for the primitives from the states the start reaches by
    turning in place alone: after such a turn the robot plans again from where it stands, and
    its next segment meets ``first`` then, so a plan whose moving segment fails what no turn can
    change (e.g. an obstacle already seen) would be refused one step on, and the robot, turning
    towards it and away again, would dither in place.  ``travel(points (M, 2)) -> (M,)``, where
    given, is a lower bound on the travel distance from each point to the goal around the
    obstacles (metres; inf where unknown): the heuristic takes the larger of it and the straight
    distance, the "holonomic with obstacles" heuristic of Hybrid A* (Dolgov et al. 2010, a 2-D
    Dijkstra from the goal).  It leads the search through a doorway instead of filling the pocket
    before the wall that the straight heuristic points into; admissible, it keeps the optimum.

    Returns (status, list of goal trajectories (best first), best partial trajectory, expansions,
    checked points).
    """
    start = np.asarray(start, np.float64)
    search = _Search(start, goal_xy, cfg, travel)
    start_points = sample_points(start[None, None, :], cfg.check_heights)
    checked = len(start_points)
    if bool(np.any(collides(start_points))):
        return "start_in_collision", [], None, 0, checked
    expansions, status = 0, "no_path"
    t0 = time.perf_counter()
    while search.heap:
        if expansions >= cfg.max_expansions or time.perf_counter() - t0 > cfg.time_limit:
            status = "timeout"
            break
        batch, accepted = search.pop_batch()
        if accepted:
            if len(search.found) >= cfg.n_traj:
                status = "ok"
                break
            continue
        if not batch:
            continue
        expansions += len(batch)
        checked += search.expand(batch, collides, first, turned)
    if search.found and status == "no_path":
        status = "ok"
    return (status, [search.unwind(i) for i in search.found], search.unwind(search.best_partial), expansions,
            checked)


def goal_on_path(path_xy, robot_xy, horizon: float):
    """The furthest point along the guidance path (a polyline) that lies within ``horizon`` of
    the robot (paper: p_goal within R_H).  The path is continuous, not its vertices alone: when the
    robot stands at the path's first vertex and the next lies beyond the horizon, the goal is
    where that segment leaves the horizon's disc, not the robot's own position.  A path wholly
    outside the disc: the point at the horizon towards its first vertex."""
    pts = np.asarray(path_xy, np.float64).reshape(-1, 2)
    r = np.asarray(robot_xy, np.float64)[:2]
    if len(pts) == 0:
        raise ValueError("goal_on_path needs a path of at least one point")
    # Per segment a -> b: the largest t in [0, 1] with |a + t (b - a) - r| <= horizon, from
    # |e|^2 t^2 + 2 (f . e) t + |f|^2 - R^2 <= 0 with e = b - a, f = a - r.
    a, b = pts[:-1], pts[1:]
    e, f = b - a, a - r
    ee, fe, ff = np.sum(e * e, 1), np.sum(f * e, 1), np.sum(f * f, 1) - horizon ** 2
    disc = fe ** 2 - ee * ff
    ok = (disc >= 0) & (ee > 0)
    den = np.where(ee > 0, ee, 1.0)
    root = np.sqrt(np.maximum(disc, 0.0))
    t_lo, t_hi = (-fe - root) / den, (-fe + root) / den
    hit = np.flatnonzero(ok & (t_hi >= 0) & (t_lo <= 1))  # the segments that meet the disc
    if len(hit):
        k = int(hit.max())
        return a[k] + min(1.0, float(t_hi[k])) * e[k]
    inside = np.flatnonzero(np.linalg.norm(pts - r, axis=1) <= horizon)  # a one-point path (or repeated points)
    if len(inside):
        return pts[inside.max()]
    direction = pts[0] - r
    return r + direction / max(np.linalg.norm(direction), 1e-9) * horizon


def plan(start, goal_xy, collides: Callable, utility: Callable | None = None,
         cfg: PlannerConfig = PlannerConfig(), first: Callable | None = None,
         turned: Callable | None = None, travel: Callable | None = None) -> PlanResult:
    """A* candidates, then the one with the largest sum of xi at its segment end states (eq. 11).

    ``utility(states (P, 3)) -> (P,)`` scores robot states (x, y, theta) in one batched call;
    ``first``, ``turned`` and ``travel`` as in :func:`astar`.
    """
    t0 = time.perf_counter()
    status, found, partial, expansions, checked = astar(start, goal_xy, collides, cfg, first, turned, travel)
    candidates = found if found else ([partial] if partial is not None and len(partial.controls) else [])
    utilities = np.zeros(len(candidates))
    chosen = None
    if candidates:
        if utility is not None:
            states = np.concatenate([c.states for c in candidates])
            xi = np.asarray(utility(states))
            splits = np.cumsum([len(c.states) for c in candidates])[:-1]
            utilities = np.array([s.sum() for s in np.split(xi, splits)])
        chosen = candidates[int(np.argmax(utilities))] if utility is not None else candidates[0]
    if status == "ok" and not found:
        status = "no_path"
    return PlanResult(status, chosen, candidates, utilities, expansions, time.perf_counter() - t0, checked)
