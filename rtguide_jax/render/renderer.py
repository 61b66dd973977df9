"""The renderer: project -> bin -> composite, on one device or with the tiles split over several.

``render`` and ``render_batch`` are the entry points; ``check_inputs`` (the checks at their door),
``default_max_pairs`` (the candidate-pair buffer they start from) and ``tile_mesh`` (the devices a
split render runs on) are public for the modules that run the same stages themselves
(``info``, ``parallel``, ``mapping``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

import numpy as np

from rtguide_jax.render import sort
from rtguide_jax.render.binning import SortedPairs, bin_gaussians, depth_keys, pair_keys, tile_boxes
from rtguide_jax.render.compositing import composite, deal_tiles, tile_pixels, untile
from rtguide_jax.render.projection import project
from rtguide_jax.types import Gaussians, Intrinsics, Pose

DEFAULT_TILE_CAPACITY = 1024


class RenderOutput(NamedTuple):
    color: jax.Array  # (H, W, 3)
    depth: jax.Array  # (H, W) sum d_i a_i T_i, metres
    silhouette: jax.Array  # (H, W) sum a_i T_i
    overflowed_tiles: jax.Array  # () int32 tiles whose list exceeded the capacity
    pairs: jax.Array  # () int32 (tile, Gaussian) pairs found
    pairs_dropped: jax.Array  # () int32 pairs cut by the capacity (farthest first)
    candidates_unexamined: jax.Array  # () int32 candidate pairs past max_pairs (farthest first)


def default_max_pairs(capacity: int, num_tiles: int, tile_capacity: int) -> int:
    """Candidate-pair buffer: two tiles per Gaussian slot on average, at least 64 per tile.

    Enough for maps seen at mapping distances (a Gaussian of a few pixels touches one
    to four 8-pixel tiles).  Candidate pairs beyond it are counted in
    ``candidates_unexamined`` and drop the farthest Gaussians first.
    """
    del tile_capacity
    return int(max(2 * capacity, 64 * num_tiles))


def check_inputs(g: Gaussians, intr: Intrinsics, pose: Pose):
    """Raises TypeError / ValueError unless ``g``, ``intr`` and ``pose`` are what :func:`render`
    takes: a float32 Gaussians map of consistent shapes, a positive image size, R (3, 3), t (3,)."""
    if not isinstance(g, Gaussians):
        raise TypeError(f"render expects a Gaussians map, got {type(g).__name__}")
    if not isinstance(intr, Intrinsics):
        raise TypeError(f"render expects Intrinsics, got {type(intr).__name__}")
    if not isinstance(pose, Pose):
        raise TypeError(f"render expects a Pose, got {type(pose).__name__}")
    if intr.width <= 0 or intr.height <= 0:
        raise ValueError(f"image size must be positive, got {intr.width}x{intr.height}")
    n = g.means.shape[0]
    chex.assert_shape(g.means, (n, 3))
    chex.assert_shape(g.colors, (n, 3))
    chex.assert_shape([g.log_radii, g.logit_opacities, g.active], (n,))
    chex.assert_type([g.means, g.colors, g.log_radii, g.logit_opacities, g.active], jnp.float32)
    chex.assert_shape(pose.R, (3, 3))
    chex.assert_shape(pose.t, (3,))


def _project_bin_composite(g, intr, pose, *, tile_size, tile_capacity, max_pairs, chunk, near, t_stop, part=None,
                           sorted_pairs=None):
    """Colour, depth, silhouette (T, P, ...) of all tiles, and the tile lists.  With ``part`` =
    (devices, device index) only that device's share of the tiles (``deal_tiles``), and which."""
    proj = project(g, intr, pose, near=near)
    tiles = bin_gaussians(
        proj, intr.width, intr.height, tile_size=tile_size, tile_capacity=tile_capacity, max_pairs=max_pairs,
        host_sort=part is None, sorted_pairs=sorted_pairs,
    )
    longest = jnp.minimum(jnp.max(tiles.counts), tile_capacity)
    n_steps = (longest + chunk - 1) // chunk
    pixels = tile_pixels(intr.width, intr.height, tile_size)
    ids, mine = tiles.ids, None
    if part is not None:
        devices, k = part
        n, num = proj.alphas.shape[0], ids.shape[0]
        mine = deal_tiles(ids, n, chunk, devices)[k]
        pad = mine.shape[0] * devices - num
        ids = jnp.concatenate([ids, jnp.full((pad, ids.shape[1]), n, ids.dtype)])[mine]
        pixels = jnp.concatenate([pixels, jnp.zeros((pad,) + pixels.shape[1:], pixels.dtype)])[mine]
    col, dep, sil = composite(
        proj.means2d, proj.radii2d, proj.alphas, proj.colors, proj.depths, ids, n_steps, chunk, pixels, t_stop,
    )
    return col, dep, sil, tiles, mine


def tile_mesh(devices: int):
    """The mesh ``render(..., devices=N)`` splits its tiles over: the first N local devices.  Its
    arguments must live on exactly these (``OnlineMapper._spread``)."""
    from jax.sharding import Mesh

    local = jax.local_devices()
    if len(local) < devices:
        raise ValueError(f"render over {devices} devices, but only {len(local)} local devices exist "
                         "(on a CPU: parallel.split_cpu(N) before the first array)")
    return Mesh(local[:devices], ("tiles",))


def _on_devices(g, intr, pose, *, devices, **static):
    """The tiles split over the first ``devices`` local devices (``render``'s ``devices``).

    Every device projects and bins the whole map, with XLA's sorts (the NumPy sorts of
    ``render.sort`` are host callbacks, and a program over several CPU devices that calls back
    into Python deadlocks, inside ``shard_map`` or not), and composites its share of the tiles;
    the gradients of the map, which each device gets from its own tiles, are summed over the
    devices.  The image is the one-device image up to float rounding (other groups of tiles walk
    together, see ``compositing.TILE_GROUPS``).  On a 2-core CPU split in two, a mapping train
    step is 1.11x faster and a forward render 0.80x: one device already keeps 1.7 cores busy.
    """
    from jax.sharding import PartitionSpec as P

    def part(g, pose):
        col, dep, sil, tiles, mine = _project_bin_composite(
            g, intr, pose, part=(devices, jax.lax.axis_index("tiles")), **static)
        return col, dep, sil, mine, tiles._replace(ids=jnp.zeros((), jnp.int32))

    # check_vma off: the composite's custom VJP sums its gradients from zeros, which the
    # varying-axes check would want cast; the map's gradients are summed over "tiles" (tested
    # against one device).  The tile counts are the same on every device: device 0's are taken.
    split, rep = P("tiles"), P()
    col, dep, sil, dealt, tiles = jax.shard_map(
        part, mesh=tile_mesh(devices), check_vma=False, in_specs=(rep, rep),
        out_specs=(split, split, split, split, rep))(g, pose)
    num = tiles.counts.shape[0]
    back = jnp.argsort(dealt)[:num]  # dealt holds every tile once (device-major)
    return col[back], dep[back], sil[back], tiles


@functools.partial(
    jax.jit, static_argnames=("intr", "tile_size", "tile_capacity", "max_pairs", "chunk", "near", "t_stop", "devices")
)
def _render(g, intr, pose, *, tile_size, tile_capacity, max_pairs, chunk, near, t_stop, devices, sorted_pairs=None):
    static = dict(tile_size=tile_size, tile_capacity=tile_capacity, max_pairs=max_pairs, chunk=chunk, near=near,
                  t_stop=t_stop)
    if devices > 1:
        col, dep, sil, tiles = _on_devices(g, intr, pose, devices=devices, **static)
    else:
        col, dep, sil, tiles, _ = _project_bin_composite(g, intr, pose, sorted_pairs=sorted_pairs, **static)
    return RenderOutput(
        color=untile(col, intr.width, intr.height, tile_size),
        depth=untile(dep, intr.width, intr.height, tile_size),
        silhouette=untile(sil, intr.width, intr.height, tile_size),
        overflowed_tiles=tiles.overflowed_tiles,
        pairs=tiles.pairs,
        pairs_dropped=tiles.pairs_dropped,
        candidates_unexamined=tiles.candidates_unexamined,
    )


def render(
    g: Gaussians,
    intr: Intrinsics,
    pose: Pose,
    *,
    tile_size: int = 8,
    tile_capacity: int = DEFAULT_TILE_CAPACITY,
    max_pairs: int | None = None,
    chunk: int = 16,
    near: float = 0.01,
    t_stop: float = 0.0,
    devices: int = 1,
    sorted_pairs: SortedPairs | None = None,
) -> RenderOutput:
    """Renders colour, depth and silhouette of ``g`` seen from ``pose``.

    Args:
      g: the map; inactive slots and slots with a non-finite parameter are left out.  A Gaussian
        with a NaN or inf mean, colour, log radius or opacity logit (``Gaussians.valid_mask``,
        so an opacity logit of -inf too) draws nothing and gets a zero, finite gradient: the
        projection replaces its parameters by harmless values before any arithmetic (the double
        ``where`` of ``render.projection.project``) and culls it, so the image is bit for bit
        that of the map with the slot inactive.
      intr: pinhole intrinsics (static: a new image size compiles anew).
      pose: camera-to-world pose, R (3, 3), t (3,).  A pose with a NaN or inf entry sees nothing
        (every Gaussian projects to a non-finite depth or pixel and is culled): a black image,
        depth and silhouette 0.  Not checked for being a rotation (``OnlineMapper.add_frame`` is).
      tile_size: tile edge in pixels.  8, not gsplat's 16: map Gaussians are a few
        pixels wide, so smaller tiles halve the (pixel, Gaussian) work: 2x faster on CPU
        (experiments/bench_render.py).
      tile_capacity: Gaussians kept per tile (the nearest); rounded up to a multiple of ``chunk``.
      max_pairs: size of the (tile, Gaussian) candidate buffer.  None: automatic, starting
        from ``default_max_pairs`` and growing in powers of two when an eager call finds
        more candidates (under jit / vmap the current size is used and overflow is reported
        in ``candidates_unexamined``).
      chunk: Gaussians composited per loop step.
      near: near plane in metres; Gaussians closer than this are culled.
      t_stop: early end of a pixel's walk: besides 3DGS's rule (stop before the contribution
        that would bring T below 1e-4), a pixel stops once its transmittance has fallen below
        ``t_stop``, after the contribution that took it there, so what it leaves out weighs
        less than ``t_stop`` in total.  0 (the default): 3DGS's rule alone.
      devices: composite the tiles split over this many local devices (the first ones); the
        same image up to float rounding (``_on_devices``).  On a CPU, split it first
        (``parallel.split_cpu(N)`` before the first array).
      sorted_pairs: the binning's sorts done already, by :func:`sorted_pairs` for the same map,
        pose and settings (``max_pairs`` then comes from it): the program sorts nothing, so on a
        CPU it holds no host callback and JAX's persistent compilation cache keeps it.  One device only.

    Returns:
      RenderOutput with color (H, W, 3), depth (H, W), silhouette (H, W) and overflow counts.
    """
    check_inputs(g, intr, pose)
    if g.capacity == 0:  # an empty map renders black; one free slot keeps the kernels' shapes non-empty
        g = g.with_capacity(1)
    tile_capacity = int(-(-int(tile_capacity) // chunk) * chunk)
    ntiles = (-(-intr.width // tile_size)) * (-(-intr.height // tile_size))
    static = dict(tile_size=int(tile_size), tile_capacity=tile_capacity, chunk=int(chunk), near=float(near),
                  t_stop=float(t_stop), devices=int(devices))
    if static["devices"] < 1:
        raise ValueError(f"devices must be >= 1, got {devices}")
    if not 0.0 <= static["t_stop"] < 1.0:
        raise ValueError(f"t_stop must lie in [0, 1), got {t_stop}")
    if sorted_pairs is not None:
        if static["devices"] != 1:
            raise ValueError("sorted_pairs renders on one device")
        return _render(g, intr, pose, max_pairs=int(sorted_pairs.perm.shape[0]), sorted_pairs=sorted_pairs, **static)
    if max_pairs is not None:
        return _render(g, intr, pose, max_pairs=int(max_pairs), **static)
    # Automatic candidate buffer: start from the default, and when a concrete (not traced)
    # render finds more candidates than fit, grow to the next power of two and render
    # again; the size is remembered per map capacity and camera, so it compiles rarely.
    budget_key = (g.capacity, intr, *static.items())
    budget = _PAIR_BUDGET.get(budget_key, default_max_pairs(g.capacity, ntiles, tile_capacity))
    out = _render(g, intr, pose, max_pairs=budget, **static)
    if isinstance(out.candidates_unexamined, jax.core.Tracer):
        return out
    missing = int(out.candidates_unexamined)
    if missing > 0:
        budget = 1 << (budget + missing - 1).bit_length()
        _PAIR_BUDGET[budget_key] = budget
        out = _render(g, intr, pose, max_pairs=budget, **static)
    return out


_PAIR_BUDGET: dict = {}


@functools.partial(jax.jit, static_argnames=("intr", "tile_size", "near"))
def _depth_stage(g, pose, *, intr, tile_size, near):
    proj = jax.lax.stop_gradient(project(g, intr, pose, near=near))
    live = tile_boxes(proj, intr.width, intr.height, tile_size)[4]
    return proj, depth_keys(proj.depths, live)[0]


@functools.partial(jax.jit, static_argnames=("intr", "tile_size", "max_pairs"))
def _pair_stage(proj, order, *, intr, tile_size, max_pairs):
    return pair_keys(proj, order, intr.width, intr.height, tile_size=tile_size, max_pairs=max_pairs)


def sorted_pairs(g: Gaussians, intr: Intrinsics, pose: Pose, *, max_pairs: int, tile_size: int = 8,
                 near: float = 0.01) -> SortedPairs:
    """The binning's two sorts for ``render(g, intr, pose, sorted_pairs=...)``, made outside the
    render's program: two compiled stages (the projection and depth keys; the candidate pairs in
    depth order) with NumPy's stable argsort after each, on the host.  The render given them is a
    program without host callbacks, which JAX's persistent cache keeps (it does not keep programs
    that call back into Python, as the CPU renderer's in-program sorts do, ``render.sort``); the
    same tile lists, so the same image and gradients.  ``max_pairs`` as in :func:`render`."""
    if g.capacity == 0:
        g = g.with_capacity(1)
    proj, keys = _depth_stage(g, pose, intr=intr, tile_size=int(tile_size), near=float(near))
    order = jnp.asarray(sort.host_argsort(np.asarray(keys)))
    pk = _pair_stage(proj, order, intr=intr, tile_size=int(tile_size), max_pairs=int(max_pairs))
    return SortedPairs(pk, jnp.asarray(sort.host_argsort(np.asarray(pk.key))))


def render_batch(g: Gaussians, intr: Intrinsics, poses: Pose, **kwargs) -> RenderOutput:
    """Renders a batch of poses, R (P, 3, 3), t (P, 3), with one compiled kernel."""
    chex.assert_rank(poses.R, 3)
    fn = lambda R, t: render(g, intr, Pose(R, t), **kwargs)  # noqa: E731
    return jax.lax.map(lambda rt: fn(*rt), (poses.R, poses.t))
