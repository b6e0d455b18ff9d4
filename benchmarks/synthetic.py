"""Larger scenes made from the real biker: every Gaussian split into jittered children.

A child's mean is drawn from its parent's own Gaussian N(mu, Sigma); its scales are the
parent's divided by the cube root of the number of children (so the children together
cover about the parent's volume); rotation, colour and opacity are the parent's.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import jax
import numpy as np

from ghap_jax.io import read_scene
from ghap_jax.scene import Scene, quat_to_rotmat

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
BIKER = DATA / "3dgs_playcanvas_biker" / "biker_decoded_inria_sh0.ply"


def biker() -> Scene:
    return read_scene(BIKER)


def children_chunks(scene: Scene, n: int, seed: int = 0,
                    chunk: int = 1 << 20) -> Iterator[Scene]:
    """`children_of(scene, n, seed)` in consecutive pieces of at most `chunk` Gaussians.

    The random draws are consumed in the same order, so the pieces concatenated are exactly
    `children_of`'s scene, while only one piece is in memory at a time.
    """
    if n <= scene.count:
        yield scene
        return
    k = -(-n // scene.count)
    rng = np.random.default_rng(seed)
    for start in range(0, n, chunk):
        parent = np.arange(start, min(start + chunk, n)) % scene.count
        rot = np.asarray(quat_to_rotmat(scene.quats[parent]))
        scales = np.exp(scene.log_scales[parent])
        offsets = np.einsum("nij,nj->ni", rot, scales * rng.standard_normal((parent.size, 3)))
        means = (scene.means[parent] + offsets).astype(np.float32)
        log_scales = (scene.log_scales[parent] - np.log(k) / 3.0).astype(np.float32)
        yield Scene(means, log_scales, scene.quats[parent], scene.opacity_logits[parent],
                    scene.sh_dc[parent], scene.sh_rest[parent], {})


def children_of(scene: Scene, n: int, seed: int = 0) -> Scene:
    """A scene of n Gaussians: ceil(n / scene.count) jittered children per parent, cut to n."""
    parts = list(children_chunks(scene, n, seed))
    return parts[0] if len(parts) == 1 else jax.tree_util.tree_map(
        lambda *xs: np.concatenate(xs), *parts)
