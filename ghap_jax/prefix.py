"""Prefix sums that compile and run fast on XLA:CPU (arrays in, arrays out).

`jnp.cumsum` lowers to a chain of slices and adds (one level per power of two of the
length): about 0.25 s of compile time each, and a renderer's binning has four of them plus
two `jnp.repeat`s (each a scatter and another cumulative sum). `prefix_sum` is two small
`fori_loop`s instead, Hillis-Steele doubling steps within rows of `ROW` elements and then
over the rows' totals: about half the compile time, and 1.4-4x faster to run (45k-4M int32
elements, one core; `benchmarks/bench_prefix.py`). For integers the result equals
`jnp.cumsum` exactly; for floats the additions happen in another order, so it differs by
rounding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

ROW = 32  # elements per row of the first level (measured: 16-64 run alike, 32 fastest)


def _doubling(v: jax.Array) -> jax.Array:
    """Inclusive prefix sum along the last axis: log2(n) steps of v += v shifted by 2^d."""
    n = v.shape[-1]

    def step(d, v):
        shift = jnp.left_shift(1, d)
        padded = jnp.concatenate([jnp.zeros_like(v), v], axis=-1)
        return v + jax.lax.dynamic_slice_in_dim(padded, n - shift, n, axis=-1)

    return jax.lax.fori_loop(0, max((n - 1).bit_length(), 0), step, v)


def prefix_sum(x: jax.Array, axis: int = 0) -> jax.Array:
    """Inclusive prefix sum of `x` along `axis` (same shape and dtype as `x`).

    Args:
      x: any shape; an integer dtype gives exactly `jnp.cumsum(x, axis)`.
      axis: the axis to sum along.

    Returns:
      out[..., i, ...] = sum of x[..., :i + 1, ...] along `axis`.
    """
    v = jnp.moveaxis(x, axis, -1)
    n = v.shape[-1]
    if n <= ROW:
        return jnp.moveaxis(_doubling(v), -1, axis)
    rows = -(-n // ROW)
    pad = [(0, 0)] * (v.ndim - 1) + [(0, rows * ROW - n)]
    blocks = _doubling(jnp.pad(v, pad).reshape(*v.shape[:-1], rows, ROW))
    totals = _doubling(blocks[..., -1])  # inclusive sums up to each row's end
    before = jnp.concatenate([jnp.zeros_like(totals[..., :1]), totals[..., :-1]], axis=-1)
    out = (blocks + before[..., None]).reshape(*v.shape[:-1], rows * ROW)[..., :n]
    return jnp.moveaxis(out, -1, axis)


def segment_of_slot(ends: jax.Array, size: int) -> jax.Array:
    """For segments laid end to end, the segment each of `size` slots falls in.

    Segment i covers slots [ends[i - 1], ends[i]) (ends[-1] := 0): the same as
    `jnp.repeat(jnp.arange(n), counts, total_repeat_length=size)` with
    `ends = cumsum(counts)`, including its padding (slots past the last end get n - 1) and
    its truncation (segments past `size` are cut off). Empty segments get no slot.

    Args:
      ends: (n,) int, nondecreasing inclusive ends (n >= 1).
      size: static number of slots.

    Returns:
      (size,) int32 segment indices.
    """
    # a slot's segment is the number of segments (but the last) ending at or before it
    marks = jnp.zeros(size, jnp.int32).at[ends[:-1]].add(1, mode="drop")
    return prefix_sum(marks)
