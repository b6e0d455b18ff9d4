"""PlayCanvas streamed SOG (version 1): `lod-meta.json` plus one unbundled SOG per chunk.

Layout (PlayCanvas "Streamed SOG format"): OUTDIR/lod-meta.json holds `count` (all levels),
`counts` (per level, 0 = most detail), `lodLevels`, `filenames` (each chunk's meta.json,
relative to OUTDIR) and `tree`, a spatial tree whose nodes carry `bound` {min, max}; inner
nodes have `children`, leaves `lods`: {level: {file, offset, count}}, a contiguous range
of texels of one chunk file. Chunk folders are named {level}_{chunk}/.

The tree here is a KD tree of the most detailed level's centres (median splits on the
longest axis until a leaf holds at most `leaf_gaussians` of it); every level's Gaussians
go to the leaf whose cell holds their centre. A chunk file gathers consecutive leaves of
one level, up to `file_gaussians`, each leaf's Gaussians in Morton order.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from ghap_jax.io._common import fail
from ghap_jax.io._quantise import morton_order
from ghap_jax.io.sog import SogConfig, write_sog_folder
from ghap_jax.scene import Scene, as_numpy, take

LOD_META = "lod-meta.json"
LOD_VERSION = 1
_EXTENT_SIGMAS = 3.0  # a leaf's bound covers its Gaussians to 3 sigma


@dataclasses.dataclass(frozen=True)
class LodLayout:
    """How the levels are cut into chunks.

    Attributes:
      leaf_gaussians: at most this many level-0 Gaussians per tree leaf.
      file_gaussians: at most this many Gaussians per chunk file (a leaf is never split).
    """

    leaf_gaussians: int = 65536
    file_gaussians: int = 524288


@dataclasses.dataclass
class _Leaf:
    members: list  # per level: (k,) indices into that level's scene
    bound: tuple


def _bound(scenes: Sequence[Scene], members: Sequence[np.ndarray]) -> tuple:
    """(min, max) lists of the 3-sigma boxes of the members of every level."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for scene, idx in zip(scenes, members):
        if len(idx) == 0:
            continue
        reach = _EXTENT_SIGMAS * np.exp(np.asarray(scene.log_scales)[idx].max(axis=1,
                                                                              keepdims=True))
        means = np.asarray(scene.means, np.float64)[idx]
        lo, hi = np.minimum(lo, (means - reach).min(0)), np.maximum(hi, (means + reach).max(0))
    return lo.tolist(), hi.tolist()


def _split(scenes: Sequence[Scene], members: list, limit: int, leaves: list) -> dict:
    """The tree node over `members` (per-level index arrays); appends its leaves in order."""
    base = np.asarray(scenes[0].means)[members[0]]
    if len(members[0]) <= limit:
        leaf = _Leaf(members, _bound(scenes, members))
        leaves.append(leaf)
        return {"leaf": len(leaves) - 1}
    axis = int(np.argmax(np.ptp(base, axis=0)))
    plane = float(np.median(base[:, axis]))
    halves = ([], [])
    for scene, idx in zip(scenes, members):
        below = np.asarray(scene.means)[idx, axis] < plane
        halves[0].append(idx[below])
        halves[1].append(idx[~below])
    if len(halves[0][0]) == 0 or len(halves[1][0]) == 0:  # all on the plane: stop here
        leaf = _Leaf(members, _bound(scenes, members))
        leaves.append(leaf)
        return {"leaf": len(leaves) - 1}
    return {"children": [_split(scenes, half, limit, leaves) for half in halves]}


def _node_json(node: dict, leaves: list, refs: dict) -> dict:
    """The lod-meta.json form of a node: bound plus children or lods."""
    if "leaf" in node:
        leaf = leaves[node["leaf"]]
        lods = {str(level): refs[(node["leaf"], level)] for level in range(len(leaf.members))
                if (node["leaf"], level) in refs}
        return {"bound": {"min": leaf.bound[0], "max": leaf.bound[1]}, "lods": lods}
    children = [_node_json(child, leaves, refs) for child in node["children"]]
    lo = np.min([c["bound"]["min"] for c in children], axis=0).tolist()
    hi = np.max([c["bound"]["max"] for c in children], axis=0).tolist()
    return {"bound": {"min": lo, "max": hi}, "children": children}


def lod_meta_and_chunks(levels: Sequence[Scene], layout: LodLayout = LodLayout()
                        ) -> tuple[dict, list[tuple[str, int, np.ndarray]]]:
    """The lod-meta.json object and the chunks to write: (meta.json path, level, indices).

    Args:
      levels: scenes from most to least detailed (level 0 first), SH degrees alike.
      layout: chunk sizes.
    """
    if not levels:
        raise ValueError("a streamed SOG needs at least one level")
    scenes = [as_numpy(s) for s in levels]
    leaves: list[_Leaf] = []
    root = _split(scenes, [np.arange(s.count) for s in scenes], layout.leaf_gaussians, leaves)
    refs, chunks, filenames = {}, [], []
    for level, scene in enumerate(scenes):
        current: list[np.ndarray] = []
        size = 0
        for index, leaf in enumerate(leaves):
            idx = leaf.members[level]
            if len(idx) == 0:
                continue
            if current and size + len(idx) > layout.file_gaussians:
                chunks.append((filenames[-1], level, np.concatenate(current)))
                current, size = [], 0
            if not current:
                filenames.append(f"{level}_{sum(c[1] == level for c in chunks)}/meta.json")
            ordered = idx[morton_order(np.asarray(scene.means)[idx])]
            refs[(index, level)] = {"file": len(filenames) - 1, "offset": size,
                                    "count": int(len(idx))}
            current.append(ordered)
            size += len(idx)
        if current:
            chunks.append((filenames[-1], level, np.concatenate(current)))
    counts = [s.count for s in scenes]
    meta = {"version": LOD_VERSION, "asset": {"generator": "ghap_jax"}, "count": sum(counts),
            "counts": counts, "lodLevels": len(scenes), "filenames": filenames,
            "tree": _node_json(root, leaves, refs)}
    return meta, chunks


def write_lod(levels: Sequence[Scene], outdir: str | os.PathLike,
              sog: SogConfig = SogConfig(), layout: LodLayout = LodLayout()) -> dict:
    """Write levels as streamed SOG into `outdir` (absent or empty); returns lod-meta.json.

    Everything is written into a temporary folder beside `outdir`, which is renamed into
    place at the end: a failed write leaves no partial output, and an existing non-empty
    folder is refused rather than overwritten.
    """
    outdir = Path(outdir)
    if outdir.exists() and (not outdir.is_dir() or any(outdir.iterdir())):
        raise fail(outdir, "output folder exists and is not empty (not overwritten)")
    meta, chunks = lod_meta_and_chunks(levels, layout)
    parent = outdir.parent if str(outdir.parent) else Path(".")
    tmp = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".part", dir=parent))
    try:
        for name, level, indices in chunks:
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            part = take(as_numpy(levels[level]), indices)
            write_sog_folder(part, tmp / name, sog, order=np.arange(len(indices)))
        (tmp / LOD_META).write_text(json.dumps(meta, separators=(",", ":")))
        os.chmod(tmp, 0o777 & ~_umask())
        if outdir.exists():
            outdir.rmdir()
        os.replace(tmp, outdir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return meta


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
