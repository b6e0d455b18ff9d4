"""Baseline reducers to measure GHAP against, called like `ghap_jax.reduce`.

Every method keeps a subset of the input's Gaussians unchanged (no merging), exactly the
requested count, in their original order (sorted indices), extras included:

- "random": a uniform random subset without replacement, seeded (`BaselineConfig.seed`).
- "opacity": the k largest opacities sigmoid(logit).
- "opacity_volume": the k largest opacity x volume.
- "significance": LightGaussian's global significance, the k largest
  GS_i = (sum over all pixels of all cameras of alpha_i T_i) x (V_i / V_q)^beta, with the
  blending weight alpha_i T_i of `splat.contributions` (the renderer's exact rules), V_q the
  `volume_quantile` (default 0.9) quantile of the volumes and beta = `volume_power` (0.1).
  The cameras are the caller's (training views) or, data-free, `views` orbit cameras of
  `resolution` pixels square around the scene (`cameras.orbit_cameras`, rig seed = `seed`).
  V_q only scales every score by the same factor, so it changes no selection.

Volume is V_i = prod_k exp(log_scale_ik), the product of the three standard deviations (scene
units cubed; the constant 4/3 pi of the ellipsoid is left out, it changes no ranking).
Scores are float64 on the host; ties are broken by the lower index (a stable sort), so every
method is deterministic.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import numpy as np

from ghap_jax import splat
from ghap_jax.cameras import Camera, orbit_cameras
from ghap_jax.plan import target_count
from ghap_jax.scene import Scene, take

METHODS = ("random", "opacity", "opacity_volume", "significance")
DEFAULT_VIEWS = 16        # orbit cameras for data-free significance (about 1 s each on CPU)
DEFAULT_RESOLUTION = 256  # their square image size in pixels
DEFAULT_RENDER = splat.RenderConfig()


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """Settings of a baseline reduction (frozen, hashable).

    Attributes:
      method: one of `METHODS`.
      seed: seed of "random"; for "significance" without cameras, the orbit rig's seed.
      views: orbit cameras for "significance" when no cameras are given.
      resolution: their square image side in pixels.
      volume_power: beta of the volume factor (V / V_q)^beta ("significance"; LightGaussian 0.1).
      volume_quantile: q of the normalising volume V_q (0.9).
      render: renderer settings of the significance pass.
    """

    method: Literal["random", "opacity", "opacity_volume", "significance"] = "random"
    seed: int = 0
    views: int = DEFAULT_VIEWS
    resolution: int = DEFAULT_RESOLUTION
    volume_power: float = 0.1
    volume_quantile: float = 0.9
    render: splat.RenderConfig = DEFAULT_RENDER

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.views < 1 or self.resolution < 1:
            raise ValueError(f"views and resolution must be positive, got {self.views} and "
                             f"{self.resolution}")
        if not 0.0 < self.volume_quantile <= 1.0:
            raise ValueError(f"volume_quantile must be in (0, 1], got {self.volume_quantile}")


class BaselineInfo(NamedTuple):
    """What a baseline reduction did.

    Attributes:
      method: the method used.
      input_count, output_count: Gaussians in and out.
      views: cameras rendered for "significance" (0 for the other methods).
      resolution: (width, height) of the first of those cameras, or None.
      seconds: wall time per stage ("cameras": building the orbit rig, "score", "select",
        "total"), compilation included on a first call.
    """

    method: str
    input_count: int
    output_count: int
    views: int
    resolution: tuple[int, int] | None
    seconds: dict


def volumes(scene: Scene) -> np.ndarray:
    """(n,) float64 volumes prod_k exp(log_scale_k) (scene units cubed, without 4/3 pi)."""
    return np.exp(np.sum(np.asarray(scene.log_scales, np.float64), axis=1))


def opacity_scores(scene: Scene) -> np.ndarray:
    """(n,) float64 opacities sigmoid(logit)."""
    logits = np.asarray(scene.opacity_logits, np.float64)
    return 1.0 / (1.0 + np.exp(-logits))


def opacity_volume_scores(scene: Scene) -> np.ndarray:
    """(n,) float64 opacity x volume."""
    return opacity_scores(scene) * volumes(scene)


def significance_scores(scene: Scene, cameras: Camera | Sequence[Camera], *,
                        volume_power: float = 0.1, volume_quantile: float = 0.9,
                        config: splat.RenderConfig = DEFAULT_RENDER,
                        progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """(n,) float64 LightGaussian global significance over the given cameras.

    GS_i = (sum over the cameras' pixels of alpha_i T_i) x (V_i / V_q)^volume_power, with
    V_q the `volume_quantile` quantile of the volumes. 0 exactly for a Gaussian no camera
    composites.

    Args:
      scene: the scene (n Gaussians).
      cameras: one camera or several (any sizes).
      volume_power: beta of the volume factor.
      volume_quantile: q of the normalising volume.
      config: renderer settings of the contribution pass.
      progress: optional callback(cameras_done, cameras_total).
    """
    hits = np.asarray(splat.contributions(scene, cameras, config=config, progress=progress),
                      np.float64)
    vol = volumes(scene)
    v_q = max(float(np.quantile(vol, volume_quantile)), np.finfo(np.float64).tiny)
    return hits * (vol / v_q) ** volume_power


def top_k(scores: np.ndarray, count: int) -> np.ndarray:
    """(count,) sorted indices of the `count` largest scores; ties go to the lower index."""
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    return np.sort(order[:count])


def random_indices(n: int, count: int, seed: int) -> np.ndarray:
    """(count,) sorted distinct indices drawn uniformly from range(n) (NumPy PCG64, seeded)."""
    return np.sort(np.random.default_rng(seed).choice(n, size=count, replace=False))


def _significance_cameras(scene: Scene, config: BaselineConfig,
                          cameras: Camera | Sequence[Camera] | None) -> tuple[Camera, ...]:
    """The cameras "significance" scores over (the default orbit rig for None); () otherwise."""
    if config.method != "significance":
        return ()
    if cameras is None:
        size = config.resolution
        return orbit_cameras(scene, config.views, size, size, seed=config.seed).cameras
    cams = (cameras,) if isinstance(cameras, Camera) else tuple(cameras)
    if not cams:
        raise ValueError("significance needs at least one camera")
    return cams


def _scores(scene: Scene, config: BaselineConfig, cameras: Sequence[Camera],
            progress: Callable[[int, int], None] | None) -> np.ndarray:
    if config.method == "opacity":
        return opacity_scores(scene)
    if config.method == "opacity_volume":
        return opacity_volume_scores(scene)
    return significance_scores(scene, cameras, volume_power=config.volume_power,
                               volume_quantile=config.volume_quantile, config=config.render,
                               progress=progress)


def prune(scene: Scene, *, ratio: float | None = None, count: int | None = None,
          config: BaselineConfig = BaselineConfig(),
          cameras: Camera | Sequence[Camera] | None = None,
          progress: Callable[[int, int], None] | None = None) -> tuple[Scene, BaselineInfo]:
    """Keep `count` (or floor(ratio * n)) of the scene's Gaussians by a baseline rule.

    Args:
      scene: the input scene.
      ratio: fraction of Gaussians to keep, in (0, 1); or
      count: exact number to keep, in [1, n].
      config: the method and its settings.
      cameras: for "significance", the cameras to score over (None: `config.views` orbit
        cameras); ignored by the other methods.
      progress: optional callback(cameras_done, cameras_total) of the significance pass.

    Returns:
      (the kept Gaussians, exactly `count`, in their original order; `BaselineInfo`).

    Raises:
      ValueError: for a ratio or count that cannot be met.
    """
    n = scene.count
    count = target_count(n, ratio, count)
    t0 = time.perf_counter()
    cams = _significance_cameras(scene, config, cameras)
    t1 = time.perf_counter()
    seconds = {"cameras": t1 - t0}
    scores = None if config.method == "random" else _scores(scene, config, cams, progress)
    t2 = time.perf_counter()
    seconds["score"] = t2 - t1
    index = random_indices(n, count, config.seed) if scores is None else top_k(scores, count)
    kept = take(scene, index)
    seconds["select"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t0
    info = BaselineInfo(method=config.method, input_count=n, output_count=int(index.shape[0]),
                        views=len(cams),
                        resolution=(cams[0].width, cams[0].height) if cams else None,
                        seconds=seconds)
    return kept, info
