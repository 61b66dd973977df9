"""Hierarchical planner (paper Sec. IV-B): regions, guidance graph, primitives, collision, A*."""

from rtguide_jax.plan import collision, graph, primitives, regions, search
from rtguide_jax.plan.search import PlannerConfig, PlanResult, plan

__all__ = ["collision", "graph", "primitives", "regions", "search", "PlannerConfig", "PlanResult", "plan"]
