"""Adaptive density control of 3DGS training (Kerbl et al. 2023, §5), on fixed-size buffers.

The Gaussians live in buffers of a static size N with an `active` mask, so every function
here is pure, jittable and shape-preserving: new Gaussians are written into free (inactive)
slots, pruned ones are only switched off.

Rules (one call of `densify_and_prune`, as in the reference `densify_and_prune`):
- the average view-space positional gradient norm of a Gaussian (in NDC units, accumulated
  over the views where it was visible) at or above `grad_threshold` marks it for growth;
- clone: a marked Gaussian whose largest scale is <= `percent_dense` x extent is copied
  (the copy is exact; the original keeps its Adam moments, the copy starts at zero);
- split: a marked larger Gaussian is replaced by 2 children drawn from it (mean + R diag(s)
  eps, eps ~ N(0, I)), each with scales / 1.6 and the parent's rotation, colour and opacity;
  one child takes the parent's slot, the other a free slot; both start with zero moments;
- prune: opacity < `min_opacity`, largest scale > `max_world_size` x extent, and (after the
  first opacity reset) a screen radius seen since the last densification above
  `max_screen_size` pixels; new and split Gaussians have no radius yet;
- the count is capped at min(`max_count`, N): when fewer free slots are left than marked
  Gaussians, the highest gradients are served first.

This module imports nothing from ghap_jax except `scene`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ghap_jax.prefix import prefix_sum
from ghap_jax.scene import quat_to_rotmat

Array = Any

SPLIT_SCALE_DIVISOR = 1.6  # 0.8 x the 2 children (reference)


@dataclasses.dataclass(frozen=True)
class DensityConfig:
    """Density-control thresholds (frozen, hashable; the reference values).

    Attributes:
      grad_threshold: average view-space positional gradient norm (NDC units) from which a
        Gaussian is cloned or split.
      percent_dense: clone/split boundary on the largest scale, as a fraction of the extent.
      min_opacity: Gaussians below this opacity are pruned.
      max_world_size: Gaussians whose largest scale exceeds this fraction of the extent are
        pruned.
      max_screen_size: Gaussians whose screen radius (3 sigma of the dilated 2D covariance's
        major axis) exceeded this many pixels of the training images are pruned (the
        reference's 20 px at any training resolution); applied only after the first opacity
        reset.
      reset_opacity: opacity reset caps every opacity at this value.
      max_count: cap on the number of Gaussians (also bounded by the buffer size).
    """

    grad_threshold: float = 2e-4
    percent_dense: float = 0.01
    min_opacity: float = 0.005
    max_world_size: float = 0.1
    max_screen_size: float = 20.0
    reset_opacity: float = 0.01
    max_count: int = 1_000_000

    def __post_init__(self) -> None:
        if self.max_count < 1:
            raise ValueError(f"max_count must be >= 1, got {self.max_count}")
        if not 0.0 < self.reset_opacity < 1.0:
            raise ValueError(f"reset_opacity must be in (0, 1), got {self.reset_opacity}")


class DensityStats(NamedTuple):
    """Statistics accumulated between densifications (leading axis N).

    Attributes:
      grad_sum: (N,) sum of the view-space positional gradient norms (NDC units).
      views: (N,) number of views in which the Gaussian was visible.
      max_radius: (N,) largest screen radius seen, in pixels.
    """

    grad_sum: jax.Array
    views: jax.Array
    max_radius: jax.Array


class Densified(NamedTuple):
    """Result of `densify_and_prune`.

    Attributes:
      params: name -> (N, ...) parameters with the children written in.
      active: (N,) bool, the Gaussians alive after densification and pruning.
      fresh: (N,) bool, slots whose Adam moments must restart at zero (new and split).
      cloned, split, pruned: () int32 counts of this call.
    """

    params: dict
    active: jax.Array
    fresh: jax.Array
    cloned: jax.Array
    split: jax.Array
    pruned: jax.Array


def empty_stats(n: int) -> DensityStats:
    """Zero statistics for a buffer of n slots."""
    return DensityStats(jnp.zeros(n, jnp.float32), jnp.zeros(n, jnp.float32),
                        jnp.zeros(n, jnp.float32))


def accumulate(stats: DensityStats, grad_norm: Array, visible: Array,
               radius: Array) -> DensityStats:
    """Add one view's gradient norms (N,), visibility (N,) bool and radii (N,) to `stats`."""
    return DensityStats(stats.grad_sum + jnp.where(visible, grad_norm, 0.0),
                        stats.views + visible.astype(jnp.float32),
                        jnp.where(visible, jnp.maximum(stats.max_radius, radius),
                                  stats.max_radius))


def average_gradient(stats: DensityStats) -> jax.Array:
    """(N,) mean gradient norm over the views where each Gaussian was visible (0 if none)."""
    return jnp.where(stats.views > 0, stats.grad_sum / jnp.maximum(stats.views, 1.0), 0.0)


def growth_requests(stats: DensityStats, active: Array, config: DensityConfig) -> jax.Array:
    """() int32 number of Gaussians that want a new slot (cloned or split), before the cap."""
    return jnp.sum(active & (average_gradient(stats) >= config.grad_threshold)).astype(jnp.int32)


def _split_children(params: dict, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Means of the two children of every Gaussian and their log-scales (N, 3)."""
    scales = jnp.exp(params["log_scales"])
    rot = quat_to_rotmat(params["quats"])  # (N, 3, 3), local -> world
    eps = jax.random.normal(key, (2,) + scales.shape, scales.dtype)
    offsets = jnp.einsum("nij,knj->kni", rot, eps * scales[None])
    child_scales = params["log_scales"] - math.log(SPLIT_SCALE_DIVISOR)
    return params["means"] + offsets[0], params["means"] + offsets[1], child_scales


def densify_and_prune(params: dict, active: Array, stats: DensityStats, key: jax.Array,
                      extent: Array, config: DensityConfig, *,
                      prune_screen: Array = False) -> Densified:
    """One clone / split / prune pass (module docstring); pure, fixed shapes.

    Args:
      params: name -> (N, ...) arrays: means (N, 3), log_scales (N, 3), quats (N, 4),
        opacity_logits (N,), sh_dc (N, 3), sh_rest (N, K, 3).
      active: (N,) bool alive slots.
      stats: gradients and radii accumulated since the last call.
      key: PRNG key of the split children's positions.
      extent: () scene extent (INRIA's camera extent), scene units.
      config: thresholds (static).
      prune_screen: () bool, also prune by screen radius (after the first opacity reset).

    Returns:
      `Densified`.
    """
    n = active.shape[0]
    active = jnp.asarray(active, bool)
    grad = average_gradient(stats)
    marked = active & (grad >= config.grad_threshold)
    largest = jnp.max(params["log_scales"], axis=1)
    small = largest <= jnp.log(config.percent_dense * extent)

    # Serve the highest gradients first when free slots run short of the marked Gaussians.
    room = jnp.minimum(config.max_count, n) - jnp.sum(active)
    order = jnp.argsort(-jnp.where(marked, grad, -jnp.inf), stable=True)
    rank = jnp.zeros(n, jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    granted = marked & (rank < room)
    clone = granted & small
    split = granted & ~small

    # The k-th granted Gaussian (in slot order) gets the k-th free slot; n = dropped.
    free_slots = jnp.nonzero(~active, size=n, fill_value=n)[0]
    kth = prefix_sum(granted.astype(jnp.int32)) - 1
    dest = jnp.where(granted, free_slots[jnp.clip(kth, 0, n - 1)], n)

    child_a, child_b, child_scales = _split_children(params, key)
    moved = dict(params)  # what each granted Gaussian writes into its new slot
    moved["means"] = jnp.where(split[:, None], child_b, params["means"])
    moved["log_scales"] = jnp.where(split[:, None], child_scales, params["log_scales"])
    out = {}
    for name, value in params.items():
        if name == "means":
            value = jnp.where(split[:, None], child_a, value)
        elif name == "log_scales":
            value = jnp.where(split[:, None], child_scales, value)
        out[name] = value.at[dest].set(moved[name], mode="drop")
    new_slot = jnp.zeros(n, bool).at[dest].set(True, mode="drop")
    fresh = new_slot | split
    alive = active | new_slot

    opacity = jax.nn.sigmoid(out["opacity_logits"])
    radius = jnp.where(fresh, 0.0, stats.max_radius)
    doomed = ((opacity < config.min_opacity)
              | (jnp.max(out["log_scales"], axis=1) > jnp.log(config.max_world_size * extent))
              | (jnp.asarray(prune_screen) & (radius > config.max_screen_size)))
    pruned = alive & doomed
    count = lambda m: jnp.sum(m).astype(jnp.int32)  # noqa: E731
    return Densified(params=out, active=alive & ~doomed, fresh=fresh & ~doomed,
                     cloned=count(clone), split=count(split), pruned=count(pruned))


def reset_opacity(opacity_logits: Array, config: DensityConfig) -> jax.Array:
    """Opacity logits capped at logit(`config.reset_opacity`) (the reference's reset)."""
    p = config.reset_opacity
    return jnp.minimum(opacity_logits, math.log(p / (1.0 - p)))
