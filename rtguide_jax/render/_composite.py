"""Front-to-back alpha compositing of tiles, with a hand-written reverse pass.

For pixel p and the depth-sorted Gaussians of its tile (DESIGN.md):

    a_i = min(0.99, alpha_i exp(-q_i)),  q_i = ((u - u_i)^2 / rx_i^2 + (v - v_i)^2 / ry_i^2) / 2
    contributions with a_i < 1/255 are skipped;
    the pixel stops before the contribution that would bring T below 1e-4;
    C = sum_i c_i a_i T_i,  D = sum_i d_i a_i T_i,  S = sum_i a_i T_i.

The forward pass walks the tile lists in chunks inside a ``lax.while_loop`` that
stops once every pixel is saturated or the longest list is exhausted, so the
work follows the map, not the capacity.  ``lax.while_loop`` has no reverse-mode
derivative, so ``composite`` is a ``jax.custom_vjp`` whose backward pass replays
the same chunks front to back (as the 3DGS backward replays its blend), using
the closed form

    dC/da_i = c_i T_i - (C - sum_{j<=i} c_j a_j T_j) / (1 - a_i)

and likewise for D and S, so no per-pair intermediate is ever stored.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rtguide_jax.render._project import ALPHA_MAX, ALPHA_MIN, T_MIN


def tile_pixels(width: int, height: int, tile_size: int):
    """(T, P, 2) pixel-centre coordinates (u, v) of every tile, row-major tiles."""
    ntx = -(-width // tile_size)
    nty = -(-height // tile_size)
    ly, lx = jnp.meshgrid(jnp.arange(tile_size), jnp.arange(tile_size), indexing="ij")
    ty, tx = jnp.meshgrid(jnp.arange(nty), jnp.arange(ntx), indexing="ij")
    u = tx.reshape(-1, 1) * tile_size + lx.reshape(1, -1) + 0.5
    v = ty.reshape(-1, 1) * tile_size + ly.reshape(1, -1) + 0.5
    return jnp.stack([u, v], -1).astype(jnp.float32)


def untile(x, width: int, height: int, tile_size: int):
    """(T, P, ...) per-tile values -> (H, W, ...) image."""
    ntx = -(-width // tile_size)
    nty = -(-height // tile_size)
    tail = x.shape[2:]
    x = x.reshape((nty, ntx, tile_size, tile_size) + tail)
    x = jnp.moveaxis(x, 2, 1)  # (nty, ts, ntx, ts, ...)
    x = x.reshape((nty * tile_size, ntx * tile_size) + tail)
    return x[:height, :width]


def _gather_chunk(ids, start, chunk, params):
    """Gathers a chunk of each tile list: ids (T, K) -> per-slot params (T, C, ...)."""
    means2d, radii2d, alphas, colors, depths = params
    n = alphas.shape[0]
    cid = jax.lax.dynamic_slice_in_dim(ids, start, chunk, axis=1)  # (T, C)
    ok = cid < n
    safe = jnp.where(ok, cid, 0)
    return (
        cid,
        ok,
        means2d[safe],
        jnp.where(ok[..., None], radii2d[safe], 1.0),
        jnp.where(ok, alphas[safe], 0.0),
        colors[safe],
        depths[safe],
    )


def _chunk_alpha(pix, ok, m2, r2, alpha):
    """Per-pixel alphas of one chunk, for one tile.

    pix (P, 2); ok (C,); m2, r2 (C, 2); alpha (C,)  ->  a, G, raw, delta, inv  (P, C)...
    """
    inv = 1.0 / r2  # (C, 2)
    delta = pix[:, None, :] - m2[None, :, :]  # (P, C, 2)
    z = delta * inv[None]
    q = 0.5 * jnp.sum(z * z, axis=-1)  # (P, C)
    gauss = jnp.exp(-q)
    raw = alpha[None, :] * gauss
    use = ok[None, :] & (raw >= ALPHA_MIN)
    a = jnp.where(use, jnp.minimum(raw, ALPHA_MAX), 0.0)
    return a, gauss, raw, delta, inv


def _prefix(log1m, tri):
    """Inclusive cumulative sum over the chunk axis as a matmul (fast on CPU and GPU)."""
    return log1m @ tri


def _chunk_weights(T_pix, done, a, tri):
    """Blend weights of one chunk for one tile: (P,), (P,), (P, C) -> w, incl, T_before, T_new, done."""
    log1m = jnp.log1p(-a)  # (P, C); a <= 0.99 so finite
    cum = _prefix(log1m, tri)
    T_after = T_pix[:, None] * jnp.exp(cum)
    incl = (T_after >= T_MIN) & ~done[:, None]
    T_before = T_pix[:, None] * jnp.exp(cum - log1m)
    w = jnp.where(incl, a * T_before, 0.0)
    T_new = T_pix * jnp.exp(jnp.sum(jnp.where(incl, log1m, 0.0), axis=1))
    done_new = done | (T_pix * jnp.exp(cum[:, -1]) < T_MIN)
    return w, incl, T_before, T_new, done_new


def _forward(params, ids, n_steps, pixels, chunk):
    num_tiles, num_pix = pixels.shape[:2]
    tri = jnp.triu(jnp.ones((chunk, chunk), jnp.float32))

    def tile_step(pix, T_pix, done, col, dep, sil, ok, m2, r2, alpha, color, depth):
        a, *_ = _chunk_alpha(pix, ok, m2, r2, alpha)
        w, _, _, T_new, done_new = _chunk_weights(T_pix, done, a, tri)
        return T_new, done_new, col + w @ color, dep + w @ depth, sil + jnp.sum(w, axis=1)

    def cond(state):
        step, _, done, *_ = state
        return (step < n_steps) & ~jnp.all(done)

    def body(state):
        step, T_pix, done, col, dep, sil = state
        _, ok, m2, r2, alpha, color, depth = _gather_chunk(ids, step * chunk, chunk, params)
        T_pix, done, col, dep, sil = jax.vmap(tile_step)(
            pixels, T_pix, done, col, dep, sil, ok, m2, r2, alpha, color, depth
        )
        return step + 1, T_pix, done, col, dep, sil

    init = (
        jnp.int32(0),
        jnp.ones((num_tiles, num_pix), jnp.float32),
        jnp.zeros((num_tiles, num_pix), bool),
        jnp.zeros((num_tiles, num_pix, 3), jnp.float32),
        jnp.zeros((num_tiles, num_pix), jnp.float32),
        jnp.zeros((num_tiles, num_pix), jnp.float32),
    )
    _, T_pix, _, col, dep, sil = jax.lax.while_loop(cond, body, init)
    return col, dep, sil, T_pix


@functools.partial(jax.custom_vjp, nondiff_argnums=(7,))
def composite(means2d, radii2d, alphas, colors, depths, ids, n_steps, chunk, pixels):
    """Composites per-tile lists.  Returns colour (T,P,3), depth (T,P), silhouette (T,P).

    Args:
      means2d (N,2), radii2d (N,2), alphas (N,), colors (N,3), depths (N,): projected Gaussians.
      ids (T,K) int32: depth-sorted tile lists, N marks an empty slot (K a multiple of chunk).
      n_steps () int32: chunks to walk (ceil of the longest list / chunk).
      chunk: static chunk length.  pixels (T,P,2): pixel centres of each tile.
    """
    col, dep, sil, _ = _forward((means2d, radii2d, alphas, colors, depths), ids, n_steps, pixels, chunk)
    return col, dep, sil


def _composite_fwd(means2d, radii2d, alphas, colors, depths, ids, n_steps, chunk, pixels):
    params = (means2d, radii2d, alphas, colors, depths)
    col, dep, sil, _ = _forward(params, ids, n_steps, pixels, chunk)
    return (col, dep, sil), (params, ids, n_steps, pixels, col, dep, sil)


def _composite_bwd(chunk, res, cotangents):
    params, ids, n_steps, pixels, col, dep, sil = res
    g_col, g_dep, g_sil = cotangents  # (T,P,3), (T,P), (T,P)
    n = params[2].shape[0]
    num_tiles, num_pix = pixels.shape[:2]
    tri = jnp.triu(jnp.ones((chunk, chunk), jnp.float32))
    # Per pixel, the cotangent-weighted total of all three outputs.
    g_total = jnp.sum(g_col * col, -1) + g_dep * dep + g_sil * sil  # (T, P)

    def tile_step(pix, gc, gd, gs, gtot, T_pix, done, g_pre, ok, m2, r2, alpha, color, depth):
        a, gauss, raw, delta, inv = _chunk_alpha(pix, ok, m2, r2, alpha)
        w, incl, T_before, T_new, done_new = _chunk_weights(T_pix, done, a, tri)
        v = gc @ color.T + gd[:, None] * depth[None, :] + gs[:, None]  # (P, C)
        wv = w * v
        g_pre_incl = g_pre[:, None] + wv @ tri
        g_a = jnp.where(incl, T_before * v - (gtot[:, None] - g_pre_incl) / (1.0 - a), 0.0)
        # Skipped (a = 0) and clamped (a = 0.99) contributions pass no gradient to alpha, mean, radius.
        g_a = jnp.where((a > 0.0) & (raw < ALPHA_MAX), g_a, 0.0)
        g_raw = g_a * a  # d a / d(log raw) where active
        g_alpha = jnp.sum(g_a * gauss, axis=0)  # (C,)
        zz = delta * inv[None]  # (P, C, 2)
        g_m2 = jnp.sum(g_raw[..., None] * zz * inv[None], axis=0)  # (C, 2)
        g_r2 = jnp.sum(g_raw[..., None] * zz * zz * inv[None], axis=0)  # (C, 2)
        g_color = w.T @ gc  # (C, 3)
        g_depth = w.T @ gd  # (C,)
        g_pre = g_pre + jnp.sum(wv, axis=1)
        return T_new, done_new, g_pre, g_m2, g_r2, g_alpha, g_color, g_depth

    def cond(state):
        step, _, done, *_ = state
        return (step < n_steps) & ~jnp.all(done)

    def body(state):
        step, T_pix, done, g_pre, grads = state
        cid, ok, m2, r2, alpha, color, depth = _gather_chunk(ids, step * chunk, chunk, params)
        T_pix, done, g_pre, *slot_grads = jax.vmap(tile_step)(
            pixels, g_col, g_dep, g_sil, g_total, T_pix, done, g_pre, ok, m2, r2, alpha, color, depth
        )
        target = jnp.where(ok, cid, n).reshape(-1)
        grads = tuple(
            acc.at[target].add(sg.reshape((-1,) + sg.shape[2:]), mode="drop")
            for acc, sg in zip(grads, slot_grads)
        )
        return step + 1, T_pix, done, g_pre, grads

    zeros = tuple(jnp.zeros_like(p) for p in params)
    init = (
        jnp.int32(0),
        jnp.ones((num_tiles, num_pix), jnp.float32),
        jnp.zeros((num_tiles, num_pix), bool),
        jnp.zeros((num_tiles, num_pix), jnp.float32),
        zeros,
    )
    *_, grads = jax.lax.while_loop(cond, body, init)
    g_m2, g_r2, g_alpha, g_color, g_depth = grads
    return (g_m2, g_r2, g_alpha, g_color, g_depth, None, None, None)


composite.defvjp(_composite_fwd, _composite_bwd)
