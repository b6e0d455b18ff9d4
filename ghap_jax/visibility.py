"""Which Gaussians a reduction may drop before merging: those that contribute nothing.

Many Gaussians of a trained scene are never seen: hidden inside an object, behind others,
or too faint to leave a mark. Merged into a cluster they still pull its mean, shape and
opacity (a hidden opaque Gaussian inside a surface makes the merged one thicker and more
opaque), and they take a share of the kept count. `negligible_rows` ranks the Gaussians by
their rendered contribution (LightGaussian's sum of alpha_i T_i over the pixels of a
data-free orbit rig, `splat.contributions`) and drops the least ones that together hold a
small fraction of the total; the rest are reduced by GHAP (`ReduceConfig.prune`).

Host-level (renders, then NumPy); not traced.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from ghap_jax import rigs, splat
from ghap_jax.cameras import Camera, orbit_cameras, resize
from ghap_jax.scene import Scene

# Scenes above this many Gaussians are not pruned: the contribution pass renders the
# whole scene at once, which an out-of-core (streamed) reduction must not need.
PRUNE_MAX_GAUSSIANS = 1 << 22
PRUNE_SEED = 7  # orbit rig of the contribution pass (the quality rigs use other seeds)
CHOICE_SEED = 11  # sampled rig the reduction's choices score on (`choice_cameras`)


def droppable(contributions: np.ndarray, fraction: float, keep_at_least: int) -> np.ndarray:
    """(k,) sorted indices of the Gaussians to drop: the least contributing ones whose
    contributions sum to at most `fraction` of the total, at most n - keep_at_least.

    Args:
      contributions: (n,) non-negative rendered contributions.
      fraction: share of the total contribution that may be dropped, in [0, 1).
      keep_at_least: Gaussians that must remain (e.g. the reduction's target count).

    Returns:
      int64 indices, ascending. Ties in contribution go to the lower index first.
    """
    c = np.asarray(contributions, np.float64).reshape(-1)
    n = c.shape[0]
    order = np.argsort(c, kind="stable")
    total = c.sum()
    if total <= 0:  # nothing is seen: no ranking to go by
        return np.zeros(0, np.int64)
    within = np.cumsum(c[order]) <= fraction * total
    k = min(int(np.count_nonzero(within)), max(n - keep_at_least, 0))
    return np.sort(order[:k]).astype(np.int64)


def orbit_contributions(scene: Scene, views: int, size: int,
                        progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """(n,) float64 contribution of every Gaussian over `views` orbit cameras of size^2 px
    (`cameras.orbit_cameras`, seed `PRUNE_SEED`)."""
    return camera_contributions(scene, pass_cameras(scene, views, size), size,
                                progress=progress)


def camera_contributions(scene: Scene, cameras: Sequence[Camera], size: int,
                         progress: Callable[[int, int], None] | None = None,
                         return_images: bool = False, capacity: splat.Capacity | None = None
                         ) -> np.ndarray | tuple[np.ndarray, list[np.ndarray]]:
    """(n,) float64 contribution of every Gaussian over `cameras`, each shrunk (same field
    of view) so that its longer side is at most `size` px; with `return_images`, also the
    pass's (H, W, 3) float64 renders (black background), one per shrunk camera.

    With the scene's own cameras (an inside-out capture: a room seen from within) this is
    the pass to use; an orbit from outside would see only the outside of the walls.
    `capacity` (renderer buffers; None: estimated) changes no result, only which compiled
    program runs."""
    shrunk = pass_cameras(scene, 0, size, cameras)
    got = splat.contributions(scene, shrunk, progress=progress, return_images=return_images,
                              capacity=capacity)
    if not return_images:
        return np.asarray(got, np.float64)
    return np.asarray(got[0], np.float64), [np.asarray(image, np.float64) for image in got[1]]


def _at_most(camera: Camera, size: int) -> Camera:
    scale = size / max(camera.width, camera.height)
    if scale >= 1.0:
        return camera
    return resize(camera, max(1, round(camera.width * scale)),
                  max(1, round(camera.height * scale)))


def rig_psnr(scene: Scene, cameras: Sequence[Camera], references: Sequence[np.ndarray],
             capacity: splat.Capacity | None = None) -> float:
    """Mean over `cameras` of the PSNR (dB, black background) of `scene`'s renders against
    `references` (e.g. the full scene's images from `camera_contributions` on the same
    cameras, rendered the same way); how `ReduceConfig.colour_choice` and `prune_choice`
    rank their candidates. One `capacity` for candidates of equal count lets them share
    a compiled renderer (the result does not depend on it)."""
    _, images = splat.contributions(scene, cameras, return_images=True, capacity=capacity)
    images = [np.asarray(image, np.float64) for image in images]
    scores = []
    for image, ref in zip(images, references):
        mse = max(float(np.mean((image - ref) ** 2)), 1e-12)
        scores.append(10.0 * np.log10(1.0 / mse))
    return float(np.mean(scores))


def choice_cameras(scene: Scene, views: int, size: int) -> list[Camera]:
    """The data-free cameras `ReduceConfig.prune_choice` and `colour_choice` score on:
    `views` cameras of size^2 px from `rigs.sample_rig` (seed `CHOICE_SEED`): stratified
    directions, close-ups to the whole scene, fields of view 30-70 degrees. Independent
    draws (`spread=False`): the choices were measured on this rig (benchmarks/RESULTS.md)."""
    config = rigs.RigConfig(resolution=size, levels=1, scale_range=(1.0, 1.0), spread=False)
    return list(rigs.sample_rig(scene, views, config, seed=CHOICE_SEED).cameras)


def pass_cameras(scene: Scene, views: int, size: int,
                 cameras: Sequence[Camera] | None = None) -> list[Camera]:
    """The cameras of the pruning pass: `cameras` shrunk to at most `size` px, or `views`
    orbit cameras of size^2 px (seed `PRUNE_SEED`)."""
    if cameras is None:
        return list(orbit_cameras(scene, views, size, size, seed=PRUNE_SEED).cameras)
    return [_at_most(cam, size) for cam in cameras]
