"""Baseline reducers: exact counts on real scans, determinism, top-k against a plain Python
sort, and the significance score against the brute-force float64 reference renderer."""

from __future__ import annotations

import numpy as np
import pytest

from ghap_jax import baselines
from ghap_jax.baselines import BaselineConfig, prune
from ghap_jax.cameras import orbit_cameras
from ghap_jax.scene import Scene

try:
    from tests._scenes import BIKER, load_ply_scene, reference_contributions, subsample
except ImportError:  # tests/ on sys.path instead of the repository root
    from _scenes import BIKER, load_ply_scene, reference_contributions, subsample

CHEAP = ["random", "opacity", "opacity_volume"]
SMALL_SIGNIFICANCE = BaselineConfig(method="significance", views=2, resolution=32)


def plain_top_k(scores, k: int) -> list[int]:
    """Reference: indices of the k largest scores, ties to the lower index, in index order."""
    ranked = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), i))
    return sorted(ranked[:k])


def reference_scores(scene: Scene, method: str, cameras=()) -> np.ndarray:
    """Every score from its definition, in float64 NumPy (no ghap_jax code)."""
    opacity = 1.0 / (1.0 + np.exp(-np.asarray(scene.opacity_logits, np.float64)))
    volume = np.prod(np.exp(np.asarray(scene.log_scales, np.float64)), axis=1)
    if method == "opacity":
        return opacity
    if method == "opacity_volume":
        return opacity * volume
    hits = sum(reference_contributions(scene, cam) for cam in cameras)
    return hits * (volume / np.quantile(volume, 0.9)) ** 0.1


def assert_kept_rows(original: Scene, kept: Scene, index) -> None:
    for field in ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest"):
        np.testing.assert_array_equal(np.asarray(getattr(kept, field)),
                                      np.asarray(getattr(original, field))[index])
    for name, values in original.extras.items():
        np.testing.assert_array_equal(np.asarray(kept.extras[name]), np.asarray(values)[index])


def tagged(scene: Scene) -> Scene:
    """The scene with an extra per-Gaussian attribute "row" = its index (extras are kept)."""
    return scene.replace(extras={**scene.extras, "row": np.arange(scene.count)})


def kept_index(kept: Scene) -> np.ndarray:
    """Indices of the kept rows in the tagged original."""
    return np.asarray(kept.extras["row"])


@pytest.mark.parametrize("method", CHEAP)
@pytest.mark.parametrize("ratio", [0.001, 0.1, 0.5, 0.999])
def test_exact_count_on_real_scans(donut, biker, method, ratio):
    for scene in (tagged(donut), tagged(biker)):
        kept, info = prune(scene, ratio=ratio, config=BaselineConfig(method=method, seed=1))
        expect = int(np.floor(ratio * scene.count))
        assert kept.count == expect == info.output_count
        assert info.input_count == scene.count and info.method == method
        index = kept_index(kept)
        assert np.all(np.diff(index) > 0)  # distinct, original order kept
        assert_kept_rows(scene, kept, index)


@pytest.mark.parametrize("method", ["opacity", "opacity_volume"])
@pytest.mark.parametrize("count", [1, 777, 30_000])
def test_top_k_matches_a_plain_sort(donut, method, count):
    kept, _ = prune(tagged(donut), count=count, config=BaselineConfig(method=method))
    expect = plain_top_k(reference_scores(donut, method), count)
    np.testing.assert_array_equal(kept_index(kept), expect)


def test_ties_go_to_the_lower_index(sh3):
    flat = sh3.replace(opacity_logits=np.zeros(sh3.count, np.float32))
    kept, _ = prune(flat, count=100, config=BaselineConfig(method="opacity"))
    assert_kept_rows(flat, kept, np.arange(100))


def test_random_is_seeded(biker):
    def pick(seed):
        kept, _ = prune(tagged(biker), count=5000,
                        config=BaselineConfig(method="random", seed=seed))
        return kept_index(kept)

    a, b, c = pick(0), pick(0), pick(1)
    np.testing.assert_array_equal(a, b)
    assert len(np.intersect1d(a, c)) < 1000  # about 5000^2 / n = 164 shared by chance
    # uniform over the scene: each half of the index range gets about half
    assert abs(np.mean(a < biker.count // 2) - 0.5) < 0.03


def test_bad_requests_raise(sh3):
    with pytest.raises(ValueError, match="ratio must be strictly between"):
        prune(sh3, ratio=1.0)
    with pytest.raises(ValueError, match="count must be between"):
        prune(sh3, count=sh3.count + 1)
    with pytest.raises(ValueError, match="method must be one of"):
        BaselineConfig(method="ghap")


# --------------------------------------------------------------------------- significance

@pytest.fixture(scope="module")
def seen_and_unseen():
    """200 biker Gaussians, two orbit cameras (32 px), plus three that no camera composites:
    one behind both cameras, one far outside both views, one below the 1/255 opacity."""
    scene = subsample(load_ply_scene(BIKER), 200, seed=3)
    cams = list(orbit_cameras(scene, 2, 32, 32, seed=4))
    forward = [np.asarray(c.R, np.float64)[2] for c in cams]  # camera z axes in the world
    centre = np.median(np.asarray(scene.means, np.float64), axis=0)
    far = 100.0 * max(np.linalg.norm(np.asarray(c.centre) - centre) for c in cams)
    behind = centre - far * (forward[0] + forward[1]) / np.linalg.norm(forward[0] + forward[1])
    side = np.cross(forward[0], forward[1])
    outside = centre + far * side / np.linalg.norm(side)
    extra = np.stack([behind, outside, centre]).astype(np.float32)

    def join(field, rows):
        return np.concatenate([np.asarray(getattr(scene, field), np.float32),
                               np.asarray(rows, np.float32)])

    scene = Scene(means=join("means", extra), log_scales=join("log_scales", np.full((3, 3), -3.0)),
                  quats=join("quats", np.tile([[1.0, 0, 0, 0]], (3, 1))),
                  opacity_logits=join("opacity_logits", [5.0, 5.0, -6.0]),
                  sh_dc=join("sh_dc", np.ones((3, 3))), sh_rest=np.zeros((203, 0, 3), np.float32),
                  extras={"row": np.arange(203)})
    return scene, cams, [200, 201, 202]


def test_significance_matches_the_brute_force_reference(seen_and_unseen):
    scene, cams, unseen = seen_and_unseen
    got = baselines.significance_scores(scene, cams)
    ref = reference_scores(scene, "significance", cams)
    np.testing.assert_array_equal(ref[unseen], 0.0)  # the setup is what it claims
    np.testing.assert_array_equal(got[unseen], 0.0)
    assert np.count_nonzero(got) > 150
    np.testing.assert_allclose(got, ref, rtol=2e-4, atol=1e-5)
    # the selection: the k whose reference scores are clearly above the rest
    order = np.sort(ref)[::-1]
    k = next(k for k in range(60, 150) if order[k - 1] - order[k] > 1e-3 * order[k - 1])
    kept, info = prune(scene, count=k, config=SMALL_SIGNIFICANCE, cameras=cams)
    np.testing.assert_array_equal(kept_index(kept), plain_top_k(ref, k))
    assert info.views == 2 and info.resolution == (32, 32) and "score" in info.seconds


def test_significance_never_keeps_what_no_camera_sees(seen_and_unseen):
    scene, cams, unseen = seen_and_unseen
    seen = int(np.count_nonzero(baselines.significance_scores(scene, cams)))
    kept, _ = prune(scene, count=seen, config=SMALL_SIGNIFICANCE, cameras=cams)
    assert not set(unseen) & set(kept_index(kept).tolist())


def test_significance_with_default_orbit_cameras_is_exact_and_deterministic(sh3):
    scene = tagged(sh3)
    runs = [prune(scene, ratio=r, config=SMALL_SIGNIFICANCE) for r in (0.1, 0.1, 0.5)]
    (a, info), (b, _), (c, _) = runs
    assert a.count == 908 and c.count == 4540 and info.views == 2
    np.testing.assert_array_equal(kept_index(a), kept_index(b))
    # the 10% are the top of the same ranking as the 50%
    assert set(kept_index(a).tolist()) <= set(kept_index(c).tolist())
    rig = orbit_cameras(sh3, 2, 32, 32, seed=0).cameras
    expect = baselines.top_k(baselines.significance_scores(sh3, rig), 908)
    np.testing.assert_array_equal(kept_index(a), expect)
    assert_kept_rows(scene, a, expect)  # extras (normals) travel with their rows
