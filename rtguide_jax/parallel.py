"""The heavy kernels spread over every local device with ``jax.sharding`` (docs/conventions.md, "Several devices").

A :func:`make_mesh` has two axes: ``"cand"`` (candidates: collision-check points of the
primitives, candidate viewpoints) and ``"gauss"`` (the map's Gaussian axis).  Each kernel here
gives the same answers as its single-device twin:

* :func:`hit_counts`, :func:`check` (``plan.collision.hit_counts`` / ``check``): points on
  ``cand``, Gaussians on ``gauss``, hits summed over ``gauss``;
* :func:`index_hit_counts`, :func:`index_check` (``CollisionIndex``): points on every device,
  the grid replicated;
* :func:`view_utility` (``info.view_utility``): poses on ``cand``, Gaussians on ``gauss``, xi
  summed over ``gauss`` (the occlusion z-buffer is a minimum over ``gauss``);
* :func:`information_scores` (``info.exact_trace`` / ``info.fisher_score`` per pose): poses on
  every device;
* :func:`tree_dot` (the information sums over Gaussians): Gaussians on every device.

One view's Jacobian needs every Gaussian in front of each pixel (the blend is sequential in
depth), so the exact metrics split the candidate axis, not the Gaussians; sums of per-parameter
values over the Gaussian axis (:func:`tree_dot`) are split over the Gaussians.

Shard counts need not divide the data: points, poses and Gaussians are padded (padding points
and poses are dropped from the answers; padding Gaussians are inactive and count for nothing).
On one device the mesh is 1 x 1 and everything still runs through ``shard_map``.  Several hosts
join the same mesh through ``jax.distributed.initialize`` before :func:`make_mesh`.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from rtguide_jax import info
from rtguide_jax.plan import collision
from rtguide_jax.render.renderer import check_inputs, default_max_pairs
from rtguide_jax.types import Gaussians, Intrinsics, Pose

CAND, GAUSS = "cand", "gauss"
ALL = (CAND, GAUSS)


def split_cpu(devices: int | None = None) -> int:
    """Makes the CPU ``devices`` JAX devices (default: one per core) if JAX has not started yet.

    For the renderer's ``devices`` (``MapperConfig.devices``, ``rtguide explore --devices``) and
    for this module's kernels on a CPU.  Call it before the first JAX array; afterwards, or when
    ``XLA_FLAGS`` already fixes the count (``--xla_force_host_platform_device_count``), the
    devices stay as they are.  Returns the local device count, at most ``devices``: what
    ``devices=`` of the renderer may use (1 on a one-GPU machine).
    """
    import os

    want = int(devices) if devices is not None else (os.cpu_count() or 1)
    if want < 1:
        raise ValueError(f"devices must be >= 1, got {devices}")
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        try:
            jax.config.update("jax_num_cpu_devices", want)
        except RuntimeError:  # JAX has started: its devices stay
            pass
    return max(1, min(want, jax.local_device_count()))


def make_mesh(candidates: int | None = None, devices=None) -> Mesh:
    """A (candidates, gaussians) mesh over ``devices`` (default: all devices, all on the Gaussian axis).

    ``candidates`` devices split the candidate axis; the remaining factor splits the Gaussians.
    """
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    c = 1 if candidates is None else int(candidates)
    if c < 1 or n % c:
        raise ValueError(f"candidates={candidates} must divide the {n} devices")
    return Mesh(np.asarray(devices, dtype=object).reshape(c, n // c), ALL)


def _size(mesh: Mesh, axes) -> int:
    axes = (axes,) if isinstance(axes, str) else axes
    return int(np.prod([mesh.shape[a] for a in axes]))


def _pad(x, multiple: int, value=0):
    x = jnp.asarray(x)
    extra = (-x.shape[0]) % multiple
    if not extra:
        return x
    return jnp.concatenate([x, jnp.full((extra,) + x.shape[1:], value, x.dtype)])


def _pad_poses(poses: Pose, multiple: int):
    """(R, t) padded to a multiple of ``multiple`` poses with the identity at the origin."""
    p = poses.R.shape[0]
    R = _pad(jnp.asarray(poses.R, jnp.float32), multiple, 0.0)
    R = R.at[p:].set(jnp.eye(3)) if R.shape[0] > p else R
    return R, _pad(jnp.asarray(poses.t, jnp.float32), multiple, 0.0)


def _pad_gaussians(g: Gaussians, multiple: int) -> Gaussians:
    """Pads with inactive slots (no effect on any output) so the capacity divides ``multiple``."""
    extra = (-g.capacity) % multiple
    return g if not extra else g.with_capacity(g.capacity + extra)


# ------------------------------------------------------------------ collision (dense)

@functools.partial(jax.jit, static_argnames=("mesh", "chunk"))
def _sharded_dense(points, centres, reach_sq, valid, *, mesh, chunk):
    def local(pts, c, r, v):
        counts = collision.dense_counts(pts, c, r, v, min(chunk, c.shape[0]))
        return jax.lax.psum(counts, GAUSS)

    return jax.shard_map(local, mesh=mesh, check_vma=False, in_specs=(P(CAND), P(GAUSS), P(GAUSS), P(GAUSS)),
                         out_specs=P(CAND))(points, centres, reach_sq, valid)


def hit_counts(points, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, mesh: Mesh,
               ground_band: float = 0.1, chunk: int = 65536, footprint: bool = False) -> jax.Array:
    """(M,) hits per point, as :func:`rtguide_jax.plan.collision.hit_counts`, spread over ``mesh``."""
    points = jnp.asarray(points, jnp.float32)
    chex.assert_rank(points, 2)
    chex.assert_axis_dimension(points, 1, 3)
    m = points.shape[0]
    centres, reach_sq, valid = collision.obstacles(g, robot_radius, radius_scale, ground_band, footprint)
    ng = _size(mesh, GAUSS)
    centres, reach_sq, valid = _pad(centres, ng), _pad(reach_sq, ng), _pad(valid, ng, False)
    counts = _sharded_dense(_pad(points, _size(mesh, CAND)), centres, reach_sq, valid, mesh=mesh,
                            chunk=int(min(chunk, max(centres.shape[0] // ng, 1))))
    return counts[:m]


def check(points, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, mesh: Mesh,
          ground_band: float = 0.1, tolerance: int = 0, footprint: bool = False) -> jax.Array:
    """(M,) bool, True = collides: :func:`rtguide_jax.plan.collision.check` spread over ``mesh``."""
    return hit_counts(points, g, robot_radius, radius_scale, mesh=mesh, ground_band=ground_band,
                      footprint=footprint) > tolerance


# ------------------------------------------------------------------ collision (culled index)

@functools.partial(jax.jit, static_argnames=("mesh", "planar", "column"))
def _sharded_query(points, arrays, *, mesh, planar, column=0.0):
    def local(pts, *rest):
        counts, total = collision.query(pts, *rest, planar=planar, column=column)
        return counts, jax.lax.pmax(total, ALL)

    rep = P()
    return jax.shard_map(local, mesh=mesh, check_vma=False, in_specs=(P(ALL),) + (rep,) * len(arrays),
                         out_specs=(P(ALL), rep))(points, *arrays)


def index_hit_counts(index: collision.CollisionIndex, points, *, mesh: Mesh) -> jax.Array:
    """(M,) hits per point from a :class:`CollisionIndex`, the points split over every device.

    The index (its grid over the map) is replicated; each device tests the candidate pairs of its
    own points, in as many chunks as they fill (the single-device query's loop).
    """
    points, m = index.padded(points, _size(mesh, ALL))
    counts, _ = _sharded_query(points, index.query_arrays(), mesh=mesh, planar=index.planar, column=index.column)
    return counts[:m]


def index_check(index: collision.CollisionIndex, points, *, mesh: Mesh) -> jax.Array:
    """(M,) bool: :meth:`CollisionIndex.check` with the points split over every device."""
    return index_hit_counts(index, points, mesh=mesh) > index.tolerance


# ------------------------------------------------------------------ view utility

@functools.partial(jax.jit, static_argnames=("intr", "mode", "max_range", "ground_band", "occlusion", "mesh"))
def _sharded_utility(g, uncertainty, intr, R, t, lambda_xi, *, mode, max_range, ground_band, occlusion, mesh):
    # Classes need the mean and std over all planning Gaussians: computed on the whole
    # (sharded) arrays, XLA reduces across devices; the per-pose counts are then local sums.
    cls = info.classify(uncertainty, info.planning_mask(g, ground_band=ground_band))

    def one(pose, g_l, cls_l, u_l):
        if occlusion is None:
            return info.pose_utility(pose, g_l, cls_l, u_l, intr, lambda_xi, mode, max_range)
        # The z-buffer needs every Gaussian: each device's nearest depths, then the minimum
        # over the Gaussian axis.
        block, depth, on, vis, nb = info.zbuffer_parts(g_l, intr, pose, max_range, occlusion)
        zbuf = jax.lax.pmin(info.zbuffer(block, depth, on & (cls_l != info.EXCLUDED), nb), GAUSS)
        vis = info.occluded_visible(block, depth, on, vis, zbuf, occlusion)
        return info.count_utility(vis, cls_l, u_l, lambda_xi, mode)

    def local(g_l, cls_l, u_l, R_l, t_l):
        fn = lambda R1, t1: one(Pose(R1, t1), g_l, cls_l, u_l)  # noqa: E731
        return jax.lax.psum(jax.vmap(fn)(R_l, t_l), GAUSS)

    return jax.shard_map(local, mesh=mesh, check_vma=False, in_specs=(P(GAUSS), P(GAUSS), P(GAUSS), P(CAND), P(CAND)),
                         out_specs=P(CAND))(g, cls, uncertainty, R, t)


def view_utility(g: Gaussians, uncertainty, intr: Intrinsics, poses: Pose, *, mesh: Mesh, lambda_xi: float = 1.0,
                 mode: str = "count", max_range: float = 5.0, ground_band: float = 0.1,
                 occlusion: info.Occlusion | None = None, culled: bool = True) -> jax.Array:
    """(P,) xi of P candidate poses: :func:`rtguide_jax.info.view_utility` spread over ``mesh``.

    Without occlusion (and ``culled``): the culled path (``info.culled_view_utility``) with the
    poses split over every device of the mesh and the map on each, its programs partitioned by
    XLA from those placements; its sort and pair list run between the programs, in NumPy on a
    CPU as on one device (XLA's nonzero over the split (pose, block) matrix took 3.3 s of 3.4 at
    1e5 Gaussians on 4 fake CPU devices).  Otherwise the dense count, Gaussians and poses both split."""
    uncertainty, poses = info.utility_inputs(g, uncertainty, poses, mode)
    p = poses.R.shape[0]
    if occlusion is None and culled:
        from jax.sharding import NamedSharding

        R, t = _pad_poses(poses, mesh.devices.size)
        split, rep = NamedSharding(mesh, P(ALL)), NamedSharding(mesh, P())
        xi = info.culled_view_utility(
            jax.device_put(g, rep), jax.device_put(uncertainty, rep), intr,
            Pose(jax.device_put(R, split), jax.device_put(t, split)), jnp.float32(lambda_xi), mode,
            float(max_range), float(ground_band))
        return xi[:p]
    ng, nc = _size(mesh, GAUSS), _size(mesh, CAND)
    gp = _pad_gaussians(g, ng)
    up = _pad(uncertainty, ng)
    R, t = _pad_poses(poses, nc)
    xi = _sharded_utility(gp, up, intr, R, t, jnp.float32(lambda_xi), mode=mode, max_range=float(max_range),
                          ground_band=float(ground_band), occlusion=occlusion, mesh=mesh)
    return xi[:p]


# ------------------------------------------------------------------ information metrics

@functools.partial(jax.jit, static_argnames=("mesh",))
def _sharded_tree_dot(a, b, *, mesh):
    local = lambda x, y: jax.lax.psum(info.tree_dot(x, y), ALL)  # noqa: E731
    return jax.shard_map(local, mesh=mesh, check_vma=False, in_specs=(P(ALL), P(ALL)), out_specs=P())(a, b)


def tree_dot(a: Gaussians, b: Gaussians, *, mesh: Mesh) -> jax.Array:
    """sum over Gaussians and parameters of a * b (e.g. Tr(Var diag(J^T J))), Gaussians split over ``mesh``."""
    n = _size(mesh, ALL)
    zero_pad = lambda x: _pad(x, n, 0)  # noqa: E731  (per-parameter values, not a map: pad with zeros)
    return _sharded_tree_dot(jax.tree_util.tree_map(zero_pad, a), jax.tree_util.tree_map(zero_pad, b), mesh=mesh)


# Candidate-pair buffers that sufficed, per (capacity, intrinsics, tiling): later calls start
# there instead of regrowing (and recompiling) from the default every time.
_SCORE_BUDGET: dict = {}


@functools.partial(jax.jit, static_argnames=("intr", "metric", "tile_size", "tile_capacity", "max_pairs", "chunk",
                                             "near", "mesh", "rgb_only"))
def _sharded_scores(g, weights, intr, R, t, lam, *, metric, tile_size, tile_capacity, max_pairs, chunk, near, mesh,
                    rgb_only=False):
    def local(g_l, w_l, R_l, t_l):
        def one(pose):
            h, missing = info.jacobian_sq_norms_kernel(g_l, intr, Pose(*pose), tile_size=tile_size,
                                                       tile_capacity=tile_capacity, max_pairs=max_pairs,
                                                       chunk=chunk, near=near, rgb_only=rgb_only, host_sort=False)
            if metric == "trace":
                return info.tree_dot(w_l, h), missing
            return info.fisher_sum(g_l, h, w_l, lam), missing

        scores, missing = jax.lax.map(one, (R_l, t_l))
        return scores, jax.lax.pmax(jnp.max(missing), ALL)

    return jax.shard_map(local, mesh=mesh, check_vma=False, in_specs=(P(), P(), P(ALL), P(ALL)), out_specs=(P(ALL), P()))(
        g, weights, R, t)


def information_scores(g: Gaussians, weights: Gaussians, intr: Intrinsics, poses: Pose, *, mesh: Mesh,
                       metric: str = "trace", lam: float = 1e-6, tile_size: int = 8, tile_capacity: int = 1024,
                       max_pairs: int | None = None, chunk: int = 16, near: float = 0.01,
                       rgb_only: bool = False) -> jax.Array:
    """(P,) exact information of P candidate poses, the poses split over every device of ``mesh``
    (``rgb_only``: of the colour image alone, as FisherRF).

    ``metric="trace"``: Tr(J Var J^T) with ``weights`` = Var (:func:`rtguide_jax.info.exact_trace`);
    ``metric="fisher"``: FisherRF's score with ``weights`` = H_train (:func:`info.fisher_score`).
    """
    if metric not in ("trace", "fisher"):
        raise ValueError(f"unknown metric {metric!r}; use 'trace' or 'fisher'")
    if poses.R.ndim == 2:
        poses = Pose(poses.R[None], poses.t[None])
    check_inputs(g, intr, Pose(poses.R[0], poses.t[0]))
    p = poses.R.shape[0]
    n = _size(mesh, ALL)
    R, t = _pad_poses(poses, n)
    tile_capacity = int(-(-int(tile_capacity) // chunk) * chunk)
    ntiles = (-(-intr.width // tile_size)) * (-(-intr.height // tile_size))
    key = (g.capacity, intr, int(tile_size), tile_capacity)
    budget = int(max_pairs) if max_pairs is not None else _SCORE_BUDGET.get(
        key, default_max_pairs(g.capacity, ntiles, tile_capacity))
    while True:
        if max_pairs is None:
            _SCORE_BUDGET[key] = budget
        scores, missing = _sharded_scores(g, weights, intr, R, t, jnp.float32(lam), metric=metric,
                                          tile_size=int(tile_size), tile_capacity=tile_capacity, max_pairs=budget,
                                          chunk=int(chunk), near=float(near), mesh=mesh, rgb_only=bool(rgb_only))
        if max_pairs is not None or int(missing) == 0:
            return scores[:p]
        budget = 1 << (budget + int(missing) - 1).bit_length()


__all__ = ["split_cpu", "make_mesh", "hit_counts", "check", "index_hit_counts", "index_check", "view_utility",
           "tree_dot", "information_scores", "CAND", "GAUSS"]
