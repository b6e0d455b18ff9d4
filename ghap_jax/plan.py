"""Planning a reduction, once and in one place: the settings, the target count, the quotas.

`ReduceConfig` holds every setting of a reduction; `ReduceConfig.solve_settings` is the part
the jitted solver and appearance program read (its static argument: a new seed, batch size
or sharding choice does not recompile). `make_plan` validates the request and fixes every
shape the solver sees: the KD depth, the padded block size, the components per block, and
the quota of every block from a pluggable allocation (size-proportional by default).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal, NamedTuple, get_args

import numpy as np

from ghap_jax import gmr, partition


OpacityRule = Literal["graded", "union", "ink", "coverage", "fit", "nearest"]
OPACITY_RULES: tuple[str, ...] = get_args(OpacityRule)  # the default first


@dataclasses.dataclass(frozen=True)
class ReduceConfig:
    """Settings of the whole reduction (hashable).

    The defaults are chosen for a reduction that looks right before any fine-tuning:
    moment-matched covariances (merged Gaussians cover their members instead of leaving
    holes), the frobenius cost in units of each block's Gaussian size (so a scene's units
    do not decide the clusters), k-means++ starting components (D^2 sampling: spread over
    the block, so few clusters start on top of each other), opacity-weighted colour and
    the "graded" opacity (union for opaque clusters, ink for soft ones). See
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
        members are stacked, ink when they lie side by side); "graded" (the default)
        mixes union and ink by the cluster's most opaque member, a union + (1 - a) ink
        with a = max alpha_i, the ink here of largest cross-sections pi s_a s_b instead of
        mean projected areas (union for opaque surfaces, ink for soft ones: +0.03 to
        +2.4 dB over union on every scene, cross-family; benchmarks/RESULTS.md); "fit"
        takes the amplitude whose merged field is closest in L2 to the members' summed
        fields (3D kernels, `appearance.overlap_ratios`). None exceeds union.
      weight: the clustering weight of each Gaussian, which weights the barycentres and
        the blended colour: "opacity" (the paper) or "ink", opacity x mean projected area
        A = pi/3 (s1 s2 + s1 s3 + s2 s3) of its 1-sigma ellipsoid.
      seed: seed of the random initialisation (one key per block is split from it).
      batch_size: at most this many blocks are solved together by the host driver
        (rounded down to a power of two; bounds peak memory and changes no result beyond
        float rounding); `functional.reduce` initialises in chunks of this many and solves at
        most this many blocks per round.
      first_pass_iters: rounds every block gets in its first turn; the few still
        unconverged after it run to the end in later turns (see
        `functional.solve_frames`). Changes no result.
      restarts: starts per block: each block is solved from this many initialisations
        (`gmr.init`, k-means++ here; keys split from the block's own) and keeps the one
        that ends with the lowest block objective. The default 4 costs about twice the
        reduction's time of one start (1: the results before 2026-12-21) and gained
        0.1-0.7 dB on most scene/fraction pairs on cameras of another family; one start's
        seed moves SH-3's cross-family mean by up to 0.7 dB (benchmarks/RESULTS.md,
        "Eighteenth session", "Nineteenth session").
      min_variance: absolute eigenvalue floor when turning covariances back into scales
        (the reference uses 1e-6, which swells small-unit scenes); a relative floor of
        1e-7 of the largest eigenvalue always applies.
      min_weight: floor on clustering weights so fully transparent Gaussians still count.
      allocation: how the kept count is shared between the KD blocks by the host driver:
        "size" in proportion to their Gaussians (`block_quotas`); "error" by the error
        that reducing each block causes (`allocation.error_driven_quotas` on error curves
        measured by solving every block at a few sizes, in units of the Gaussians' ink,
        so large soft Gaussians are merged less than dense small ones). A pure
        `functional.reduce` always uses "size" (its quotas fix its static shapes).
      prune: before merging, drop the least visible Gaussians, those whose rendered
        contributions (sum of alpha T over the pixels of `prune_views` orbit cameras of
        `prune_size`^2 px, `ghap_jax.visibility`) add up to at most this fraction of the
        scene's total; GHAP then reduces the rest to the same count. Hidden or faint
        Gaussians merged into a cluster still pull its shape and opacity. 0.02 measured
        +0.4 to +2.5 dB over no pruning on every scene of ../shared/data, cross-family
        (benchmarks/RESULTS.md, seventh session). Never drops below the target count; 0
        turns it off; done by the host driver only (a pure `functional.reduce` keeps its
        static shapes and does not prune), and skipped above
        `visibility.PRUNE_MAX_GAUSSIANS` Gaussians or with a precomputed partition.
      colour_choice: colour weights (`GMRConfig.colour_weight`) to choose from: when the
        pruning pass runs and this holds two or more, the blocks are solved once per
        weight and the reduction whose renders are closest (mean PSNR) to the full
        scene's on the pass's cameras is kept (`ReduceInfo.colour_weight`); otherwise
        `gmr.colour_weight` is used. The colour term helps scenes with sharp colour
        edges (the biker's logo on black leather) and costs smooth ones (the donut);
        the default chooses between none and 0.25 (benchmarks/RESULTS.md, "Eighth
        session"). Empty: always `gmr.colour_weight`.
      prune_choice: shares for `prune` to choose from: when the pass runs and this holds
        two or more, the scene is reduced once per share (and per colour weight of
        `colour_choice`); the colour weight is chosen per share as below, and the share
        by the renders' mean PSNR against the full scene on a rig the pass did not see
        (the pass's cameras would favour dropping more: what a share drops is what
        matters least there). `ReduceInfo.prune` says which was kept; empty: always
        `prune`, which must be one of the shares otherwise (0 turns the pass and both
        choices off). A larger share suits SH-3 at 5% and costs the biker's close-ups
        (benchmarks/RESULTS.md, "Tenth session").
      opacity_choice: opacity rules to choose from when the pass runs and this holds two
        or more: the first is `opacity`, the others are computed from the same solve
        (`appearance.assemble(alternatives=)`: no extra solve), and the rule is chosen
        with the share, on the rig the pass did not see. Ink suits scenes of soft
        Gaussians seen close (SH-3: +0.3 to +0.4 dB at 10-20%), graded opaque surfaces
        seen from afar (ink costs the biker 0.6-1.9 dB); the pass's own whole-scene
        views favour graded on both (benchmarks/RESULTS.md, "Eleventh session"). Empty:
        always `opacity`. "nearest" cannot be chosen.
      prune_views, prune_size: the contribution pass's orbit rig; given cameras
        (`driver.run(prune_cameras=...)`, `compact --cameras`) are shrunk to at most
        `prune_size` px on their longer side instead. 256 was tried (2026-12-22): it
        met part 3 of issue 10 on all three rigs of `bench_vs_splat` but cost `compact`'s
        cross-family mean 0.66 dB on the donut and 0.15 dB on the biker, and the donut's
        reduction 0.2-0.74 dB (benchmarks/RESULTS.md, "Twentieth session"); not kept.
      choice_views: the held-out rig of the share's choice: this many data-free cameras
        of `prune_size`^2 px from `rigs.sample_rig` (close-ups to the whole scene,
        `visibility.choice_cameras`); with given cameras both choices score on those.
      choice_max_gaussians: the choices above (`prune_choice`, `colour_choice`,
        `opacity_choice`) are made for scenes of at most this many Gaussians; a larger
        scene solves one candidate (`without_choices`). The choices' solves and renders
        grow with the scene: on one core the default reduced 1M Gaussians in 2.8 min with
        them and 3M in 9.1 min, or 2.5 min with one candidate; 10M (above
        `visibility.PRUNE_MAX_GAUSSIANS`, no pass) in 1.6 min (benchmarks/RESULTS.md,
        bench_scale Run 3).
      shard: split each batch of blocks over all devices (GPUs, or CPU devices made with
        XLA_FLAGS=--xla_force_host_platform_device_count=N); changes no result.
    """

    gmr: gmr.GMRConfig = gmr.GMRConfig(covariance_update="moment", frobenius_unit=4.0,
                                       init="kmeans++")
    partition: partition.PartitionConfig = partition.PartitionConfig()
    colour: Literal["nearest", "blend"] = "blend"
    opacity: OpacityRule = "graded"
    weight: Literal["opacity", "ink"] = "opacity"
    seed: int = 0
    batch_size: int = 256
    first_pass_iters: int = 12
    restarts: int = 4
    min_variance: float = 0.0
    min_weight: float = 1e-6
    shard: bool = True
    allocation: Literal["size", "error"] = "size"
    prune: float = 0.02
    prune_views: int = 16
    prune_size: int = 128
    colour_choice: tuple[float, ...] = (0.0, 0.25)
    prune_choice: tuple[float, ...] = (0.02, 0.05)
    choice_views: int = 16
    opacity_choice: tuple[str, ...] = ("graded", "ink")
    choice_max_gaussians: int = 1 << 20

    def __post_init__(self) -> None:
        if self.colour not in ("nearest", "blend"):
            raise ValueError(f"colour must be 'nearest' or 'blend', got {self.colour!r}")
        if self.opacity not in OPACITY_RULES:
            raise ValueError(f"opacity must be one of {', '.join(map(repr, OPACITY_RULES))}, "
                             f"got {self.opacity!r}")
        if self.weight not in ("opacity", "ink"):
            raise ValueError(f"weight must be 'opacity' or 'ink', got {self.weight!r}")
        if self.allocation not in ("size", "error"):
            raise ValueError(f"allocation must be 'size' or 'error', got {self.allocation!r}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if int(self.restarts) != self.restarts or self.restarts < 1:
            raise ValueError(f"restarts must be a positive integer, got {self.restarts}")
        if self.first_pass_iters < 1:
            raise ValueError(f"first_pass_iters must be positive, got {self.first_pass_iters}")
        if not 0.0 <= self.prune < 1.0:
            raise ValueError(f"prune must be in [0, 1), got {self.prune}")
        if any(not 0.0 <= w < float("inf") for w in self.colour_choice):
            raise ValueError(f"colour_choice must hold finite weights >= 0, got "
                             f"{self.colour_choice}")
        if any(not 0.0 <= f < 1.0 for f in self.prune_choice):
            raise ValueError(f"prune_choice must hold fractions in [0, 1), got "
                             f"{self.prune_choice}")
        if self.prune > 0 and len(self.prune_choice) > 1 \
                and self.prune not in self.prune_choice:
            raise ValueError(f"prune={self.prune} would be ignored: prune_choice "
                             f"{self.prune_choice} chooses the share; pass prune_choice=() "
                             f"to fix it")
        if any(r not in OPACITY_RULES or r == "nearest" for r in self.opacity_choice):
            raise ValueError(f"opacity_choice must hold rules of "
                             f"{', '.join(repr(r) for r in OPACITY_RULES if r != 'nearest')}, got "
                             f"{self.opacity_choice}")
        if self.prune > 0 and len(self.opacity_choice) > 1 \
                and self.opacity != self.opacity_choice[0]:
            raise ValueError(f"opacity={self.opacity!r} would be ignored: opacity_choice "
                             f"{self.opacity_choice} chooses the rule (its first is the "
                             f"default); pass opacity_choice=() to fix it")
        if int(self.choice_max_gaussians) != self.choice_max_gaussians \
                or self.choice_max_gaussians < 0:
            raise ValueError(f"choice_max_gaussians must be an integer >= 0, got "
                             f"{self.choice_max_gaussians}")
        if self.choice_views < 1:
            raise ValueError(f"choice_views must be positive, got {self.choice_views}")
        if self.prune_views < 1 or self.prune_size < 8:
            raise ValueError(f"prune needs at least 1 view of at least 8 px, got "
                             f"{self.prune_views} of {self.prune_size}")

    @classmethod
    def reference(cls, **changes) -> "ReduceConfig":
        """The released code's recipe: frobenius cost with its exact barycentre (mean of
        covariances), depth 10, atol 1e-5, eigenvalue floor 1e-6, nearest-donor colour and
        opacity, no pruning, no colour term and one start per block."""
        base = cls(gmr=gmr.GMRConfig(cost="frobenius", rtol=0.0, atol=1e-5, max_iters=100,
                                     init="random", stop_on_cycle=False),
                   partition=partition.PartitionConfig(depth=10, axis="cycle"),
                   colour="nearest", opacity="nearest", min_variance=1e-6, prune=0.0,
                   colour_choice=(), prune_choice=(), opacity_choice=(), restarts=1)
        return dataclasses.replace(base, **changes)

    @classmethod
    def fast(cls, **changes) -> "ReduceConfig":
        """The default's recipe with one solve of one start per block: its one candidate
        (`without_choices`: the pruning pass at the share 0.02, the colour weight 0.25
        and the graded opacity, fixed) instead of four candidates of four starts each.
        README.md ("Performance") gives its time and quality against the default."""
        return dataclasses.replace(cls(restarts=1).without_choices(), **changes)

    def without_choices(self) -> "ReduceConfig":
        """This config with one candidate instead of the choices: the pruning share
        `prune`, the largest of `colour_weights` (the colour term on: it keeps sharp
        colour edges and costs smooth scenes less than it gains there, see README.md) and
        the rule `opacity`."""
        gmr_config = dataclasses.replace(self.gmr, colour_weight=max(self.colour_weights))
        return dataclasses.replace(self, gmr=gmr_config, prune_choice=(), colour_choice=(),
                                   opacity_choice=())

    @property
    def prune_fractions(self) -> tuple[float, ...]:
        """The pruning shares a reduction with the pass tries (`prune_choice`, else `prune`)."""
        return self.prune_choice if len(self.prune_choice) > 1 else (self.prune,)

    @property
    def colour_weights(self) -> tuple[float, ...]:
        """The colour weights a reduction with the pass tries (`colour_choice`, else
        `gmr.colour_weight`)."""
        return self.colour_choice if len(self.colour_choice) > 1 else (self.gmr.colour_weight,)

    @property
    def opacity_rules(self) -> tuple[str, ...]:
        """The opacity rules a reduction with the pass tries (`opacity_choice`, else
        `opacity`); the first is `opacity`."""
        return self.opacity_choice if len(self.opacity_choice) > 1 else (self.opacity,)

    @property
    def solve_settings(self) -> "SolveSettings":
        """The fields the jitted solve-and-appearance program reads (its static part)."""
        return SolveSettings(self.gmr, min(self.first_pass_iters, self.gmr.max_iters),
                             self.min_weight, self.colour, self.opacity, self.weight,
                             self.min_variance, restarts=int(self.restarts))


class SolveSettings(NamedTuple):
    """The static settings of `functional.reduce_rows`: only what it reads (hashable)."""

    gmr: gmr.GMRConfig
    first_pass_iters: int
    min_weight: float
    colour: str
    opacity: str
    weight: str
    min_variance: float
    alternatives: tuple[str, ...] = ()  # opacity rules computed beside `opacity`
    restarts: int = 1  # starts per block, the lowest final objective kept

    @property
    def rules(self) -> tuple[str, ...]:
        """Every opacity rule the program computes, `opacity` first."""
        return (self.opacity, *self.alternatives)


# The opacity rules the default chooses between (`ReduceConfig.opacity_choice`): a solve
# that asks for rules among them computes all of them (`shared_settings`).
SHARED_RULES: tuple[str, ...] = ReduceConfig().opacity_choice


def shared_settings(settings: SolveSettings) -> SolveSettings:
    """The static settings of the program that solves a run asking for `settings`.

    A run whose rules (`opacity`, then `alternatives`) all lie in `SHARED_RULES` computes
    every rule of `SHARED_RULES` (each rule's logits are computed on their own, so the
    others change none; the caller keeps those it asked for, `appearance.keep_rules`),
    and a colour term that is on has its weight traced (`GMRConfig.colour_weight` > 0:
    every positive weight shares the program). So the default's choices and runs with a
    fixed share, rule or positive weight share one compiled program per shape; the extra
    work is one more opacity rule. Weight 0 keeps the term off, statically: at weight 0
    an "on" program differs from it by float rounding, which was seen to move cluster
    donors between one device and four (tests/test_sharding.py).
    """
    if settings.gmr.colour_weight > 0:
        settings = settings._replace(gmr=dataclasses.replace(settings.gmr, colour_weight=1.0))
    if set(settings.rules) <= set(SHARED_RULES):
        settings = settings._replace(opacity=SHARED_RULES[0], alternatives=SHARED_RULES[1:])
    return settings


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


# An allocation maps (n, depth, count) to (B,) quotas that sum to count, each at most its
# block's size (see `block_quotas`, the default).
Allocation = Callable[[int, int, int], np.ndarray]

# Padded shapes are rounded up to these multiples, so scenes of different sizes share the
# compiled solver (and its persistent-cache entry). Padding rows and component slots are
# masked out; they change no result.
BLOCK_SIZE_BUCKET = 32
COMPONENT_BUCKET = 8


def _round_up(x: int, multiple: int) -> int:
    return -(-x // multiple) * multiple


class Plan(NamedTuple):
    """Everything decided before solving (host values).

    Attributes:
      input_count: n, the Gaussians in. count: the Gaussians out.
      depth: KD depth D (B = 2^D blocks).
      block_size: s, padded slots per block (ceil(n / B) rounded up to BLOCK_SIZE_BUCKET).
      components: m, component slots per block (max quota, rounded up to COMPONENT_BUCKET,
        at most s).
      quotas: (B,) int64 components of every block, summing to `count`.
    """

    input_count: int
    count: int
    depth: int
    block_size: int
    components: int
    quotas: np.ndarray

    @property
    def num_blocks(self) -> int:
        return int(self.quotas.shape[0])

    def used_slots(self) -> np.ndarray:
        """(count,) flat indices into the B * m component slots of the used components."""
        return used_slots(self.quotas, self.components)


def used_slots(quotas: np.ndarray, m: int) -> np.ndarray:
    """Static flat indices (into len(quotas) * m component slots) of the used components."""
    return np.flatnonzero(np.arange(m)[None, :] < np.asarray(quotas)[:, None])


def make_plan(n: int, config: ReduceConfig, *, ratio: float | None = None,
              count: int | None = None, allocation: Allocation = block_quotas,
              depth: int | None = None) -> Plan:
    """Validate a request for n Gaussians and fix the solver's shapes and quotas.

    Args:
      n: Gaussians in the scene.
      config: settings (the partition's depth or block size).
      ratio, count: exactly one: the fraction in (0, 1), or the exact number, to keep.
      allocation: quotas per block (default `block_quotas`, proportional to block size).
      depth: the depth of a precomputed partition (default: `config.partition`'s).

    Raises:
      ValueError: for a request that cannot be met, or quotas that do not add up.
    """
    count = target_count(n, ratio, count)
    depth = config.partition.resolve_depth(n) if depth is None else depth
    quotas = np.asarray(allocation(n, depth, count), np.int64)
    sizes = np.diff(partition.leaf_bounds(n, depth))
    if quotas.shape != sizes.shape or quotas.sum() != count or np.any(quotas < 0) \
            or np.any(quotas > sizes):
        raise ValueError(f"allocation gave quotas that do not add up to {count} within "
                         f"the {sizes.size} blocks")
    s = _round_up(partition.block_size_for(n, depth), BLOCK_SIZE_BUCKET)
    m = min(_round_up(max(int(quotas.max()), 1), COMPONENT_BUCKET), s)
    return Plan(n, count, depth, s, m, quotas)
