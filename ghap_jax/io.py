"""Scene files: INRIA 3DGS .ply (SH degree 0-3) read and write, and .splat read.

Every problem with a file is raised as `SceneFormatError` whose message names the file and
the problem on one line; nothing here prints or exits. Writes are atomic: the data goes to a
temporary file in the destination folder, then is renamed over the destination.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np
import plyfile

from ghap_jax.scene import OPACITY_LOGIT_LIMIT, SH_C0, Scene, as_numpy, sh_degree_of

_POSITION = ("x", "y", "z")
_NORMALS = ("nx", "ny", "nz")
_DC = ("f_dc_0", "f_dc_1", "f_dc_2")
_SCALES = ("scale_0", "scale_1", "scale_2")
_ROTS = ("rot_0", "rot_1", "rot_2", "rot_3")
_REQUIRED = _POSITION + _DC + ("opacity",) + _SCALES + _ROTS
SPLAT_RECORD_BYTES = 32


class SceneFormatError(ValueError):
    """A scene file is missing, unreadable or holds invalid data (message names the file)."""


def _fail(path: Path, problem: str) -> SceneFormatError:
    return SceneFormatError(f"{path}: {problem}")


def read_scene(path: str | os.PathLike) -> Scene:
    """Read a scene file, choosing the format by extension (.ply or .splat).

    Raises:
      SceneFormatError: missing file, unknown extension, or invalid content.
    """
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "no such file")
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return read_ply(path)
    if suffix == ".splat":
        return read_splat(path)
    raise _fail(path, f"unknown scene format '{suffix}' (expected .ply or .splat)")


def _f_rest_names(names: list[str]) -> list[str]:
    rest = [n for n in names if n.startswith("f_rest_")]
    return sorted(rest, key=lambda n: int(n[len("f_rest_"):]) if n[7:].isdigit() else -1)


def _load_vertex(path: Path) -> np.ndarray:
    try:
        with open(path, "rb") as f:
            if f.read(3) != b"ply":
                raise _fail(path, "not a PLY file (it does not start with 'ply')")
        ply = plyfile.PlyData.read(str(path))
    except SceneFormatError:
        raise
    except Exception as err:  # plyfile raises several types for malformed files
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise _fail(path, f"unreadable PLY ({reason})") from None
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise _fail(path, f"no 'vertex' element (elements: {', '.join(names) or 'none'})")
    if "chunk" in names:
        raise _fail(path, "PlayCanvas compressed PLY is not supported yet; convert it first")
    return ply["vertex"].data


def read_ply(path: str | os.PathLike) -> Scene:
    """Read an INRIA-layout 3DGS .ply (SH degree 0-3, normals optional).

    Vertex properties other than the 3DGS ones (normals included) are kept in
    `Scene.extras` with their file dtype, so a write -> read round trip is bit-exact.

    Raises:
      SceneFormatError: naming the file and the problem.
    """
    path = Path(path)
    data = _load_vertex(path)
    names = list(data.dtype.names or ())
    missing = [n for n in _REQUIRED if n not in names]
    if missing:
        raise _fail(path, f"missing vertex properties: {', '.join(missing)}")
    rest_names = _f_rest_names(names)
    expected_rest = [f"f_rest_{i}" for i in range(len(rest_names))]
    if rest_names != expected_rest or len(rest_names) % 3:
        raise _fail(path, f"f_rest properties are not f_rest_0..f_rest_{3 * (len(rest_names) // 3) - 1}")
    try:
        degree_k = len(rest_names) // 3
        sh_degree_of(degree_k)
    except ValueError as err:
        raise _fail(path, str(err)) from None
    if len(data) == 0:
        raise _fail(path, "the scene has no Gaussians")

    def stack(cols: tuple[str, ...] | list[str]) -> np.ndarray:
        return np.stack([np.asarray(data[c], dtype=np.float32) for c in cols], axis=-1)

    means, log_scales, quats = stack(_POSITION), stack(_SCALES), stack(_ROTS)
    sh_dc = stack(_DC)
    rest = stack(rest_names) if rest_names else np.zeros((len(data), 0), np.float32)
    # Files store f_rest channel-major: all red coefficients, then green, then blue.
    sh_rest = rest.reshape(len(data), 3, degree_k).transpose(0, 2, 1)
    opacity = np.asarray(data["opacity"], dtype=np.float32)
    _check_finite(path, means=means, scales=log_scales, rotations=quats, f_dc=sh_dc, f_rest=sh_rest)
    if np.isnan(opacity).any():
        raise _fail(path, f"{int(np.isnan(opacity).sum())} NaN opacity values")
    opacity = np.where(np.isinf(opacity), np.sign(opacity) * OPACITY_LOGIT_LIMIT, opacity)
    if not np.all(np.linalg.norm(quats, axis=1) > 0):
        raise _fail(path, "rotations with zero norm")
    used = set(_REQUIRED) | set(rest_names)
    extras = {n: np.ascontiguousarray(data[n]) for n in names if n not in used}
    return Scene(means, log_scales, quats, opacity.astype(np.float32), sh_dc,
                 np.ascontiguousarray(sh_rest), extras)


def _check_finite(path: Path, **arrays: np.ndarray) -> None:
    for label, arr in arrays.items():
        bad = ~np.isfinite(arr).reshape(len(arr), -1).all(axis=1)
        if bad.any():
            raise _fail(path, f"{int(bad.sum())} Gaussians with NaN or infinite {label} "
                              f"(first at index {int(np.argmax(bad))})")


def read_splat(path: str | os.PathLike) -> Scene:
    """Read a .splat file (32 bytes per splat, antimatter15 layout).

    Layout per splat: position float32 x3, linear scale float32 x3, RGBA uint8 x4
    (colour = 0.5 + C0 * f_dc, alpha = opacity), quaternion uint8 x4 as (w, x, y, z),
    decoded as (q - 128) / 128. Alpha 0 and 255 map to the clamped logit limit.
    """
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) == 0:
        raise _fail(path, "the scene has no Gaussians (empty file)")
    if len(raw) % SPLAT_RECORD_BYTES:
        raise _fail(path, f"size {len(raw)} is not a multiple of {SPLAT_RECORD_BYTES} bytes "
                          "(truncated or not a .splat)")
    rec = np.frombuffer(raw, dtype=np.dtype([("pos", "<f4", 3), ("scale", "<f4", 3),
                                             ("rgba", "u1", 4), ("rot", "u1", 4)]))
    means = rec["pos"].astype(np.float32)
    scales = rec["scale"].astype(np.float32)
    _check_finite(path, means=means, scales=scales)
    if not np.all(scales > 0):
        raise _fail(path, f"{int((scales <= 0).any(axis=1).sum())} splats with non-positive scale")
    quats = (rec["rot"].astype(np.float32) - 128.0) / 128.0
    if not np.all(np.linalg.norm(quats, axis=1) > 0):
        raise _fail(path, "rotations with zero norm")
    rgba = rec["rgba"].astype(np.float32) / 255.0
    sh_dc = (rgba[:, :3] - 0.5) / SH_C0
    alpha = rgba[:, 3]
    with np.errstate(divide="ignore"):
        logit = np.log(alpha) - np.log1p(-alpha)
    logit = np.clip(logit, -OPACITY_LOGIT_LIMIT, OPACITY_LOGIT_LIMIT)
    return Scene(means, np.log(scales), quats, logit.astype(np.float32), sh_dc.astype(np.float32),
                 np.zeros((len(rec), 0, 3), np.float32), {})


def ply_vertex_array(scene: Scene) -> np.ndarray:
    """The scene as a structured array in the INRIA property order (extras keep their dtype)."""
    scene = as_numpy(scene)
    n, k = scene.count, scene.sh_rest.shape[1]
    extras = dict(scene.extras)
    columns: list[tuple[str, np.ndarray]] = [(c, scene.means[:, i]) for i, c in enumerate(_POSITION)]
    if all(c in extras for c in _NORMALS):
        columns += [(c, extras.pop(c)) for c in _NORMALS]
    columns += [(c, scene.sh_dc[:, i]) for i, c in enumerate(_DC)]
    rest = scene.sh_rest.transpose(0, 2, 1).reshape(n, 3 * k)
    columns += [(f"f_rest_{i}", rest[:, i]) for i in range(3 * k)]
    columns += [("opacity", scene.opacity_logits)]
    columns += [(c, scene.log_scales[:, i]) for i, c in enumerate(_SCALES)]
    columns += [(c, scene.quats[:, i]) for i, c in enumerate(_ROTS)]
    columns += list(extras.items())
    dtype = [(name, np.float32 if name not in scene.extras else np.asarray(col).dtype)
             for name, col in columns]
    out = np.empty(n, dtype=dtype)
    for name, col in columns:
        out[name] = col
    return out


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent or ".")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_ply(scene: Scene, path: str | os.PathLike) -> None:
    """Write the scene as a binary little-endian INRIA .ply, atomically."""
    element = plyfile.PlyElement.describe(ply_vertex_array(scene), "vertex")
    with atomic_output(path) as tmp:
        plyfile.PlyData([element], text=False, byte_order="<").write(str(tmp))


def write_scene(scene: Scene, path: str | os.PathLike) -> None:
    """Write a scene, choosing the format by extension (only .ply is writable for now)."""
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise _fail(path, f"cannot write '{path.suffix}' files yet (use .ply)")
    write_ply(scene, path)
