"""Information gain (paper Sec. IV-A): the cheap heuristic and the exact metrics it stands for.

* Uncertainty bookkeeping: u = |mu_after - mu_before| of each Gaussian over a mapping round;
  a Gaussian that did not move keeps its last nonzero value (the paper's bookkeeping).  A new
  Gaussian that has not moved yet starts at the mean u of the Gaussians that moved this round
  (the paper is silent; new Gaussians sit where the map is least known, so they start neither
  certain nor maximal).  Variants: ``l2`` (default), ``sq`` (squared, the derivation of eq. 9).
* Classes H / L / O: u > mean + 0.5 std, u < mean - 0.5 std, the rest, where mean and std are
  taken over the active Gaussians outside the ground band (which are left out of planning).
* ``view_utility``: xi(x) = |H and visible| - lambda_xi |L and visible| (eq. 10), or the
  ``sum`` of u over visible Gaussians (RT-GuIDE-sum); written for one pose, vmapped.
* ``jacobian_sq_norms``: diag(J^T J) exactly, J the Jacobian of the rendered colour and depth
  (4 channels per pixel) with respect to all 8 parameters of every Gaussian.  Each pixel
  depends only on its tile's Gaussians, so a replay of the blend accumulates, per Gaussian,
  the 5x5 second moment of d a / d(2-D parameters) over its pixels
  (``render.compositing.jacobian_moments``), which the per-Gaussian
  projection Jacobian then maps to the 8 parameters: exact, in one pass, no per-pixel VJPs.
* ``exact_trace`` = Tr(J Var J^T) = sum(Var * diag(J^T J)) for diagonal Var (eq. 9);
  ``hutchinson_trace`` estimates it with VJPs of random output-space probes;
  ``fisher_score`` is FisherRF's sum(diag(J^T J)_candidate / (H_train + lambda)).
* ``link_scores``: the paper's chain of approximations from eq. 9 to eq. 10, link by link, on
  the same Gaussians (the planning mask), image and Var (:data:`LINKS`): the exact trace, the
  trace with J replaced by its 0/1 sparsity pattern B, the sum of Var over Gaussians with a
  nonzero column, the same over the paper's v(x, g), and eq. 10 with and without occlusion.

Non-finite inputs are left out, never propagated (finite inputs get exactly the answers they got
before these rules):

* A Gaussian with a NaN or inf parameter (``Gaussians.valid_mask``) is in no class (EXCLUDED), is
  visible from no pose, adds nothing to any utility, has a zero column of J (diag(J^T J) = 0) and
  adds nothing to a trace or a Fisher score.
* A NaN or inf u leaves its Gaussian out of the classes (EXCLUDED: not in the mean and std, in
  neither H nor L, not summed by mode "sum").
* In a trace, a term Var * diag(J^T J) that is not finite (a NaN or inf variance, which times
  the zero column of a left-out Gaussian is NaN) is left out; in a Fisher score, so is a term
  h / (H_train + lambda) that is not finite (a NaN in H_train).
* A pose with a NaN or inf entry sees nothing: no Gaussian is visible from it, its utility is 0
  and diag(J^T J) is zero.
* In ``visible(depth_image=...)``, a NaN depth reads as no measurement (as 0 does).
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax.render.binning import bin_gaussians
from rtguide_jax.render.compositing import composite, contribution_counts, jacobian_moments, tile_pixels
from rtguide_jax.render.projection import ALPHA_MIN, project
from rtguide_jax.render.renderer import check_inputs, default_max_pairs
from rtguide_jax.types import Gaussians, Intrinsics, Pose, capacity_bucket

HIGH, OTHER, LOW, EXCLUDED = 2, 1, 0, -1


# ------------------------------------------------------------ bookkeeping

class Uncertainty(NamedTuple):
    value: jax.Array  # (N,) float32 u per slot (0 for free slots)
    seen: jax.Array  # (N,) bool: the slot's Gaussian has been through a mapping round


def init_uncertainty(capacity: int) -> Uncertainty:
    return Uncertainty(jnp.zeros((capacity,), jnp.float32), jnp.zeros((capacity,), bool))


def update_uncertainty(state: Uncertainty, means_before, means_after, active, *, kind: str = "l2",
                       fresh: str = "displacement", touched=None, per_step: bool = False,
                       eps: float = 1e-9) -> Uncertainty:
    """One mapping round's bookkeeping.  Grows with the map's capacity (padding free slots).

    Args:
      state: previous Uncertainty (any capacity <= the map's).
      means_before, means_after: (N, 3) means around the round (new Gaussians included in both).
      active: (N,) mask of Gaussians alive after the round (pruned slots reset).
      kind: "l2" for |d mu|, "sq" for |d mu|^2.
      fresh: what a Gaussian's first round (the one it was born in) records.  "displacement":
        its displacement, as for any other Gaussian.  "mean": the mean u of the Gaussians that
        had been through a round before and moved in this one; the birth round's displacement
        is not recorded, since a fresh Adam state makes the first steps of every new Gaussian
        about lr long whatever its gradient (a property of the optimiser, not of the map).
      touched: optional (N,) count of the round's iterations in which each mean received a
        gradient (``MapUpdate.touched``).  Given, a Gaussian "moved" (records a new value) only
        when it was touched: one out of every view of the round keeps its value although Adam's
        momentum still drifts it (the paper's "Gaussians that remain unchanged ... retain their
        previously computed displacement values", read as "not updated by a gradient").
        None: moved means displaced by more than ``eps`` (the default).
      per_step: with ``touched``, record the displacement per touched iteration (Adam's steps
        are about lr long whatever the gradient, so a round's displacement otherwise counts how
        often a Gaussian was drawn rather than how unsettled it is).
    """
    if kind not in ("l2", "sq"):
        raise ValueError(f"unknown uncertainty kind {kind!r}; use 'l2' or 'sq'")
    if fresh not in ("displacement", "mean"):
        raise ValueError(f"unknown fresh rule {fresh!r}; use 'displacement' or 'mean'")
    means_before = jnp.asarray(means_before, jnp.float32)
    means_after = jnp.asarray(means_after, jnp.float32)
    n = means_after.shape[0]
    chex.assert_shape([means_before, means_after], (n, 3))
    active = jnp.asarray(active) > 0.5 if jnp.asarray(active).dtype != bool else jnp.asarray(active)
    value, seen = state
    if value.shape[0] < n:
        pad = n - value.shape[0]
        value = jnp.concatenate([value, jnp.zeros((pad,), value.dtype)])
        seen = jnp.concatenate([seen, jnp.zeros((pad,), bool)])
    if per_step and touched is None:
        raise ValueError("per_step needs the round's touched counts")
    sq = jnp.sum((means_after - means_before) ** 2, axis=-1)
    if touched is not None:
        touched = jnp.asarray(touched, jnp.int32)
        chex.assert_shape(touched, (n,))
        if per_step:  # the displacement per touched iteration
            sq = sq / jnp.maximum(touched, 1).astype(jnp.float32) ** 2
    disp = sq if kind == "sq" else jnp.sqrt(sq)
    moved = active & ((disp > eps) if touched is None else (touched > 0))
    born = active & ~seen
    if fresh == "mean":
        # The movers that existed before this round set the newborns' value (all movers in
        # the first round, when every Gaussian is new).
        ref = moved & ~born
        ref = jnp.where(jnp.any(ref), ref, moved)
        new = born
    else:
        ref, new = moved, born & ~moved
    value = jnp.where(moved, disp, value)
    n_ref = jnp.sum(ref)
    fresh_value = jnp.where(n_ref > 0, jnp.sum(jnp.where(ref, disp, 0.0)) / jnp.maximum(n_ref, 1), 0.0)
    value = jnp.where(new, fresh_value, value)
    value = jnp.where(active, value, 0.0)
    return Uncertainty(value, active)


def planning_mask(g: Gaussians, *, ground_band: float = 0.1) -> jax.Array:
    """(N,) bool: active Gaussians above the ground band (z > ground_band) used for planning."""
    return g.valid_mask() & (g.means[:, 2] > ground_band)


def classify(u, mask) -> jax.Array:
    """(N,) int: HIGH / OTHER / LOW by mean +- 0.5 std over ``mask``; EXCLUDED outside it, and
    where u is NaN or inf (such a u takes no part in the mean and std either)."""
    u = jnp.asarray(u, jnp.float32)
    m = jnp.asarray(mask, bool) & jnp.isfinite(u)  # a NaN or inf u is in no class
    count = jnp.maximum(jnp.sum(m), 1)
    mean = jnp.sum(jnp.where(m, u, 0.0)) / count
    std = jnp.sqrt(jnp.sum(jnp.where(m, (u - mean) ** 2, 0.0)) / count)
    cls = jnp.where(u > mean + 0.5 * std, HIGH, jnp.where(u < mean - 0.5 * std, LOW, OTHER))
    return jnp.where(m, cls, EXCLUDED).astype(jnp.int32)


# ---------------------------------------------------------------- utility

def view_terms(g: Gaussians):
    """The pose-independent part of :func:`visible`, as ``render.projection.project`` computes it:
    (means (N, 3), margin (N,), ok (N,)): the sanitised means; footprint * radius in metres, how
    far beyond an image edge a Gaussian still reaches there (its footprint where alpha >= 1/255
    is ``margin * f / depth`` pixels); whether it can be seen at all (``valid_mask``, alpha >
    1/255 and a radius > 0)."""
    valid = g.valid_mask()
    means = jnp.where(valid[:, None], g.means, 0.0)
    radius = jnp.exp(jnp.where(valid, g.log_radii, 0.0))
    alpha = jax.nn.sigmoid(jnp.where(valid, g.logit_opacities, -30.0))
    log_ratio = jnp.log(jnp.maximum(alpha, 1e-30)) - jnp.log(ALPHA_MIN)
    margin = jnp.sqrt(2.0 * jnp.maximum(log_ratio, 0.0)) * radius
    return means, margin, valid & (log_ratio > 0.0) & (radius > 0.0)


def image_planes(intr: Intrinsics, pose: Pose, max_range: float, near: float = 0.01):
    """The frustum of :func:`visible` as six planes in the world: (normals (6, 3), offsets (6,),
    margin factors (6,)), a Gaussian being visible when ``normals @ mean + offsets + factors *
    margin`` is >= 0 on every plane (> 0 on the first): in front of ``near``, within
    ``max_range`` of depth, and its footprint past none of the four image edges (each edge's test
    on the projection, u + f margin / z >= 0.5 and so on, times the depth z > 0)."""
    ax, ay, az = pose.R[:, 0], pose.R[:, 1], pose.R[:, 2]  # the camera's axes in the world
    normals = jnp.stack([az, -az,
                         intr.fx * ax + (intr.cx - 0.5) * az, -intr.fx * ax + (intr.width - 0.5 - intr.cx) * az,
                         intr.fy * ay + (intr.cy - 0.5) * az, -intr.fy * ay + (intr.height - 0.5 - intr.cy) * az])
    offsets = -(normals[:, 0] * pose.t[0] + normals[:, 1] * pose.t[1] + normals[:, 2] * pose.t[2])
    offsets = offsets + jnp.array([-near, max_range, 0.0, 0.0, 0.0, 0.0], jnp.float32)
    return normals, offsets, jnp.array([0.0, 0.0, intr.fx, intr.fx, intr.fy, intr.fy], jnp.float32)


def in_image(means, margin, ok, intr: Intrinsics, pose: Pose, *, max_range: float = 5.0, near: float = 0.01):
    """(N,) bool from :func:`view_terms`: in front (depth > near), within ``max_range`` and the
    footprint touching the image, on the camera-frame coordinates (the planes of
    :func:`image_planes`; multiplied out by the depth, no division)."""
    # ``pose.to_camera`` written per coordinate: the (N, 3) layout costs 4x in this loop.
    dx, dy, dz = means[..., 0] - pose.t[0], means[..., 1] - pose.t[1], means[..., 2] - pose.t[2]
    R = pose.R
    x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
    y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
    z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
    mx, my = intr.fx * margin, intr.fy * margin
    return (ok & (z > near) & (z <= max_range)
            & (intr.fx * x + (intr.cx - 0.5) * z + mx >= 0.0)
            & (-intr.fx * x + (intr.width - 0.5 - intr.cx) * z + mx >= 0.0)
            & (intr.fy * y + (intr.cy - 0.5) * z + my >= 0.0)
            & (-intr.fy * y + (intr.height - 0.5 - intr.cy) * z + my >= 0.0))


def visible(g: Gaussians, intr: Intrinsics, pose: Pose, *, max_range: float = 5.0, near: float = 0.01,
            depth_image=None, depth_tolerance: float = 0.1):
    """(N,) bool v(x, g) for one pose: in front, within range, its projection inside the image.

    "Inside the image" is the renderer's footprint (where a >= 1/255) touching the image, so
    every Gaussian with a nonzero Jacobian column at the pose counts as visible.  With
    ``depth_image`` (H, W) (e.g. rendered depth / silhouette at the pose) a Gaussian whose
    centre projects into the image must also lie no farther than that depth + tolerance there
    (a depth of 0 or NaN there is no measurement: it hides nothing).

    A Gaussian with a non-finite parameter is visible from no pose, and a pose with a non-finite
    entry sees no Gaussian (the renderer's projection culls both).
    """
    vis = in_image(*view_terms(g), intr, pose, max_range=max_range, near=near)
    if depth_image is not None:
        proj = project(g, intr, pose, near=near)
        u, v, d = proj.means2d[:, 0], proj.means2d[:, 1], proj.depths
        on = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        j = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, intr.width - 1)
        i = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, intr.height - 1)
        ref = depth_image[i, j]
        vis = vis & (~on | (ref <= 0) | jnp.isnan(ref) | (d <= ref + depth_tolerance))
    return vis


class Occlusion(NamedTuple):
    """Occlusion-aware visibility: a coarse z-buffer of the Gaussians' centres at the pose.

    The image is cut into ``cell`` x ``cell`` pixel blocks; a block's depth is the nearest centre
    of a visible Gaussian projecting into it.  A Gaussian whose centre projects into the image is
    visible only when it lies no farther than that depth + ``tolerance`` (metres): Gaussians
    behind a wall of nearer Gaussians do not count.  (Cheaper than rendering each candidate's
    depth; the renderer's depth could stand in via ``visible(depth_image=...)``.)
    """

    cell: int = 8
    tolerance: float = 0.2


def zbuffer_parts(g, intr, pose, max_range, occ: Occlusion):
    """What :func:`zbuffer` takes, for one pose: (block ids (N,), centre depths (N,), on-image (N,),
    visible (N,), n_blocks): the ``occ.cell``-pixel block each centre projects into, and whether
    it projects into the image at all."""
    proj = project(g, intr, pose, near=0.01)
    vis = visible(g, intr, pose, max_range=max_range)
    u, v = proj.means2d[:, 0], proj.means2d[:, 1]
    on = vis & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    bw = -(-intr.width // occ.cell)
    bh = -(-intr.height // occ.cell)
    bi = jnp.clip(jnp.floor(v / occ.cell).astype(jnp.int32), 0, bh - 1)
    bj = jnp.clip(jnp.floor(u / occ.cell).astype(jnp.int32), 0, bw - 1)
    return bi * bw + bj, proj.depths, on, vis, bw * bh


def zbuffer(block, depth, on, n_blocks):
    """(n_blocks,) nearest centre depth per block over the Gaussians marked ``on`` (inf: none)."""
    return jnp.full((n_blocks,), jnp.inf).at[jnp.where(on, block, n_blocks)].min(depth, mode="drop")


def occluded_visible(block, depth, on, vis, zbuf, occ: Occlusion):
    """(N,) bool: visible and, when its centre is in the image, no farther than its block's
    z-buffer depth + ``occ.tolerance`` (:class:`Occlusion`)."""
    return vis & (~on | (depth <= zbuf[block] + occ.tolerance))


def count_utility(vis, cls, u, lambda_xi, mode):
    """() xi of one view from its visibility mask: |H| - lambda_xi |L| over the visible
    Gaussians (``mode`` "count", eq. 10), or the sum of their u (``mode`` "sum")."""
    if mode == "sum":
        return jnp.sum(jnp.where(vis & (cls != EXCLUDED), u, 0.0))
    high = jnp.sum((vis & (cls == HIGH)).astype(jnp.float32))
    low = jnp.sum((vis & (cls == LOW)).astype(jnp.float32))
    return high - lambda_xi * low


def pose_utility(pose: Pose, g, cls, u, intr, lambda_xi, mode, max_range, occlusion=None):
    """() xi of one pose (the kernel :func:`view_utility` vmaps): ``cls`` from :func:`classify`,
    ``u`` the uncertainty (N,); with ``occlusion`` Gaussians behind nearer ones do not count."""
    if occlusion is None:
        return count_utility(visible(g, intr, pose, max_range=max_range), cls, u, lambda_xi, mode)
    block, depth, on, vis, nb = zbuffer_parts(g, intr, pose, max_range, occlusion)
    zbuf = zbuffer(block, depth, on & (cls != EXCLUDED), nb)  # the floor hides nothing
    return count_utility(occluded_visible(block, depth, on, vis, zbuf, occlusion), cls, u, lambda_xi, mode)


def utility_inputs(g, uncertainty, poses, mode):
    """Checks :func:`view_utility`'s arguments; returns u as float32 (N,) and poses batched (P, ...)."""
    if mode not in ("count", "sum"):
        raise ValueError(f"unknown utility mode {mode!r}; use 'count' or 'sum'")
    uncertainty = jnp.asarray(uncertainty, jnp.float32)
    chex.assert_shape(uncertainty, (g.capacity,))
    if poses.R.ndim == 2:
        poses = Pose(poses.R[None], poses.t[None])
    chex.assert_rank(poses.R, 3)
    return uncertainty, poses


@functools.partial(jax.jit, static_argnames=("intr", "mode", "max_range", "ground_band", "occlusion"))
def _view_utility(g, uncertainty, intr, poses, lambda_xi, mode, max_range, ground_band, occlusion):
    mask = planning_mask(g, ground_band=ground_band)
    cls = classify(uncertainty, mask)
    fn = lambda R, t: pose_utility(Pose(R, t), g, cls, uncertainty, intr, lambda_xi, mode, max_range,  # noqa: E731
                                   occlusion)
    return jax.vmap(fn)(poses.R, poses.t)


def view_utility(g: Gaussians, uncertainty, intr: Intrinsics, poses: Pose, *, lambda_xi: float = 1.0,
                 mode: str = "count", max_range: float = 5.0, ground_band: float = 0.1,
                 occlusion: Occlusion | None = None, culled: bool = True) -> jax.Array:
    """(P,) heuristic utility xi of P candidate poses (paper eq. 10), one vmapped call.

    Args:
      g: the map.  uncertainty: (N,) u per slot (``Uncertainty.value``).
      poses: R (P, 3, 3), t (P, 3) (a single pose is promoted to P = 1).
      mode: "count" (eq. 10) or "sum" (RT-GuIDE-sum: sum of u over visible Gaussians).
      occlusion: None (v(x, g) as the paper: in front, in range, in the image) or an
        :class:`Occlusion` (also not hidden behind nearer Gaussians).
      culled: without occlusion, test blocks of nearby Gaussians against each pose's frustum
        first and only the Gaussians of the blocks it cuts one by one
        (:func:`culled_view_utility`); False: every Gaussian for every pose (the reference).

    Non-finite inputs are left out: a Gaussian with a NaN or inf parameter, or with a NaN or inf
    u, counts for no pose (and is not in the classes' mean and std); a pose with a NaN or inf
    entry sees nothing and gets 0.
    """
    uncertainty, poses = utility_inputs(g, uncertainty, poses, mode)
    if occlusion is None and culled:
        return culled_view_utility(g, uncertainty, intr, poses, jnp.float32(lambda_xi), mode, float(max_range),
                                   float(ground_band))
    return _view_utility(g, uncertainty, intr, poses, jnp.float32(lambda_xi), mode, float(max_range),
                         float(ground_band), occlusion)


# ---------------------------------------------------- the culled utility (no occlusion)
#
# Without occlusion, v(x, g) is a point-in-polytope test: with z the depth, a Gaussian is visible
# when near < z <= max_range and its footprint (``footprint * fx r / z`` pixels) touches the
# image; times z > 0 each image-bound test is linear in the mean, with the margin
# m = footprint * r on its side.  So the map is cut into blocks of BLOCK Gaussians that are near
# each other (sorted by the Morton code of their means), and each pose tests each block's box
# against its six planes: a block wholly inside adds its precomputed H and L counts, a block
# wholly outside nothing, and only the Gaussians of the blocks the planes cut are tested one by
# one, by the same :func:`visible` as the dense path.  The answers are the dense path's: the box
# tests have a slack (:data:`BOX_SLACK`) far above float32 rounding, so no Gaussian within
# rounding of a plane is decided at the block level.

BLOCK = 16  # Gaussians per block (16 and 32 were fastest for 1024 poses x 1e5 on 2 CPU cores)
# (pose, block) pairs per step of the pair pass's loop: the pairs are padded to a bucket of
# chunks (:func:`_bucket`), so the pass compiles once per bucket of chunks (1-3 in a closed loop,
# whose 32 poses cut 0.3-8k pairs) and not once per bucket of pairs; the padding's dead pairs cost
# 4096 x BLOCK visibility tests at most (under 1 ms on a CPU core).
PAIR_CHUNK = 4096
BOX_SLACK = 1e-4  # metres (plus 1e-5 of the box centre's norm) added to every block's box


class UtilityBlocks(NamedTuple):
    """The Gaussians that count, sorted into blocks of nearby ones (:func:`utility_blocks`).

    ``slots`` (nb, 5, B), one row per block so that a block is one contiguous gather: the
    means' x, y, z and the margin (:func:`view_terms`), and the weight: the class (mode
    "count": EXCLUDED in padding slots) or u ("sum": 0 there).  Per block (nb,):
    ``lo`` / ``hi`` the box of its Gaussians' means, ``margin`` their largest footprint *
    radius (metres), ``high`` / ``low`` how many are in H / L, ``usum`` the sum of their u,
    ``live`` whether it holds any.  The last block is always dead (the fill of the per-pose
    gathers).  A Gaussian counts when it can be seen and weighs in the mode: in H or L
    ("count"), in any class ("sum").
    """

    slots: jax.Array
    lo: jax.Array
    hi: jax.Array
    margin: jax.Array
    high: jax.Array
    low: jax.Array
    usum: jax.Array
    live: jax.Array


def _spread_bits(v):
    """10-bit integers -> their bits at every third position (one axis of a Morton code)."""
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


def _counted(g: Gaussians, cls, mode):
    terms = view_terms(g)
    weighs = ((cls == HIGH) | (cls == LOW)) if mode == "count" else (cls != EXCLUDED)
    return terms, terms[2] & weighs


def morton_codes(means, counted):
    """(N,) uint32 Morton codes of the counted Gaussians' means (10 bits per axis over their box);
    the others get the largest code (they sort last)."""
    lo = jnp.min(jnp.where(counted[:, None], means, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(counted[:, None], means, -jnp.inf), axis=0)
    q = jnp.floor((means - lo) * (1023.0 / jnp.maximum(hi - lo, 1e-6)))
    q = jnp.clip(jnp.where(counted[:, None], q, 0.0), 0, 1023).astype(jnp.uint32)
    code = _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << 1) | (_spread_bits(q[:, 2]) << 2)
    return jnp.where(counted, code, jnp.uint32(0xFFFFFFFF))


def _on_host(host: bool | None) -> bool:
    """Whether the culled utility's sort and pair list run in NumPy: ``host``, by default on the
    CPU backend (where XLA's sort and nonzero cost 5-10x more), XLA's elsewhere."""
    return jax.default_backend() == "cpu" if host is None else host


def morton_order(codes, host: bool | None = None):
    """(N,) int32 slot order by :func:`morton_codes` (stable), in NumPy or XLA (:func:`_on_host`)."""
    if _on_host(host):
        return jnp.asarray(np.argsort(np.asarray(codes), kind="stable").astype(np.int32))
    return _xla_argsort(codes)


@jax.jit
def _xla_argsort(codes):
    return jnp.argsort(codes, stable=True).astype(jnp.int32)


def utility_blocks(g: Gaussians, cls, u, mode: str, n_blocks: int, block: int = BLOCK, order=None) -> UtilityBlocks:
    """The first ``n_blocks`` blocks of ``block`` Gaussians in ``order`` (by default
    :func:`morton_order`; enough blocks to hold every counted Gaussian and a dead block: see
    :func:`culled_view_utility`)."""
    (means, margin, _), counted = _counted(g, cls, mode)
    n = g.capacity
    if order is None:
        order = _xla_argsort(morton_codes(means, counted))
    order = jnp.concatenate([order, jnp.full((max(n_blocks * block - n, 0),), n, order.dtype)])[: n_blocks * block]
    order = order.reshape(n_blocks, block)
    take = lambda x, fill: jnp.concatenate([x, jnp.full((1,) + x.shape[1:], fill, x.dtype)])[order]  # noqa: E731
    on = take(counted, False)
    m = take(means, 0.0)
    mg = take(margin, 0.0)
    c = jnp.where(on, take(cls, EXCLUDED), EXCLUDED)
    w = jnp.where(on, take(u, 0.0), 0.0)
    weight = c.astype(jnp.float32) if mode == "count" else w
    return UtilityBlocks(
        slots=jnp.stack([m[..., 0], m[..., 1], m[..., 2], mg, weight], axis=1),
        lo=jnp.min(jnp.where(on[..., None], m, jnp.inf), axis=1),
        hi=jnp.max(jnp.where(on[..., None], m, -jnp.inf), axis=1),
        margin=jnp.max(jnp.where(on, mg, 0.0), axis=1),
        high=jnp.sum(c == HIGH, axis=1).astype(jnp.int32),
        low=jnp.sum(c == LOW, axis=1).astype(jnp.int32),
        usum=jnp.sum(w, axis=1),
        live=jnp.any(on, axis=1))


def _block_status(blocks: UtilityBlocks, intr: Intrinsics, pose: Pose, max_range: float, near: float = 0.01):
    """(inside (nb,), cut (nb,)) for one pose: every Gaussian of the block is visible / the
    frustum's planes cut the block (it is neither wholly inside nor wholly outside)."""
    normals, offsets, k = image_planes(intr, pose, max_range, near)
    centre = 0.5 * (blocks.lo + blocks.hi)
    slack = BOX_SLACK * (1.0 + 0.1 * jnp.sqrt(jnp.sum(centre * centre, axis=1)))
    ext = 0.5 * (blocks.hi - blocks.lo) + slack[:, None]
    inside = outside = None
    for j in range(6):  # plane by plane on (nb,) vectors: one elementwise loop, no reduction over 6
        n = normals[j]
        mid = centre[:, 0] * n[0] + centre[:, 1] * n[1] + centre[:, 2] * n[2] + offsets[j]
        spread = ext[:, 0] * jnp.abs(n[0]) + ext[:, 1] * jnp.abs(n[1]) + ext[:, 2] * jnp.abs(n[2])
        i, o = mid - spread > 0.0, mid + spread + k[j] * blocks.margin < 0.0
        inside, outside = (i, o) if j == 0 else (inside & i, outside | o)
    live = blocks.live & jnp.all(jnp.isfinite(pose.R)) & jnp.all(jnp.isfinite(pose.t))  # a non-finite pose sees nothing
    return inside & live, live & ~inside & ~outside


def _block_counts(slots, intr, pose, mode, max_range):
    """(H, L) counts ("count") or (sum of u, 0) ("sum") over one block's Gaussians (``slots``
    (5, B), :class:`UtilityBlocks`) visible from ``pose``."""
    vis = in_image(slots[:3].T, slots[3], slots[4] != EXCLUDED if mode == "count" else True, intr, pose,
                   max_range=max_range)
    if mode == "sum":
        return jnp.sum(jnp.where(vis, slots[4], 0.0)), jnp.float32(0.0)
    return (jnp.sum(vis & (slots[4] == HIGH)).astype(jnp.float32),
            jnp.sum(vis & (slots[4] == LOW)).astype(jnp.float32))


@functools.partial(jax.jit, static_argnames=("mode", "ground_band"))
def _classes(g, uncertainty, mode, ground_band):
    """(classes, how many Gaussians count, their Morton codes)."""
    cls = classify(uncertainty, planning_mask(g, ground_band=ground_band))
    (means, _, _), counted = _counted(g, cls, mode)
    return cls, jnp.sum(counted), morton_codes(means, counted)


@functools.partial(jax.jit, static_argnames=("intr", "mode", "max_range", "n_blocks", "block"))
def _block_pass(g, cls, uncertainty, order, intr, R, t, mode, max_range, n_blocks, block):
    blocks = utility_blocks(g, cls, uncertainty, mode, n_blocks, block, order)
    inside, cut = jax.vmap(lambda R, t: _block_status(blocks, intr, Pose(R, t), max_range))(R, t)  # (P, nb)
    # The wholly seen blocks' sums as products (a masked sum over nb per pose costs 3x more here);
    # counts stay exact in float32 below 2^24.
    inside = inside.astype(jnp.float32)
    if mode == "sum":
        high, low = inside @ blocks.usum, jnp.zeros(R.shape[0], jnp.float32)
    else:
        high, low = inside @ blocks.high.astype(jnp.float32), inside @ blocks.low.astype(jnp.float32)
    return blocks, cut, high, low, jnp.sum(cut)


@functools.partial(jax.jit, static_argnames=("pairs", "n_blocks"))
def _cut_pairs(cut, pairs, n_blocks):
    return jnp.nonzero(cut, size=pairs, fill_value=(0, n_blocks - 1))


def cut_pairs(cut, n_cut: int, pairs: int, host: bool | None = None):
    """The (pose, block) pairs of the (P, nb) ``cut`` matrix, row by row, padded to ``pairs`` with
    (pose 0, the dead last block), by NumPy's nonzero or XLA's (:func:`_on_host`; XLA's is a
    cumulative sum and a scatter over all P x nb entries)."""
    if not _on_host(host):
        return _cut_pairs(cut, pairs, cut.shape[1])
    pose_id, block_id = np.nonzero(np.asarray(cut))
    fill = pairs - n_cut
    return (jnp.asarray(np.concatenate([pose_id, np.zeros(fill, pose_id.dtype)]).astype(np.int32)),
            jnp.asarray(np.concatenate([block_id, np.full(fill, cut.shape[1] - 1, block_id.dtype)]).astype(np.int32)))


@functools.partial(jax.jit, static_argnames=("intr", "mode", "max_range"))
def _pair_pass(blocks, pose_id, block_id, high, low, intr, R, t, lambda_xi, mode, max_range):
    """The cut pairs, (C, PAIR_CHUNK) pose and block ids, Gaussian by Gaussian: a loop over C
    chunks, so the program's shape follows C (a few buckets), not the count of pairs."""
    def chunk(acc, ids):
        p_ids, b_ids = ids
        ph, pl = jax.vmap(lambda p, b: _block_counts(blocks.slots[b], intr, Pose(R[p], t[p]), mode, max_range))(
            p_ids, b_ids)
        return (acc[0] + jax.ops.segment_sum(ph, p_ids, R.shape[0]),
                acc[1] + jax.ops.segment_sum(pl, p_ids, R.shape[0])), None

    (high, low), _ = jax.lax.scan(chunk, (high, low), (pose_id, block_id))
    return high if mode == "sum" else high - lambda_xi * low


def _block_bucket(n_counted: int, block: int) -> int:
    """Blocks for ``n_counted`` Gaussians and the dead block: the power of two above
    ceil(n_counted / block), at least 2.  Powers of two alone (no 1.5x steps): a closed-loop run
    calls the utility every step on a map whose counted Gaussians rise and fall, and each bucket
    compiles the block and pair passes anew (0.2-0.9 s on a 2-core CPU, ~8 buckets per run
    with 1.5x steps); at most 2x the blocks needed, whose box tests cost little next to the pairs."""
    return capacity_bucket(-(-int(n_counted) // block) + 1, minimum=2)


def _bucket(n: int, least: int) -> int:
    """The least of 2^k and 3 * 2^(k - 1) (k >= 1) that is >= n, and >= ``least``: few compiled
    shapes, at most 1.5x the room needed."""
    p = 1 << max(n - 1, 0).bit_length()
    return max(least, 3 * p // 4 if p >= 4 and n <= 3 * p // 4 else p)


def culled_view_utility(g: Gaussians, uncertainty, intr: Intrinsics, poses: Pose, lambda_xi, mode: str,
                        max_range: float, ground_band: float, block: int = BLOCK,
                        host: bool | None = None, clock: dict | None = None) -> jax.Array:
    """:func:`view_utility` without occlusion, through :class:`UtilityBlocks`: the same answers.

    Three compiled passes, each sized on the host by the one before (:func:`_block_bucket`,
    :data:`PAIR_CHUNK`: few compiled shapes): the classes (how many Gaussians count) and their Morton codes; the blocks
    and each pose's box tests against them (how many (pose, block) pairs the frusta cut); those
    pairs, Gaussian by Gaussian.  ``host``: the sort and the pair list in NumPy (the default on
    the CPU) or in XLA.  The work follows the counted Gaussians and the blocks the frusta cut, not the
    map's capacity.  ``clock``: a dict that gets each step's wall seconds added (classes_s,
    sort_s, blocks_and_box_tests_s, pair_list_s, pairs_s; each step blocked on) and the sizes
    (counted, blocks, cut_pairs), for benchmarks.
    """
    def timed(name, fn, *a):
        if clock is None:
            return fn(*a)
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*a))
        clock[name] = clock.get(name, 0.0) + time.perf_counter() - t0
        return out

    cls, counted, codes = timed("classes_s", _classes, g, uncertainty, mode, ground_band)
    n_blocks = _block_bucket(int(counted), block)
    order = timed("sort_s", morton_order, codes, host)
    blocks, cut, high, low, n_cut = timed("blocks_and_box_tests_s", _block_pass, g, cls, uncertainty, order, intr,
                                          poses.R, poses.t, mode, max_range, n_blocks, block)
    n_cut = int(n_cut)
    n_chunks = _bucket(-(-n_cut // PAIR_CHUNK), 1)
    pose_id, block_id = timed("pair_list_s", cut_pairs, cut, n_cut, n_chunks * PAIR_CHUNK, host)
    xi = timed("pairs_s", _pair_pass, blocks, pose_id.reshape(n_chunks, PAIR_CHUNK),
               block_id.reshape(n_chunks, PAIR_CHUNK), high, low, intr, poses.R, poses.t, lambda_xi, mode, max_range)
    if clock is not None:
        clock.update(counted=int(counted), blocks=n_blocks, cut_pairs=n_cut)
    return xi

# ---------------------------------------------------------- exact metrics

def _project_one(theta, intr, pose, near):
    """8 parameters of one Gaussian -> (u, v, rx, ry, alpha, depth): the 2-D quantities."""
    mean, log_r, logit = theta[:3], theta[3], theta[4]
    p = pose.to_camera(mean)
    d = jnp.where(p[2] > near, p[2], 1.0)
    r = jnp.exp(log_r)
    return jnp.stack([intr.fx * p[0] / d + intr.cx, intr.fy * p[1] / d + intr.cy,
                      intr.fx * r / d, intr.fy * r / d, jax.nn.sigmoid(logit), p[2]])


def _binned(g, intr, pose, tile_size, tile_capacity, max_pairs, chunk, near, host_sort=True):
    """The renderer's projection and tile binning at one pose, as the replay kernels take them:
    (projection, tiles, loop steps, tile pixels, the projected parameters).  ``host_sort`` False:
    XLA's sorts on a CPU too (inside a program over several devices, where a host callback
    deadlocks)."""
    proj = project(g, intr, pose, near=near)
    tiles = bin_gaussians(proj, intr.width, intr.height, tile_size=tile_size, tile_capacity=tile_capacity,
                          max_pairs=max_pairs, host_sort=host_sort)
    n_steps = (jnp.minimum(jnp.max(tiles.counts), tile_capacity) + chunk - 1) // chunk
    pixels = tile_pixels(intr.width, intr.height, tile_size)
    return proj, tiles, n_steps, pixels, (proj.means2d, proj.radii2d, proj.alphas, proj.colors, proj.depths)


@functools.partial(jax.jit, static_argnames=("intr", "tile_size", "tile_capacity", "max_pairs", "chunk", "near", "rgb_only",
                                             "host_sort"))
def jacobian_sq_norms_kernel(g, intr, pose, *, tile_size, tile_capacity, max_pairs, chunk, near, rgb_only=False,
                             host_sort=True):
    """The jitted kernel of :func:`jacobian_sq_norms` for a fixed candidate-pair buffer
    ``max_pairs``: returns (diag(J^T J) as a Gaussians-shaped pytree, () candidate pairs left
    unexamined, 0 when the buffer sufficed).  Runs under ``vmap`` / ``shard_map`` (``parallel``,
    with ``host_sort`` False: see :func:`_binned`)."""
    proj, tiles, n_steps, pixels, params = _binned(g, intr, pose, tile_size, tile_capacity, max_pairs, chunk, near,
                                                   host_sort)
    col, dep, _ = composite(*params, tiles.ids, n_steps, chunk, pixels)
    M, b, c = jacobian_moments(params, tiles.ids, n_steps, pixels, chunk, (col, dep), intr.width, intr.height,
                               rgb_only=rgb_only)
    valid = g.valid_mask()
    theta = jnp.concatenate([jnp.where(valid[:, None], g.means, 0.0), jnp.where(valid, g.log_radii, 0.0)[:, None],
                             jnp.where(valid, g.logit_opacities, 0.0)[:, None]], -1)  # (N, 5): colour enters linearly
    P = jax.vmap(jax.jacfwd(lambda th: _project_one(th, intr, pose, near)))(theta)  # (N, 6, 5)
    Pa, Pd = P[:, :5, :], P[:, 5, :]  # 2-D quantities a depends on; depth
    # Pa^T M Pa per Gaussian (its diagonal), written out: as an einsum (a batched 5 x 5 dot) XLA's
    # CPU backend took 48 ms at 32k Gaussians against 7 ms.
    quad = jnp.sum(jnp.sum(Pa[:, :, None, :] * M[..., None], 1) * Pa, 1)  # (N, 5)
    # The depth output's own terms (dD/dd = w): none when only colour counts.
    geo = quad if rgb_only else quad + 2.0 * Pd * jnp.sum(b[..., None] * Pa, 1) + c[:, None] * Pd**2
    geo = jnp.where(proj.visible[:, None], geo, 0.0)
    colour = jnp.where(proj.visible, c, 0.0)
    return Gaussians(means=geo[:, :3], colors=jnp.repeat(colour[:, None], 3, 1), log_radii=geo[:, 3],
                     logit_opacities=geo[:, 4], active=jnp.zeros_like(g.active)), tiles.candidates_unexamined


def jacobian_sq_norms(g: Gaussians, intr: Intrinsics, pose: Pose, *, tile_size: int = 8, tile_capacity: int = 1024,
                      max_pairs: int | None = None, chunk: int = 16, near: float = 0.01,
                      rgb_only: bool = False) -> Gaussians:
    """diag(J^T J): for every parameter, the sum over pixels and over (r, g, b, depth) of (dy/dtheta)^2
    (over (r, g, b) alone with ``rgb_only``: FisherRF's information of the colour image).

    Returns a Gaussians-shaped pytree (``active`` is zero).  Exact, up to float32 rounding, wherever
    no tile list overflows (as the renderer).  A Gaussian with a NaN or inf parameter (and every
    Gaussian, at a pose with a non-finite entry) gets zeros: the renderer leaves it out.
    """
    check_inputs(g, intr, pose)
    tile_capacity = int(-(-int(tile_capacity) // chunk) * chunk)
    ntiles = (-(-intr.width // tile_size)) * (-(-intr.height // tile_size))
    budget = int(max_pairs) if max_pairs is not None else default_max_pairs(g.capacity, ntiles, tile_capacity)
    while True:
        out, missing = jacobian_sq_norms_kernel(g, intr, pose, tile_size=int(tile_size), tile_capacity=tile_capacity,
                                                max_pairs=budget, chunk=int(chunk), near=float(near),
                                                rgb_only=bool(rgb_only))
        if max_pairs is not None or isinstance(missing, jax.core.Tracer) or int(missing) == 0:
            return out
        budget = 1 << (budget + int(missing) - 1).bit_length()


# The Gaussians fields that hold parameters (per-parameter pytrees: variances, diag(J^T J)).
PARAMETER_FIELDS = ("means", "colors", "log_radii", "logit_opacities")


def tree_dot(a: Gaussians, b: Gaussians):
    """() sum over Gaussians and parameters of a * b, for Gaussians-shaped per-parameter pytrees.

    A product that is not finite is left out (a NaN or inf variance, also times the zero
    diag(J^T J) of a Gaussian the renderer leaves out)."""
    return sum(jnp.sum(_finite_or_zero(getattr(a, f) * getattr(b, f))) for f in PARAMETER_FIELDS)


def _finite_or_zero(x):
    return jnp.where(jnp.isfinite(x), x, 0.0)


def exact_trace(g: Gaussians, var: Gaussians, intr: Intrinsics, pose: Pose, **kwargs) -> jax.Array:
    """Tr(J Var J^T) at ``pose`` (paper eq. 9), Var diagonal, given as a Gaussians-shaped pytree.

    Always finite: a Gaussian with a NaN or inf parameter adds nothing (its column of J is zero),
    nor does a NaN or inf entry of ``var`` (:func:`tree_dot` leaves out non-finite terms); a pose
    with a non-finite entry gives 0."""
    return tree_dot(var, jacobian_sq_norms(g, intr, pose, **kwargs))


def variance_from_uncertainty(g: Gaussians, u) -> Gaussians:
    """Var[G] of the paper's heuristic: u on the three mean coordinates, 0 elsewhere."""
    u = jnp.asarray(u, jnp.float32)
    z = jnp.zeros_like(u)
    return Gaussians(means=jnp.repeat(u[:, None], 3, 1), colors=jnp.zeros_like(g.colors), log_radii=z,
                     logit_opacities=z, active=z)


def fisher_score(g: Gaussians, h_train: Gaussians, intr: Intrinsics, pose: Pose, *, lam: float = 1e-6, **kwargs):
    """FisherRF's acquisition: sum(diag(J^T J) at the candidate / (H_train + lambda)).

    Always finite: Gaussians with a NaN or inf parameter are left out, and so are terms that are
    not finite (a NaN or inf in ``h_train``; :func:`fisher_sum`)."""
    return fisher_sum(g, jacobian_sq_norms(g, intr, pose, **kwargs), h_train, lam)


def fisher_sum(g: Gaussians, h: Gaussians, h_train: Gaussians, lam):
    """() FisherRF's score from a candidate's diag(J^T J) ``h``: sum over the map's valid slots of
    h / (h_train + lam), leaving out terms that are not finite (a NaN in ``h`` or ``h_train``)."""
    mask = g.valid_mask()
    total = 0.0
    for f in PARAMETER_FIELDS:
        ratio = getattr(h, f) / (getattr(h_train, f) + lam)
        m = mask.reshape((-1,) + (1,) * (ratio.ndim - 1))
        total = total + jnp.sum(jnp.where(m & jnp.isfinite(ratio), ratio, 0.0))
    return total


def add_views(h_train: Gaussians | None, g: Gaussians, intr: Intrinsics, poses, **kwargs) -> Gaussians:
    """Accumulates diag(J^T J) of training views into H_train (FisherRF's Hessian).

    The map may have grown or pruned since ``h_train`` was made: it is padded with zeros to the
    map's capacity and its entries are zeroed wherever the slot is free now (a Gaussian later
    born in a pruned slot starts with no information).
    """
    if h_train is not None:
        h_train = conform(h_train, g)
    for i in range(poses.R.shape[0] if poses.R.ndim == 3 else 1):
        pose = Pose(poses.R[i], poses.t[i]) if poses.R.ndim == 3 else poses
        h = jacobian_sq_norms(g, intr, pose, **kwargs)
        h_train = h if h_train is None else jax.tree_util.tree_map(jnp.add, h_train, h)
    return h_train


def conform(h: Gaussians, g: Gaussians) -> Gaussians:
    """Per-parameter values ``h`` (a Gaussians-shaped pytree) fitted to the map ``g``: padded with
    zeros to its capacity, zero in its free slots."""
    n = g.capacity
    if h.capacity > n:
        raise ValueError(f"per-parameter values of capacity {h.capacity} do not fit a map of capacity {n}")
    live = g.valid_mask()

    def fit(x):
        x = jnp.concatenate([x, jnp.zeros((n - x.shape[0],) + x.shape[1:], x.dtype)]) if x.shape[0] < n else x
        return jnp.where(live.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0)

    return jax.tree_util.tree_map(fit, h)


def hutchinson_trace(key, g: Gaussians, var: Gaussians, intr: Intrinsics, pose: Pose, *, samples: int = 16,
                     **render_kwargs):
    """Hutchinson estimate of Tr(J Var J^T): mean over Rademacher z in output space of |Var^1/2 J^T z|^2.

    Returns (estimate, standard error).  One VJP per sample, so it scales to large images.  As
    :func:`exact_trace`, non-finite terms (a NaN or inf variance) are left out (:func:`tree_dot`).
    """
    from rtguide_jax.render import render

    def outputs(g):
        o = render(g, intr, pose, **render_kwargs)
        return jnp.concatenate([o.color, o.depth[..., None]], -1)

    y, vjp = jax.vjp(outputs, g)
    zs = jax.random.rademacher(key, (samples,) + y.shape, dtype=jnp.float32)

    def one(z):
        (jt,) = vjp(z)
        return tree_dot(jax.tree_util.tree_map(lambda a, b: a * b * b, var, jt), jax.tree_util.tree_map(jnp.ones_like, var))

    vals = jax.lax.map(one, zs)
    return jnp.mean(vals), jnp.std(vals) / np.sqrt(samples)



# ------------------------------------------- the chain from eq. 9 to eq. 10, link by link

# The links of the paper's approximation (Sec. IV-A), each scored on the same Gaussians (the
# planning mask), the same image and the same Var (u, or u^2 for kind "sq", on the three mean
# coordinates of each Gaussian, nothing on the other parameters):
#   exact              Tr(J Var J^T) (eq. 9), by the blend replay of jacobian_sq_norms
#   sparsity           Tr(B Var B^T), B the 0/1 pattern of J's nonzero entries
#   visible_sum        sum of Var over the Gaussians with a nonzero column of J (no pixel count)
#   paper_visible_sum  the same over the Gaussians of the paper's v(x, g) (no occlusion)
#   eq10               |H visible| - lambda_xi |L visible| with the paper's v (eq. 10)
#   eq10_occluded      the same with the occlusion-aware v (Occlusion())
LINKS = ("exact", "sparsity", "visible_sum", "paper_visible_sum", "eq10", "eq10_occluded")


class LinkSettings(NamedTuple):
    """Static settings shared by every link (hashable: a jit static argument)."""

    kind: str = "l2"  # "l2": Var = u, "sq": Var = u^2 (the derivation of eq. 9)
    ground_band: float = 0.1  # metres: Gaussians at z <= ground_band are left out (planning_mask)
    max_range: float = 5.0  # metres: the paper's v(x, g) culls beyond the sensor's range
    lambda_xi: float = 1.0  # eq. 10's weight of the low-uncertainty class
    tile_size: int = 8
    tile_capacity: int = 1024  # rounded up to a multiple of chunk
    chunk: int = 16
    near: float = 0.01
    batch_size: int = 8  # candidates vmapped together inside the map over candidates
    occlusion: Occlusion = Occlusion()


def link_variance(g: Gaussians, uncertainty, settings: LinkSettings = LinkSettings()) -> jax.Array:
    """(N,) the variance of each coordinate of each Gaussian's mean: u (kind "l2") or u^2 ("sq")
    over the planning mask, 0 elsewhere and where u is not finite."""
    if settings.kind not in ("l2", "sq"):
        raise ValueError(f"unknown variance kind {settings.kind!r}; use 'l2' or 'sq'")
    u = jnp.asarray(uncertainty, jnp.float32)
    var = u * u if settings.kind == "sq" else u
    keep = planning_mask(g, ground_band=settings.ground_band) & jnp.isfinite(var)
    return jnp.where(keep, var, 0.0)


def footprint_counts_kernel(g, intr, pose, *, tile_size, tile_capacity, max_pairs, chunk, near):
    """For one pose: (used (N,), unclamped (N,), () pairs left unexamined): per Gaussian, the
    pixels where its contribution is used, and those where it is not clamped at a = 0.99
    (``render.compositing.contribution_counts``), after the renderer's projection and binning."""
    proj, tiles, n_steps, pixels, params = _binned(g, intr, pose, tile_size, tile_capacity, max_pairs, chunk, near)
    used, unclamped = contribution_counts(params, tiles.ids, n_steps, pixels, chunk, intr.width, intr.height)
    ok = proj.visible
    return jnp.where(ok, used, 0.0), jnp.where(ok, unclamped, 0.0), tiles.candidates_unexamined


def pattern_entries(used, unclamped, pose: Pose) -> jax.Array:
    """(N,) nonzero entries of each mean coordinate's column of J, summed over the 3 coordinates,
    from the footprint counts: a used, unclamped contribution has all 4 rows (r, g, b, D) of each
    coordinate nonzero (12 entries); a clamped one only the depth row, through dD/dd = w, of the
    coordinates that move the depth (the nonzero entries of the optical axis R e_3)."""
    axis_nonzero = jnp.sum((pose.R[:, 2] != 0).astype(jnp.float32))
    return 12.0 * unclamped + axis_nonzero * (used - unclamped)


def _kind_inputs(g, uncertainty, settings: LinkSettings, kind: str):
    """(Var (N,), classes (N,), the u eq. 10 classifies (N,)) of one variance kind."""
    settings = settings._replace(kind=kind)
    var = link_variance(g, uncertainty, settings)
    u_cls = jnp.asarray(uncertainty, jnp.float32)
    u_cls = u_cls * u_cls if kind == "sq" else u_cls  # eq. 10's classes of the same Var
    return var, classify(u_cls, planning_mask(g, ground_band=settings.ground_band)), u_cls


def _pose_links(R, t, g, per_kind, intr, settings: LinkSettings, pairs: int, with_exact: bool):
    """Every link's score at one pose for each variance kind (the kernel the link functions map
    over candidates): the renderer's passes run once, each kind's Var only weighs them."""
    pose = Pose(R, t)
    kw = dict(tile_size=settings.tile_size, tile_capacity=settings.tile_capacity, max_pairs=pairs,
              chunk=settings.chunk, near=settings.near)
    used, unclamped, missing = footprint_counts_kernel(g, intr, pose, **kw)
    if with_exact:
        sq, missing_j = jacobian_sq_norms_kernel(g, intr, pose, **kw)
        column_sq = jnp.sum(sq.means, -1)
        missing = jnp.maximum(missing, missing_j)
    entries = pattern_entries(used, unclamped, pose)
    vis = visible(g, intr, pose, max_range=settings.max_range, near=settings.near)
    block, depth, on, vis_o, nb = zbuffer_parts(g, intr, pose, settings.max_range, settings.occlusion)
    outs = []
    for var, cls, u_cls in per_kind:
        out = {"exact": jnp.sum(var * column_sq)} if with_exact else {}
        out["sparsity"] = jnp.sum(var * entries)
        out["visible_sum"] = 3.0 * jnp.sum(jnp.where(used > 0, var, 0.0))
        out["paper_visible_sum"] = 3.0 * jnp.sum(jnp.where(vis, var, 0.0))
        out["eq10"] = count_utility(vis, cls, u_cls, settings.lambda_xi, "count")
        zbuf = zbuffer(block, depth, on & (cls != EXCLUDED), nb)  # the floor hides nothing
        out["eq10_occluded"] = count_utility(occluded_visible(block, depth, on, vis_o, zbuf, settings.occlusion),
                                             cls, u_cls, settings.lambda_xi, "count")
        outs.append(out)
    return tuple(outs), missing


@functools.partial(jax.jit, static_argnames=("intr", "settings", "pairs", "with_exact", "kinds"))
def links_kernel(g, uncertainty, intr, R, t, *, settings: LinkSettings, pairs: int, with_exact: bool = True,
                 kinds: tuple = ("l2",)):
    """Every link for candidate poses R (P, 3, 3), t (P, 3) and each variance kind of ``kinds``:
    (({link: (P,)} per kind), () pairs left unexamined, 0 when the pair buffer ``pairs`` sufficed),
    vmapped ``settings.batch_size`` candidates at a time."""
    per_kind = [_kind_inputs(g, uncertainty, settings, k) for k in kinds]
    one = lambda pose: _pose_links(pose[0], pose[1], g, per_kind, intr, settings, pairs, with_exact)  # noqa: E731
    scores, missing = jax.lax.map(one, (R, t), batch_size=min(settings.batch_size, R.shape[0]))
    return scores, jnp.max(missing)


def _settings(settings: LinkSettings) -> LinkSettings:
    cap = int(-(-int(settings.tile_capacity) // settings.chunk) * settings.chunk)
    return settings._replace(tile_capacity=cap, max_range=float(settings.max_range),
                             ground_band=float(settings.ground_band), lambda_xi=float(settings.lambda_xi))


# Pair buffers that sufficed per (capacity, intrinsics, tile size): later calls start there.
_LINK_PAIRS: dict = {}


def link_scores(g: Gaussians, uncertainty, intr: Intrinsics, poses: Pose, *,
                settings: LinkSettings = LinkSettings(), with_exact: bool = True, kinds: tuple | None = None) -> dict:
    """{link: (P,) float32} every link of :data:`LINKS` at P candidate poses, in one mapped call.

    Args:
      g: the map.  uncertainty: (N,) u per slot.  poses: R (P, 3, 3), t (P, 3) (one pose is P = 1).
      settings: the shared mask, Var kind, range, lambda_xi, tiling (:class:`LinkSettings`).
      with_exact: False leaves out link 1 (its blend replay is the costly part).
      kinds: several variance kinds at once (e.g. ("l2", "sq")): returns {kind: {link: (P,)}},
        the renderer's passes shared between them.  None: ``settings.kind`` alone.

    Non-finite inputs are left out as in the module's other metrics (a Gaussian with a NaN or
    inf parameter or u adds nothing to any link; a pose with a non-finite entry scores 0).
    """
    uncertainty, poses = utility_inputs(g, uncertainty, poses, "count")
    check_inputs(g, intr, Pose(poses.R[0], poses.t[0]))
    settings = _settings(settings)
    ntiles = (-(-intr.width // settings.tile_size)) * (-(-intr.height // settings.tile_size))
    key = (g.capacity, intr, settings.tile_size, settings.tile_capacity)
    pairs = _LINK_PAIRS.get(key, default_max_pairs(g.capacity, ntiles, settings.tile_capacity))
    while True:
        _LINK_PAIRS[key] = pairs
        scores, missing = links_kernel(g, uncertainty, intr, poses.R, poses.t, settings=settings, pairs=pairs,
                                       with_exact=with_exact, kinds=tuple(kinds) if kinds else (settings.kind,))
        if int(missing) == 0:
            return dict(zip(kinds, scores)) if kinds else scores[0]
        pairs = 1 << (pairs + int(missing) - 1).bit_length()


def _one_link(name):
    def fn(g: Gaussians, uncertainty, intr: Intrinsics, poses: Pose, *,
           settings: LinkSettings = LinkSettings()) -> jax.Array:
        return link_scores(g, uncertainty, intr, poses, settings=settings, with_exact=name == "exact")[name]

    fn.__name__ = f"{name}_link"
    fn.__doc__ = f"(P,) the ``{name}`` link at P candidate poses (:func:`link_scores`, :data:`LINKS`)."
    return fn


exact_link, sparsity_link, visible_sum_link, paper_visible_sum_link, eq10_link, eq10_occluded_link = (
    _one_link(n) for n in LINKS)


# Timed one link at a time (experiments/heuristic_validation.py): each jitted kernel computes only
# what its link needs, vmapped over candidates as link_scores.

@functools.partial(jax.jit, static_argnames=("intr", "settings", "pairs", "link"))
def single_link_kernel(g, uncertainty, intr, R, t, *, settings: LinkSettings, pairs: int, link: str):
    """(P,) one link's scores and () pairs left unexamined (links 1 and 2; 0 for the others)."""
    var, cls, u_cls = _kind_inputs(g, uncertainty, settings, settings.kind)
    kw = dict(tile_size=settings.tile_size, tile_capacity=settings.tile_capacity, max_pairs=pairs,
              chunk=settings.chunk, near=settings.near)

    def one(pose):
        pose = Pose(*pose)
        zero = jnp.int32(0)
        if link == "exact":
            sq, missing = jacobian_sq_norms_kernel(g, intr, pose, **kw)
            return jnp.sum(var * jnp.sum(sq.means, -1)), missing
        if link in ("sparsity", "visible_sum"):
            used, unclamped, missing = footprint_counts_kernel(g, intr, pose, **kw)
            if link == "sparsity":
                return jnp.sum(var * pattern_entries(used, unclamped, pose)), missing
            return 3.0 * jnp.sum(jnp.where(used > 0, var, 0.0)), missing
        if link in ("paper_visible_sum", "eq10"):
            vis = visible(g, intr, pose, max_range=settings.max_range, near=settings.near)
            if link == "eq10":
                return count_utility(vis, cls, u_cls, settings.lambda_xi, "count"), zero
            return 3.0 * jnp.sum(jnp.where(vis, var, 0.0)), zero
        if link == "eq10_occluded":
            return pose_utility(pose, g, cls, u_cls, intr, settings.lambda_xi, "count", settings.max_range,
                                settings.occlusion), zero
        raise ValueError(f"unknown link {link!r}; links: {', '.join(LINKS)}")

    scores, missing = jax.lax.map(one, (R, t), batch_size=min(settings.batch_size, R.shape[0]))
    return scores, jnp.max(missing)


def single_link(g: Gaussians, uncertainty, intr: Intrinsics, poses: Pose, link: str, *,
                settings: LinkSettings = LinkSettings()) -> jax.Array:
    """(P,) one link alone (the same values as ``link_scores(...)[link]``), for timing each link."""
    if link not in LINKS:
        raise ValueError(f"unknown link {link!r}; links: {', '.join(LINKS)}")
    uncertainty, poses = utility_inputs(g, uncertainty, poses, "count")
    settings = _settings(settings)
    ntiles = (-(-intr.width // settings.tile_size)) * (-(-intr.height // settings.tile_size))
    key = (g.capacity, intr, settings.tile_size, settings.tile_capacity)
    pairs = _LINK_PAIRS.get(key, default_max_pairs(g.capacity, ntiles, settings.tile_capacity))
    while True:
        _LINK_PAIRS[key] = pairs
        scores, missing = single_link_kernel(g, uncertainty, intr, poses.R, poses.t, settings=settings,
                                             pairs=pairs, link=link)
        if int(missing) == 0:
            return scores
        pairs = 1 << (pairs + int(missing) - 1).bit_length()


__all__ = [
    "Uncertainty", "Occlusion", "init_uncertainty", "update_uncertainty", "planning_mask", "classify", "visible",
    "view_utility", "jacobian_sq_norms", "exact_trace", "variance_from_uncertainty", "fisher_score",
    "add_views", "conform", "hutchinson_trace", "HIGH", "OTHER", "LOW", "EXCLUDED",
    "PARAMETER_FIELDS", "tree_dot", "fisher_sum", "jacobian_sq_norms_kernel", "utility_inputs", "pose_utility",
    "count_utility", "zbuffer_parts", "zbuffer", "occluded_visible",
    "LINKS", "LinkSettings", "link_variance", "footprint_counts_kernel", "pattern_entries", "links_kernel",
    "link_scores", "exact_link", "sparsity_link", "visible_sum_link", "paper_visible_sum_link", "eq10_link",
    "eq10_occluded_link", "single_link_kernel", "single_link",
]
