"""Slow, obviously correct NumPy references used as test oracles (and benchmark baselines)."""

from __future__ import annotations

import numpy as np


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def render_dense(means, colors, log_radii, logit_opacities, active, intr, R, t, near=0.01):
    """Every Gaussian at every pixel, sequential front-to-back blend in float64.

    Follows DESIGN.md literally: project, sort by depth, a = min(0.99, alpha exp(-q)),
    skip a < 1/255, stop before T would drop below 1e-4.
    """
    means = np.asarray(means, np.float64)
    colors = np.asarray(colors, np.float64)
    radii = np.exp(np.asarray(log_radii, np.float64))
    alphas = sigmoid(np.asarray(logit_opacities, np.float64))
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
    return color, depth, sil
