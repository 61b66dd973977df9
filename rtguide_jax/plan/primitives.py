"""Unicycle motion primitives (paper Sec. IV-B): exact integration of constant controls.

State (x, y, theta) on the floor; control (v, omega); over a duration tau

    theta(t) = theta0 + omega t
    x(t) = x0 + v / omega (sin(theta(t)) - sin(theta0)),  y(t) = y0 - v / omega (cos(theta(t)) - cos(theta0))

and the straight-line limit for omega -> 0 (evaluated by a series that is smooth through 0).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class PrimitiveSet(NamedTuple):
    controls: np.ndarray  # (K, 2) (v, omega)
    duration: float  # tau, seconds


def control_set(n_v: int = 3, v_max: float = 0.6, n_omega: int = 5, omega_max: float = 0.9) -> np.ndarray:
    """N_v x N_omega controls spread uniformly over [0, v_max] x [-omega_max, omega_max] (paper: 3, 0.6, 5, 0.9)."""
    v = np.linspace(0.0, v_max, n_v)
    w = np.linspace(-omega_max, omega_max, n_omega)
    vv, ww = np.meshgrid(v, w, indexing="ij")
    return np.stack([vv.ravel(), ww.ravel()], -1).astype(np.float32)


def _sinc_terms(omega, t):
    """(sin(w t) / w, (1 - cos(w t)) / w), smooth at w = 0."""
    wt = omega * t
    small = jnp.abs(wt) < 1e-3
    safe = jnp.where(small, 1.0, omega)
    s = jnp.where(small, t * (1 - wt**2 / 6), jnp.sin(wt) / safe)
    c = jnp.where(small, t * (wt / 2 - wt**3 / 24), (1 - jnp.cos(wt)) / safe)
    return s, c


def integrate(state, control, t):
    """State after applying ``control`` for time ``t`` from ``state`` (one instance; vmap outside)."""
    x, y, th = state[0], state[1], state[2]
    v, w = control[0], control[1]
    s, c = _sinc_terms(w, t)
    # Rotate the body-frame displacement (v s, v c) by theta0.
    dx = v * (jnp.cos(th) * s - jnp.sin(th) * c)
    dy = v * (jnp.sin(th) * s + jnp.cos(th) * c)
    return jnp.stack([x + dx, y + dy, th + w * t])


def sample_states(state, control, duration, n_samples: int):
    """(n_samples, 3) states at t = duration * k / n_samples, k = 1..n_samples (end state last)."""
    ts = duration * jnp.arange(1, n_samples + 1, dtype=jnp.float32) / n_samples
    return jax.vmap(lambda t: integrate(state, control, t))(ts)


def expand(state, controls, duration, n_samples: int):
    """All children of one state: end states (K, 3) and sampled states (K, n_samples, 3)."""
    samples = jax.vmap(lambda u: sample_states(state, u, duration, n_samples))(jnp.asarray(controls))
    return samples[:, -1], samples


def control_cost(control, duration, time_weight: float):
    """lambda_t tau + integral of u^T u over the primitive (paper Prob. 1)."""
    return time_weight * duration + (control[..., 0] ** 2 + control[..., 1] ** 2) * duration
