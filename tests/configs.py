"""Small exploration settings shared by the tests (not a test module)."""

from rtguide_jax.explore import config

# 48 x 36 images, a short evaluation; expansions, not wall time, bound the planner, so runs are deterministic.
SMALL = config.from_dict({"camera": {"width": 48, "height": 36},
                          "evaluation": {"test_views": 3, "coverage_samples": 2000, "accuracy_samples": 50_000},
                          "planner": {"time_limit": 1e9, "max_expansions": 300}})
