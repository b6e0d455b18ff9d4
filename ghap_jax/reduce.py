"""The GHAP pipeline: partition -> per-block GMR -> appearance -> a smaller Scene.

`reduce_mixture` is the pure, jit-compatible core on plain arrays (for use inside other
JAX programs); `reduce` runs it on a `Scene`, stage by stage, with timings and an optional
progress callback, and returns exactly the requested number of Gaussians.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, Iterator, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ghap_jax import gmr, partition
from ghap_jax.scene import (LOG_SCALE_LIMIT, OPACITY_LOGIT_LIMIT, Scene, covariances, opacities,
                            scale_rotation_from_covariances, take)

MAX_UNION_OPACITY = 0.99


@dataclasses.dataclass(frozen=True)
class ReduceConfig:
    """Settings of the whole reduction (hashable; every field is static under jit).

    The defaults are chosen for a reduction that looks right before any fine-tuning:
    moment-matched covariances (merged Gaussians cover their members instead of leaving
    holes), the frobenius cost in units of each block's Gaussian size (so a scene's units
    do not decide the clusters), opacity-weighted colour and mass-preserving opacity. See
    benchmarks/RESULTS.md (bench_quality) for every rule against the others and against
    pruning and splat-transform; `ReduceConfig.reference()` is the released recipe.

    Attributes:
      gmr: the per-block loop (cost, covariance update, tolerances).
      partition: the KD-tree (depth or block size, split axis).
      colour: "nearest" copies the SH of the original cheapest to each component (the
        reference); "blend" takes the opacity-weighted mean SH of the cluster's members.
      opacity: "nearest" copies the donor's opacity (the reference); "union" keeps the
        cluster's opacity mass, 1 - prod(1 - alpha_i), capped at 0.99; "ink" keeps the
        cluster's ink (opacity x mean projected area, see `weight`): sum(alpha_i A_i) / A,
        A the merged Gaussian's area; "coverage" lets each member's transmittance act on
        its share of the merged area, 1 - prod(1 - alpha_i)^(A_i / A) (union when the
        members are stacked, ink when they lie side by side). Neither exceeds union.
      weight: the clustering weight of each Gaussian, which weights the barycentres and
        the blended colour: "opacity" (the paper) or "ink", opacity x mean projected area
        A = pi/3 (s1 s2 + s1 s3 + s2 s3) of its 1-sigma ellipsoid, which lets the few
        large translucent Gaussians of a background pull the merged ones their way.
      seed: seed of the random initialisation (one key per block is split from it).
      batch_size: blocks solved together (bounds peak memory).
      first_pass_iters: rounds every block gets in the first pass; the few blocks still
        unconverged then are resumed together (see `_solve`). Changes no result.
      min_variance: absolute eigenvalue floor when turning covariances back into scales
        (the reference uses 1e-6, which swells small-unit scenes); a relative floor of
        1e-7 of the largest eigenvalue always applies.
      min_weight: floor on clustering weights so fully transparent Gaussians still count.
      shard: split each batch of blocks over all local devices (GPUs, or CPU devices made
        with XLA_FLAGS=--xla_force_host_platform_device_count=N); changes no result.
    """

    gmr: gmr.GMRConfig = gmr.GMRConfig(covariance_update="moment", frobenius_unit=4.0)
    partition: partition.PartitionConfig = partition.PartitionConfig()
    colour: Literal["nearest", "blend"] = "blend"
    opacity: Literal["nearest", "union", "ink"] = "union"
    weight: Literal["opacity", "ink"] = "opacity"
    seed: int = 0
    batch_size: int = 256
    first_pass_iters: int = 12
    min_variance: float = 0.0
    min_weight: float = 1e-6
    shard: bool = True

    def __post_init__(self) -> None:
        if self.colour not in ("nearest", "blend"):
            raise ValueError(f"colour must be 'nearest' or 'blend', got {self.colour!r}")
        if self.opacity not in ("nearest", "union", "ink", "coverage"):
            raise ValueError(f"opacity must be 'nearest', 'union' or 'ink', got {self.opacity!r}")
        if self.weight not in ("opacity", "ink"):
            raise ValueError(f"weight must be 'opacity' or 'ink', got {self.weight!r}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")

    @classmethod
    def reference(cls, **changes) -> "ReduceConfig":
        """The released code's recipe: frobenius cost with its exact barycentre (mean of
        covariances), depth 10, atol 1e-5, eigenvalue floor 1e-6, nearest-donor colour and
        opacity."""
        base = cls(gmr=gmr.GMRConfig(cost="frobenius", rtol=0.0, atol=1e-5, max_iters=100,
                                     init="random", stop_on_cycle=False),
                   partition=partition.PartitionConfig(depth=10, axis="cycle"),
                   colour="nearest", opacity="nearest", min_variance=1e-6)
        return dataclasses.replace(base, **changes)


class ReduceInfo(NamedTuple):
    """What a reduction did.

    Attributes:
      input_count, output_count: Gaussians in and out.
      depth, num_blocks, block_size: the KD-tree used (block_size is the padded s).
      iterations_mean, iterations_max: rounds per non-empty block.
      objective: final CTD objective summed over blocks (opacity-weighted).
      reseeded: empty components re-seeded, over all blocks and rounds.
      unconverged_blocks: blocks that stopped at the iteration cap.
      seconds: wall time per stage ("partition", "solve", "assemble", "total"),
        compilation included on a first call.
    """

    input_count: int
    output_count: int
    depth: int
    num_blocks: int
    block_size: int
    iterations_mean: float
    iterations_max: int
    objective: float
    reseeded: int
    unconverged_blocks: int
    seconds: dict


def target_count(n: int, ratio: float | None, count: int | None) -> int:
    """The number of Gaussians to keep; raises ValueError for a request that can't be met."""
    if (ratio is None) == (count is None):
        raise ValueError("give exactly one of ratio and count")
    if ratio is not None:
        if not 0.0 < ratio < 1.0:
            raise ValueError(f"ratio must be strictly between 0 and 1, got {ratio}")
        count = int(np.floor(ratio * n))
        if count < 1:
            raise ValueError(f"ratio {ratio} of {n} Gaussians keeps none")
    if isinstance(count, bool) or int(count) != count:
        raise ValueError(f"count must be an integer, got {count}")
    if not 1 <= count <= n:
        raise ValueError(f"count must be between 1 and the scene's {n} Gaussians, got {count}")
    return int(count)


def block_quotas(n: int, depth: int, count: int) -> np.ndarray:
    """(B,) components per block, proportional to block size and summing to `count`.

    Block b gets floor(C_{b+1} * count / n) - floor(C_b * count / n) with C the cumulative
    block sizes, so no block gets more than it holds. (The reference gives block b
    floor(left / (B - b)) in order, which is about the same for equal blocks.)
    """
    cum = partition.leaf_bounds(n, depth).astype(object)  # exact big-integer products
    cut = np.array([(c * count) // n for c in cum], dtype=np.int64)
    return np.diff(cut)


def projected_areas(log_scales: jax.Array) -> jax.Array:
    """(n,) mean projected area pi/3 (s1 s2 + s1 s3 + s2 s3) of 1-sigma ellipsoids.

    Args:
      log_scales: (n, 3) log standard deviations (scene units).
    """
    # Clamped as `covariances` clamps them, so hostile scales cannot overflow to inf.
    s = jnp.exp(jnp.clip(log_scales, -LOG_SCALE_LIMIT, LOG_SCALE_LIMIT))
    pairs = s[:, 0] * s[:, 1] + s[:, 0] * s[:, 2] + s[:, 1] * s[:, 2]
    return (jnp.pi / 3.0) * pairs


def clustering_weights(scene: Scene, weight: str, min_opacity: float = 0.0) -> jax.Array:
    """(n,) weight of every Gaussian: "opacity", or "ink" (opacity x `projected_areas`).

    The opacity is floored at `min_opacity` first, so fully transparent Gaussians can still
    count; the ink weight scales with the scene's units squared, which changes no
    barycentre.
    """
    alpha = jnp.maximum(opacities(scene), min_opacity)
    if weight == "ink":
        return alpha * projected_areas(scene.log_scales)
    return alpha


def _gather_blocks(means, covs, weights, blocks: partition.Blocks):
    index = blocks.index
    return means[index], covs[index], jnp.where(blocks.mask, weights[index], 0.0)


def reduce_mixture(means: jax.Array, covs: jax.Array, weights: jax.Array, count: int,
                   config: ReduceConfig = ReduceConfig(),
                   key: jax.Array | None = None) -> tuple[gmr.BlockResult, partition.Blocks]:
    """Pure, jit-compatible GHAP on a plain mixture (count and config static).

    Args:
      means: (n, 3); covs: (n, 3, 3); weights: (n,) non-negative.
      count: components wanted in total (1 <= count <= n).
      config: settings; `config.seed` is used when `key` is None.
      key: optional PRNG key for the initialisation.

    Returns:
      (per-block `BlockResult` with a leading (B,) axis, the `Blocks` used). Use
      `flatten_components` to get exactly `count` components.
    """
    n = means.shape[0]
    depth = config.partition.resolve_depth(n)
    blocks = partition.kd_blocks(means, depth, config.partition.axis)
    quotas = block_quotas(n, depth, count)
    key = jax.random.PRNGKey(config.seed) if key is None else key
    keys = jax.random.split(key, quotas.shape[0])
    bm, bc, bw = _gather_blocks(means, covs, weights, blocks)
    result = gmr.reduce_blocks(bm, bc, bw, blocks.mask, jnp.asarray(quotas), keys,
                               max(int(quotas.max()), 1), config.gmr, config.batch_size)
    return result, blocks


def used_slots(quotas: np.ndarray, m: int) -> np.ndarray:
    """Static flat indices (into B * m component slots) of the used components."""
    return np.flatnonzero(np.arange(m)[None, :] < quotas[:, None])


def flatten_components(result: gmr.BlockResult, quotas: np.ndarray):
    """(count, 3) means, (count, 3, 3) covariances, (count,) weights of the used slots."""
    m = result.means.shape[1]
    keep = used_slots(quotas, m)
    return (result.means.reshape(-1, 3)[keep], result.covs.reshape(-1, 3, 3)[keep],
            result.weights.reshape(-1)[keep])


@functools.partial(jax.jit, static_argnames=("config",))
def _prepare(scene: Scene, config: ReduceConfig):
    covs = covariances(scene)
    return covs, clustering_weights(scene, config.weight, config.min_weight)


def _frames(means, covs, weights, blocks: partition.Blocks, quotas, m: int,
            config: gmr.GMRConfig) -> gmr.BlockFrame:
    bm, bc, bw = _gather_blocks(means, covs, weights, blocks)
    return jax.vmap(lambda *a: gmr.block_frame(*a, m=m, config=config))(
        bm, bc, bw, blocks.mask, quotas)


@functools.partial(jax.jit, static_argnames=("m", "config", "cap"))
def _start_batch(means, covs, weights, blocks: partition.Blocks, quotas, keys, m: int,
                 config: gmr.GMRConfig, cap: int) -> gmr.LoopState:
    frames = _frames(means, covs, weights, blocks, quotas, m, config)

    def one(frame, key):
        state = gmr.start_state(frame, gmr.initial_index(key, frame, m, config), config)
        return gmr.iterate(frame, state, config, max_iters=cap)

    return jax.vmap(one)(frames, keys)


@functools.partial(jax.jit, static_argnames=("m", "config"))
def _resume_batch(means, covs, weights, blocks: partition.Blocks, quotas,
                  states: gmr.LoopState, m: int, config: gmr.GMRConfig) -> gmr.LoopState:
    frames = _frames(means, covs, weights, blocks, quotas, m, config)
    return jax.vmap(lambda f, st: gmr.iterate(f, st, config))(frames, states)


@functools.partial(jax.jit, static_argnames=("m", "config"))
def _finish_batch(means, covs, weights, blocks: partition.Blocks, quotas,
                  states: gmr.LoopState, m: int, config: gmr.GMRConfig) -> gmr.BlockResult:
    frames = _frames(means, covs, weights, blocks, quotas, m, config)
    return jax.vmap(lambda f, st: gmr.finish(f, st, config))(frames, states)


def _take_blocks(blocks: partition.Blocks, rows) -> partition.Blocks:
    return partition.Blocks(blocks.index[rows], blocks.mask[rows])


def _take_rows(tree, rows):
    return jax.tree_util.tree_map(lambda x: x[rows], tree)


def _set_rows(rows: np.ndarray, x: jax.Array, y: jax.Array) -> jax.Array:
    return x.at[rows].set(y[:rows.size])


def _concat(parts):
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *parts)


def _global_array(x, sharding: NamedSharding) -> jax.Array:
    """A global array of host value `x` (the same on every process): each process puts only
    the shards its own devices hold."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


class _Placement(NamedTuple):
    """Where batches of blocks live: split over all devices, or on the default one.

    With several processes (after `jax.distributed.initialize()`) the mesh spans every
    process's devices; every process runs the same loop on the same host values, feeds
    the shards of its own devices and gets every result back (an all-gather).
    """

    blocks: NamedSharding | None
    replicated: NamedSharding | None
    devices: int
    multiprocess: bool = False

    def put(self, tree, replicated: bool = False):
        sharding = self.replicated if replicated else self.blocks
        if sharding is None:
            return tree
        if self.multiprocess:
            return jax.tree_util.tree_map(lambda x: _global_array(x, sharding), tree)
        return jax.device_put(tree, sharding)

    def get(self, tree):
        """Results as arrays this process can read whole (a no-op on one process)."""
        if not self.multiprocess:
            return tree
        from jax.experimental import multihost_utils

        return jax.tree_util.tree_map(jnp.asarray,
                                      multihost_utils.process_allgather(tree, tiled=True))

    def round_up(self, size: int) -> int:
        return -(-size // self.devices) * self.devices


def _placement(shard: bool) -> _Placement:
    multiprocess = jax.process_count() > 1
    devices = jax.devices() if multiprocess else jax.local_devices()
    if not shard or len(devices) == 1:
        return _Placement(None, None, 1)
    mesh = Mesh(np.asarray(devices), ("blocks",))
    return _Placement(NamedSharding(mesh, PartitionSpec("blocks")),
                      NamedSharding(mesh, PartitionSpec()), len(devices), multiprocess)


class Batch(NamedTuple):
    """The data a batch of blocks is solved on, as `_start_batch` and friends take it.

    Attributes:
      means: (N, 3); covs: (N, 3, 3); weights: (N,) rows the blocks index into.
      blocks: `Blocks` (b, s) of the batch, indices into those rows.
      payload: anything the gatherer wants back with the batch's results.
    """

    means: jax.Array
    covs: jax.Array
    weights: jax.Array
    blocks: partition.Blocks
    payload: object = None


Gather = Callable[[np.ndarray], Batch]


def local_batch(rows: Scene, mask, config: ReduceConfig) -> Batch:
    """The `Batch` of b blocks whose (b * s) rows, in block-slot order, are `rows`.

    Both gatherers (memory and file) end here, so the solver and `_assemble` see the same
    shapes and values either way and compile to the same programs: results are bitwise
    the same whichever way the rows were fetched.

    Args:
      rows: the Gaussians of every slot of the batch (a padding slot holds any row).
      mask: (b, s) bool, the real slots.
      config: settings (clustering weights).
    """
    b, s = mask.shape
    covs, weights = _prepare(rows, config)
    local = partition.Blocks(jnp.arange(b * s, dtype=jnp.int32).reshape(b, s),
                             jnp.asarray(mask))
    return Batch(jnp.asarray(rows.means), covs, weights, local, rows)


def _gather_from(scene: Scene, blocks: partition.Blocks, config: ReduceConfig) -> Gather:
    """The in-memory gatherer: the chosen blocks' rows taken from the whole scene."""
    return lambda sel: local_batch(take(scene, blocks.index[sel].reshape(-1)),
                                   blocks.mask[sel], config)


def solve_batches(gather: Gather, quotas: np.ndarray, keys, m: int, config: ReduceConfig,
                  progress=None):
    """All blocks in two passes, then their results batch by batch (a generator).

    Pass 1 runs every block for at most `config.first_pass_iters` rounds, in batches.
    Pass 2 gathers the blocks still unconverged (usually a few percent) and runs them to
    the end, in a batch padded to a power of two so its compilation is reused. Resuming
    from the saved loop state gives the same result as one uninterrupted run. With
    `config.shard` and several local devices, every batch is split over a 1-D mesh of
    them along the block axis (blocks are independent, so results are identical); after
    `jax.distributed.initialize()` the mesh spans the devices of every process, each
    process feeds its own devices' shards and every process gets all the results.

    Args:
      gather: maps (b,) block numbers to their `Batch` (rows from memory or a file).
      quotas: (B,) components per block; keys: (B, 2) PRNG keys; m: slots per block.
      config: settings; progress: optional callback(blocks_done, B) after pass-1 batches.

    Yields:
      (number of real blocks in the batch, its `Batch`, its `gmr.BlockResult` with a
      leading batch axis), for consecutive batches in block order; the last batch is
      padded with block 0, whose extra results are to be dropped.
    """
    place = _placement(config.shard)
    num_blocks = quotas.shape[0]
    batch = place.round_up(min(config.batch_size, num_blocks))
    pad = (-num_blocks) % batch
    rows = np.concatenate([np.arange(num_blocks), np.zeros(pad, np.int64)])
    quotas_j = jnp.asarray(quotas, jnp.int32)

    def run(fn, sel, *args):
        data = gather(sel)
        arrays = place.put((data.means, data.covs, data.weights), replicated=True)
        placed = place.put((data.blocks, quotas_j[sel]) + args)
        return data, place.get(fn(*arrays, *placed, m, config.gmr))

    states = []
    for start in range(0, num_blocks + pad, batch):
        sel = rows[start:start + batch]
        states.append(run(functools.partial(_start_batch, cap=config.first_pass_iters), sel,
                          keys[sel])[1])
        if progress is not None:
            jax.block_until_ready(states[-1].done)
            progress(min(start + batch, num_blocks), num_blocks)
    state = jax.tree_util.tree_map(lambda x: x[:num_blocks], _concat(states))
    todo = np.flatnonzero(~np.asarray(state.done) &
                          (np.asarray(state.iterations) < config.gmr.max_iters))
    for start in range(0, todo.size, batch):
        sel = todo[start:start + batch]
        size = place.round_up(min(batch, 1 << max(int(sel.size - 1).bit_length(), 3)))
        padded = np.concatenate([sel, np.full(size - sel.size, sel[0])])
        sub = run(_resume_batch, padded, _take_rows(state, padded))[1]
        state = jax.tree_util.tree_map(functools.partial(_set_rows, sel), state, sub)
    for start in range(0, num_blocks + pad, batch):
        sel = rows[start:start + batch]
        data, result = run(_finish_batch, sel, _take_rows(state, sel))
        yield min(batch, num_blocks - start), data, result


@functools.partial(jax.jit, static_argnames=("config",))
def _assemble(scene: Scene, blocks: partition.Blocks, result: gmr.BlockResult,
              keep: jax.Array, config: ReduceConfig) -> Scene:
    num_blocks, m = result.means.shape[:2]
    comp_means = result.means.reshape(-1, 3)[keep]
    comp_covs = result.covs.reshape(-1, 3, 3)[keep]
    log_scales, quats = scale_rotation_from_covariances(comp_covs,
                                                        min_variance=config.min_variance)
    donor = jnp.take_along_axis(blocks.index, result.nearest, axis=1).reshape(-1)[keep]
    reduced = jax.tree_util.tree_map(lambda leaf: leaf[donor], scene)
    reduced = reduced.replace(means=comp_means, log_scales=log_scales, quats=quats)
    if config.colour == "nearest" and config.opacity == "nearest":
        return reduced
    # Cluster of every original Gaussian, as a slot index into B * m (padding dropped).
    slot = (jnp.arange(num_blocks)[:, None] * m + result.assignment)
    members = jnp.where(blocks.mask, slot, num_blocks * m).reshape(-1)
    originals = blocks.index.reshape(-1)
    alpha = opacities(scene)[originals]
    # Unused terms (the areas under the default rules) are dropped by XLA.
    area = projected_areas(scene.log_scales)[originals]
    merged_area = projected_areas(log_scales)
    log_clear = jnp.log1p(-jnp.minimum(alpha, MAX_UNION_OPACITY))

    def cluster_sum(values):
        sums = jax.ops.segment_sum(values, members, num_segments=num_blocks * m + 1)
        return sums[:-1][keep]

    if config.colour == "blend":
        w = clustering_weights(scene, config.weight)[originals]
        wsum = jnp.maximum(cluster_sum(w), 1e-30)
        sh_dc = cluster_sum(w[:, None] * scene.sh_dc[originals]) / wsum[:, None]
        sh_rest = cluster_sum(w[:, None, None] * scene.sh_rest[originals])
        reduced = reduced.replace(sh_dc=sh_dc, sh_rest=sh_rest / wsum[:, None, None])
    if config.opacity != "nearest":
        merged = jnp.clip(-jnp.expm1(cluster_sum(log_clear)), 1e-12, MAX_UNION_OPACITY)
        if config.opacity == "ink":
            merged = jnp.clip(cluster_sum(alpha * area) / merged_area, 1e-12, merged)
        if config.opacity == "coverage":
            clear = cluster_sum(area * log_clear) / merged_area
            merged = jnp.clip(-jnp.expm1(clear), 1e-12, merged)
        logit = jnp.clip(jnp.log(merged) - jnp.log1p(-merged), -OPACITY_LOGIT_LIMIT,
                         OPACITY_LOGIT_LIMIT)
        reduced = reduced.replace(opacity_logits=logit)
    return reduced


class ReducedBatch(NamedTuple):
    """One finished batch of blocks: its reduced Gaussians, loop statistics, assemble time."""

    scene: Scene
    stats: "SolveStats"
    assemble_seconds: float


def reduced_batches(gather: Gather, quotas: np.ndarray, keys, m: int, config: ReduceConfig,
                    progress=None) -> Iterator[ReducedBatch]:
    """`solve_batches`, each finished batch given its appearance by `_assemble`, in order.

    Concatenated, the batches' scenes are the reduced scene: each block's used components
    in block order. `_assemble` sees a fixed-size `keep` (padded with slot 0 and cut
    afterwards), so it compiles once; the payload of every `Batch` is the Scene its
    blocks index into.
    """
    done = 0
    for real, data, result in solve_batches(gather, quotas, keys, m, config, progress):
        jax.block_until_ready(result)
        t0 = time.perf_counter()
        used = used_slots(quotas[done:done + real], m)
        keep = np.zeros(data.blocks.index.shape[0] * m, np.int32)
        keep[:used.size] = used
        reduced = _assemble(data.payload, data.blocks, result, jnp.asarray(keep), config)
        reduced = jax.block_until_ready(_take_rows(reduced, slice(0, used.size)))
        stats = SolveStats(*(x[:real] for x in SolveStats.of(result)))
        done += real
        yield ReducedBatch(reduced, stats, time.perf_counter() - t0)


# Scenes of at least this many Gaussians build the KD tree level by level (less memory).
# Below it the single program is kept: in one long test process (the whole suite) the
# stepwise build's XLA compilation segfaulted, unexplained; fresh processes never did.
STEPWISE_PARTITION_MIN = 1 << 21


@functools.partial(jax.jit, static_argnums=(1, 2))
def _partition(means, depth: int, axis: str, presorted) -> partition.Blocks:
    return partition.kd_blocks(means, depth, axis, presorted)


def kd_partition(means, config: ReduceConfig) -> tuple[partition.Blocks, int]:
    """(the KD `Blocks` of (n, 3) means, the depth), built as `reduce` builds them.

    On CPU the tree is built on the host with NumPy (`partition.kd_blocks_host`: the same
    blocks, no compilation, faster than the jitted build's run alone; see notes/solver.md).
    Elsewhere the per-axis sorts run on the device; from STEPWISE_PARTITION_MIN points on,
    the levels are split one jitted call at a time (`partition.kd_blocks_stepwise`: the
    same blocks, a fifth of the peak memory); below it, by the single jitted `kd_blocks`.
    """
    n = means.shape[0]
    depth = config.partition.resolve_depth(n)
    if jax.default_backend() == "cpu":
        return partition.kd_blocks_host(np.asarray(means), depth, config.partition.axis), depth
    build = (partition.kd_blocks_stepwise if n >= STEPWISE_PARTITION_MIN
             else _partition)
    blocks = build(means, depth, config.partition.axis, None)
    return jax.block_until_ready(blocks), depth


class SolveStats(NamedTuple):
    """Per-block loop statistics of a reduction: (B,) arrays, host NumPy."""

    iterations: np.ndarray
    objective: np.ndarray
    reseeded: np.ndarray

    @classmethod
    def of(cls, result: gmr.BlockResult) -> "SolveStats":
        return cls(np.asarray(result.iterations), np.asarray(result.objective, np.float64),
                   np.asarray(result.reseeded))

    @classmethod
    def concat(cls, parts: list["SolveStats"]) -> "SolveStats":
        return cls(*(np.concatenate(xs) for xs in zip(*parts)))


def reduce_info(n: int, output_count: int, depth: int, block_size: int, quotas: np.ndarray,
                stats: SolveStats, config: ReduceConfig, seconds: dict) -> ReduceInfo:
    """The `ReduceInfo` of a finished reduction (quotas (B,), stats per block)."""
    nonempty = quotas > 0
    iters = stats.iterations[nonempty]
    return ReduceInfo(
        input_count=n, output_count=output_count, depth=depth,
        num_blocks=int(quotas.shape[0]), block_size=block_size,
        iterations_mean=float(iters.mean()) if iters.size else 0.0,
        iterations_max=int(iters.max()) if iters.size else 0,
        objective=float(np.sum(stats.objective)),
        reseeded=int(np.sum(stats.reseeded)),
        unconverged_blocks=int(np.sum(iters >= config.gmr.max_iters)),
        seconds=seconds)


def solve_plan(n: int, depth: int, count: int, seed: int) -> tuple[np.ndarray, int, jax.Array]:
    """(quotas (B,), component slots per block m, (B, 2) per-block PRNG keys)."""
    quotas = block_quotas(n, depth, count)
    keys = jax.random.split(jax.random.PRNGKey(seed), quotas.shape[0])
    return quotas, max(int(quotas.max()), 1), keys


def reduce(scene: Scene, *, ratio: float | None = None, count: int | None = None,
           config: ReduceConfig = ReduceConfig(),
           progress: Callable[[int, int], None] | None = None) -> tuple[Scene, ReduceInfo]:
    """Reduce a scene to `count` (or floor(ratio * n)) Gaussians with GHAP.

    Each stage is jit-compiled once per (n, count, config) and reused. Blocks are solved
    `config.batch_size` at a time, so peak memory stays bounded for millions of Gaussians.
    For scenes larger than memory, `ghap_jax.stream.reduce_file` gives the same result
    file to file.

    Args:
      scene: the input scene.
      ratio: fraction of Gaussians to keep, in (0, 1); or
      count: exact number to keep, in [1, n].
      config: settings.
      progress: optional callback(blocks_done, blocks_total) called after each batch.

    Returns:
      (the reduced scene with exactly `count` Gaussians, `ReduceInfo`). The extras of each
      reduced Gaussian are copied from its donor (the original nearest to it).

    Raises:
      ValueError: for a ratio or count that cannot be met.
    """
    n = scene.count
    count = target_count(n, ratio, count)
    seconds: dict = {}
    t0 = time.perf_counter()
    blocks, depth = kd_partition(scene.means, config)
    seconds["partition"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    quotas, m, keys = solve_plan(n, depth, count, config.seed)
    gather = _gather_from(jax.tree_util.tree_map(jnp.asarray, scene), blocks, config)
    parts = list(reduced_batches(gather, quotas, keys, m, config, progress))
    reduced = _concat([p.scene for p in parts])
    seconds["assemble"] = sum(p.assemble_seconds for p in parts)
    seconds["solve"] = time.perf_counter() - t1 - seconds["assemble"]
    seconds["total"] = time.perf_counter() - t0
    info = reduce_info(n, int(reduced.means.shape[0]), depth, int(blocks.index.shape[1]),
                       quotas, SolveStats.concat([p.stats for p in parts]), config, seconds)
    return reduced, info
