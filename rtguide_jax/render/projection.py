"""Projection of isotropic 3D Gaussians to axis-aligned 2D Gaussians (paper, Sec. III).

mu_2D = K R^T (mu - t) / d,  r_2D = f r / d  (f = fx along u, fy along v),  d = e_3^T R^T (mu - t).
Gaussians with d below the near plane, invalid slots and Gaussians too faint to
ever reach a = 1/255 are culled.  All divisions go through safe values so that
culled Gaussians give zero (not NaN) gradients.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from rtguide_jax.types import Gaussians, Intrinsics, Pose

ALPHA_MAX = 0.99  # 3DGS / gsplat clamp of a single contribution.
ALPHA_MIN = 1.0 / 255.0  # contributions below this are skipped.
T_MIN = 1e-4  # a pixel stops before its transmittance would fall below this.


class Projected(NamedTuple):
    """Per-Gaussian screen-space quantities, all (N, ...) float32."""

    means2d: jax.Array  # (N, 2) pixel coordinates (u, v)
    radii2d: jax.Array  # (N, 2) standard deviations along u and v, pixels
    depths: jax.Array  # (N,) depth along the optical axis, metres
    alphas: jax.Array  # (N,) opacity in (0, 1)
    colors: jax.Array  # (N, 3)
    footprint: jax.Array  # (N,) sqrt(2 ln(255 alpha)): footprint in units of radii2d (0 if culled)
    visible: jax.Array  # (N,) bool: survives culling


def _safe(x, ok, fill):
    return jnp.where(ok, x, fill)


def project(g: Gaussians, intr: Intrinsics, pose: Pose, *, near: float = 0.01) -> Projected:
    """Projects every slot of ``g`` into the camera at ``pose``."""
    valid = g.valid_mask()
    # Sanitise invalid slots first (double-where) so NaN never reaches a gradient.
    means = jnp.where(valid[:, None], g.means, 0.0)
    colors = jnp.where(valid[:, None], g.colors, 0.0)
    log_r = jnp.where(valid, g.log_radii, 0.0)
    logit = jnp.where(valid, g.logit_opacities, -30.0)

    p_cam = pose.to_camera(means)  # (N, 3)
    depth = p_cam[:, 2]
    in_front = depth > near
    safe_depth = _safe(depth, in_front, 1.0)
    u = intr.fx * p_cam[:, 0] / safe_depth + intr.cx
    v = intr.fy * p_cam[:, 1] / safe_depth + intr.cy
    radius = jnp.exp(log_r)
    rx = intr.fx * radius / safe_depth
    ry = intr.fy * radius / safe_depth
    alpha = jax.nn.sigmoid(logit)
    # Footprint where alpha * exp(-q) >= 1/255  <=>  q <= ln(255 alpha).
    # Binning only: no gradient flows through the footprint (sqrt at 0 would give inf).
    log_ratio = jax.lax.stop_gradient(jnp.log(jnp.maximum(alpha, 1e-30)) - jnp.log(ALPHA_MIN))
    bright = log_ratio > 0.0
    footprint = jnp.sqrt(2.0 * jnp.maximum(log_ratio, 0.0))
    visible = valid & in_front & bright & jnp.isfinite(u) & jnp.isfinite(v)
    visible = visible & (rx > 0) & (ry > 0)
    return Projected(
        means2d=jnp.stack([u, v], -1),
        radii2d=jnp.stack([rx, ry], -1),
        depths=depth,
        alphas=alpha,
        colors=colors,
        footprint=jnp.where(visible, footprint, 0.0),
        visible=visible,
    )
