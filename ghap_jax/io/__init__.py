"""Scene files: the formats users have, chosen by extension and checked by content.

| extension | read | write |
|---|---|---|
| .ply | INRIA layout (SH 0-3), PlayCanvas compressed PLY | INRIA layout |
| .splat | antimatter15 32-byte records | yes (SH degree 0) |
| .spz | Niantic versions 2-3 (gzip), 4 (zstd, optional `zstandard`) | version 3 |

Every problem is raised as `SceneFormatError` whose message names the file and the
problem on one line; nothing here prints or exits. Writes are atomic (temporary file in
the destination folder, then rename), so a failed write leaves no partial file.
"""

from __future__ import annotations

import os
from pathlib import Path

from ghap_jax.io._common import SceneFormatError, atomic_output, fail
from ghap_jax.io.ply import ply_vertex_array, read_ply, write_ply
from ghap_jax.io.splat_format import read_splat, write_splat
from ghap_jax.io.spz import read_spz, write_spz
from ghap_jax.scene import Scene

READERS = {".ply": read_ply, ".splat": read_splat, ".spz": read_spz}
WRITERS = {".ply": write_ply, ".splat": write_splat, ".spz": write_spz}


def read_scene(path: str | os.PathLike) -> Scene:
    """Read a scene file, choosing the format by extension (.ply, .splat, .spz).

    Raises:
      SceneFormatError: missing file, unknown extension, or invalid content.
    """
    path = Path(path)
    if not path.is_file():
        raise fail(path, "no such file")
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise fail(path, f"unknown scene format '{path.suffix}' (expected "
                         f"{', '.join(READERS)})")
    return reader(path)


def write_scene(scene: Scene, path: str | os.PathLike) -> None:
    """Write a scene, choosing the format by extension (.ply, .splat, .spz)."""
    path = Path(path)
    writer = WRITERS.get(path.suffix.lower())
    if writer is None:
        raise fail(path, f"cannot write '{path.suffix}' files (use {', '.join(WRITERS)})")
    writer(scene, path)


__all__ = ["READERS", "WRITERS", "SceneFormatError", "atomic_output", "ply_vertex_array",
           "read_ply", "read_scene", "read_splat", "read_spz", "write_ply", "write_scene",
           "write_splat", "write_spz"]
