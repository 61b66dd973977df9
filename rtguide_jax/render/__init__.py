"""Differentiable tile-based splatting of isotropic Gaussians.

One entry point, :func:`render`; the pieces (projection, binning, compositing)
are pure and jit-able.  Conventions are those of DESIGN.md: OpenCV camera,
camera-to-world poses, pixel centres at (j + 0.5, i + 0.5), black background,
depth = sum d_i a_i T_i (not normalised), silhouette = sum a_i T_i.
"""

from rtguide_jax.render._api import RenderOutput, render, render_batch
from rtguide_jax.render._binning import TileLists, bin_gaussians
from rtguide_jax.render._project import Projected, project

__all__ = ["RenderOutput", "render", "render_batch", "project", "bin_gaussians", "Projected", "TileLists"]
