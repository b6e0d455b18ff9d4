"""A procedural 3DGS scene built in code, for `ghap-jax demo` and quick experiments.

Flat Gaussians tile a torus, a sphere and a ground disc, oriented along each surface and
coloured by position, with a spread of opacities: about what a trained object scan
looks like to the reduction, with no download and no data files.
"""

from __future__ import annotations

import numpy as np

from ghap_jax.scene import SH_C0, Scene


def _quat_from_normals(normals: np.ndarray) -> np.ndarray:
    """(n, 4) (w, x, y, z) rotations taking the local z axis onto unit `normals`."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, normals)
    cos = normals @ z
    quats = np.concatenate([(1.0 + cos)[:, None], axis], axis=1)
    flipped = cos < -0.999999  # normal = -z: any half turn about a horizontal axis
    quats[flipped] = [0.0, 1.0, 0.0, 0.0]
    return quats / np.linalg.norm(quats, axis=1, keepdims=True)


def _torus(rng, n, big=1.0, small=0.35):
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    ring = np.stack([np.cos(u), np.sin(u), np.zeros(n)], 1)
    normals = np.cos(v)[:, None] * ring + np.sin(v)[:, None] * np.array([0.0, 0.0, 1.0])
    return big * ring + small * normals + [0.0, 0.0, 0.6], normals


def _sphere(rng, n, radius=0.45, centre=(1.6, 1.2, 0.45)):
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return radius * normals + centre, normals


def _ground(rng, n, radius=3.0):
    r = radius * np.sqrt(rng.uniform(0, 1, n))
    t = rng.uniform(0, 2 * np.pi, n)
    pts = np.stack([r * np.cos(t), r * np.sin(t), np.zeros(n)], 1)
    return pts, np.tile([0.0, 0.0, 1.0], (n, 1))


def procedural_scene(n: int = 200_000, seed: int = 0) -> Scene:
    """A deterministic SH-degree-0 scene of n Gaussians (torus, sphere, ground disc).

    Args:
      n: number of Gaussians (split 45% / 20% / 35% between the three surfaces).
      seed: NumPy seed.

    Returns:
      A `Scene` in scene units of about 6 across, with flat surface-aligned Gaussians.
    """
    rng = np.random.default_rng(seed)
    counts = [int(0.45 * n), int(0.2 * n)]
    counts.append(n - sum(counts))
    parts = [_torus(rng, counts[0]), _sphere(rng, counts[1]), _ground(rng, counts[2])]
    means = np.concatenate([p[0] for p in parts]).astype(np.float32)
    normals = np.concatenate([p[1] for p in parts])
    # Surface density sets the footprint: about the spacing of neighbours, thin along z.
    spacing = np.sqrt(40.0 / n)
    tangent = spacing * rng.lognormal(0.0, 0.3, (n, 2))
    log_scales = np.log(np.concatenate([tangent, 0.1 * tangent[:, :1]], 1)).astype(np.float32)
    spin = rng.uniform(0, 2 * np.pi, n)  # random in-plane rotation about the normal
    local = np.stack([np.cos(spin / 2), 0 * spin, 0 * spin, np.sin(spin / 2)], 1)
    quats = _quat_mul(_quat_from_normals(normals), local).astype(np.float32)
    rgb = 0.5 + 0.4 * np.sin(np.stack([1.3 * means[:, 0], 1.7 * means[:, 1] + 1.0,
                                       2.1 * means[:, 2] + 2.0], 1))
    rgb += rng.normal(0, 0.03, rgb.shape)
    sh_dc = ((rgb - 0.5) / SH_C0).astype(np.float32)
    alpha = np.clip(rng.beta(2.0, 1.2, n), 0.02, 0.98)
    logits = np.log(alpha / (1 - alpha)).astype(np.float32)
    return Scene(means, log_scales, quats, logits, sh_dc, np.zeros((n, 0, 3), np.float32), {})


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], 1)
