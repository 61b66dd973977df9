"""SplaTAM-style online mapping with known poses (paper Sec. III-IV-A).

Pure pieces:
  mapping_loss      docs/conventions.md / paper eq. 4: mean |D^ - D| over valid depth
                    + 0.4 mean |C^ - C| + 0.1 (1 - SSIM(C^, C)).
  densify_mask      pixels where the map is missing: silhouette < 0.5, or the
                    rendered depth lies behind the measurement by more than 50x
                    the median depth error (SplaTAM's rule).
  sparse_mask       stride-grid pixels whose surface point has no map centre within the
                    spacing the view resolves (our addition, see MapperConfig.min_spacing).
  backproject       new Gaussians from masked pixels: radius depth / f, opacity 0.5,
                    the pixel's colour (SplaTAM).
  prune_mask        opacity below 0.005 or radius above a bound (3DGS / SplaTAM), or a
                    parameter gone NaN / inf.
  make_optimizer    optax Adam with per-parameter learning rates (multi_transform).

Non-finite inputs (finite inputs get exactly the results they got before these rules):

* Depth: NaN, inf, negative and zero depths are no measurement (:func:`sanitize_depth`): left
  out of the depth term and of densification.
* Colour: a pixel with a NaN or inf channel has no colour measurement (:func:`sanitize_rgb`): in
  the colour terms (L1 and SSIM) it is filled on both sides with the rendered colour, held
  constant, so it adds no colour error and passes no gradient, and it seeds no Gaussian (a new
  Gaussian takes its pixel's colour).  Its depth, if valid, still counts in the depth term.
* Pose: ``OnlineMapper.add_frame`` refuses a pose with a NaN or inf entry, or whose rotation is
  not orthonormal (max |R^T R - I| >= 1e-4) or not proper (det R <= 0), with a ValueError that
  says which.
* Map: a Gaussian with a NaN or inf parameter is left out of every render and gets a zero
  gradient (``Gaussians.valid_mask``), and :func:`prune_mask` prunes it at the end of the round.

The stateful shell :class:`OnlineMapper` owns the map, the optimiser state, the
keyframes and capacity growth, and returns the means before and after every
mapping round (the uncertainty of the information module is their displacement).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rtguide_jax import render as rendering
from rtguide_jax.types import Gaussians, Intrinsics, Pose


@dataclasses.dataclass(frozen=True)
class MapperConfig:
    """Every setting of the mapper and its default (frozen: hashed as a static jit argument)."""

    iterations: int = 10  # optimiser steps per frame: 10 for real time, 50 for view-selection experiments
    # Adam learning rates of means, colours, log radii and opacity logits: SplaTAM's TUM values.
    # Faster means sharpen the images but let the geometry drift (room surveys).
    lr_means: float = 1e-4
    lr_colors: float = 2.5e-3
    lr_log_radii: float = 1e-3
    lr_opacities: float = 0.05
    color_weight: float = 0.4  # lambda_1 of the loss (eq. 4): weight of the colour L1
    ssim_weight: float = 0.1  # lambda_2 of the loss (eq. 4): weight of 1 - SSIM
    silhouette_threshold: float = 0.5  # densify where the rendered silhouette is below this
    depth_error_factor: float = 50.0  # ... or where the depth lies behind by this x the median depth error
    new_opacity: float = 0.5  # opacity of a new Gaussian
    prune_opacity: float = 0.005  # Gaussians below this opacity are pruned
    max_radius: float = 0.5  # metres; larger Gaussians are pruned
    keyframe_window: int = 8  # views per round: the frame and the keyframes that overlap it most
    densify_stride: int = 1  # 1: a Gaussian per pixel (SplaTAM); 2: every other pixel, twice the radius
    # Spacing rule (ours; SplaTAM densifies only where the silhouette or the depth says the map is
    # missing): a surface first seen from afar keeps its coarse spacing when seen from close by,
    # since its silhouette is already full.  So a new Gaussian also goes at every seeding pixel
    # whose back-projected point has no active centre within
    # max(min_spacing, spacing_factor x stride x depth / f).  min_spacing in metres; 0 turns the
    # rule off.  Chosen by a sweep of coverage at 5 cm against map size on the room surveys.
    min_spacing: float = 0.04
    spacing_factor: float = 0.5
    # > 0 (ours; SplaTAM and 3DGS keep a Gaussian until its opacity or size prunes it): a Gaussian
    # wider than retire_coarse x the radius of a new Gaussian seeded within its radius is removed
    # when that frame densifies, so a surface seen from afar and then from close by keeps the
    # close view's resolution alone.  The far view's Gaussians otherwise stay, their radii moving
    # at lr_log_radii, and their reach r_robot + lambda_g r closes doorways to the planner
    # (docs/findings.md, warehouse0's doorways).  2 opens them (warehouse0, 900 s, seed 0: 4 of
    # 7 rooms visited against 1) but costs the images (PSNR 13.5 against 16.1 dB).  0: off.
    retire_coarse: float = 0.0
    keyframe_every: int = 1  # every keyframe_every-th frame is kept as a keyframe
    tile_capacity: int = 1024  # Gaussians kept per tile in the iterations' renders (the nearest)
    # Gaussians composited per loop step in the iterations' renders; 8, not the renderer's 16: less
    # work past saturated pixels (a 17% faster gradient on survey views).
    chunk: int = 8
    tile_size: int = 8  # tile edge in pixels of the iterations' renders (the renderer's default)
    # Early end of the iterations' renders (render's t_stop): a pixel stops once its transmittance
    # is below this.  0: 3DGS's rule alone, which the renders that densify and evaluate always
    # keep.  Off: it saves little, since in nearly every group of tiles some pixel still sees
    # T > 0.03 at the end of its list.
    t_stop: float = 0.0
    # True: each iteration renders only the Gaussians whose footprint, grown by cull_margin pixels
    # (what moves during the round), touches the view, gathered into a power-of-two buffer: the same
    # image and gradients, one more compiled train step per buffer size.  Off: the gather, scatter
    # and extra compiles cost what the smaller projection and depth sort save (closed loop).
    cull: bool = False
    cull_margin: float = 8.0
    # True: Adam's moments are re-initialised before every frame's mapping (SplaTAM); False keeps
    # them across frames (new slots start from zero moments either way).
    reset_optimizer: bool = False
    # The iterations' candidate-pair buffer covers every window view: before each round it grows
    # (in powers of two, never shrinking: few compiled train steps) to pair_headroom x the most
    # crowded window view's candidate count, the headroom for what grows during the round.
    pair_headroom: float = 1.25
    # True: each window view gets its own buffer (the next power of two above pair_headroom x its
    # count): smaller sorts for sparse views, more compiled train steps.  Off: no faster on survey
    # frames, slower in closed loop (more compiled sizes).
    per_view_pairs: bool = False
    # Local devices the renders composite their tiles over (render's ``devices``; on a CPU split by
    # parallel.split_cpu).  1: one device; 2 on a 2-core CPU makes a train step 1.11x faster but a
    # forward render 0.80x as fast.
    devices: int = 1
    # The binning's two sorts of every render (train steps, densification, evaluation) done on the
    # host between compiled stages (``render.renderer.sorted_pairs``) rather than inside the
    # render's program: the programs then hold no host callback, and JAX's persistent cache keeps
    # them, so a second run does not compile them again.  None: on a CPU backend with one device
    # (elsewhere XLA sorts in the program, which the cache keeps anyway).  Same images and gradients.
    staged_sorts: bool | None = None


class Frame(NamedTuple):
    rgb: jax.Array  # (H, W, 3)
    depth: jax.Array  # (H, W), 0 = no measurement
    pose: Pose


def sanitize_depth(depth):
    """NaN, inf, negative and zero depths all mean "no measurement" (0)."""
    depth = jnp.asarray(depth, jnp.float32)
    return jnp.where(jnp.isfinite(depth) & (depth > 0), depth, 0.0)


def sanitize_rgb(rgb):
    """(H, W, 3) float32 colours clipped to [0, 1]; a pixel with a NaN or inf channel is NaN in all
    three (no colour measurement: the loss fills it with the render, and it seeds no Gaussian)."""
    rgb = jnp.asarray(rgb, jnp.float32)
    return jnp.where(colour_measured(rgb)[..., None], jnp.clip(rgb, 0, 1), jnp.nan)


def colour_measured(rgb):
    """(H, W) bool: pixels whose three channels are finite (the others have no colour)."""
    return jnp.all(jnp.isfinite(rgb), axis=-1)


ORTHONORMAL_TOLERANCE = 1e-4  # largest |R^T R - I| entry add_frame accepts in a pose's rotation


def _check_pose(pose: Pose):
    """Raises ValueError unless ``pose`` is a finite rigid transform: R (3, 3) orthonormal to
    ``ORTHONORMAL_TOLERANCE`` with det R > 0, t (3,)."""
    if not isinstance(pose, Pose):
        raise TypeError(f"pose must be a Pose, got {type(pose).__name__}")
    R = np.asarray(pose.R, np.float64)
    t = np.asarray(pose.t, np.float64)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"pose must have R (3, 3) and t (3,), got R {R.shape} and t {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        part = "R" if not np.all(np.isfinite(R)) else "t"
        raise ValueError(f"pose is not finite: {part} holds NaN or inf (R = {R.tolist()}, t = {t.tolist()})")
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if not err < ORTHONORMAL_TOLERANCE:
        raise ValueError(f"pose rotation is not orthonormal: max |R^T R - I| = {err:.3g} "
                         f"(tolerance {ORTHONORMAL_TOLERANCE:g})")
    det = float(np.linalg.det(R))
    if not det > 0:
        raise ValueError(f"pose rotation is a reflection, not a rotation: det R = {det:.3g} (must be > 0)")


def _check_frame(rgb, depth, intr: Intrinsics):
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.shape != (intr.height, intr.width, 3):
        raise ValueError(f"rgb has shape {rgb.shape}, expected {(intr.height, intr.width, 3)}")
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth has shape {depth.shape}, expected {(intr.height, intr.width)}")


def _gaussian_taps(size: int, sigma: float) -> np.ndarray:
    x = np.arange(size) - (size - 1) / 2.0
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return (w / w.sum()).astype(np.float32)


def _band(n: int, taps: np.ndarray) -> np.ndarray:
    """(n - k + 1, n) matrix of a 'valid' 1-D correlation with ``taps``."""
    k = len(taps)
    m = np.zeros((n - k + 1, n), np.float32)
    for i in range(n - k + 1):
        m[i, i : i + k] = taps
    return m


def ssim(a, b, *, filter_size: int = 11, filter_sigma: float = 1.5, k1: float = 0.01, k2: float = 0.03):
    """Mean SSIM of two (H, W, C) images in [0, 1] (Gaussian window, 'valid' borders).

    The same definition as dm_pix.ssim (tests check it), with the separable blur of all five
    moment maps done as two banded matmuls, which is several times faster to differentiate on
    CPU; the mapper differentiates it every iteration.
    """
    h, w, c = a.shape
    taps = _gaussian_taps(filter_size, filter_sigma)
    rows, cols = jnp.asarray(_band(h, taps)), jnp.asarray(_band(w, taps))
    stack = jnp.concatenate([a, b, a * a, b * b, a * b], axis=-1)  # (H, W, 5C)
    blurred = jnp.einsum("ih,hwc,jw->ijc", rows, stack, cols)
    mu_a, mu_b, e_aa, e_bb, e_ab = jnp.split(blurred, 5, axis=-1)
    s_aa, s_bb, s_ab = e_aa - mu_a**2, e_bb - mu_b**2, e_ab - mu_a * mu_b
    c1, c2 = k1**2, k2**2
    num = (2 * mu_a * mu_b + c1) * (2 * s_ab + c2)
    den = (mu_a**2 + mu_b**2 + c1) * (s_aa + s_bb + c2)
    return jnp.mean(num / den)


def mapping_loss(g: Gaussians, intr: Intrinsics, frame: Frame, cfg: MapperConfig, max_pairs: int | None = None):
    return _loss_and_render(g, intr, frame, cfg, max_pairs)[0]


def _loss_and_render(g, intr, frame, cfg, max_pairs, sorted_pairs=None):
    out = rendering.render(g, intr, frame.pose, tile_size=cfg.tile_size, tile_capacity=cfg.tile_capacity,
                           max_pairs=max_pairs, chunk=cfg.chunk, t_stop=cfg.t_stop, devices=cfg.devices,
                           sorted_pairs=sorted_pairs)
    depth = sanitize_depth(frame.depth)  # (a no-op on add_frame's frames) NaN never reaches a gradient
    valid = depth > 0
    n_valid = jnp.maximum(jnp.sum(valid), 1)
    depth_l1 = jnp.sum(jnp.where(valid, jnp.abs(out.depth - depth), 0.0)) / n_valid
    # A pixel without colour (NaN) is the render on both sides, held constant: no error, no gradient.
    measured = colour_measured(frame.rgb)[..., None]
    held = jax.lax.stop_gradient(out.color)
    pred = jnp.where(measured, out.color, held)
    target = jnp.where(measured, frame.rgb, held)
    color_l1 = jnp.mean(jnp.abs(pred - target))
    similarity = ssim(pred, target)
    return depth_l1 + cfg.color_weight * color_l1 + cfg.ssim_weight * (1.0 - similarity), out


def densify_mask(out, depth, cfg: MapperConfig):
    """(H, W) bool: pixels with a measurement that the map does not explain."""
    valid = depth > 0
    err = jnp.abs(out.depth - depth)
    median = jnp.nanmedian(jnp.where(valid, err, jnp.nan))
    median = jnp.where(jnp.isfinite(median), median, 0.0)
    behind = (out.depth > depth) & (err > cfg.depth_error_factor * median)
    return valid & ((out.silhouette < cfg.silhouette_threshold) | behind)


def sparse_mask(map_means, points, thresholds) -> np.ndarray:
    """(P,) bool: ``points`` (P, 3) with no row of ``map_means`` (N, 3) closer than ``thresholds`` (P,).

    A k-d tree on the host (scipy): the mapper's shell already brings the means to the host
    every round, and one query per frame of a few thousand points takes milliseconds.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64).reshape(-1, 3)
    thresholds = np.broadcast_to(np.asarray(thresholds, np.float64), points.shape[:1])
    map_means = np.asarray(map_means, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, bool)
    if len(map_means) == 0:
        return np.ones(len(points), bool)
    dist, _ = cKDTree(map_means).query(points, k=1, distance_upper_bound=float(thresholds.max()))
    return dist >= thresholds


def coarse_mask(means, radii, seeds, seed_radii, factor: float) -> np.ndarray:
    """(N,) bool: rows of ``means`` / ``radii`` (N,) with a row of ``seeds`` (P, 3) within their
    radius whose ``seed_radii`` (P,) times ``factor`` is below their own radius.

    A k-d tree on the seeds (scipy, on the host as :func:`sparse_mask`); only the Gaussians wider
    than ``factor`` x the smallest seed can qualify, so only those are queried.
    """
    from scipy.spatial import cKDTree

    means = np.asarray(means, np.float64).reshape(-1, 3)
    radii = np.asarray(radii, np.float64).reshape(-1)
    seeds = np.asarray(seeds, np.float64).reshape(-1, 3)
    seed_radii = np.asarray(seed_radii, np.float64).reshape(-1)
    out = np.zeros(len(means), bool)
    if len(seeds) == 0 or len(means) == 0:
        return out
    todo = np.flatnonzero(radii > factor * seed_radii.min())
    if len(todo) == 0:
        return out
    tree = cKDTree(seeds)
    for i, near in zip(todo, tree.query_ball_point(means[todo], radii[todo])):
        out[i] = bool(near) and factor * seed_radii[near].min() < radii[i]
    return out


def depth_noise_std(depth) -> float:
    """Robust estimate of a depth image's per-pixel noise (std, metres), from the image alone.

    Second differences along rows, r = d_j - (d_{j-1} + d_{j+1}) / 2 over valid triples, have
    variance 1.5 sigma^2 under independent noise and are ~0 on noise-free surfaces (a level
    camera sees a floor row at one depth; planes are linear in 1/z); their median absolute
    value (x 1.4826, the Gaussian MAD factor) ignores the few triples across depth edges.
    """
    d = np.asarray(depth, np.float64)
    if d.ndim != 2 or d.shape[1] < 3:
        return 0.0
    a, b, c = d[:, :-2], d[:, 1:-1], d[:, 2:]
    ok = (a > 0) & (b > 0) & (c > 0)
    if not ok.any():
        return 0.0
    r = np.abs(b - 0.5 * (a + c))[ok]
    return float(1.4826 * np.median(r) / np.sqrt(1.5))


def backproject(rgb, depth, intr: Intrinsics, pose: Pose, mask, *, opacity=0.5, stride: int = 1) -> Gaussians:
    """One candidate Gaussian per pixel (or per ``stride`` x ``stride`` block), active where ``mask``.

    Radius depth / f (SplaTAM), times ``stride`` when only every stride-th pixel seeds one.
    """
    rgb, depth, mask = rgb[::stride, ::stride], depth[::stride, ::stride], mask[::stride, ::stride]
    h, w = depth.shape
    jj, ii = jnp.meshgrid(jnp.arange(w) * stride + 0.5, jnp.arange(h) * stride + 0.5)
    z = depth.reshape(-1)
    cam = jnp.stack([(jj.reshape(-1) - intr.cx) / intr.fx * z, (ii.reshape(-1) - intr.cy) / intr.fy * z, z], -1)
    means = pose.to_world(cam)
    radii = stride * jnp.maximum(z, 1e-3) / (0.5 * (intr.fx + intr.fy))
    g = Gaussians.create(means, radii, rgb.reshape(-1, 3), jnp.full((h * w,), opacity))
    return dataclasses.replace(g, active=mask.reshape(-1).astype(jnp.float32))


def prune_mask(g: Gaussians, cfg: MapperConfig):
    """(N,) bool: active Gaussians to remove: opacity below ``cfg.prune_opacity``, radius above
    ``cfg.max_radius`` (both strict: a Gaussian exactly at a threshold stays), or a NaN or inf
    parameter (``Gaussians.valid_mask``).  Inactive slots are never in it, whatever they hold."""
    return (g.active > 0.5) & ((g.opacities < cfg.prune_opacity) | (g.radii > cfg.max_radius) | ~g.valid_mask())


def make_optimizer(cfg: MapperConfig) -> optax.GradientTransformation:
    labels = Gaussians(means="means", colors="colors", log_radii="log_radii", logit_opacities="opacities", active="frozen")
    return optax.multi_transform(
        {
            "means": optax.adam(cfg.lr_means),
            "colors": optax.adam(cfg.lr_colors),
            "log_radii": optax.adam(cfg.lr_log_radii),
            "opacities": optax.adam(cfg.lr_opacities),
            "frozen": optax.set_to_zero(),
        },
        labels,
    )


def _pad_state(state, old_cap, new_cap, fresh):
    """Pads per-Gaussian optimiser leaves to the new capacity; zeroes moments where ``fresh``.

    ``fresh`` is an (new_cap,) bool mask, so the update has one shape per capacity bucket.
    """
    fresh = jnp.asarray(fresh)

    def fix(x):
        if not isinstance(x, jax.Array) or x.ndim == 0 or x.shape[0] != old_cap:
            return x
        if new_cap > old_cap:
            x = jnp.concatenate([x, jnp.zeros((new_cap - old_cap,) + x.shape[1:], x.dtype)])
        return jnp.where(fresh.reshape((-1,) + (1,) * (x.ndim - 1)), 0, x)

    return jax.tree_util.tree_map(fix, state)


class MapUpdate(NamedTuple):
    means_before: np.ndarray  # (N, 3) after densification, before optimisation
    means_after: np.ndarray  # (N, 3)
    active: np.ndarray  # (N,) bool after pruning
    added: int
    pruned: int
    loss_first: float
    loss_last: float
    pairs_unexamined: int = 0  # candidate pairs past a view's buffer, summed over the round (0: exact)
    # (N,) int32: iterations of the round in which each Gaussian's mean received a nonzero gradient
    # (0: not drawn in any view it was optimised on; what Adam's momentum moved it by is no
    # information about it).  None for a round without iterations.
    touched: np.ndarray | None = None


class OnlineMapper:
    """Stateful shell: map, optimiser state, keyframes, capacity growth."""

    def __init__(self, intr: Intrinsics, cfg: MapperConfig = MapperConfig(), *, seed: int = 0, capacity: int = 4096):
        self.intr = intr
        self.cfg = cfg
        self.gaussians = Gaussians.empty(capacity)
        # Compiled pieces are shared by every mapper of the same camera and settings (a new
        # mapper per run of an experiment, or two in a test, compile once).
        self.optimizer, self._step_jit, self._count, self._render_jit = _kernels(intr, _step_config(cfg))
        staged = cfg.staged_sorts
        self.staged = (jax.default_backend() == "cpu" and cfg.devices == 1) if staged is None else bool(staged)
        self.opt_state = self.optimizer.init(self.gaussians)
        self.keyframes: list[Frame] = []
        self.rng = np.random.default_rng(seed)
        self.frames_seen = 0
        self.max_pairs = 0  # candidate-pair buffer of the renderer; grown by render() and each round
        self.last_pairs = 0  # the largest pair buffer of the last round's iterations

    # ------------------------------------------------------------------
    def add_frame(self, rgb, depth, pose: Pose) -> MapUpdate:
        """Densifies, optimises over the window and prunes, for one RGB-D frame at a known pose.

        NaN / inf / non-positive depths and pixels with a NaN or inf colour are no measurement
        (see the module docstring); a pose with a non-finite entry or a rotation that is not
        orthonormal with det > 0 raises ValueError, as do frames of the wrong shape.
        """
        _check_frame(rgb, depth, self.intr)
        _check_pose(pose)
        frame = Frame(sanitize_rgb(rgb), sanitize_depth(depth), pose)
        added = self._densify(frame)
        window = self._window(frame)
        before = np.asarray(self.gaussians.means)
        if self.cfg.reset_optimizer:
            self.opt_state = self.optimizer.init(self.gaussians)
        self.gaussians, self.opt_state, losses, unexamined, touched, self.last_pairs = self._rounds(
            self.gaussians, self.opt_state, window, self.cfg.iterations, self.rng)
        pruned = self._prune()
        if self.frames_seen % self.cfg.keyframe_every == 0:
            self.keyframes.append(frame)
        self.frames_seen += 1
        losses = losses or [float("nan")]
        return MapUpdate(before, np.asarray(self.gaussians.means), np.asarray(self.gaussians.active) > 0.5,
                         added, pruned, losses[0], losses[-1], unexamined,
                         np.asarray(touched) if self.cfg.iterations else None)

    def fine_tuned(self, frames: list[Frame], iterations: int, *, seed: int) -> Gaussians:
        """A copy of the map optimised for ``iterations`` more steps over ``frames`` (each step on one
        of them, drawn with ``seed``), from a fresh optimiser state; the mapper itself is left as it
        is (an ensemble member: the Ensemble baseline trains its leave-one-out models with it).
        At most ``cfg.keyframe_window`` frames (the compiled round's window)."""
        if not 0 < len(frames) <= self.cfg.keyframe_window:
            raise ValueError(f"fine_tuned takes 1 to {self.cfg.keyframe_window} frames, not {len(frames)}")
        g = self.gaussians
        g, *_ = self._rounds(g, self.optimizer.init(g), frames, iterations, np.random.default_rng(seed))
        return g

    def refine(self) -> int:
        """One round of ``cfg.iterations`` optimiser steps over up to ``cfg.keyframe_window``
        keyframes drawn at random, then the prune: no new frame, no densification.  What the
        mapper does with time left once the robot has nothing more to look at (3DGS and SplaTAM
        go on training over the views they have).  Returns the Gaussians pruned (0 without
        keyframes)."""
        if not self.keyframes:
            return 0
        pick = self.rng.choice(len(self.keyframes), min(len(self.keyframes), self.cfg.keyframe_window), replace=False)
        window = [self.keyframes[i] for i in sorted(pick)]
        self.gaussians, self.opt_state, *_, self.last_pairs = self._rounds(
            self.gaussians, self.opt_state, window, self.cfg.iterations, self.rng)
        return self._prune()

    def _rounds(self, g, opt_state, window, iterations: int, rng):
        """``iterations`` optimiser steps, each on one view of ``window`` drawn with ``rng``:
        (map, optimiser state, losses as floats, candidate pairs left unexamined, (capacity,) how
        many steps rendered each Gaussian, the largest pair buffer of the window's views)."""
        slots = [self._view_slots(f.pose) for f in window]
        budgets = self._pair_budgets(window)
        losses, unexamined = [], []
        touched = jnp.zeros((g.capacity,), jnp.int32)
        g, opt_state = self._spread((g, opt_state))
        for _ in range(iterations):
            k = int(rng.integers(len(window)))
            g, opt_state, loss, missing, hit = self._step(g, opt_state, window[k], slots[k], max_pairs=budgets[k])
            losses.append(loss)
            unexamined.append(missing)
            touched = touched + hit
        g, opt_state, touched = self._home((g, opt_state, touched))
        return g, opt_state, [float(x) for x in losses], int(sum(int(m) for m in unexamined)), touched, max(budgets)

    def render_gaussians(self, g: Gaussians, pose: Pose):
        """Renders ``g`` (a map of this mapper's capacity, e.g. :meth:`fine_tuned`'s) at ``pose``
        with the mapper's camera and compiled renderer."""
        while True:
            # Start small (most of a growing map is out of view) and grow on demand.
            budget = max(self.max_pairs, 64 * self._num_tiles())
            self.max_pairs = budget
            out = self._render_jit(self._spread(g), pose, max_pairs=budget, sorted_pairs=self._sorted_pairs(g, pose, budget))
            missing = int(out.candidates_unexamined)
            if missing == 0:
                return self._home(out)
            # Powers of two: the kernels compile a handful of times per exploration.
            self.max_pairs = 1 << (budget + missing - 1).bit_length()

    def _sorted_pairs(self, g: Gaussians, pose: Pose, max_pairs: int):
        """The binning's sorts of ``g`` at ``pose`` made on the host (``cfg.staged_sorts``), or None."""
        if not self.staged:
            return None
        return rendering.renderer.sorted_pairs(g, self.intr, pose, max_pairs=max_pairs, tile_size=self.cfg.tile_size)

    def _step(self, g, opt_state, frame: Frame, idx, *, max_pairs: int):
        """One optimiser step on ``frame`` (the slots ``idx``, None: all): the compiled train step,
        after the binning's sorts on the host when the mapper stages them."""
        view = g if idx is None or not self.staged else _take_jit(g, idx)
        return self._step_jit(g, opt_state, frame, idx, self._sorted_pairs(view, frame.pose, max_pairs),
                              max_pairs=max_pairs)

    def _spread(self, tree):
        """``tree`` copied onto each of the ``cfg.devices`` devices the renders run over (a program
        over several devices takes no argument that lives on one of them)."""
        if self.cfg.devices <= 1:
            return tree
        from jax.sharding import NamedSharding, PartitionSpec

        from rtguide_jax.render.renderer import tile_mesh

        return jax.device_put(tree, NamedSharding(tile_mesh(self.cfg.devices), PartitionSpec()))

    def _home(self, tree):
        """``tree`` back on the default device, uncommitted as the outputs of a one-device program
        (so ``parallel``'s kernels over every device still take them).  A program over several
        devices leaves its outputs on all of them, and every later program on such arrays would
        run on all of them too: twice the work, and one with a host callback in it (the NumPy
        sorts) deadlocks.  Through the host: on a CPU a copy of a few MB per frame."""
        if self.cfg.devices <= 1:
            return tree
        return jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), tree)

    def _pair_budgets(self, window: list[Frame]) -> list[int]:
        """Each window view's pair buffer (see ``MapperConfig.pair_headroom``, ``per_view_pairs``):
        one vmapped candidate count over the window's poses, padded to the largest window (one
        compiled count per capacity while the keyframes accumulate, not one per window size)."""
        poses = [f.pose for f in window]
        poses += poses[:1] * max(0, self.cfg.keyframe_window - len(poses))
        R = jnp.stack([p.R for p in poses])
        t = jnp.stack([p.t for p in poses])
        counts = np.asarray(self._count(self.gaussians, R, t))[: len(window)]
        need = np.ceil(self.cfg.pair_headroom * counts).astype(np.int64)
        if self.cfg.per_view_pairs:
            floor = 64 * self._num_tiles()
            return [1 << int(max(floor, int(c)) - 1).bit_length() for c in need]
        if int(need.max()) > self.max_pairs:
            self.max_pairs = 1 << int(need.max() - 1).bit_length()
        return [self.max_pairs] * len(window)

    def _view_slots(self, pose: Pose):
        """Slot indices rendered by an iteration at ``pose``: those :func:`view_mask` keeps (in
        index order, so depth ties break as in the full map), padded with an out-of-range index
        to a power of two >= 1024; None (every slot, no gather) when culling is off."""
        n = self.gaussians.capacity
        if not self.cfg.cull:
            return None  # the whole map: no gather (nor its scatter in the backward pass)
        keep = np.flatnonzero(np.asarray(view_mask(self.gaussians, self.intr, pose, margin=float(self.cfg.cull_margin))))
        size = min(n, max(1024, 1 << int(max(len(keep) - 1, 0)).bit_length()))
        return jnp.asarray(np.concatenate([keep, np.full(size - len(keep), n)]).astype(np.int32))

    def render(self, pose: Pose):
        """Renders the map, growing the candidate-pair buffer until nothing is left unexamined."""
        return self.render_gaussians(self.gaussians, pose)

    def _num_tiles(self) -> int:
        ts = self.cfg.tile_size
        return (-(-self.intr.width // ts)) * (-(-self.intr.height // ts))

    # ------------------------------------------------------------------
    def _densify(self, frame: Frame) -> int:
        # A pixel without colour seeds no Gaussian: it is no measurement for densification.
        frame = frame._replace(depth=jnp.where(colour_measured(frame.rgb), frame.depth, 0.0))
        out = self.render(frame.pose)
        mask = densify_mask(out, frame.depth, self.cfg)
        new = backproject(frame.rgb, frame.depth, self.intr, frame.pose, mask, opacity=self.cfg.new_opacity,
                          stride=self.cfg.densify_stride)
        if self.cfg.min_spacing > 0:
            new = dataclasses.replace(new, active=jnp.maximum(new.active, self._too_sparse(new, frame)))
        k = int(np.asarray(new.active).sum())
        if k == 0:
            return 0
        if self.cfg.retire_coarse > 0:
            self._retire_coarse(new)
        old_cap = self.gaussians.capacity
        was_free = np.asarray(self.gaussians.active) <= 0.5
        self.gaussians = self.gaussians.append(new)
        new_cap = self.gaussians.capacity
        now_active = np.asarray(self.gaussians.active) > 0.5
        padded_free = np.concatenate([was_free, np.ones(new_cap - old_cap, bool)])
        fresh = now_active & padded_free
        self.opt_state = _pad_state(self.opt_state, old_cap, new_cap, fresh)
        # No render here to size the pair buffer for the grown map: the round's candidate count
        # over the window (_pair_budgets, this view included) does it, with headroom.
        return k

    def _retire_coarse(self, new: Gaussians) -> int:
        """Removes the active Gaussians :func:`coarse_mask` finds over ``new``'s active seeds
        (``MapperConfig.retire_coarse``); returns how many."""
        g = self.gaussians
        active = np.asarray(g.active) > 0.5
        seeded = np.asarray(new.active) > 0.5
        idx = np.flatnonzero(active)
        kill = coarse_mask(np.asarray(g.means)[idx], np.asarray(g.radii)[idx], np.asarray(new.means)[seeded],
                           np.asarray(new.radii)[seeded], self.cfg.retire_coarse)
        off = np.zeros(g.capacity, bool)
        off[idx[kill]] = True
        return self._deactivate(off)

    def _too_sparse(self, new: Gaussians, frame: Frame) -> jax.Array:
        """(S,) float32 over the seeding pixels of :func:`backproject` (``new``, one candidate
        per pixel of the stride grid): 1 where the spacing rule (``MapperConfig.min_spacing``)
        densifies and SplaTAM's rules (``new.active``) do not already.  The candidate's radius
        is stride x depth / f, so the threshold is max(min_spacing, spacing_factor x radius).

        The threshold is also at least 3x the frame's depth noise (:func:`depth_noise_std`): a
        noisy measurement lies off the surface, far from every centre, and depth noise of
        variance 0.1 would otherwise seed a Gaussian at nearly every pixel of every frame."""
        s = self.cfg.densify_stride
        valid = np.asarray(frame.depth)[::s, ::s].reshape(-1) > 0
        todo = np.flatnonzero(valid & (np.asarray(new.active) <= 0.5))
        far = np.zeros(valid.shape, np.float32)
        if len(todo) == 0:
            return jnp.asarray(far)
        thresholds = np.maximum(self.cfg.min_spacing, self.cfg.spacing_factor * np.asarray(new.radii)[todo])
        thresholds = np.maximum(thresholds, 3.0 * depth_noise_std(frame.depth))
        active = np.asarray(self.gaussians.active) > 0.5
        far[todo] = sparse_mask(np.asarray(self.gaussians.means)[active], np.asarray(new.means)[todo], thresholds)
        return jnp.asarray(far)

    def _prune(self) -> int:
        return self._deactivate(prune_mask(self.gaussians, self.cfg))

    def _deactivate(self, kill) -> int:
        """Frees the slots where ``kill`` (capacity,) is True; returns how many."""
        n = int(np.asarray(kill).sum())
        if n:
            self.gaussians = dataclasses.replace(self.gaussians, active=jnp.where(kill, 0.0, self.gaussians.active))
        return n

    def _window(self, frame: Frame) -> list[Frame]:
        """The current frame plus the keyframes that overlap it most (SplaTAM's selection).

        Overlap = fraction of the current frame's back-projected points (a subsample)
        that fall inside a keyframe's image in front of its camera.
        """
        k = self.cfg.keyframe_window - 1
        if k <= 0 or not self.keyframes:
            return [frame]
        d = np.asarray(frame.depth)
        ii, jj = np.nonzero(d > 0)
        if len(ii) == 0:
            return [frame] + self.keyframes[-k:]
        sel = self.rng.choice(len(ii), min(len(ii), 1600), replace=False)
        intr = self.intr
        z = d[ii[sel], jj[sel]]
        cam = np.stack([(jj[sel] + 0.5 - intr.cx) / intr.fx * z, (ii[sel] + 0.5 - intr.cy) / intr.fy * z, z], -1)
        world = cam @ np.asarray(frame.pose.R).T + np.asarray(frame.pose.t)
        scores = []
        for kf in self.keyframes:
            pc = (world - np.asarray(kf.pose.t)) @ np.asarray(kf.pose.R)
            zc = pc[:, 2]
            safe = np.where(zc > 1e-3, zc, 1.0)
            u = intr.fx * pc[:, 0] / safe + intr.cx
            v = intr.fy * pc[:, 1] / safe + intr.cy
            inside = (zc > 1e-3) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
            scores.append(inside.mean())
        order = np.argsort(scores)[::-1][:k]
        return [frame] + [self.keyframes[i] for i in order if scores[i] > 0]


def _take(g: Gaussians, idx) -> Gaussians:
    """The slots ``idx`` of ``g``; out-of-range indices give inactive (all-zero) slots."""
    return jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=0, mode="fill", fill_value=0), g)


_take_jit = jax.jit(_take)


@functools.partial(jax.jit, static_argnames=("intr", "margin"))
def view_mask(g: Gaussians, intr: Intrinsics, pose: Pose, *, margin: float = 8.0):
    """(N,) bool: active Gaussians whose footprint, grown by ``margin`` pixels, touches the image
    in front of the camera (a superset of every slot the renderer draws at ``pose``)."""
    from rtguide_jax.render.projection import project

    proj = project(g, intr, pose, near=0.005)
    u, v = proj.means2d[:, 0], proj.means2d[:, 1]
    ex = proj.footprint * proj.radii2d[:, 0] + margin
    ey = proj.footprint * proj.radii2d[:, 1] + margin
    return (proj.visible & (u + ex >= 0) & (u - ex <= intr.width) & (v + ey >= 0) & (v - ey <= intr.height))


# Fields only the shell reads (densification, pruning, keyframes, buffers): mappers differing in
# them share compiled kernels.  A field missing here costs a compile, never a wrong kernel.
_SHELL_FIELDS = ("iterations", "silhouette_threshold", "depth_error_factor", "new_opacity", "prune_opacity",
                 "max_radius", "keyframe_window", "densify_stride", "keyframe_every", "cull", "cull_margin",
                 "reset_optimizer", "pair_headroom", "per_view_pairs", "min_spacing", "spacing_factor",
                 "retire_coarse", "staged_sorts")


def _step_config(cfg: MapperConfig) -> MapperConfig:
    """``cfg`` with the shell-only fields at their defaults: the key of the compiled kernels."""
    default = MapperConfig()
    return dataclasses.replace(cfg, **{k: getattr(default, k) for k in _SHELL_FIELDS})


@functools.lru_cache(maxsize=None)
def _kernels(intr: Intrinsics, cfg: MapperConfig):
    optimizer = make_optimizer(cfg)
    step = jax.jit(functools.partial(_train_step, intr=intr, cfg=cfg, optimizer=optimizer), static_argnames="max_pairs")
    count = jax.jit(jax.vmap(functools.partial(_candidates, intr=intr, tile_size=cfg.tile_size), in_axes=(None, 0, 0)))
    render = jax.jit(
        lambda g, pose, max_pairs, sorted_pairs=None: rendering.render(
            g, intr, pose, tile_size=cfg.tile_size, tile_capacity=cfg.tile_capacity, max_pairs=max_pairs,
            devices=cfg.devices, sorted_pairs=sorted_pairs),
        static_argnames="max_pairs")
    return optimizer, step, count, render


def _candidates(g, R, t, *, intr, tile_size: int = 8):
    from rtguide_jax.render.binning import candidate_pairs
    from rtguide_jax.render.projection import project

    return candidate_pairs(project(g, intr, Pose(R, t)), intr.width, intr.height, tile_size)


def _train_step(g, opt_state, frame, idx, sorted_pairs=None, *, intr, cfg, optimizer, max_pairs):
    view = (lambda g: g) if idx is None else (lambda g: _take(g, idx))  # noqa: E731

    def loss_fn(g):
        loss, out = _loss_and_render(view(g), intr, frame, cfg, max_pairs, sorted_pairs)
        return loss, out.candidates_unexamined

    (loss, missing), grads = jax.value_and_grad(loss_fn, has_aux=True)(g)
    updates, opt_state = optimizer.update(grads, opt_state, g)
    g = optax.apply_updates(g, updates)
    return g, opt_state, loss, missing, jnp.any(grads.means != 0, axis=-1).astype(jnp.int32)


__all__ = [
    "MapperConfig", "Frame", "MapUpdate", "OnlineMapper", "mapping_loss", "densify_mask",
    "backproject", "prune_mask", "make_optimizer", "sanitize_depth", "sanitize_rgb", "colour_measured",
    "ORTHONORMAL_TOLERANCE",
]
