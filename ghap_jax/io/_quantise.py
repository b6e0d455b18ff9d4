"""Quantisers for compressed scene formats: 1D codebooks, vector palettes, Morton order.

All NumPy, deterministic for a given seed, and fast on a CPU:
- `codebook_1d` runs Lloyd's algorithm on sorted values, where one iteration is a
  `searchsorted` plus prefix sums (O(k log n)), so 256 entries for a million values take
  milliseconds.
- `palette_kmeans` clusters vectors (SH coefficients) into up to 65,536 entries in two
  levels: sqrt(P) coarse clusters, then each coarse cluster split into its share of the
  palette. That costs about 2 sqrt(P) distance evaluations per vector per iteration
  instead of P, which is what makes SH palettes quick on a CPU.
"""

from __future__ import annotations

import numpy as np

_ROW_CHUNK = 1 << 15  # rows per distance block: bounds the (rows, centroids) scratch


def codebook_1d(values: np.ndarray, size: int = 256, iterations: int = 100
                ) -> tuple[np.ndarray, np.ndarray]:
    """A sorted codebook of `size` float32 entries minimising squared error, and the labels.

    Args:
      values: (...) finite values (flattened).
      size: number of entries (256 for a byte index).
      iterations: at most this many Lloyd steps (it stops once the entries settle).

    Returns:
      (codebook (size,) float32 ascending, labels of `values`' shape, uint8 for size <= 256
      else uint32), every label the index of the nearest float32 entry.
    """
    flat = np.asarray(values, np.float64).reshape(-1)
    ordered = np.sort(flat)
    distinct = np.unique(ordered)
    if len(distinct) <= size:  # exact: every value is an entry
        centres = distinct
    else:
        centres = _cube_root_start(ordered, size)
        prefix = np.concatenate([[0.0], np.cumsum(ordered)])
        for _ in range(iterations):
            cuts = np.searchsorted(ordered, 0.5 * (centres[:-1] + centres[1:]))
            edges = np.concatenate([[0], cuts, [len(ordered)]])
            counts = np.diff(edges)
            sums = prefix[edges[1:]] - prefix[edges[:-1]]
            updated = np.where(counts > 0, sums / np.maximum(counts, 1), centres)
            if np.array_equal(updated, centres):
                break
            centres = updated
    codebook = np.sort(centres.astype(np.float32))
    codebook = np.concatenate([codebook, np.full(size - len(codebook), codebook[-1])])
    return codebook, nearest_1d(codebook, values)


def _cube_root_start(ordered: np.ndarray, size: int) -> np.ndarray:
    """Start entries at quantiles of density^(1/3), the high-rate optimal spacing.

    Plain quantiles crowd entries into dense regions and starve the tails; Lloyd then
    needs thousands of steps to move them out.
    """
    bins = max(4 * size, 4096)
    hist, edges = np.histogram(ordered, bins=bins)
    cdf = np.concatenate([[0.0], np.cumsum(np.cbrt(hist))])
    targets = (np.arange(size) + 0.5) / size * cdf[-1]
    centres = np.interp(targets, cdf, edges)
    return np.unique(np.clip(centres, ordered[0], ordered[-1]))


def nearest_1d(codebook: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Index of the nearest entry of an ascending codebook for every value (same shape)."""
    book = np.asarray(codebook, np.float64)
    flat = np.asarray(values, np.float64).reshape(-1)
    right = np.clip(np.searchsorted(book, flat), 1, len(book) - 1)
    left = right - 1
    pick = np.where(flat - book[left] <= book[right] - flat, left, right)
    dtype = np.uint8 if len(book) <= 256 else np.uint32
    return pick.astype(dtype).reshape(np.shape(values))


def _assign(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(m,) index of the nearest centre (squared Euclidean) for each of (m, d) points."""
    norms = np.einsum("ij,ij->i", centres, centres)
    labels = np.empty(len(points), np.int64)
    for start in range(0, len(points), _ROW_CHUNK):
        block = points[start:start + _ROW_CHUNK]
        labels[start:start + len(block)] = np.argmin(norms[None, :] - 2.0 * block @ centres.T,
                                                     axis=1)
    return labels


def _lloyd(points: np.ndarray, count: int, iterations: int, rng: np.random.Generator
           ) -> tuple[np.ndarray, np.ndarray]:
    """k-means of (m, d) float32 points into `count` <= m centres; (centres, labels)."""
    centres = points[rng.choice(len(points), count, replace=False)].copy()
    labels = _assign(points, centres)
    for _ in range(iterations):
        sizes = np.bincount(labels, minlength=count)
        filled = np.flatnonzero(sizes)  # an empty centre keeps its place
        order = np.argsort(labels, kind="stable")
        starts = np.concatenate([[0], np.cumsum(sizes[filled])[:-1]])
        sums = np.add.reduceat(points[order].astype(np.float64), starts, axis=0)
        centres[filled] = (sums / sizes[filled, None]).astype(np.float32)
        updated = _assign(points, centres)
        if np.array_equal(updated, labels):
            break
        labels = updated
    return centres, labels


def _shares(sizes: np.ndarray, total: int) -> np.ndarray:
    """Integer shares of `total` proportional to `sizes`, each in [1, size], summing to total."""
    raw = sizes * (total / sizes.sum())
    share = np.clip(np.floor(raw).astype(np.int64), 1, sizes)
    order = np.argsort(share - raw)  # most under-served first
    while share.sum() < total:
        room = order[share[order] < sizes[order]]
        share[room[: total - share.sum()]] += 1
    while share.sum() > total:
        spare = order[::-1][share[order[::-1]] > 1]
        share[spare[: share.sum() - total]] -= 1
    return share


def palette_kmeans(vectors: np.ndarray, size: int, iterations: int = 10, seed: int = 0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Cluster (n, d) vectors into a palette of min(size, n) entries (two-level k-means).

    Args:
      vectors: (n, d) finite vectors.
      size: palette entries wanted (at most 65,536 for 16-bit labels).
      iterations: Lloyd steps per level.
      seed: seed of the initial centres.

    Returns:
      (palette (p, d) float32 with p = min(size, n), labels (n,) int64 in [0, p)).
    """
    points = np.ascontiguousarray(vectors, np.float32)
    n = len(points)
    if n <= size:  # every vector is its own entry
        return points.copy(), np.arange(n)
    rng = np.random.default_rng(seed)
    coarse_count = max(1, int(np.ceil(np.sqrt(size))))
    _, coarse = _lloyd(points, coarse_count, iterations, rng)
    groups = np.argsort(coarse, kind="stable")
    sizes = np.bincount(coarse, minlength=coarse_count)
    present = np.flatnonzero(sizes)
    shares = np.zeros(coarse_count, np.int64)
    shares[present] = _shares(sizes[present], size)
    palette = np.empty((size, points.shape[1]), np.float32)
    labels = np.empty(n, np.int64)
    start, first = 0, 0
    for group, group_size in enumerate(sizes):
        members = groups[start:start + group_size]
        start += group_size
        if group_size == 0:
            continue
        centres, local = _lloyd(points[members], int(shares[group]), iterations, rng)
        palette[first:first + len(centres)] = centres
        labels[members] = local + first
        first += len(centres)
    return palette, labels


def _spread_bits(values: np.ndarray, bits: int) -> np.ndarray:
    """Put bit i of each value at bit 3i (uint64), for 3D Morton codes."""
    out = np.zeros(values.shape, np.uint64)
    v = values.astype(np.uint64)
    for bit in range(bits):
        out |= ((v >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit)
    return out


def morton_order(points: np.ndarray, bits: int = 21) -> np.ndarray:
    """(n,) permutation sorting (n, 3) points along a Z-order curve over their bounding box.

    Neighbouring texels of an image written in this order hold nearby Gaussians, so their
    quantised values are similar and the lossless WebP compresses well.
    """
    pts = np.asarray(points, np.float64)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    cells = np.floor((pts - lo) / span * ((1 << bits) - 1)).astype(np.int64)
    code = (_spread_bits(cells[:, 0], bits) | (_spread_bits(cells[:, 1], bits) << np.uint64(1))
            | (_spread_bits(cells[:, 2], bits) << np.uint64(2)))
    return np.argsort(code, kind="stable")
