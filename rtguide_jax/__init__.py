"""rtguide_jax: RT-GuIDE (real-time Gaussian splatting for information-driven exploration) in JAX."""

from rtguide_jax import info, mapping, metrics, plan, render, sim
from rtguide_jax.types import Gaussians, Intrinsics, Pose, camera_pose, capacity_bucket, look_at

__version__ = "0.1.0"

__all__ = [
    "Gaussians", "Intrinsics", "Pose", "camera_pose", "capacity_bucket", "look_at",
    "info", "mapping", "metrics", "plan", "render", "sim",
]
