"""Commitment to the current guidance target, as a wrapper around a viewpoint policy.

``Commitment(RTGuide(...), cfg.commitment)`` behaves as the inner policy except that the last
target viewpoint stays a candidate, with its region's current Omega times (1 + hysteresis),
until the robot is within the planner's goal radius of it, its region's Omega is gone, or it is
given up (no progress of ``progress`` metres in travel distance within ``patience`` steps, or
``failed_searches`` A* searches in a row towards it that ended short of the goal region; then
viewpoints within ``abandon_radius`` of it are no candidates for ``abandon_steps`` steps).  At 1 Hz
replanning the best viewpoint can swap between rooms from one step to the next, and the robot then
dithers between them; the commitment holds it to one.  The inner policy must offer
``candidates(world, pmap)`` and ``choose(world, pmap, candidates)``
(:class:`rtguide_jax.policies.rtguide.RTGuide` does).  A target on the known space's boundary
(``Candidates.boundary``) is held with the Omega of this step's boundary viewpoints within
``BOUNDARY_RADIUS`` of it (its piece of boundary, shifted as the map grew) and dropped once no
such viewpoint is left (the boundary there is cleared).
"""

from __future__ import annotations

import math

import numpy as np

from rtguide_jax.plan import graph, regions
from rtguide_jax.policies.base import Decision, PolicyBase
from rtguide_jax.policies.rtguide import BOUNDARY_DONE_RADIUS

# Metres within which a boundary viewpoint of this step continues a boundary target: the same
# piece of boundary, as RTGuide's blacklist counts it.
BOUNDARY_RADIUS = BOUNDARY_DONE_RADIUS


class Commitment(PolicyBase):
    def __init__(self, inner, cfg, *, goal_radius: float):
        if cfg.hysteresis <= 0:
            raise ValueError("Commitment needs hysteresis > 0 (0 is the inner policy alone)")
        self.inner = inner
        self.name = inner.name
        self.cfg = cfg
        self.goal_radius = goal_radius
        # (x, y, yaw, region, best travel distance so far, steps since it last shrank)
        self.target: tuple | None = None
        self.target_boundary = False  # whether the target is a boundary viewpoint
        self.abandoned: list = []  # given-up targets (x, y, until step)
        self.failed = 0  # A* searches in a row towards the target that ended short of its goal region

    def decide(self, world, pmap) -> Decision:
        c = self.inner.candidates(world, pmap)
        if self.target is not None:  # the regions follow the map's growing extent: find the target's anew
            x, y, yaw, _, best, since = self.target
            intr = world.intr
            far = graph.viewing_distance(c.regions.size, 2 * math.atan(0.5 * intr.width / intr.fx),
                                         2 * math.atan(0.5 * intr.height / intr.fy))
            k = regions.region_near(c.regions, (x + far * math.cos(yaw), y + far * math.sin(yaw)))
            self.target = (x, y, yaw, k, best, since)
        bnd = np.zeros(len(c.viewpoints), bool) if c.boundary is None else np.asarray(c.boundary, bool)
        held = None
        if self.target is not None and self.target_boundary:  # its piece's Omega, 0 when cleared
            near = bnd & (np.hypot(c.viewpoints[:, 0] - self.target[0], c.viewpoints[:, 1] - self.target[1])
                          <= BOUNDARY_RADIUS)
            held = float(np.max(c.omega[near])) if near.any() else 0.0
        vps, om, rid = self.keep_target(world, c.viewpoints, c.omega, c.region, c.region_omega, c.travel, held=held)
        far = self.not_abandoned(c.viewpoints)
        bnd = bnd[far]
        taken = None if c.taken is None else np.asarray(c.taken, bool)[far]
        if self.target is not None:
            bnd = np.append(bnd, self.target_boundary)
            taken = None if taken is None else np.append(taken, False)  # the held target: not a view just taken
        choice = self.inner.choose(world, pmap, c._replace(viewpoints=vps, omega=om, region=rid, boundary=bnd,
                                                           taken=taken))
        if choice.chosen is None:
            if choice.reason != "no_candidates":
                self.target = None
        elif self.target is None or tuple(self.target[:4]) != choice.chosen:  # a new target: progress starts now
            k = np.flatnonzero((vps[:, 0] == choice.chosen[0]) & (vps[:, 1] == choice.chosen[1]))
            self.target = choice.chosen + (c.travel(choice.chosen[0], choice.chosen[1]), 0)
            self.target_boundary = bool(len(k) and bnd[k[0]])
            self.failed = 0
        return choice.decision

    def keep_target(self, world, vps, om, rid, omega, travel, held=None):
        """Appends the held target to the candidates with its bonus, unless it is reached, its region
        no longer holds any Omega, or it is given up; drops the candidates near given-up targets.
        ``held``: the target's Omega this step where it is not its region's (a boundary target's)."""
        cfg, state, step = self.cfg, world.state, world.step_count
        self.abandoned = [a for a in self.abandoned if a[2] > step]
        if self.target is not None:
            x, y, yaw, k, best, since = self.target
            value = float(omega[k]) if held is None else held
            if math.hypot(x - state[0], y - state[1]) <= self.goal_radius or value <= 0:
                self.target = None
            else:
                d = travel(x, y)
                best, since = (d, 0) if d <= best - cfg.progress else (best, since + 1)
                self.target = (x, y, yaw, k, best, since)
                stalled = cfg.patience > 0 and since >= cfg.patience
                if stalled or 0 < cfg.failed_searches <= self.failed:
                    self.abandoned.append((x, y, step + cfg.abandon_steps))
                    self.target = None
        if self.target is None:
            self.failed = 0
        far = self.not_abandoned(vps)
        vps, om, rid = vps[far], om[far], rid[far]
        if self.target is None:
            return vps, om, rid
        x, y, yaw, k = self.target[:4]  # still held: ``value`` is its Omega of this step
        return (np.vstack([vps, [[x, y, yaw]]]), np.append(om, (1.0 + cfg.hysteresis) * value), np.append(rid, k))

    def not_abandoned(self, vps) -> np.ndarray:
        """(V,) bool: the viewpoints farther than ``abandon_radius`` from every given-up target."""
        if not self.abandoned or not len(vps):
            return np.ones(len(vps), bool)
        a = np.asarray(self.abandoned, np.float64)[:, :2]
        return np.min(np.linalg.norm(vps[:, None, :2] - a[None], axis=-1), 1) > self.cfg.abandon_radius

    # ------------------------------------------------------------ the rest is the inner policy's
    def observe(self, world, depth, pose) -> None:
        self.inner.observe(world, depth, pose)

    def no_plan(self, world, decision) -> None:
        self.inner.no_plan(world, decision)

    def after_step(self, world) -> None:
        """Counts the step's A* search towards the target: one that ended short of its goal region
        (status other than "ok", a partial plan or none) adds one, one that reached it starts
        the count again."""
        plan = getattr(world, "last_plan", None)
        if self.target is not None and plan is not None:
            self.failed = 0 if plan.status == "ok" else self.failed + 1
        self.inner.after_step(world)

    def summary(self) -> dict:
        return self.inner.summary()

    def state_dict(self):
        arrays, meta = self.inner.state_dict()
        return arrays, {**meta, "target": None if self.target is None else list(self.target),
                        "target_boundary": self.target_boundary, "failed_searches": self.failed,
                        "abandoned": [list(a) for a in self.abandoned]}

    def load_state_dict(self, arrays, meta):
        self.inner.load_state_dict(arrays, meta)
        t = meta.get("target")
        self.target = None if t is None else (float(t[0]), float(t[1]), float(t[2]), int(t[3]),
                                              float(t[4]) if len(t) > 4 else math.inf, int(t[5]) if len(t) > 5 else 0)
        self.abandoned = [(float(a[0]), float(a[1]), int(a[2])) for a in meta.get("abandoned", [])]
        self.target_boundary = bool(meta.get("target_boundary", False))
        self.failed = int(meta.get("failed_searches", 0))
