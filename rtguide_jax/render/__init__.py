"""Differentiable tile-based splatting of isotropic Gaussians.

One entry point, :func:`render`; its stages are pure, jit-able modules of their own, as gsplat
separates them:

  projection    3-D Gaussians -> screen-space means, radii, depths, footprints (:func:`project`)
  binning       which Gaussians touch which tile, in depth order (:func:`bin_gaussians`)
  compositing   front-to-back blend of the tile lists, its custom VJP, the Jacobian moments
  renderer      project -> bin -> composite, on one device or split over several
  sort          the binning's integer sorts (NumPy on CPU, XLA elsewhere)
  reference     a slow dense renderer, independent of the above: the test oracle

Conventions are those of docs/conventions.md: OpenCV camera, camera-to-world poses, pixel centres at
(j + 0.5, i + 0.5), black background, depth = sum d_i a_i T_i (not normalised),
silhouette = sum a_i T_i.
"""

from rtguide_jax.render.binning import TileLists, bin_gaussians
from rtguide_jax.render.projection import Projected, project
from rtguide_jax.render.renderer import RenderOutput, render, render_batch

__all__ = ["RenderOutput", "render", "render_batch", "project", "bin_gaussians", "Projected", "TileLists"]
