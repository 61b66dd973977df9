"""Front-to-back alpha compositing of tiles, with a hand-written reverse pass.

For pixel p and the depth-sorted Gaussians of its tile (docs/conventions.md):

    a_i = min(0.99, alpha_i exp(-q_i)),  q_i = ((u - u_i)^2 / rx_i^2 + (v - v_i)^2 / ry_i^2) / 2
    contributions with a_i < 1/255 are skipped;
    the pixel stops before the contribution that would bring T below 1e-4;
    C = sum_i c_i a_i T_i,  D = sum_i d_i a_i T_i,  S = sum_i a_i T_i.

The forward pass walks the tile lists in chunks inside ``lax.while_loop``s that
stop once every pixel is saturated or the lists are exhausted, so the work
follows the map, not the capacity; tiles are walked in ``TILE_GROUPS`` groups of
similar list length, so one crowded tile does not make all tiles walk its length.  Within a chunk everything is computed vectorised (T, C, P): the
transmittances as a cumulative product along the chunk,

    P_i = T_0 prod_{j<=i} (1 - a_j),   used_i = a_i > 0 and P_i >= 1e-4,   w_i = a_i P_{i-1},

which is the 3DGS loop's stopping rule (P only falls, so the first contribution
that would bring T below 1e-4 ends the pixel and nothing after it is used).  The
products are associated differently from the loop's, so they agree to float32
rounding, not bit for bit; measured 5-15% faster than an unrolled sequential blend
on the mapper's views (CPU).  ``lax.while_loop`` has no reverse-mode
derivative, so ``composite`` is a ``jax.custom_vjp`` whose backward pass replays
the same chunks front to back (as the 3DGS backward replays its blend), using
the closed form

    dC/da_i = c_i T_i - (C - sum_{j<=i} c_j a_j T_j) / (1 - a_i)

and likewise for D and S, so no per-pair intermediate is ever stored.
:func:`jacobian_moments` replays the blend the same way for the exact information metrics
(``info.jacobian_sq_norms``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rtguide_jax.render.projection import ALPHA_MAX, ALPHA_MIN, T_MIN

# Groups of tiles (sorted by list length) that walk their lists apart; 1 walks every tile in
# lockstep.  16: 7% less gradient wall time than 8 on the mapper's views (CPU).  Read when a
# composite is traced.
TILE_GROUPS = 16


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


def _chunk_alpha(pixels, ok, m2, r2, alpha):
    """Alphas of one chunk for every tile, laid out (T, C, P) so that slices are contiguous.

    pixels (T, P, 2); ok (T, C); m2, r2 (T, C, 2); alpha (T, C).
    Returns a (clamped, skipped -> 0), gauss = exp(-q), raw = alpha * gauss, and the
    scaled offsets zu, zv = (pixel - mean) / radius, all (T, C, P).
    """
    inv = 1.0 / r2
    zu = (pixels[:, None, :, 0] - m2[:, :, 0:1]) * inv[:, :, 0:1]
    zv = (pixels[:, None, :, 1] - m2[:, :, 1:2]) * inv[:, :, 1:2]
    gauss = jnp.exp(-0.5 * (zu * zu + zv * zv))
    raw = alpha[:, :, None] * gauss
    a = jnp.where(ok[:, :, None] & (raw >= ALPHA_MIN), jnp.minimum(raw, ALPHA_MAX), 0.0)
    return a, gauss, raw, zu, zv


def _blend_step(a, T, done):
    """One contribution, exactly as the 3DGS blend loop: (T, P) arrays in and out."""
    test_T = T * (1.0 - a)
    done = done | ((a > 0.0) & (test_T < T_MIN))
    use = (a > 0.0) & ~done
    w = jnp.where(use, a * T, 0.0)
    return w, use, jnp.where(use, test_T, T), done


def _chunk_weights(a, T, done, t_stop=0.0):
    """Vectorised blend of one chunk: alphas ``a`` (T, C, P), transmittance ``T`` and ``done`` (T, P).

    Returns the weights w = a T_before (T, C, P), which contributions are used, T_before, the
    transmittance after each contribution P, and ``live`` (alpha above the skip threshold in a
    pixel not yet saturated)."""
    P = T[:, None, :] * jnp.cumprod(1.0 - a, axis=1)
    Tb = jnp.concatenate([T[:, None, :], P[:, :-1]], 1)
    live = (a > 0.0) & ~done[:, None, :]
    use = live & (P >= T_MIN)
    if t_stop > 0:  # static: the default render carries no early-stop test
        use = use & (Tb >= t_stop)
    w = jnp.where(use, a * Tb, 0.0)
    return w, use, Tb, P, live


def _chunk_end(T, done, use, P, live, t_stop=0.0):
    """(T, P) transmittance and saturation after a chunk: T after the last used contribution."""
    T = jnp.minimum(T, jnp.min(jnp.where(use, P, 1.0), 1))
    done = done | jnp.any(live & (P < T_MIN), 1)
    return T, (done | (T < t_stop)) if t_stop > 0 else done


def _loop(n_steps, done_index, body, init):
    """Walks chunks until n_steps or until every pixel is saturated."""

    def cond(state):
        return (state[0] < n_steps) & ~jnp.all(state[done_index])

    return jax.lax.while_loop(cond, body, init)


def _tile_steps(ids, n, chunk):
    """(T,) chunks each tile list needs (lists are front-packed, ``n`` marks empty slots)."""
    return (jnp.sum(ids < n, axis=1, dtype=jnp.int32) + chunk - 1) // chunk


def _grouped_loop(n_steps, steps, body, tile, targs, glob, *, done_index, groups=None):
    """Walks chunks as :func:`_loop`, but each group of tiles only as far as its own lists go.

    Tiles in lockstep all walk as many chunks as the longest list (a close wall in one corner
    of the view makes every tile walk its 1000 Gaussians).  Instead the tiles are sorted by
    list length and cut into ``groups`` (default ``TILE_GROUPS``) groups of equal (static)
    size; a loop over the groups gathers each group's per-tile state, walks it as far as the
    group's longest list (or until all its pixels are saturated) and scatters it back.  One
    compiled body serves all groups.  A tile walking past the end of its list blends nothing,
    so the result is the lockstep result (to float rounding: XLA may vectorise a chunk's sums
    differently for another group size).

    body(step, tile, targs, glob) -> (tile, glob): ``tile`` and ``targs`` are tuples of
    per-tile arrays (leading axis T), ``glob`` anything carried whole (e.g. gradient sums).
    """
    tmap = jax.tree_util.tree_map
    groups = TILE_GROUPS if groups is None else groups
    num = steps.shape[0]
    n_groups = max(1, min(groups, num))
    size = -(-num // n_groups)
    pad = n_groups * size - num
    if pad:  # padding tiles sort last; integer fields (the lists) get the largest id: empty

        def grow(x):
            fill = jnp.iinfo(x.dtype).max if jnp.issubdtype(x.dtype, jnp.integer) else 0
            return jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)])

        steps = jnp.concatenate([steps, jnp.zeros((pad,), steps.dtype)])
        tile, targs = tmap(grow, tile), tmap(grow, targs)
    order = jnp.argsort(-steps)
    longest = steps[order]

    def group(k, carry):
        tile, glob = carry
        idx = jax.lax.dynamic_slice_in_dim(order, k * size, size)
        end = jnp.minimum(longest[k * size], n_steps)
        sub, sargs = tmap(lambda x: x[idx], tile), tmap(lambda x: x[idx], targs)

        def cond(state):
            return (state[0] < end) & ~jnp.all(state[1][done_index])

        def walk(state):
            step, sub, glob = state
            sub, glob = body(step, sub, sargs, glob)
            return step + 1, sub, glob

        _, sub, glob = jax.lax.while_loop(cond, walk, (jnp.int32(0), sub, glob))
        return tmap(lambda x, y: x.at[idx].set(y), tile, sub), glob

    tile, glob = jax.lax.fori_loop(0, n_groups, group, (tile, glob))
    if pad:
        tile = tmap(lambda x: x[:num], tile)
    return tile, glob


def _forward(params, ids, n_steps, pixels, chunk, t_stop=0.0):
    num_tiles, num_pix = pixels.shape[:2]

    def body(step, tile, targs, glob):
        T, done, col, dep, sil = tile
        tids, tpix = targs
        _, ok, m2, r2, alpha, color, depth = _gather_chunk(tids, step * chunk, chunk, params)
        a, *_ = _chunk_alpha(tpix, ok, m2, r2, alpha)
        w, use, Tb, P, live = _chunk_weights(a, T, done, t_stop)
        col = col + jnp.stack([jnp.sum(w * color[:, :, k, None], 1) for k in range(3)], -1)
        dep = dep + jnp.sum(w * depth[:, :, None], 1)
        sil = sil + jnp.sum(w, 1)
        T, done = _chunk_end(T, done, use, P, live, t_stop)
        return (T, done, col, dep, sil), glob

    init = (
        jnp.ones((num_tiles, num_pix), jnp.float32),
        jnp.zeros((num_tiles, num_pix), bool),
        jnp.zeros((num_tiles, num_pix, 3), jnp.float32),
        jnp.zeros((num_tiles, num_pix), jnp.float32),
        jnp.zeros((num_tiles, num_pix), jnp.float32),
    )
    steps = _tile_steps(ids, params[2].shape[0], chunk)
    (T, _, col, dep, sil), _ = _grouped_loop(n_steps, steps, body, init, (ids, pixels), (), done_index=1)
    return col, dep, sil, T


@functools.partial(jax.custom_vjp, nondiff_argnums=(7, 9))
def composite(means2d, radii2d, alphas, colors, depths, ids, n_steps, chunk, pixels, t_stop=0.0):
    """Composites per-tile lists.  Returns colour (T,P,3), depth (T,P), silhouette (T,P).

    Args:
      means2d (N,2), radii2d (N,2), alphas (N,), colors (N,3), depths (N,): projected Gaussians.
      ids (T,K) int32: depth-sorted tile lists, N marks an empty slot (K a multiple of chunk).
      n_steps () int32: chunks to walk (ceil of the longest list / chunk).
      chunk: static chunk length.  pixels (T,P,2): pixel centres of each tile.
      t_stop: static early end: a pixel also stops once its transmittance has fallen below
        t_stop (after the contribution that took it there); 0 keeps 3DGS's rule alone.
    """
    col, dep, sil, _ = _forward((means2d, radii2d, alphas, colors, depths), ids, n_steps, pixels, chunk, t_stop)
    return col, dep, sil


def _composite_fwd(means2d, radii2d, alphas, colors, depths, ids, n_steps, chunk, pixels, t_stop):
    params = (means2d, radii2d, alphas, colors, depths)
    col, dep, sil, _ = _forward(params, ids, n_steps, pixels, chunk, t_stop)
    return (col, dep, sil), (params, ids, n_steps, pixels, col, dep, sil)


def _composite_bwd(chunk, t_stop, res, cotangents):
    params, ids, n_steps, pixels, col, dep, sil = res
    g_col, g_dep, g_sil = cotangents  # (T,P,3), (T,P), (T,P)
    n = params[2].shape[0]
    num_tiles, num_pix = pixels.shape[:2]
    # Per pixel, the cotangent-weighted total of all three outputs.
    g_total = jnp.sum(g_col * col, -1) + g_dep * dep + g_sil * sil  # (T, P)

    def body(step, tile, targs, grads):
        T, done, g_pre = tile
        tids, tpix, g_col, g_dep, g_sil, g_total = targs
        cid, ok, m2, r2, alpha, color, depth = _gather_chunk(tids, step * chunk, chunk, params)
        a, gauss, raw, zu, zv = _chunk_alpha(tpix, ok, m2, r2, alpha)
        # v = d(output . cotangent) / d(weight) of each contribution, (T, C, P).
        v = (sum(g_col[:, None, :, k] * color[:, :, k, None] for k in range(3))
             + depth[:, :, None] * g_dep[:, None] + g_sil[:, None])
        w, use, Tb, P, live = _chunk_weights(a, T, done, t_stop)
        cum = g_pre[:, None, :] + jnp.cumsum(w * v, axis=1)
        g_pre = cum[:, -1]
        ok_a = use & (raw < ALPHA_MAX)
        # dL/da_i = T_i v_i - (sum_{j > i} w_j v_j) / (1 - a_i); clamped and skipped pass nothing.
        g_a = jnp.where(ok_a, Tb * v - (g_total[:, None, :] - cum) / (1.0 - a), 0.0)
        T, done = _chunk_end(T, done, use, P, live, t_stop)
        g_raw = g_a * a  # d/d(log raw): a = raw where live
        inv = 1.0 / r2  # (T, C, 2)
        g_alpha = jnp.sum(g_a * gauss, -1)
        g_m2 = jnp.stack([jnp.sum(g_raw * zu, -1), jnp.sum(g_raw * zv, -1)], -1) * inv
        g_r2 = jnp.stack([jnp.sum(g_raw * zu * zu, -1), jnp.sum(g_raw * zv * zv, -1)], -1) * inv
        g_color = jnp.stack([jnp.sum(w * g_col[:, None, :, k], -1) for k in range(3)], -1)
        g_depth = jnp.sum(w * g_dep[:, None], -1)
        target = jnp.where(ok, cid, n).reshape(-1)
        grads = tuple(
            acc.at[target].add(sg.reshape((-1,) + sg.shape[2:]), mode="drop")
            for acc, sg in zip(grads, (g_m2, g_r2, g_alpha, g_color, g_depth))
        )
        return (T, done, g_pre), grads

    init = (
        jnp.ones((num_tiles, num_pix), jnp.float32),
        jnp.zeros((num_tiles, num_pix), bool),
        jnp.zeros((num_tiles, num_pix), jnp.float32),
    )
    targs = (ids, pixels, g_col, g_dep, g_sil, g_total)
    _, grads = _grouped_loop(n_steps, _tile_steps(ids, n, chunk), body, init, targs,
                            tuple(jnp.zeros_like(p) for p in params), done_index=1)
    g_m2, g_r2, g_alpha, g_color, g_depth = grads
    return (g_m2, g_r2, g_alpha, g_color, g_depth, None, None, None)


composite.defvjp(_composite_fwd, _composite_bwd)


def jacobian_moments(params, ids, n_steps, pixels, chunk, outputs, width, height, rgb_only: bool = False):
    """Per-Gaussian second moments of the blend's Jacobian over the image: M (N,5,5), b (N,5), c (N,).

    A replay of the forward blend (one contribution at a time, as the 3DGS loop) that gives
    ``info.jacobian_sq_norms`` what it needs of each Gaussian i without a per-pixel VJP.  With,
    per pixel p of i's tiles inside the ``width`` x ``height`` image, y_p = (C, D) (4 outputs),
    w_p = a_p T_p, and q_p = d a_p / d(u, v, rx, ry, alpha) of i's 2-D quantities:

        M = sum_p |dy_p/da_p|^2 q_p q_p^T,   b = sum_p (dD_p/da_p) w_p q_p,   c = sum_p w_p^2

    (dy/da by the closed form of the module docstring; clamped and skipped contributions pass
    nothing).  ``params`` = (means2d, radii2d, alphas, colors, depths) and ``ids``, ``n_steps``,
    ``chunk``, ``pixels`` as for :func:`composite` (with t_stop 0); ``outputs`` = its colour
    (T,P,3) and depth (T,P).  ``rgb_only``: y_p = C alone (3 outputs, as FisherRF), so b = 0.
    """
    n = params[2].shape[0]
    # Partial tiles hang over the image's edge: their outside pixels are no measurement.
    inside = ((pixels[..., 0] < width) & (pixels[..., 1] < height)).astype(jnp.float32)[:, None, :]  # (T, 1, P)
    num_tiles, num_pix = pixels.shape[:2]
    col, dep = outputs  # (T, P, 3), (T, P)
    final = jnp.concatenate([col, dep[..., None]], -1)  # (T, P, 4)

    def body(state):
        step, T, done, pre, acc = state
        cid, ok, m2, r2, alpha, color, depth = _gather_chunk(ids, step * chunk, chunk, params)
        a, gauss, raw, zu, zv = _chunk_alpha(pixels, ok, m2, r2, alpha)
        value = jnp.concatenate([color, depth[..., None]], -1)  # (T, C, 4)
        ws, dydas = [], []
        for c in range(chunk):
            a_c = a[:, c]
            T_before = T
            w, use, T, done = _blend_step(a_c, T, done)
            pre = pre + w[..., None] * value[:, c, None, :]
            live = (use & (raw[:, c] < ALPHA_MAX))[..., None]
            dyda = jnp.where(live, T_before[..., None] * value[:, c, None, :] - (final - pre) / (1.0 - a_c[..., None]), 0.0)
            ws.append(w)
            dydas.append(dyda)
        w = jnp.stack(ws, 1) * inside  # (T, C, P)
        dyda = jnp.stack(dydas, 1) * inside[..., None]  # (T, C, P, 4)
        inv = 1.0 / r2  # (T, C, 2)
        q = jnp.stack([a * zu * inv[..., 0:1], a * zv * inv[..., 1:2], a * zu * zu * inv[..., 0:1],
                       a * zv * zv * inv[..., 1:2], gauss], -1)  # d a / d(u, v, rx, ry, alpha), (T, C, P, 5)
        s2 = jnp.sum(dyda[..., :3] * dyda[..., :3], -1) if rgb_only else jnp.sum(dyda * dyda, -1)
        # Written out: XLA's CPU dot is a poor kernel for these tiny batched contractions (an
        # einsum took 1.1 ms a chunk against 0.7 ms at 48 tiles x 16 x 64 pixels).
        sq = s2[..., None] * q
        M = jnp.sum(sq[..., :, None] * q[..., None, :], 2)  # (T, C, 5, 5)
        b = jnp.sum((dyda[..., 3] * w * (0.0 if rgb_only else 1.0))[..., None] * q, 2)  # (T, C, 5)
        cw = jnp.sum(w * w, -1)
        target = jnp.where(ok, cid, n).reshape(-1)
        acc = tuple(x.at[target].add(y.reshape((-1,) + y.shape[2:]), mode="drop") for x, y in zip(acc, (M, b, cw)))
        return step + 1, T, done, pre, acc

    init = (jnp.int32(0), jnp.ones((num_tiles, num_pix)), jnp.zeros((num_tiles, num_pix), bool),
            jnp.zeros((num_tiles, num_pix, 4)), (jnp.zeros((n, 5, 5)), jnp.zeros((n, 5)), jnp.zeros((n,))))
    *_, acc = _loop(n_steps, 2, body, init)
    return acc


def contribution_counts(params, ids, n_steps, pixels, chunk, width, height):
    """Per Gaussian, the pixels of the ``width`` x ``height`` image its contribution reaches:
    (used (N,), unclamped (N,)) float32 counts.

    "Used" is the blend's rule (a >= 1/255, before the pixel saturates, occlusion included), so a
    Gaussian's used pixels are where its column of the Jacobian of (C, D) is nonzero; "unclamped"
    leaves out the contributions clamped at a = 0.99, where only the depth row of that column is
    nonzero (d a / d theta = 0 there; dD/dd = w is not).  A forward replay as :func:`composite`
    (t_stop 0), for the sparsity pattern of ``info``'s links.
    """
    n = params[2].shape[0]
    inside = ((pixels[..., 0] < width) & (pixels[..., 1] < height))[:, None, :]  # (T, 1, P)
    num_tiles, num_pix = pixels.shape[:2]

    def body(state):
        step, T, done, acc = state
        cid, ok, m2, r2, alpha, _, _ = _gather_chunk(ids, step * chunk, chunk, params)
        a, _, raw, _, _ = _chunk_alpha(pixels, ok, m2, r2, alpha)
        _, use, _, P, live = _chunk_weights(a, T, done)
        counted = use & inside
        per = (jnp.sum(counted, -1, dtype=jnp.float32), jnp.sum(counted & (raw < ALPHA_MAX), -1, dtype=jnp.float32))
        target = jnp.where(ok, cid, n).reshape(-1)
        acc = tuple(x.at[target].add(y.reshape(-1), mode="drop") for x, y in zip(acc, per))
        T, done = _chunk_end(T, done, use, P, live)
        return step + 1, T, done, acc

    init = (jnp.int32(0), jnp.ones((num_tiles, num_pix)), jnp.zeros((num_tiles, num_pix), bool),
            (jnp.zeros((n,)), jnp.zeros((n,))))
    *_, acc = _loop(n_steps, 2, body, init)
    return acc


def deal_tiles(ids, n, chunk, devices: int):
    """(devices, T') tile indices, T' = ceil(T / devices): the tiles dealt by list length (the
    longest to device 0, the next to device 1, ...) so that each device gets as much work.
    Indices >= T are padding tiles (empty lists)."""
    steps = _tile_steps(ids, n, chunk)
    pad = -steps.shape[0] % devices
    steps = jnp.concatenate([steps, jnp.full((pad,), -1, steps.dtype)])  # padding deals last
    return jnp.argsort(-steps).reshape(-1, devices).T

