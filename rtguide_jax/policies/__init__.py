"""Exploration methods as objects (the paper's Table III): one module each, one registry.

``make(cfg, scene, seed=...)`` builds the policy that ``cfg.policy`` names; RT-GuIDE is wrapped in
:class:`Commitment` when ``cfg.commitment.hysteresis > 0``.  A new method is a new module with a
class following :class:`Policy` and one entry in :data:`POLICIES`.
"""

from rtguide_jax.policies.base import Decision, Policy, PolicyBase
from rtguide_jax.policies.commitment import Commitment
from rtguide_jax.policies.ensemble import Ensemble
from rtguide_jax.policies.fisherrf import FisherRF
from rtguide_jax.policies.frontier import Frontier
from rtguide_jax.policies.gt_survey import GTSurvey
from rtguide_jax.policies.rtguide import RTGuide

POLICIES = {"rtguide": RTGuide, "frontier": Frontier, "fisherrf": FisherRF, "ensemble": Ensemble, "gt": GTSurvey}


def make(cfg, scene, *, seed: int) -> Policy:
    """The policy ``cfg.policy`` for ``scene``, with RT-GuIDE's commitment when configured."""
    if cfg.policy not in POLICIES:
        raise ValueError(f"unknown policy {cfg.policy!r}; use one of {sorted(POLICIES)}")
    policy = POLICIES[cfg.policy](cfg, scene, seed=seed)
    if cfg.policy == "rtguide" and cfg.commitment.hysteresis > 0:
        policy = Commitment(policy, cfg.commitment, goal_radius=cfg.planner.goal_radius)
    return policy


__all__ = ["Commitment", "Decision", "Ensemble", "FisherRF", "Frontier", "GTSurvey", "POLICIES", "Policy", "PolicyBase",
           "RTGuide", "make"]
