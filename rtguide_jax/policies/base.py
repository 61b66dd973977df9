"""What the exploration loop asks of a method (a policy), and what a policy may ask of the loop.

Each step the loop builds a :class:`rtguide_jax.explore.PlanningMap` (the collision index of the
current map, the bumps the robot felt, the view utility) and asks the policy for a
:class:`Decision`: where the motion-primitive A* should go, along which guidance path, and whether
its top trajectories are ranked by the view utility (RT-GuIDE's eq. 11) or by cost alone; or
that the method has finished (``Decision.finished``, e.g. no reachable frontier left), which ends
the run before its budget, with the reason and the time recorded.  The
loop then plans, executes the first segment, observes and maps; it tells the policy of every frame
(:meth:`Policy.observe`), of a step that found no plan (:meth:`Policy.no_plan`) and of a finished
step (:meth:`Policy.after_step`).  A policy keeps its own state and saves it in checkpoints.
"""

from __future__ import annotations

import json
from typing import Any, NamedTuple, Protocol

import numpy as np


class Decision(NamedTuple):
    goal: np.ndarray | None  # (2,) or (3,) the A*'s goal; None: nothing to plan towards this step
    path: list  # [(x, y)] the guidance path shown in plots (may be empty)
    use_utility: bool = False  # rank the A*'s top trajectories by the sum of view utility
    regions: Any = None  # plan.regions.RegionUtilities of this step, for plots (RT-GuIDE only)
    finished: str | None = None  # why the method has nothing left to do: the run ends here
    look_around: bool = False  # no goal, but turn in place to see more (not a recovery)
    turn: int = 1  # the look-around's direction: +1 counter-clockwise, -1 clockwise


class Policy(Protocol):
    name: str

    def decide(self, world, pmap) -> Decision:
        """The step's goal.  ``world`` is the :class:`rtguide_jax.explore.Explorer` (robot state,
        map, uncertainty, scene bounds, step count, recovery counter); ``pmap`` its PlanningMap."""

    def observe(self, world, depth, pose) -> None:
        """A new depth frame at ``pose`` (after the mapper has taken it)."""

    def no_plan(self, world, decision: Decision) -> None:
        """The step's plan was empty (the loop turns in place)."""

    def after_step(self, world) -> None:
        """The step is done."""

    def summary(self) -> dict:
        """What the policy records for the run's metrics (e.g. when a survey ended)."""

    def state_dict(self) -> tuple[dict, dict]:
        """(arrays, JSON-ready meta) for checkpoints."""

    def load_state_dict(self, arrays: dict, meta: dict) -> None: ...


class PolicyBase:
    """No-op hooks: a policy overrides what it needs."""

    name = "base"

    def observe(self, world, depth, pose) -> None:
        pass

    def no_plan(self, world, decision: Decision) -> None:
        pass

    def after_step(self, world) -> None:
        pass

    def summary(self) -> dict:
        return {}

    def state_dict(self) -> tuple[dict, dict]:
        return {}, {}

    def load_state_dict(self, arrays: dict, meta: dict) -> None:
        pass


def rng_state(rng) -> dict:
    """A NumPy Generator's state as plain JSON data (for checkpoints)."""
    return json.loads(json.dumps(rng.bit_generator.state))


def arc_length(path) -> np.ndarray:
    """(K,) arc length along a (K, 2) polyline from its first point."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


def along_free(path, target, horizon: float, pmap) -> np.ndarray:
    """The furthest point of a grid path within ``horizon`` of arc length that the planner's map
    ``pmap`` holds free for the robot (the grid's clearance is the bare robot radius, the planner's
    margin is wider: a point in a doorway can be free on the grid and blocked for the A*); the
    target itself when the path is empty, the path's first point when no point is free."""
    if len(path) == 0 or pmap is None:
        return along(path, target, horizon)
    pts = np.asarray(path, np.float64)[arc_length(path) <= horizon]
    z = np.full((len(pts), 1), pmap.planner.check_heights[0])
    free = ~np.asarray(pmap.collides(np.concatenate([pts, z], 1).astype(np.float32)))
    return pts[int(np.flatnonzero(free).max())] if free.any() else pts[0]


def along(path, target, horizon: float) -> np.ndarray:
    """The goal the primitives aim at on a grid path: its furthest point within ``horizon`` of
    arc length (the target itself when the path is empty)."""
    if len(path) == 0:
        return np.asarray(target)
    return path[int(np.flatnonzero(arc_length(path) <= horizon).max())]
