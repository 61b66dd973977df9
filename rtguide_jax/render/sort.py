"""Integer sorts of the binning, with a faster kernel on CPU.

XLA's CPU sort is a comparison sort running on one thread: on this project's 2-core machine a
2^18-element int32 sort takes ~15 ms, and the mapper sorts twice per iteration (the Gaussians by
depth, the (tile, Gaussian) pairs by tile), a quarter of a mapping iteration.  NumPy's sort of
the same array (x86-simd-sort, AVX-512 / AVX2) takes ~1 ms.  So on the CPU backend the sorts go
to NumPy through ``jax.pure_callback``; on every other backend (GPU, TPU) XLA's own sort runs.
``jax.lax.platform_dependent`` picks the kernel when the computation is lowered, so the same
function runs everywhere and returns the same result: every sort here is of unique keys (or
made stable by packing the position in), so no tie is ever broken differently.

The inputs are integers, so the sorts carry no derivative (the renderer sorts only
``stop_gradient`` data); under ``vmap`` the callback sorts the rows of the batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _host_sort(x):
    return np.sort(np.asarray(x), axis=-1, kind="quicksort")


def host_argsort(keys) -> np.ndarray:
    """NumPy's stable argsort along the last axis of non-negative int32 ``keys``, as int32: sorts
    int64 (key << 32 | position), unique keys."""
    keys = np.asarray(keys).astype(np.int64)
    position = np.arange(keys.shape[-1], dtype=np.int64)
    packed = np.sort((keys << 32) | position, axis=-1, kind="quicksort")
    return (packed & 0xFFFFFFFF).astype(np.int32)


def _callback(fn, x):
    return jax.pure_callback(fn, jax.ShapeDtypeStruct(x.shape, jnp.int32), x, vmap_method="expand_dims")


def xla_radix_argsort(keys, key_bits: int):
    """Stable argsort of non-negative int32 ``keys`` < 2**key_bits (ties by index), in XLA.

    An LSD radix sort whose passes are single-operand int32 sorts of packed (digit, position)
    keys: XLA's single-operand integer sort is several times faster on CPU than sorting a key
    with a payload, and packing keeps every pass exact and stable.
    """
    n = keys.shape[0]
    if n <= 1:
        return jnp.arange(n, dtype=jnp.int32)
    idx_bits = int(n - 1).bit_length()
    digit_bits = 31 - idx_bits
    if digit_bits <= 0:
        return jnp.argsort(keys, stable=True).astype(jnp.int32)
    order = jnp.arange(n, dtype=jnp.int32)
    position = jnp.arange(n, dtype=jnp.int32)
    for shift in range(0, max(int(key_bits), 1), digit_bits):
        digit = (keys[order] >> shift) & ((1 << digit_bits) - 1)
        packed = jnp.sort((digit << idx_bits) | position)
        order = order[packed & ((1 << idx_bits) - 1)]
    return order


def stable_argsort(keys, key_bits: int, host: bool = True):
    """(n,) int32 permutation sorting int32 ``keys`` (0 <= key < 2**key_bits), ties by index.

    ``host`` False: XLA's sort on every backend (a program over several CPU devices cannot call
    back into Python: it deadlocks, see ``render``'s ``devices``)."""
    keys = jnp.asarray(keys, jnp.int32)
    if keys.shape[0] <= 1:
        return jnp.arange(keys.shape[0], dtype=jnp.int32)
    if not host:
        return xla_radix_argsort(keys, key_bits)
    return jax.lax.platform_dependent(
        keys, cpu=lambda k: _callback(host_argsort, k), default=lambda k: xla_radix_argsort(k, key_bits))


def sort_unique(x, host: bool = True):
    """Ascending sort of an (n,) int32 array whose entries are distinct (so any sort is stable);
    ``host`` as in :func:`stable_argsort`."""
    x = jnp.asarray(x, jnp.int32)
    if not host:
        return jnp.sort(x)
    return jax.lax.platform_dependent(x, cpu=lambda v: _callback(_host_sort, v), default=jnp.sort)
