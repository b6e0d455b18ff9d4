"""Balanced KD-tree blocks ("pens") over Gaussian means, as static-shape index arrays.

The tree is built level by level with no sorting after the start: the points are argsorted
once per axis, and every level splits each node at a fixed position of its axis-sorted
order (a median split), then stably partitions the three sorted orders into the children
with prefix sums. Node boundaries depend only on n and the depth, so every shape is static
and the whole build is jit-compatible; the cost is O(n log n) for the three initial sorts
plus O(n) per level. Arrays in, arrays out: nothing here knows about scenes or files.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class PartitionConfig:
    """How to build the KD-tree.

    Attributes:
      depth: tree depth D (B = 2^D leaves); None picks the smallest depth whose leaves hold
        at most `block_size` Gaussians.
      block_size: largest leaf size wanted when `depth` is None.
      axis: "cycle" splits on x, y, z in turn by level (the reference); "widest" splits
        each node on the axis along which its points spread the most.
    """

    depth: int | None = None
    block_size: int = 256
    axis: Literal["cycle", "widest"] = "cycle"

    def resolve_depth(self, n: int) -> int:
        """The depth used for n points."""
        if self.depth is not None:
            if not 0 <= self.depth <= 24:
                raise ValueError(f"depth must be in [0, 24], got {self.depth}")
            return self.depth
        if self.block_size < 1:
            raise ValueError(f"block_size must be positive, got {self.block_size}")
        return max(0, math.ceil(math.log2(max(n, 1) / self.block_size)))


class Blocks(NamedTuple):
    """Equal-size padded blocks.

    Attributes:
      index: (B, s) int32 indices into the points; padding rows hold 0.
      mask: (B, s) bool, True where `index` is a real point.
    """

    index: jax.Array
    mask: jax.Array


def leaf_bounds(n: int, depth: int) -> np.ndarray:
    """(B + 1,) start offsets of the leaves in tree order: leaf k is [b[k], b[k+1]).

    Leaf sizes are floor(n / B) or ceil(n / B), and a node at any level covers a
    contiguous run of leaves, so its offsets are read from this array too.
    """
    num_leaves = 2**depth
    return (np.arange(num_leaves + 1, dtype=np.int64) * n) // num_leaves


def block_size_for(n: int, depth: int) -> int:
    """Static padded block size s = ceil(n / 2^depth)."""
    return -(-n // 2**depth)


def _partition_within_nodes(order: jax.Array, goes_left: jax.Array, positions: jax.Array,
                            starts: jax.Array, mids: jax.Array,
                            node_of_pos: jax.Array) -> jax.Array:
    """Stably move each node's left-going points to its front, the rest after `mids`."""
    left = goes_left[order]
    # associative_scan beats jnp.cumsum (a reduce-window) by 2-3x on XLA:CPU.
    cum_left = jax.lax.associative_scan(jnp.add, left.astype(jnp.int32))
    start = starts[node_of_pos]
    rank_left = cum_left - jnp.where(start > 0, cum_left[jnp.maximum(start - 1, 0)], 0)
    rank_right = positions - start + 1 - rank_left
    new_pos = jnp.where(left, start + rank_left, mids[node_of_pos] + rank_right) - 1
    return jnp.zeros_like(order).at[new_pos].set(order, unique_indices=True)


def axis_orders(means: np.ndarray) -> np.ndarray:
    """(3, n) int32 per-axis argsorts of (n, 3) host means, computed with NumPy.

    XLA's CPU sort is several times slower than NumPy's, so host callers pass this to
    `kd_leaf_order(presorted=...)`. The order is the stable one (ties by index), the same
    as the jnp path's: each coordinate's float bits are mapped to an order-preserving
    unsigned integer and packed with the index into one unique 64-bit key.
    """
    means = np.asarray(means, np.float32) + np.float32(0.0)  # -0.0 -> +0.0
    bits = means.view(np.uint32)
    ordered = np.where(bits >> 31 == 1, ~bits, bits | np.uint32(0x80000000))
    index = np.arange(means.shape[0], dtype=np.uint64)
    keys = (ordered.astype(np.uint64) << np.uint64(32)) | index[:, None]
    return np.stack([np.sort(keys[:, a]) & np.uint64(0xFFFFFFFF)
                     for a in range(3)]).astype(np.int32)


def kd_leaf_order(means: jax.Array, depth: int, axis: str = "cycle",
                  presorted: jax.Array | None = None) -> jax.Array:
    """(n,) permutation of the points listing the KD-tree leaves in order.

    Leaf k holds the points `order[b[k]:b[k+1]]` with b = `leaf_bounds(n, depth)`.

    Args:
      means: (n, 3) point positions.
      depth: static tree depth.
      axis: "cycle" or "widest".
      presorted: optional (3, n) per-axis argsorts of `means` (see `axis_orders`);
        computed with `jnp.argsort` (stable) when None.
    """
    chex.assert_rank(means, 2)
    chex.assert_axis_dimension(means, 1, 3)
    n = means.shape[0]
    bounds = leaf_bounds(n, depth)
    # The barrier keeps XLA from constant-folding n-sized index arithmetic at compile time.
    positions = jax.lax.optimization_barrier(jnp.arange(n, dtype=jnp.int32))
    leaf_of_pos = (jnp.searchsorted(jnp.asarray(bounds[1:-1], jnp.int32), positions,
                                    side="right", method="scan_unrolled").astype(jnp.int32)
                   if depth > 0 else jnp.zeros(n, jnp.int32))
    if presorted is None:
        keys = jnp.where(means == 0, 0.0, means)  # -0.0 ties +0.0, as in `axis_orders`
        orders = [jnp.argsort(keys[:, a], stable=True).astype(jnp.int32) for a in range(3)]
    else:
        chex.assert_shape(presorted, (3, n))
        orders = [jnp.asarray(presorted[a], jnp.int32) for a in range(3)]
    for level in range(depth):
        span = 2 ** (depth - level)
        starts = jnp.asarray(bounds[0:-1:span], jnp.int32)
        mids = jnp.asarray(bounds[span // 2::span], jnp.int32)
        ends = jnp.asarray(bounds[span::span], jnp.int32)
        node_of_pos = leaf_of_pos >> (depth - level)
        is_left_pos = positions < mids[node_of_pos]
        def left_if_split_on(a: int) -> jax.Array:
            # Point-indexed flag: would the point go left if its node split on axis a?
            return jnp.zeros(n, bool).at[orders[a]].set(is_left_pos, unique_indices=True)

        if axis == "cycle":
            split = level % 3
            goes_left = left_if_split_on(split)
        elif axis == "widest":
            split = None
            last = jnp.maximum(ends - 1, starts)
            spread = jnp.stack([means[o[last], a] - means[o[starts], a]
                                for a, o in enumerate(orders)])
            node_axis = jnp.argmax(spread, axis=0)
            node_of_point = jnp.zeros(n, jnp.int32).at[orders[0]].set(node_of_pos)
            goes_left = jnp.stack([left_if_split_on(a) for a in range(3)])
            goes_left = jnp.take_along_axis(goes_left, node_axis[node_of_point][None], 0)[0]
        else:
            raise ValueError(f"axis must be 'cycle' or 'widest', got {axis!r}")
        # The split axis's own order already lists each node's left half first.
        orders = [o if a == split else
                  _partition_within_nodes(o, goes_left, positions, starts, mids, node_of_pos)
                  for a, o in enumerate(orders)]
    return orders[0]


def kd_blocks(means: jax.Array, depth: int, axis: str = "cycle",
              presorted: jax.Array | None = None) -> Blocks:
    """Balanced KD-tree leaves as padded (B, s) blocks; every point is in exactly one block.

    Args:
      means: (n, 3) point positions.
      depth: tree depth D, static; B = 2^D blocks (some empty when n < B).
      axis: "cycle" or "widest" (see `PartitionConfig`).
      presorted: optional (3, n) per-axis argsorts (see `kd_leaf_order`).

    Returns:
      `Blocks` with index (B, s) and mask (B, s), s = ceil(n / B).
    """
    n = means.shape[0]
    order = kd_leaf_order(means, depth, axis, presorted)
    bounds = leaf_bounds(n, depth)
    s = block_size_for(n, depth)
    starts = jnp.asarray(bounds[:-1], jnp.int32)[:, None]
    sizes = jnp.asarray(np.diff(bounds), jnp.int32)[:, None]
    slot = jnp.arange(s, dtype=jnp.int32)[None, :]
    mask = slot < sizes
    index = jnp.where(mask, order[jnp.minimum(starts + slot, n - 1)], 0)
    return Blocks(index=index, mask=mask)


def partition(means: jax.Array, config: PartitionConfig = PartitionConfig(),
              presorted: jax.Array | None = None) -> Blocks:
    """Partition (n, 3) means into balanced KD-tree blocks; jit with `config` static."""
    return kd_blocks(means, config.resolve_depth(means.shape[0]), config.axis, presorted)
