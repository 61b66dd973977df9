"""Core types: the Gaussian map, camera intrinsics and camera poses.

Conventions (see docs/conventions.md, stated once here):

* World frame: metres, right-handed, z up, floor at z = 0.
* Camera frame: OpenCV pinhole, x right, y down, z forward.
* ``Pose(R, t)`` is camera-to-world: ``p_world = R @ p_cam + t``.
* Gaussians are isotropic with 8 parameters: colour (3, raw RGB), mean (3),
  log radius (1) and opacity logit (1).  They live in a fixed-capacity buffer
  with an ``active`` mask; inactive slots have no effect on any output or
  gradient.  Capacity grows in powers of two so kernels compile a handful of
  times per exploration, not every frame.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Gaussians",
    "Intrinsics",
    "Pose",
    "look_at",
    "camera_pose",
    "capacity_bucket",
]

_EPS = 1e-6


def capacity_bucket(n: int, *, minimum: int = 256) -> int:
    """Smallest power of two >= max(n, minimum): the capacity buckets of the map."""
    n = max(int(n), int(minimum), 1)
    return 1 << (n - 1).bit_length()


def _logit(p):
    p = jnp.clip(p, _EPS, 1.0 - _EPS)
    return jnp.log(p) - jnp.log1p(-p)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gaussians:
    """A fixed-capacity buffer of isotropic Gaussians.

    Attributes:
      means: (N, 3) float32 world positions in metres.
      colors: (N, 3) float32 raw RGB (initialised from pixels, nominally [0, 1]).
      log_radii: (N,) float32 natural log of the radius in metres.
      logit_opacities: (N,) float32 opacity logit; alpha = sigmoid(logit).
      active: (N,) float32 mask, 1.0 for slots that hold a Gaussian, 0.0 for free slots.
        (float, not bool, so that ``jax.grad`` and optax take the whole pytree; it
        only ever enters through ``> 0.5``, so its gradient is zero.)
    """

    means: jax.Array
    colors: jax.Array
    log_radii: jax.Array
    logit_opacities: jax.Array
    active: jax.Array

    # ----------------------------------------------------------- construction
    @classmethod
    def create(cls, means, radii, colors, opacities, *, capacity: int | None = None) -> "Gaussians":
        """Builds a map from activated values.

        Args:
          means: (N, 3) positions.  radii: (N,) radii in metres (> 0).
          colors: (N, 3) RGB.  opacities: (N,) in (0, 1).
          capacity: buffer size >= N; defaults to N exactly (no padding).
        """
        means = jnp.asarray(means, jnp.float32)
        radii = jnp.asarray(radii, jnp.float32)
        colors = jnp.asarray(colors, jnp.float32)
        opacities = jnp.asarray(opacities, jnp.float32)
        chex.assert_rank(means, 2)
        n = means.shape[0]
        chex.assert_shape(means, (n, 3))
        chex.assert_shape(radii, (n,))
        chex.assert_shape(colors, (n, 3))
        chex.assert_shape(opacities, (n,))
        g = cls(
            means=means,
            colors=colors,
            log_radii=jnp.log(jnp.maximum(radii, 1e-12)),
            logit_opacities=_logit(opacities),
            active=jnp.ones((n,), jnp.float32),
        )
        if capacity is not None:
            g = g.with_capacity(capacity)
        return g

    @classmethod
    def empty(cls, capacity: int) -> "Gaussians":
        """A buffer with ``capacity`` inactive slots."""
        return cls(
            means=jnp.zeros((capacity, 3), jnp.float32),
            colors=jnp.zeros((capacity, 3), jnp.float32),
            log_radii=jnp.full((capacity,), -5.0, jnp.float32),
            logit_opacities=jnp.full((capacity,), -10.0, jnp.float32),
            active=jnp.zeros((capacity,), jnp.float32),
        )

    # ------------------------------------------------------------- properties
    @property
    def capacity(self) -> int:
        return self.means.shape[0]

    @property
    def radii(self) -> jax.Array:
        return jnp.exp(self.log_radii)

    @property
    def opacities(self) -> jax.Array:
        return jax.nn.sigmoid(self.logit_opacities)

    def num_active(self) -> jax.Array:
        return jnp.sum((self.active > 0.5).astype(jnp.int32))

    def valid_mask(self) -> jax.Array:
        """(N,) bool: active and every parameter finite.

        A Gaussian with a NaN or inf parameter is *left out* of every kernel
        (render: draws nothing, zero gradient; collision: no obstacle; utility and
        information: no contribution) rather than poisoning the outputs, and the
        mapper prunes it (``mapping.prune_mask``).  An opacity logit of -inf is
        non-finite too (left out), although its opacity would be 0.
        """
        finite = (
            jnp.all(jnp.isfinite(self.means), axis=-1)
            & jnp.all(jnp.isfinite(self.colors), axis=-1)
            & jnp.isfinite(self.log_radii)
            & jnp.isfinite(self.logit_opacities)
        )
        return (self.active > 0.5) & finite

    # --------------------------------------------------------------- capacity
    def with_capacity(self, capacity: int) -> "Gaussians":
        """Pads (or, if the tail is inactive, truncates) the buffer to ``capacity``.

        Active slots keep their index, so padding changes no rendered pixel.
        """
        n = self.capacity
        if capacity == n:
            return self
        if capacity < n:
            if bool(jnp.any(self.active[capacity:] > 0.5)):
                raise ValueError(
                    f"cannot shrink capacity to {capacity}: active Gaussians live beyond it"
                )
            return jax.tree_util.tree_map(lambda x: x[:capacity], self)
        pad = Gaussians.empty(capacity - n)
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b], 0), self, pad)

    def grow_to_fit(self, n_needed: int, *, minimum: int = 256) -> "Gaussians":
        """Grows capacity to the power-of-two bucket that holds ``n_needed`` slots."""
        cap = capacity_bucket(n_needed, minimum=minimum)
        return self.with_capacity(cap) if cap > self.capacity else self

    def compact(self) -> "Gaussians":
        """Moves active Gaussians to the front (host-side; changes indices, not the picture)."""
        order = np.argsort(~(np.asarray(self.active) > 0.5), kind="stable")
        return jax.tree_util.tree_map(lambda x: x[order], self)

    def append(self, other: "Gaussians") -> "Gaussians":
        """Writes the active Gaussians of ``other`` into free slots (host-side shell helper).

        Grows capacity to the next power of two when they do not fit.
        """
        new_active = np.flatnonzero(np.asarray(other.active) > 0.5)
        k = new_active.size
        g = self.grow_to_fit(int(np.asarray(self.num_active())) + k)
        free = np.flatnonzero(~(np.asarray(g.active) > 0.5))
        slots = free[:k]
        # On the host: an index update of a new length each call would recompile on device.
        out = {}
        for f in dataclasses.fields(Gaussians):
            arr = np.array(getattr(g, f.name))
            arr[slots] = np.asarray(getattr(other, f.name))[new_active]
            out[f.name] = jnp.asarray(arr)
        return Gaussians(**out)


class Intrinsics(NamedTuple):
    """OpenCV pinhole intrinsics.  Hashable: static under ``jax.jit``.

    Pixel (row i, column j) has its centre at (u, v) = (j + 0.5, i + 0.5).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float = 90.0) -> "Intrinsics":
        """Square pixels, principal point at the image centre, horizontal FoV in degrees."""
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(float(f), float(f), width / 2.0, height / 2.0, int(width), int(height))

    def scaled(self, factor: float) -> "Intrinsics":
        """Same camera at another resolution (e.g. 0.5 for 320x240 -> 160x120)."""
        w = int(round(self.width * factor))
        h = int(round(self.height * factor))
        return Intrinsics(self.fx * factor, self.fy * factor, self.cx * factor, self.cy * factor, w, h)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float32)


# Intrinsics is a NamedTuple of Python numbers; register it as a leafless pytree so
# that jit treats it as static configuration (hashed), not as traced data.
jax.tree_util.register_pytree_node(
    Intrinsics,
    lambda k: ((), tuple(k)),
    lambda aux, _: Intrinsics(*aux),
)


def _times_3x3(x, m):
    """x (..., 3) @ m (3, 3) as three broadcast multiply-adds.

    XLA's CPU dot with a contraction of 3 is a poor kernel: (N, 3) @ (3, 3) took 0.9 ms at N = 32k
    against 0.09 ms written out, and vmapped over 64 poses (a batched dot) 110 ms against 1.3 ms.
    Any other rank of ``m`` (batched rotations) keeps ``@``.
    """
    if jnp.ndim(m) != 2:
        return x @ m
    return x[..., 0:1] * m[0] + x[..., 1:2] * m[1] + x[..., 2:3] * m[2]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Pose:
    """Camera-to-world rigid transform.

    Attributes:
      R: (..., 3, 3) rotation, columns are the camera axes in world coordinates.
      t: (..., 3) camera centre in world coordinates.
    """

    R: jax.Array
    t: jax.Array

    def __post_init__(self):
        # Coerce to float32 arrays unless we are inside a transformation that
        # builds the pytree with placeholder leaves (e.g. object() sentinels).
        if isinstance(self.R, (np.ndarray, list, tuple)):
            object.__setattr__(self, "R", jnp.asarray(self.R, jnp.float32))
        if isinstance(self.t, (np.ndarray, list, tuple)):
            object.__setattr__(self, "t", jnp.asarray(self.t, jnp.float32))

    def to_camera(self, points):
        """World points (..., 3) -> camera frame (..., 3): (p - t) R."""
        return _times_3x3(points - self.t, self.R)

    def to_world(self, points_cam):
        """Camera-frame points (..., 3) -> world frame (..., 3): p R^T + t."""
        return _times_3x3(points_cam, jnp.swapaxes(self.R, -1, -2)) + self.t

    def compose(self, other: "Pose") -> "Pose":
        """self o other: applies ``other`` first, then ``self``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def inverse(self) -> "Pose":
        Rt = jnp.swapaxes(self.R, -1, -2)
        return Pose(Rt, -(Rt @ self.t))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> Pose:
    """Camera at ``eye`` looking at ``target``; image y points along -up.

    Args:
      eye: (3,) camera centre.  target: (3,) point to look at.  up: (3,) world up.
    """
    eye = jnp.asarray(eye, jnp.float32)
    target = jnp.asarray(target, jnp.float32)
    up = jnp.asarray(up, jnp.float32)
    z = target - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)
    x = x / jnp.maximum(jnp.linalg.norm(x), 1e-12)
    y = jnp.cross(z, x)
    return Pose(jnp.stack([x, y, z], axis=-1), eye)


def camera_pose(x, y, theta, height=0.5) -> Pose:
    """Pose of the robot's camera: at (x, y, height), looking horizontally along theta.

    Works on scalars or batches (broadcast): returns R (..., 3, 3), t (..., 3).
    """
    x, y, theta = jnp.broadcast_arrays(
        jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), jnp.asarray(theta, jnp.float32)
    )
    c, s = jnp.cos(theta), jnp.sin(theta)
    zero = jnp.zeros_like(c)
    one = jnp.ones_like(c)
    # Camera z (forward) = (c, s, 0); camera x (right) = (s, -c, 0); camera y (down) = (0, 0, -1).
    cam_x = jnp.stack([s, -c, zero], -1)
    cam_y = jnp.stack([zero, zero, -one], -1)
    cam_z = jnp.stack([c, s, zero], -1)
    R = jnp.stack([cam_x, cam_y, cam_z], axis=-1)
    t = jnp.stack([x, y, jnp.full_like(c, height)], -1)
    return Pose(R, t)
