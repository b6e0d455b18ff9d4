"""antimatter15 .splat files: 32 bytes per splat, read and write.

Layout per splat: position float32 x3, linear scale float32 x3, RGBA uint8 x4
(colour = 0.5 + C0 * f_dc, alpha = opacity), rotation uint8 x4 as (w, x, y, z) decoded
(q - 128) / 128. SH degree 0 only; writing drops higher SH bands.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ghap_jax.io._common import alpha_from_logit, atomic_output, fail, logit_from_alpha
from ghap_jax.scene import SH_C0, Scene, as_numpy

RECORD_BYTES = 32
_RECORD = np.dtype([("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])


def decode_splat(path: str | os.PathLike) -> Scene:
    """Decode a .splat file. Alpha 0 and 255 map to the clamped logit limit; a
    non-positive scale decodes to a NaN/-inf log-scale (invalid, see `load_scene`).

    Raises:
      SceneFormatError: empty or truncated file.
    """
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) == 0:
        raise fail(path, "the scene has no Gaussians (empty file)")
    if len(raw) % RECORD_BYTES:
        raise fail(path, f"size {len(raw)} is not a multiple of {RECORD_BYTES} bytes "
                         "(truncated or not a .splat)")
    rec = np.frombuffer(raw, dtype=_RECORD)
    means = rec["pos"].astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_scales = np.log(rec["scale"].astype(np.float32))
    quats = (rec["rot"].astype(np.float32) - 128.0) / 128.0
    rgba = rec["rgba"].astype(np.float32) / 255.0
    sh_dc = ((rgba[:, :3] - 0.5) / SH_C0).astype(np.float32)
    return Scene(means, log_scales, quats, logit_from_alpha(rgba[:, 3]), sh_dc,
                 np.zeros((len(rec), 0, 3), np.float32), {})


def encode_splat(scene: Scene) -> bytes:
    """The scene's .splat bytes (SH degree 0; colours and alphas clipped to [0, 1])."""
    scene = as_numpy(scene)
    rec = np.zeros(scene.count, dtype=_RECORD)
    rec["pos"] = scene.means
    rec["scale"] = np.exp(scene.log_scales)
    rgb = 0.5 + SH_C0 * scene.sh_dc.astype(np.float64)
    rec["rgba"][:, :3] = np.clip(np.round(rgb * 255.0), 0, 255)
    rec["rgba"][:, 3] = np.clip(np.round(alpha_from_logit(scene.opacity_logits) * 255.0), 0, 255)
    q = scene.quats / np.linalg.norm(scene.quats, axis=1, keepdims=True)
    rec["rot"] = np.clip(np.round(q * 128.0 + 128.0), 0, 255)
    return rec.tobytes()


def write_splat(scene: Scene, path: str | os.PathLike) -> None:
    """Write the scene as a .splat file, atomically."""
    data = encode_splat(scene)
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
