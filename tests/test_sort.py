"""The binning's sorts (NumPy on CPU, XLA elsewhere) against NumPy's stable argsort."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rtguide_jax.render import sort

keys_st = st.integers(1, 3000).flatmap(
    lambda n: st.tuples(st.just(n), st.integers(1, 30), st.integers(0, 2**31 - 1)))


def _keys(n, bits, seed):
    return np.random.default_rng(seed).integers(0, 2**bits, n).astype(np.int32)  # many ties when bits is small


@settings(max_examples=30, deadline=None)
@given(keys_st)
def test_stable_argsort_matches_numpy(case):
    n, bits, seed = case
    keys = _keys(n, bits, seed)
    want = np.argsort(keys, kind="stable")
    np.testing.assert_array_equal(np.asarray(sort.stable_argsort(jnp.asarray(keys), bits)), want)
    np.testing.assert_array_equal(np.asarray(jax.jit(sort.stable_argsort, static_argnums=1)(keys, bits)), want)
    # The XLA kernel other backends run, checked here on CPU.
    np.testing.assert_array_equal(np.asarray(jax.jit(sort.xla_radix_argsort, static_argnums=1)(keys, bits)), want)


@settings(max_examples=30, deadline=None)
@given(keys_st)
def test_sort_unique_matches_numpy(case):
    n, _, seed = case
    x = np.random.default_rng(seed).permutation(4 * n)[:n].astype(np.int32) * 7 + 3
    np.testing.assert_array_equal(np.asarray(jax.jit(sort.sort_unique)(x)), np.sort(x))
    np.testing.assert_array_equal(np.asarray(jnp.sort(x)), np.sort(x))


def test_sorts_under_vmap_and_autodiff():
    keys = np.stack([_keys(500, 6, s) for s in range(4)])
    got = jax.vmap(lambda k: sort.stable_argsort(k, 6))(keys)
    np.testing.assert_array_equal(np.asarray(got), np.argsort(keys, axis=1, kind="stable"))
    uniq = np.stack([np.random.default_rng(s).permutation(900)[:500] for s in range(4)]).astype(np.int32)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(sort.sort_unique))(uniq)), np.sort(uniq, axis=1))

    # A float function that gathers through the permutation: forward and reverse mode pass it.
    values = jnp.asarray(np.random.default_rng(1).normal(size=500), jnp.float32)
    weights = jnp.arange(500, dtype=jnp.float32)

    def f(v):
        order = sort.stable_argsort(jnp.round(v * 4).astype(jnp.int32) + 100, 9)
        return jnp.sum(v[order] * weights)

    order = np.argsort(np.round(np.asarray(values) * 4).astype(np.int32) + 100, kind="stable")
    want = np.zeros(500, np.float32)
    want[order] = np.arange(500)
    np.testing.assert_allclose(np.asarray(jax.grad(f)(values)), want)
    np.testing.assert_allclose(np.asarray(jax.jacfwd(f)(values)), want)


def test_tiny_inputs():
    for n in (0, 1):
        assert sort.stable_argsort(jnp.zeros((n,), jnp.int32), 4).shape == (n,)
