"""Out-of-core GHAP: reduce a scene file to a file without holding the scene in memory.

The input's vertex rows are memory-mapped (`ghap_jax.io.ply.vertex_memmap`). One pass over
them in chunks validates every Gaussian (the rules and messages of
`ghap_jax.io.load_scene`) and keeps only the (n, 3) means; the KD partition is built from
those alone (`reduce.kd_partition`, level by level). The blocks then go through
`reduce.reduced_batches`, the solver and appearance step `reduce` uses, with a gatherer
that reads each batch's rows from the mapping (in file order) and hands them to
`reduce.local_batch`, where the in-memory gatherer hands its rows too; each finished batch
is appended to the output PLY, whose header (the exact count is known from the block
quotas) comes first. Pages read are dropped from the process after every chunk and batch,
so resident memory is the means and the partition's buffers (during the partition), the
block index, the loop state of every block (about 1 KB each) and one batch, not the file.
The file is read once to validate and about three times more by the solver (first pass,
the few blocks resumed, finish).

Batches, their padding, their shapes and the order of every computation are those of
`reduce`, so the output file equals `write_scene(reduce(load_scene(in_path)[0], ...)[0],
out_path)` byte for byte (with the same settings and validation; tests/test_stream.py).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from ghap_jax import partition
from ghap_jax.io import load_scene, write_scene
from ghap_jax.io._common import (
    atomic_output,
    check_on_invalid,
    clamp_opacity_logits,
    fail,
    invalid_checks,
    invalid_mask,
)
from ghap_jax.io.ply import (
    MappedVertices,
    ply_header,
    ply_vertex_array,
    scene_from_vertices,
    vertex_memmap,
)
from ghap_jax.reduce import (
    Batch,
    ReduceConfig,
    ReducedBatch,
    ReduceInfo,
    SolveStats,
    kd_partition,
    local_batch,
    reduce,
    reduce_info,
    reduced_batches,
    solve_plan,
    target_count,
)
from ghap_jax.scene import Scene, take

CHUNK_ROWS = 1 << 18  # rows per chunk of the validation pass
DEFAULT_CONFIG = ReduceConfig()


class FileReduceInfo(NamedTuple):
    """What `reduce_file` did.

    Attributes:
      reduce: the reduction's `ReduceInfo`; its `seconds` also hold "read" (the
        validation pass, or the whole read when not streamed) and "write".
      dropped: invalid Gaussians dropped (on_invalid="drop").
      streamed: False when the input or output format made it fall back to memory.
    """

    reduce: ReduceInfo
    dropped: int
    streamed: bool


class _Valid(NamedTuple):
    """The result of the validation pass: means of the valid rows and where they are."""

    means: np.ndarray  # (n, 3) float32
    rows: np.ndarray   # (n,) int64 file row of each valid Gaussian
    dropped: int


def reduce_file(in_path: str | os.PathLike, out_path: str | os.PathLike, *,
                ratio: float | None = None, count: int | None = None,
                config: ReduceConfig = DEFAULT_CONFIG, on_invalid: str = "error",
                progress: Callable[[int, int], None] | None = None,
                chunk_rows: int = CHUNK_ROWS) -> FileReduceInfo:
    """Reduce the scene in `in_path` to `count` (or floor(ratio * n)) Gaussians, into `out_path`.

    A binary little-endian INRIA .ply written to a .ply is streamed (see the module
    docstring). Other inputs (.splat, .spz, PlayCanvas compressed or ASCII .ply) and
    non-.ply outputs are read whole and reduced in memory with `reduce`. The output is
    written atomically: a temporary file beside it is renamed at the end and removed on
    any error or interrupt, so no partial output is ever left.

    Args:
      in_path: the scene file.
      out_path: the output file (never the input); its extension picks the format.
      ratio: fraction of the valid Gaussians to keep, in (0, 1); or
      count: exact number to keep.
      config: reduction settings, as for `reduce`.
      on_invalid: "error" refuses a file with NaN/Inf or degenerate Gaussians; "drop"
        removes them first (as `ghap_jax.io.load_scene`).
      progress: optional callback(blocks_done, blocks_total), called after each batch of
        the first pass (as in `reduce`).
      chunk_rows: rows per chunk of the validation pass (changes no result).

    Returns:
      `FileReduceInfo`.

    Raises:
      SceneFormatError: a missing, unreadable or invalid input.
      ValueError: a ratio or count the scene cannot meet, or `out_path` is the input.
    """
    in_path, out_path = Path(in_path), Path(out_path)
    check_on_invalid(on_invalid)
    if not in_path.is_file():
        raise fail(in_path, "no such file")
    if out_path.exists() and out_path.resolve() == in_path.resolve():
        raise ValueError(f"{out_path}: refusing to overwrite the input scene")
    mapped = None
    if in_path.suffix.lower() == ".ply" and out_path.suffix.lower() == ".ply":
        mapped = vertex_memmap(in_path)
    if mapped is None:
        return _reduce_in_memory(in_path, out_path, ratio, count, config, on_invalid, progress)
    if chunk_rows < 1:
        raise ValueError(f"chunk_rows must be positive, got {chunk_rows}")
    return _reduce_streamed(in_path, mapped, out_path, ratio, count, config, on_invalid,
                            progress, chunk_rows)


def _reduce_in_memory(in_path: Path, out_path: Path, ratio, count, config: ReduceConfig,
                      on_invalid: str, progress) -> FileReduceInfo:
    t0 = time.perf_counter()
    scene, dropped = load_scene(in_path, on_invalid=on_invalid)
    t_read = time.perf_counter() - t0
    reduced, info = reduce(scene, ratio=ratio, count=count, config=config, progress=progress)
    t1 = time.perf_counter()
    write_scene(reduced, out_path)
    seconds = {**info.seconds, "read": t_read, "write": time.perf_counter() - t1,
               "total": time.perf_counter() - t0}
    return FileReduceInfo(info._replace(seconds=seconds), dropped, False)


def _chunk_scene(path: Path, mapped: MappedVertices, rows) -> Scene:
    """The clamped scene of some file rows (a slice or sorted indices)."""
    return clamp_opacity_logits(scene_from_vertices(path, np.asarray(mapped.rows[rows])))


def _validate_pass(path: Path, mapped: MappedVertices, on_invalid: str,
                   chunk_rows: int) -> _Valid:
    """Check every row chunk by chunk (same rules and messages as `load_scene`)."""
    n = mapped.rows.shape[0]
    means, checks = [], []
    for start in range(0, n, chunk_rows):
        chunk = _chunk_scene(path, mapped, slice(start, min(start + chunk_rows, n)))
        means.append(chunk.means)
        checks.append(invalid_checks(chunk))
        mapped.release()
    labels = [label for label, _ in checks[0]]
    merged = [(label, np.concatenate([c[i][1] for c in checks])) for i, label in enumerate(labels)]
    bad = invalid_mask(path, merged, on_invalid)
    keep = np.flatnonzero(~bad)
    all_means = np.concatenate(means)
    return _Valid(all_means if keep.size == n else all_means[keep], keep, int(bad.sum()))


def _gatherer(path: Path, mapped: MappedVertices, valid_rows: np.ndarray,
              blocks: partition.Blocks, config: ReduceConfig):
    """A `reduce.Gather` reading the chosen blocks' rows from the file.

    The batch's rows are read from the mapping in file order, laid out in block-slot order
    (padding slots hold the row the index's 0 points at, as in memory) and handed to
    `reduce.local_batch`, as the in-memory gatherer's rows are.
    """
    def gather(sel: np.ndarray) -> Batch:
        index = blocks.index[sel]
        unique, inverse = np.unique(valid_rows[index.reshape(-1)], return_inverse=True)
        rows = take(_chunk_scene(path, mapped, unique), inverse.reshape(-1))
        mapped.release()
        return local_batch(rows, blocks.mask[sel], config)

    return gather


def _write_batches(f: BinaryIO, batches: Iterator[ReducedBatch], count: int,
                   seconds: dict) -> SolveStats:
    """Append each reduced batch's rows to `f`; the header (for `count` rows) goes first."""
    stats, written = [], 0
    t0 = time.perf_counter()
    for batch in batches:
        t1 = time.perf_counter()
        rows = ply_vertex_array(batch.scene)
        if written == 0:
            f.write(ply_header(rows.dtype, count))
        f.write(rows.tobytes())
        written += rows.shape[0]
        stats.append(batch.stats)
        seconds["write"] += time.perf_counter() - t1
        seconds["solve"] += t1 - t0 - batch.assemble_seconds
        seconds["assemble"] += batch.assemble_seconds
        t0 = time.perf_counter()
    if written != count:  # the quotas sum to count; anything else is a bug
        raise RuntimeError(f"wrote {written} Gaussians, expected {count}")
    return SolveStats.concat(stats)


def _reduce_streamed(in_path: Path, mapped: MappedVertices, out_path: Path, ratio, count,
                     config: ReduceConfig, on_invalid: str, progress,
                     chunk_rows: int) -> FileReduceInfo:
    t0 = time.perf_counter()
    valid = _validate_pass(in_path, mapped, on_invalid, chunk_rows)
    n = valid.means.shape[0]
    count = target_count(n, ratio, count)
    seconds = {"read": time.perf_counter() - t0}
    t1 = time.perf_counter()
    blocks, depth = kd_partition(valid.means, config)
    blocks = partition.Blocks(np.asarray(blocks.index), np.asarray(blocks.mask))
    quotas, m, keys = solve_plan(n, depth, count, config.seed)
    seconds.update(partition=time.perf_counter() - t1, solve=0.0, assemble=0.0, write=0.0)
    gather = _gatherer(in_path, mapped, valid.rows, blocks, config)
    del valid  # the partition was the means' only use
    with atomic_output(out_path) as tmp, open(tmp, "wb") as f:
        batches = reduced_batches(gather, quotas, keys, m, config, progress)
        stats = _write_batches(f, batches, count, seconds)
    seconds["total"] = time.perf_counter() - t0
    info = reduce_info(n, count, depth, int(blocks.index.shape[1]), quotas,
                       stats, config, seconds)
    return FileReduceInfo(info, int(mapped.rows.shape[0]) - n, True)


# Stream automatically (`should_stream`) when the input .ply is larger than this fraction
# of the machine's memory: the in-memory path peaks at about 12x the file of an SH0 scene
# (3M Gaussians: 168 MB file, 2.0 GB peak RSS; benchmarks/RESULTS.md).
AUTO_STREAM_MEMORY_FRACTION = 1 / 16


def physical_memory() -> int | None:
    """The machine's physical memory in bytes, or None where the OS does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return None


def should_stream(in_path: str | os.PathLike, out_path: str | os.PathLike) -> bool:
    """Whether `reduce_file` should stream rather than read the scene into memory.

    True for a .ply to a .ply whose input is larger than `AUTO_STREAM_MEMORY_FRACTION` of
    physical memory (both paths give the same output file; streaming only bounds memory).
    """
    in_path, out_path = Path(in_path), Path(out_path)
    memory = physical_memory()
    plys = in_path.suffix.lower() == ".ply" and out_path.suffix.lower() == ".ply"
    return (plys and memory is not None and in_path.is_file()
            and in_path.stat().st_size > AUTO_STREAM_MEMORY_FRACTION * memory)
