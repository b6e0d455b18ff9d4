"""Prefix sums against NumPy's cumsum and repeat (int32: exact), with and without jit."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ghap_jax.prefix import ROW, prefix_sum, segment_of_slot

# lengths: one element, under a row, exactly a row, a row and one, several rows with a
# ragged tail, a power of two, a row count that is itself over a row
LENGTHS = [1, 5, ROW, ROW + 1, 7 * ROW + 3, 4096, ROW * ROW * 3 + 17]


class TestPrefixSum(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_equals_cumsum_exactly(self):
        for n in LENGTHS:
            x = np.random.default_rng(n).integers(-1000, 1000, n).astype(np.int32)
            out = np.asarray(self.variant(prefix_sum)(jnp.asarray(x)))
            assert out.dtype == np.int32
            np.testing.assert_array_equal(out, np.cumsum(x), err_msg=f"length {n}")

    def test_one_trace_per_shape(self):
        fn = jax.jit(chex.assert_max_traces(prefix_sum, n=1))
        for seed in range(3):
            x = np.random.default_rng(seed).integers(0, 9, 500).astype(np.int32)
            np.testing.assert_array_equal(np.asarray(fn(x)), np.cumsum(x))


@pytest.mark.parametrize("shape,axis", [((9, 70), 0), ((9, 70), 1), ((3, 40, 5), 1),
                                        ((3, 40, 5), -1)])
def test_prefix_sum_along_any_axis(shape, axis):
    x = np.random.default_rng(1).integers(0, 9, shape).astype(np.int32)
    np.testing.assert_array_equal(np.asarray(jax.jit(prefix_sum, static_argnums=1)(x, axis)),
                                  np.cumsum(x, axis))


def test_prefix_sum_of_floats_is_close():
    x = np.random.default_rng(2).uniform(size=1000).astype(np.float32)
    np.testing.assert_allclose(np.asarray(prefix_sum(jnp.asarray(x))),
                               np.cumsum(x.astype(np.float64)), rtol=1e-5)


@pytest.mark.parametrize("counts,size", [
    ([2, 0, 3, 1], 6),            # an empty segment gets no slot
    ([2, 0, 3, 1], 9),            # padding past the end: the last segment
    ([2, 0, 3, 1], 4),            # truncated
    ([0, 0, 4], 5),               # leading empty segments
    ([5], 3),                     # one segment
    ([0, 1, 0, 0, 2, 0], 4),      # trailing empty segments: padding is still n - 1
])
def test_segment_of_slot_hand_cases(counts, size):
    counts = np.asarray(counts, np.int32)
    expected = np.repeat(np.arange(len(counts)), counts)[:size]
    expected = np.concatenate([expected, np.full(size - len(expected), len(counts) - 1)])
    got = segment_of_slot(jnp.asarray(np.cumsum(counts)), size)
    np.testing.assert_array_equal(np.asarray(got), expected)


def test_segment_of_slot_equals_jnp_repeat_on_random_counts():
    rng = np.random.default_rng(3)
    counts = rng.integers(0, 6, 3000).astype(np.int32) * (rng.uniform(size=3000) < 0.7)
    for size in (int(counts.sum()) - 100, int(counts.sum()), int(counts.sum()) + 50):
        ref = jnp.repeat(jnp.arange(3000), jnp.asarray(counts), total_repeat_length=size)
        got = jax.jit(segment_of_slot, static_argnums=1)(jnp.cumsum(counts), size)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
