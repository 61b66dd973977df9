"""A slow, obviously correct renderer: the oracle the tiled renderer is tested against.

As gsplat keeps a reference implementation beside its fast one, this module follows docs/conventions.md
literally, every Gaussian at every pixel in one sequential front-to-back blend, and shares no
code with ``projection``, ``binning`` or ``compositing`` (so a bug there cannot hide here):

* :func:`render_dense`: NumPy, float64, an image (colour, depth, silhouette);
* :func:`render_dense_jax`: the same blend in plain JAX, differentiable by plain autodiff in
  both modes, for the brute-force Jacobians of the information metrics;
* :func:`depth_order`: the depth order :func:`render_dense_jax` takes.

Both cost O(N H W) and unroll a Python loop over the Gaussians: for tests and benchmarks of a
few hundred Gaussians at small images, not for maps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def render_dense(means, colors, log_radii, logit_opacities, active, intr, R, t, near=0.01, t_stop=0.0):
    """Every Gaussian at every pixel, sequential front-to-back blend in float64.

    Follows docs/conventions.md literally: project, sort by depth, a = min(0.99, alpha exp(-q)),
    skip a < 1/255, stop before T would drop below 1e-4, and (``t_stop`` > 0) stop after
    the contribution that brings T below ``t_stop``.
    """
    means = np.asarray(means, np.float64)
    colors = np.asarray(colors, np.float64)
    radii = np.exp(np.asarray(log_radii, np.float64))
    alphas = _sigmoid(np.asarray(logit_opacities, np.float64))
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    finite = (
        np.isfinite(means).all(1) & np.isfinite(colors).all(1) & np.isfinite(radii) & np.isfinite(alphas)
    )
    keep = (np.asarray(active) > 0.5) & finite
    H, W = intr.height, intr.width
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    color = np.zeros((H, W, 3))
    depth = np.zeros((H, W))
    sil = np.zeros((H, W))
    T = np.ones((H, W))
    done = np.zeros((H, W), bool)
    p_cam = (means - t) @ R
    d = p_cam[:, 2]
    order = np.argsort(np.where(keep & (d > near), d, np.inf), kind="stable")
    for k in order:
        if not keep[k] or not d[k] > near:
            continue
        u = intr.fx * p_cam[k, 0] / d[k] + intr.cx
        v = intr.fy * p_cam[k, 1] / d[k] + intr.cy
        rx = intr.fx * radii[k] / d[k]
        ry = intr.fy * radii[k] / d[k]
        q = 0.5 * (((jj - u) / rx) ** 2 + ((ii - v) / ry) ** 2)
        a = np.minimum(0.99, alphas[k] * np.exp(-q))
        use = (a >= 1.0 / 255.0) & ~done
        test_T = T * (1.0 - a)
        stop = use & (test_T < 1e-4)
        done |= stop
        use &= ~stop
        w = np.where(use, a * T, 0.0)
        color += w[..., None] * colors[k]
        depth += w * d[k]
        sil += w
        T = np.where(use, test_T, T)
        done |= T < t_stop
    return color, depth, sil


def render_dense_jax(params, order, intr, R, t):
    """The dense definition in plain JAX (every Gaussian at every pixel, in the given order).

    Differentiable by plain autodiff in both modes (jacfwd works): the brute-force oracle for
    Jacobians.  ``params`` = dict(means, colors, log_radii, logit_opacities); ``order`` lists the
    Gaussians in front of the camera, nearest first (the order is piecewise constant, so it is
    taken from the primal values).  Returns (H, W, 4): colour and depth.
    """
    means, colors = params["means"], params["colors"]
    radii, alphas = jnp.exp(params["log_radii"]), jax.nn.sigmoid(params["logit_opacities"])
    p_cam = (means - t) @ R
    d = p_cam[:, 2]
    H, W = intr.height, intr.width
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pix = jnp.asarray(np.stack([jj, ii], -1).reshape(-1, 2), jnp.float32)
    T = jnp.ones(H * W)
    C = jnp.zeros((H * W, 3))
    D = jnp.zeros(H * W)
    done = jnp.zeros(H * W, bool)
    for k in order:
        u = intr.fx * p_cam[k, 0] / d[k] + intr.cx
        v = intr.fy * p_cam[k, 1] / d[k] + intr.cy
        rx, ry = intr.fx * radii[k] / d[k], intr.fy * radii[k] / d[k]
        q = 0.5 * (((pix[:, 0] - u) / rx) ** 2 + ((pix[:, 1] - v) / ry) ** 2)
        a = jnp.minimum(0.99, alphas[k] * jnp.exp(-q))
        use = (a >= 1.0 / 255.0) & ~done
        test_T = T * (1.0 - a)
        stop = use & (test_T < 1e-4)
        done = done | stop
        use = use & ~stop
        w = jnp.where(use, a * T, 0.0)
        C = C + w[:, None] * colors[k]
        D = D + w * d[k]
        T = jnp.where(use, test_T, T)
    return jnp.concatenate([C, D[:, None]], -1).reshape(H, W, 4)


def depth_order(means, R, t, near=0.01):
    """Indices of the Gaussians in front of the camera (depth > ``near``), nearest first (ties by
    index): the ``order`` :func:`render_dense_jax` takes."""
    d = (np.asarray(means, np.float64) - np.asarray(t)) @ np.asarray(R)
    d = d[:, 2]
    return [int(k) for k in np.argsort(d, kind="stable") if d[k] > near]
