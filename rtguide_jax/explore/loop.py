"""Closed-loop active mapping (paper Fig. 2) in simulation: the receding-horizon loop.

Each step: build the planning map -> ask the policy for a goal -> primitive A* -> execute the
chosen trajectory's first 1 s segment on the simulated unicycle -> observe one RGB-D frame and map
it (10 iterations) -> update the uncertainty; until the simulated-time budget is spent.  Without a
plan the robot turns in place (a recovery step) and observes.  The loop prints nothing: drivers
draw progress through ``run``'s ``callback``.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax import info, mapping, parallel, policies
from rtguide_jax.baselines import FrontierMap
from rtguide_jax.explore import checkpoint, evaluation
from rtguide_jax.explore.config import ExploreConfig
from rtguide_jax.explore.planning_map import PlanningMap
from rtguide_jax.plan import primitives, search
from rtguide_jax.types import Intrinsics, camera_pose

UNCERTAINTY_RULES = ("displacement", "per_step")
AFTER_FINISH = ("refine", "stop")
FIRST_SEGMENT = ("seen", "map")
HEURISTIC_TRAVEL = ("seen", "straight")
# Metres beyond the body's radius that the robot's own footprint marks known on the seen grid: the
# camera looks out from the body's centre with a 90-degree cone, so the band beside the body is
# never in view; a disc of sqrt(2) times the radius covers what a straight segment of the body
# sweeps outside the cone (0.2 m body: 0.08 m, rounded up to the grid's 5 cm cells).  The
# sharpest arcs (v 0.6, omega 0.9) sweep a little outside both: they need that floor seen by an
# earlier frame (conservative, never the other way).
SEEN_BODY_MARGIN = 0.1
# The planner's robot, as fractions of its radius, in the escapes from a start the map holds in
# collision (Explorer.plan): the bare footprint first, then a half and a quarter body (ours; as
# move_base's recoveries clear the costmap around the robot when it cannot plan).
ESCAPE_BODIES = (1.0, 0.5, 0.25)
# Points on the body's rim (and its centre) tested on the seen grid: 32 keep neighbouring rim
# points under one 5 cm cell apart for a body of radius up to 0.25 m, so no cell the rim crosses
# falls between two of them.
FOOTPRINT_POINTS = 32
# Wall seconds of a step's parts besides mapping (``map_s``), in its history row: the simulator's
# render of the frame; the uncertainty update and the policy's bookkeeping of the frame; building
# the planning map (collision index, utility inputs); the policy's decision (RT-GuIDE: regions,
# viewpoints, the guidance tree); the primitive A* with the utility of its candidates.  The rest
# of ``wall_s`` is ``bookkeeping_s``.
STEP_PARTS = ("sim_s", "uncertainty_s", "planning_map_s", "guidance_s", "search_s")


class Explorer:
    """The stateful shell: the robot, the mapper, the uncertainty and the policy.

    Public state: ``state`` (x, y, theta), ``sim_time``, ``step_count``, ``collisions`` (primitives
    stopped by a ground-truth contact), ``contacts`` (one row each: where, what was planned, whether
    the planner's map knew the obstacle), ``stuck`` (failed plans in a row), ``log`` (one row per
    observation), ``history`` (one row per step), ``last_plan`` / ``last_decision`` / ``last_index``.
    """

    def __init__(self, scene, cfg: ExploreConfig = ExploreConfig(), *, seed: int = 0, start=None):
        if cfg.uncertainty.rule not in UNCERTAINTY_RULES:
            raise ValueError(f"unknown uncertainty rule {cfg.uncertainty.rule!r}; use {' or '.join(UNCERTAINTY_RULES)}")
        if cfg.after_finish not in AFTER_FINISH:
            raise ValueError(f"unknown after_finish {cfg.after_finish!r}; use {' or '.join(AFTER_FINISH)}")
        if cfg.first_segment not in FIRST_SEGMENT:
            raise ValueError(f"unknown first_segment {cfg.first_segment!r}; use {' or '.join(FIRST_SEGMENT)}")
        if cfg.heuristic_travel not in HEURISTIC_TRAVEL:
            raise ValueError(f"unknown heuristic_travel {cfg.heuristic_travel!r}; use {' or '.join(HEURISTIC_TRAVEL)}")
        self.scene, self.cfg, self.seed = scene, cfg, seed
        self.intr = Intrinsics.from_fov(cfg.camera.width, cfg.camera.height, cfg.camera.hfov)
        self.mapper = mapping.OnlineMapper(self.intr, cfg.mapper, seed=seed, capacity=cfg.capacity)
        self.uncertainty = info.init_uncertainty(self.mapper.gaussians.capacity)
        self.policy = policies.make(cfg, scene, seed=seed)
        if start is None:
            xy = scene.sample_free(1, np.random.default_rng(seed), cfg.robot_radius, clearance=0.3)[0]
            start = (float(xy[0]), float(xy[1]), float(np.random.default_rng(seed + 7).uniform(-math.pi, math.pi)))
        self.state = np.asarray(start, np.float64)
        self.sim_time, self.step_count, self.collisions, self.stuck = 0.0, 0, 0, 0
        self.contacts: list[dict] = []
        self.log: list[dict] = []
        self.history: list[dict] = []
        self.last_plan = self.last_decision = self.last_index = None
        self.finished: str | None = None  # why the policy ended the run early (None: it has not)
        self.finished_at: float | None = None  # simulated seconds when it did
        self.controls = primitives.control_set(cfg.planner.n_v, cfg.planner.v_max, cfg.planner.n_omega,
                                               cfg.planner.omega_max)
        self.evaluator = evaluation.Evaluator(scene, cfg.evaluation, self.intr, seed=seed)
        self.device_mesh = parallel.make_mesh() if cfg.shard else None
        # The floor space the depth images have shown free (rays cast to the sensor's range, returns
        # above the ground band occupied) and the robot's own footprints: the executed segment's
        # test with ``first_segment`` "seen".  It grows with what the rays reach.
        self.seen = FrontierMap(None, resolution=0.05, max_range=float(getattr(scene, "max_depth", 5.0)),
                                band=(cfg.ground_band, 2.0))
        self._map_s, self._frames = 0.0, 0  # mapping time and frames of the step in flight
        self._clock = dict.fromkeys(STEP_PARTS, 0.0)  # the step's other parts (STEP_PARTS)

    @property
    def last_regions(self):
        """The regions' Omega of the last decision (RT-GuIDE), for plots."""
        return None if self.last_decision is None else self.last_decision.regions

    # ------------------------------------------------------------ sensing
    def pose(self, state=None):
        s = self.state if state is None else state
        return camera_pose(float(s[0]), float(s[1]), float(s[2]), self.cfg.camera.height_m)

    def observe(self, event: str = "observe"):
        """Renders the RGB-D frame at the robot's pose, maps it, updates the uncertainty."""
        pose = self.pose()
        t_sim = time.perf_counter()
        rgb, depth = self.scene.render(self.intr, pose, key=jax.random.PRNGKey(self.seed * 100003 + len(self.log)))
        t_map = time.perf_counter()
        self._clock["sim_s"] += t_map - t_sim
        upd = self.mapper.add_frame(rgb, depth, pose)
        t_unc = time.perf_counter()
        self._map_s += t_unc - t_map
        self._frames += 1
        rule = self.cfg.uncertainty.rule
        self.uncertainty = info.update_uncertainty(self.uncertainty, upd.means_before, upd.means_after, upd.active,
                                                   kind=self.cfg.uncertainty.kind,
                                                   touched=None if rule == "displacement" else upd.touched,
                                                   per_step=rule == "per_step")
        self.policy.observe(self, depth, pose)
        self.seen.integrate(np.asarray(depth), pose, self.intr)
        self.mark_footprint()
        self._clock["uncertainty_s"] += time.perf_counter() - t_unc
        self.log.append({"t": self.sim_time, "x": float(self.state[0]), "y": float(self.state[1]),
                         "theta": float(self.state[2]), "step": self.step_count, "event": event})
        return upd

    # ----------------------------------------------------------- planning
    def planning_map(self) -> PlanningMap:
        return PlanningMap(self.mapper.gaussians, self.uncertainty, self.intr, self.cfg, bumps=self.bumps(),
                           mesh=self.device_mesh)

    def plan(self):
        """The policy's decision and the A*'s plan towards its goal (None without a goal)."""
        t0 = time.perf_counter()
        pmap = self.planning_map()
        self.last_index = pmap.index
        t1 = time.perf_counter()
        decision = self.policy.decide(self, pmap)
        self.last_decision = decision
        t2 = time.perf_counter()
        self._clock["planning_map_s"] += t1 - t0
        self._clock["guidance_s"] += t2 - t1
        if decision.goal is None:
            self.last_plan = None
            return None, decision
        utility = pmap.utility if decision.use_utility else None
        first = turned = None
        if self.cfg.first_segment == "seen":
            first, turned = self.seen_segments, functools.partial(self.seen_segments, unknown=True)
        travel = self.travel_to(decision.goal)
        res = search.plan(self.state, decision.goal, pmap.collides, utility, pmap.planner, first, turned, travel)
        # The robot sits inside the inflated map (an obstacle seen late): escape with the bare
        # footprint for this step, then the full margin again.  If the bare footprint holds it too
        # (a surface mapped within its body's reach only once it stood there, e.g. beside a goal in
        # unknown space), with the smaller bodies of ESCAPE_BODIES in turn: the segment it executes
        # is still checked against the space seen free, and the simulator's contact test keeps the
        # full body.
        if res.status == "start_in_collision":
            for body in ESCAPE_BODIES:
                tight = pmap.escape(body * pmap.planner.robot_radius)
                res = search.plan(self.state, decision.goal, tight.collides, utility, tight.planner, first, turned,
                                  travel)
                self.last_index = tight.index  # the index this plan was checked against (contacts)
                if res.status != "start_in_collision":
                    break
        self.last_plan = res
        self._clock["search_s"] += time.perf_counter() - t2
        return res, decision

    def travel_to(self, goal) -> Callable | None:
        """The A*'s ``travel`` lower bound towards ``goal`` (``heuristic_travel`` "seen"): metres
        from each point to the goal over the cells of :attr:`seen` not marked occupied, farther
        than the body's radius from every occupied one, within the box of the robot and the goal
        widened by ``heuristic_margin``; None with "straight"."""
        if self.cfg.heuristic_travel != "seen" or not self.seen.grid.size:
            return None
        goal = np.asarray(goal, np.float64)[:2]
        m = self.cfg.heuristic_margin
        lo, hi = np.minimum(goal, self.state[:2]) - m, np.maximum(goal, self.state[:2]) + m
        field = self.seen.distances(goal, unknown=True, radius=self.cfg.robot_radius, within=(lo, hi))
        return functools.partial(self.seen.lookup, field)

    def mark_footprint(self) -> None:
        """Marks where the body stands (with ``SEEN_BODY_MARGIN``) known free on :attr:`seen`."""
        self.seen.mark_disc(self.state[:2], self.cfg.robot_radius + SEEN_BODY_MARGIN)

    def seen_segments(self, samples, unknown: bool = False) -> np.ndarray:
        """(K, S, 3) states along K primitives from the robot's position -> (K,) bool: the body
        (its centre and rim) at every sample lies in cells of :attr:`seen` marked free, or under
        the body where it stands now (it is there: a cell an obstacle's return marked occupied
        next to the rim does not pin the robot, and turning in place always passes).  With
        ``unknown``, cells not seen yet pass too: the test of a segment the robot may execute
        after turning in place (the turn's frames may show those cells; an occupied cell stays
        occupied)."""
        samples = np.asarray(samples, np.float64)
        r = self.cfg.robot_radius
        a = np.linspace(0.0, 2 * math.pi, FOOTPRINT_POINTS, endpoint=False)
        rim = np.concatenate([[[0.0, 0.0]], r * np.c_[np.cos(a), np.sin(a)]])
        pts = (samples[:, :, None, :2] + rim[None, None]).reshape(-1, 2)
        here = np.sum((pts - self.state[:2]) ** 2, axis=-1) <= r * r * (1 + 1e-9)
        ok = (~self.seen.occupied(pts) if unknown else self.seen.known_free(pts)) | here
        return ok.reshape(len(samples), -1).all(axis=1)

    def mark_bump(self, blocked, stopped) -> None:
        """After a contact: the unknown cells of :attr:`seen` within the body's radius plus
        ``SEEN_BODY_MARGIN`` of the ``blocked`` sample and beyond the body where it ``stopped``
        are marked occupied (the solid is somewhere there, never in view), so the body's own
        footprint (:meth:`mark_footprint`) does not mark it free and no first segment drives
        into it again."""
        self.seen.mark_occupied_disc(blocked, self.cfg.robot_radius + SEEN_BODY_MARGIN,
                                     outside=(stopped, self.cfg.robot_radius))

    def bumps(self) -> np.ndarray:
        """(B, 2) obstacle points found by contacts: the robot's front at its radius along the
        heading of the blocked motion (what a bumper reports)."""
        return np.asarray([c["obstacle"] for c in self.contacts if "obstacle" in c], np.float64).reshape(-1, 2)

    # ------------------------------------------------------------ execution
    def execute(self, control) -> bool:
        """Runs one primitive on the simulated robot; stops before a ground-truth collision."""
        dt = self.cfg.planner.dt
        samples = np.asarray(primitives.sample_states(jnp.asarray(self.state, jnp.float32), jnp.asarray(control), dt, 8),
                             np.float64)
        free = self.scene.is_free(samples[:, :2], self.cfg.robot_radius)
        if not free.all():
            self.collisions += 1
            k = int(np.argmin(free))  # first colliding sample: stop just before it (a bumper)
            self._record_contact(samples[k], control)
            if k > 0:
                self.state = samples[k - 1]
            self.mark_bump(samples[k], self.state)
            # The bump takes time (at least one sample's), so a plan repeated into the same
            # obstacle cannot stall the budget.
            self.sim_time += dt * max(k, 1) / 8
            return False
        self.state = samples[-1]
        self.state[2] = math.atan2(math.sin(self.state[2]), math.cos(self.state[2]))
        self.sim_time += dt
        return True

    def _record_contact(self, sample, control):
        mapped = None
        if self.last_index is not None:
            pts = search.sample_points(np.asarray(sample, np.float64)[None, None], self.cfg.planner.check_heights)
            mapped = bool(np.asarray(self.last_index.check(pts)).any())
        plan, r = self.last_plan, self.cfg.planner.robot_radius
        self.contacts.append({"step": self.step_count, "t": self.sim_time, "state": [float(x) for x in self.state],
                              "at": [float(sample[0]), float(sample[1])], "control": [float(c) for c in control],
                              "obstacle": [float(sample[0] + r * math.cos(sample[2])),
                                           float(sample[1] + r * math.sin(sample[2]))],
                              "status": None if plan is None else plan.status, "in_planning_map": mapped,
                              "policy": self.cfg.policy})

    def recover(self):
        """No plan (or the goal reached): turn in place (the other way after every four such steps) and observe."""
        self.stuck += 1
        w = self.cfg.planner.omega_max * (1 if (self.stuck // 4) % 2 == 0 else -1)
        self.execute(np.array([0.0, w], np.float32))
        self.observe("recover")

    # ------------------------------------------------------------ the loop
    def step(self) -> dict:
        """One receding-horizon iteration; returns its history row."""
        t0 = time.perf_counter()
        self._map_s, self._frames = 0.0, 0
        self._clock = dict.fromkeys(STEP_PARTS, 0.0)
        if self.finished is not None:
            return self._refine_step(t0)
        if self.step_count == 0 and not self.log:
            self.observe("start")
        t_plan = time.perf_counter()
        res, decision = self.plan()
        plan_s = time.perf_counter() - t_plan
        if decision.finished is not None:
            self.finished, self.finished_at = decision.finished, self.sim_time
            branch = "finished"
        elif decision.look_around:
            branch = "look_around"
            self.execute(np.array([0.0, self.cfg.planner.omega_max * (1 if decision.turn >= 0 else -1)], np.float32))
            self.observe("look_around")
        elif res is None or res.chosen is None or len(res.chosen.controls) == 0:
            if res is not None and res.chosen is not None:  # a plan of no motion: the robot is at its goal
                branch = "arrived"  # it turns in place to look around
            else:
                branch = "recover_no_goal" if decision.goal is None else "recover_no_path"
            self.policy.no_plan(self, decision)
            self.recover()
        else:
            branch = "plan"
            self.stuck = 0
            self.execute(res.chosen.controls[0])
            self.observe("segment")
        self.policy.after_step(self)
        return self._end_step(t0, plan_s, branch, res)

    def _refine_step(self, t0: float) -> dict:
        """A step after the policy has finished (``after_finish`` "refine"): the robot stands, the
        mapper optimises over its keyframes (:meth:`OnlineMapper.refine`), ``planner.dt`` passes."""
        t_map = time.perf_counter()
        self.mapper.refine()
        self._map_s = time.perf_counter() - t_map
        self.sim_time += self.cfg.planner.dt
        return self._end_step(t0, 0.0, "refine", None)

    def _end_step(self, t0: float, plan_s: float, branch: str, res) -> dict:
        """Counts the step and appends its history row (``res``: the A*'s result, None without one)."""
        self.step_count += 1
        row = {"step": self.step_count, "sim_time_s": self.sim_time, "wall_s": time.perf_counter() - t0,
               "plan_s": plan_s, "map_s": self._map_s, "frames": self._frames, "max_pairs": self.mapper.last_pairs,
               "n_gaussians": int(np.asarray(self.mapper.gaussians.num_active())), "branch": branch,
               "segments": int(branch == "plan"), "status": None if res is None else res.status,
               "expansions": None if res is None else int(res.expansions), "collisions": self.collisions}
        row.update(self._clock)
        row["bookkeeping_s"] = row["wall_s"] - row["map_s"] - sum(self._clock.values())
        self.history.append(row)
        return row

    def running(self, budget: float) -> bool:
        """Whether another step is due: budget left, and the policy not finished (or finished with
        ``after_finish`` "refine")."""
        return self.sim_time < budget and (self.finished is None or self.cfg.after_finish == "refine")

    def run(self, budget: float, callback: Callable | None = None, checkpoint: Callable | None = None):
        """Steps while :meth:`running`; ``callback(row)`` and ``checkpoint(self)`` after each step."""
        while self.running(budget):
            row = self.step()
            if callback:
                callback(row)
            if checkpoint:
                checkpoint(self)
        return self

    # ------------------------------------------------------------ evaluation and checkpoints
    def coverage(self, n: int | None = None) -> dict:
        """Coverage of the observable surface (``n``: a quick look on n samples, no accuracy)."""
        return self.evaluator.coverage(self.mapper.gaussians, n)

    def evaluate(self, n_views: int | None = None):
        """(metrics dict, a few (gt rgb, rendered rgb, gt depth, rendered depth) shots)."""
        result, shots = self.evaluator.evaluate(self.mapper, n_views)
        result.update(collisions=self.collisions,
                      collisions_unmapped=sum(c["in_planning_map"] is False for c in self.contacts),
                      sim_time_s=self.sim_time, steps=self.step_count, **self.policy.summary(),
                      finished=self.finished, finished_at_s=self.finished_at,
                      recovery_fraction=evaluation.recovery_fraction(self.history),
                      **self.rooms_visited())
        return result, shots

    def rooms_visited(self) -> dict:
        """{"rooms": the rooms of the scene's reachable floor (``sim.floor.rooms``), "rooms_visited":
        how many of them the robot's logged positions entered}."""
        from rtguide_jax.sim import floor

        xy = np.asarray([[r["x"], r["y"]] for r in self.log], np.float64).reshape(-1, 2)
        v = floor.rooms_visited(self.scene, xy, self.cfg.robot_radius)
        return {"rooms": v["rooms"], "rooms_visited": v["visited"]}

    def state_dict(self):
        return checkpoint.state_dict(self)

    def load_state_dict(self, arrays, meta):
        checkpoint.load_state_dict(self, arrays, meta)
