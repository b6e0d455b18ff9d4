"""Balanced KD-tree blocks: coverage, balance, median splits, jit, no retrace."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ghap_jax import partition as P


def _check_blocks(blocks, n, depth):
    index, mask = np.asarray(blocks.index), np.asarray(blocks.mask)
    num_blocks, s = index.shape
    assert num_blocks == 2**depth and s == -(-n // 2**depth)
    # Every point in exactly one block; masks mark a prefix of each row.
    assert np.array_equal(np.sort(index[mask]), np.arange(n))
    sizes = mask.sum(1)
    assert sizes.max() - sizes.min() <= 1 and sizes.sum() == n
    assert np.all(mask == (np.arange(s)[None] < sizes[:, None]))
    assert np.all(index[~mask] == 0)
    return index, mask


def _median_split_holds(points, index, mask, depth, axis_of_level):
    """Brute-force check of every level: left child <= right child along the split axis."""
    for level in range(depth):
        span = 2 ** (depth - level)
        for node in range(2**level):
            rows = slice(node * span, (node + 1) * span)
            half = node * span + span // 2
            left = index[node * span:half][mask[node * span:half]]
            right = index[half:(node + 1) * span][mask[half:(node + 1) * span]]
            if len(left) == 0 or len(right) == 0:
                continue
            axis = axis_of_level(level, points[index[rows][mask[rows]]])
            assert points[left, axis].max() <= points[right, axis].min()


def _variant_blocks(variant, points, depth, axis):
    fn = variant(lambda x: P.kd_blocks(x, depth, axis))
    return fn(jnp.asarray(points))


class TestKD(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_cover_balance_and_median_cycle(self):
        for n, depth in [(1001, 5), (7, 4), (1, 2)]:
            points = np.random.default_rng(n).normal(size=(n, 3)).astype(np.float32)
            blocks = _variant_blocks(self.variant, points, depth, "cycle")
            index, mask = _check_blocks(blocks, n, depth)
            _median_split_holds(points, index, mask, depth, lambda level, _: level % 3)

    @chex.variants(with_jit=True, without_jit=True)
    def test_widest_axis(self):
        rng = np.random.default_rng(1)
        points = (rng.normal(size=(999, 3)) * [1.0, 10.0, 0.1]).astype(np.float32)
        blocks = _variant_blocks(self.variant, points, 4, "widest")
        index, mask = _check_blocks(blocks, 999, 4)

        def widest(level, pts):
            return int(np.argmax(pts.max(0) - pts.min(0)))

        _median_split_holds(points, index, mask, 4, widest)
        # The root splits on y (the widest axis), not x as cycling would.
        left = index[:8][mask[:8]]
        assert points[left, 1].max() <= np.median(points[:, 1]) + 1e-6


def test_real_scene_blocks(biker):
    blocks = jax.jit(P.partition, static_argnums=1)(jnp.asarray(biker.means),
                                                    P.PartitionConfig(depth=10))
    index, mask = _check_blocks(blocks, biker.count, 10)
    assert index.shape == (1024, 150)


def test_presorted_matches_jnp_sort_with_ties(biker):
    # The decoded biker is quantised: many coordinates tie, so stability matters.
    means = np.asarray(biker.means)
    assert len(np.unique(means[:, 0])) < len(means)
    pre = P.axis_orders(means)
    for a in range(3):
        np.testing.assert_array_equal(pre[a], np.argsort(means[:, a], kind="stable"))
    kd = jax.jit(P.kd_blocks, static_argnums=(1, 2))
    with_pre = kd(jnp.asarray(means), 8, "cycle", pre)
    without = kd(jnp.asarray(means), 8, "cycle")
    np.testing.assert_array_equal(np.asarray(with_pre.index), np.asarray(without.index))


def test_identical_means_still_balanced():
    points = np.ones((100, 3), np.float32)
    _check_blocks(jax.jit(P.kd_blocks, static_argnums=1)(jnp.asarray(points), 3), 100, 3)


@pytest.mark.parametrize("n,block_size,expected", [(152_746, 256, 10), (1000, 1000, 0),
                                                   (1001, 1000, 1), (1, 256, 0)])
def test_default_depth_from_block_size(n, block_size, expected):
    depth = P.PartitionConfig(block_size=block_size).resolve_depth(n)
    assert depth == expected and P.block_size_for(n, depth) <= block_size


def test_no_retrace_for_same_shapes():
    fn = jax.jit(chex.assert_max_traces(lambda x: P.kd_blocks(x, 4), n=1))
    rng = np.random.default_rng(0)
    for _ in range(3):
        fn(jnp.asarray(rng.normal(size=(500, 3)), jnp.float32))


@pytest.mark.parametrize("axis", ["cycle", "widest"])
@pytest.mark.parametrize("n,depth", [(152_746, 10), (1_000, 0), (1_001, 3), (37, 7)])
def test_stepwise_equals_single_program(biker, axis, n, depth):
    means = np.asarray(biker.means)[:n]
    presorted = P.axis_orders(means)
    one = jax.jit(P.kd_blocks, static_argnums=(1, 2))(jnp.asarray(means), depth, axis,
                                                      presorted)
    for pre in (presorted, None):
        for build in (P.kd_blocks_stepwise, P.kd_blocks_host):
            steps = build(means, depth, axis, pre)
            np.testing.assert_array_equal(np.asarray(steps.index), np.asarray(one.index))
            np.testing.assert_array_equal(np.asarray(steps.mask), np.asarray(one.mask))


def test_host_build_hand_case():
    # 7 points, depth 2, cycle: the root splits 7 = 3 + 4 on x, then each half on y.
    points = np.array([[6, 0, 0], [0, 5, 0], [5, 1, 0], [1, 4, 0], [4, 3, 0], [2, 2, 0],
                       [3, 6, 0]], np.float32)
    # x order: 1 3 5 6 4 2 0 -> left {1, 3, 5} (bounds 0, 1, 3, 5, 7 -> mid 3), right
    # {6, 4, 2, 0}. Left splits 1 + 2 on y: {5} | {3, 1}; right 2 + 2: {0, 2} | {4, 6}.
    # Within a leaf the points are listed in x order.
    expected = [[5, 0], [1, 3], [2, 0], [6, 4]]
    expected_mask = [[True, False], [True, True], [True, True], [True, True]]
    blocks = P.kd_blocks_host(points, 2)
    np.testing.assert_array_equal(blocks.index, expected)
    np.testing.assert_array_equal(blocks.mask, expected_mask)
    # "widest": the root's widest axis is y (spread 6 against x's 6: the first, x, wins a
    # tie), so stretch y to make it win; then each half splits on its own widest axis.
    tall = points * np.array([1, 2, 1], np.float32)
    # y order: 0 2 5 4 3 1 6 -> left {0, 2, 5}: x spread 4, y 4 -> x: {5} | {2, 0};
    # right {4, 3, 1, 6}: x spread 4, y 6 -> y: {4, 3} | {1, 6}.
    blocks = P.kd_blocks_host(tall, 2, "widest")
    np.testing.assert_array_equal(blocks.index, [[5, 0], [2, 0], [3, 4], [1, 6]])
    jitted = jax.jit(P.kd_blocks, static_argnums=(1, 2))(jnp.asarray(tall), 2, "widest")
    np.testing.assert_array_equal(np.asarray(jitted.index), blocks.index)


# depth 11: more leaves than points (empty blocks).
@pytest.mark.parametrize("axis,depth", [("cycle", 11), ("widest", 5)])
def test_host_build_equals_jitted_with_ties_and_signed_zeros(axis, depth):
    rng = np.random.default_rng(3)
    points = np.round(rng.normal(size=(999, 3)), 1).astype(np.float32)
    points[::7] = 0.0
    points[::11] *= -0.0  # -0.0 ties +0.0 in both builds
    host = P.kd_blocks_host(points, depth, axis)
    jitted = jax.jit(P.kd_blocks, static_argnums=(1, 2))(jnp.asarray(points), depth, axis)
    np.testing.assert_array_equal(np.asarray(jitted.index), host.index)
    np.testing.assert_array_equal(np.asarray(jitted.mask), host.mask)
    _check_blocks(host, 999, depth)
