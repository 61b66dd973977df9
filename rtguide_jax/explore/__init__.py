"""The exploration loop (observe, map, ask the policy, plan, execute, record), its settings and checkpoints."""

from rtguide_jax.explore.config import (CameraConfig, CommitmentConfig, EvaluationConfig, ExploreConfig,
                                        GuidanceConfig, UncertaintyConfig)
from rtguide_jax.explore.loop import Explorer
from rtguide_jax.explore.planning_map import PlanningMap

__all__ = ["CameraConfig", "CommitmentConfig", "EvaluationConfig", "ExploreConfig", "Explorer", "GuidanceConfig",
           "PlanningMap", "UncertaintyConfig"]
