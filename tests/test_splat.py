"""The splatting renderer against an independent brute-force float64 reference, hand-checkable
cases, finite-difference gradients, capacity overflow and compile reuse.

Compilation dominates the cost on CPU, so test scenes are padded to shared sizes and share
capacities: every group below compiles once.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ghap_jax import splat
from ghap_jax.cameras import look_at, make_camera, orbit_cameras, stack_cameras
from ghap_jax.scene import SH_C0, Scene

try:
    from tests._scenes import (BIKER, DONUT, SH3, load_ply_scene, needed_at_own_size, psnr,
                               reference_contributions, reference_render, subsample)
except ImportError:  # tests/ on sys.path instead of the repository root
    from _scenes import (BIKER, DONUT, SH3, load_ply_scene, needed_at_own_size, psnr,
                         reference_contributions, reference_render, subsample)

CONFIG = splat.RenderConfig()


def pad_scene(scene: Scene, n: int, k: int) -> Scene:
    """Pad to n Gaussians (transparent, so culled) and K SH rest coefficients (zeros)."""
    m = scene.count
    f = lambda a: np.asarray(a, np.float32)  # noqa: E731
    rest = f(scene.sh_rest)
    rest = np.concatenate([rest, np.zeros((m, k - rest.shape[1], 3), np.float32)], 1)
    pad = n - m
    return Scene(
        means=np.concatenate([f(scene.means), np.zeros((pad, 3), np.float32)]),
        log_scales=np.concatenate([f(scene.log_scales), np.full((pad, 3), -3.0, np.float32)]),
        quats=np.concatenate([f(scene.quats),
                              np.tile([[1, 0, 0, 0]], (pad, 1)).astype(np.float32)]),
        opacity_logits=np.concatenate([f(scene.opacity_logits), np.full(pad, -30.0, np.float32)]),
        sh_dc=np.concatenate([f(scene.sh_dc), np.zeros((pad, 3), np.float32)]),
        sh_rest=np.concatenate([rest, np.zeros((pad, k, 3), np.float32)]))


# --------------------------------------------------------------------------- real scenes

REAL_N, REAL_W, REAL_H = 12000, 40, 32
BG = (0.1, 0.2, 0.3)


@pytest.fixture(scope="module")
def real_cases():
    """name -> (original scene, padded scene, cameras); one shared capacity."""
    scenes = {"biker": subsample(load_ply_scene(BIKER), REAL_N, seed=1),
              "donut": subsample(load_ply_scene(DONUT), REAL_N, seed=2),
              "sh3": load_ply_scene(SH3)}
    cases = {}
    for i, (name, sc) in enumerate(scenes.items()):
        cams = orbit_cameras(sc, 2, REAL_W, REAL_H, seed=10 + i)
        cases[name] = (sc, pad_scene(sc, REAL_N, 15), list(cams))
    cap = splat.estimate_capacity(cases["biker"][1], cases["biker"][2], CONFIG)
    for _, padded, cams in cases.values():
        cap = splat.capacity_for(np.maximum(
            [cap.intersections, cap.chunks],
            np.asarray(needed_at_own_size(padded, cams[0], CONFIG)) * CONFIG.headroom), CONFIG)
    return cases, cap


@pytest.mark.parametrize("name", ["biker", "donut", "sh3"])
def test_matches_brute_force_reference(real_cases, name):
    cases, cap = real_cases
    scene, padded, cams = cases[name]
    assert scene.sh_degree == (3 if name == "sh3" else 0)
    scores, alphas = [], []
    for cam in cams:
        out, used = splat.render_with_capacity(padded, cam, background=BG, capacity=cap)
        assert used == cap
        ref, ref_alpha = reference_render(scene, cam, BG)
        assert out.image.shape == (REAL_H, REAL_W, 3) and out.alpha.shape == (REAL_H, REAL_W)
        scores.append(psnr(out.image, ref))
        alphas.append(psnr(out.alpha, ref_alpha))
        assert float(np.mean(ref_alpha)) > 0.1  # the object is in view
    assert np.mean(scores) >= 45.0, scores
    assert np.mean(alphas) >= 45.0, alphas


@pytest.mark.slow
def test_full_biker_matches_reference():
    scene = load_ply_scene(BIKER)
    cam = orbit_cameras(scene, 1, 24, 24, seed=5)[0]
    out = splat.render(scene, cam, background=BG)
    ref, _ = reference_render(scene, cam, BG)
    assert psnr(out.image, ref) >= 45.0


# --------------------------------------------------------------------------- hand-checkable cases

HAND_N, HAND_W = 4, 32
HAND_CAP = splat.Capacity(intersections=4096, chunks=64)


def hand_scene(means, scales, opacities, dc, rest=None) -> Scene:
    m = len(means)
    logit = lambda o: np.log(o) - np.log1p(-o)  # noqa: E731
    sc = Scene(means=np.asarray(means, np.float32),
               log_scales=np.log(np.broadcast_to(np.asarray(scales, np.float32)[:, None], (m, 3))
                                 ).astype(np.float32),
               quats=np.tile([[1, 0, 0, 0]], (m, 1)).astype(np.float32),
               opacity_logits=logit(np.asarray(opacities, np.float64)).astype(np.float32),
               sh_dc=np.asarray(dc, np.float32),
               sh_rest=(np.zeros((m, 3, 3), np.float32) if rest is None
                        else np.asarray(rest, np.float32)))
    return pad_scene(sc, HAND_N, 3)


def rgb_to_dc(rgb):
    return (np.asarray(rgb, np.float64) - 0.5) / SH_C0


def front_camera() -> object:
    """At the origin looking along +z; image centre (16, 16) is a pixel corner."""
    return make_camera(np.eye(3), np.zeros(3), 32.0, 32.0, HAND_W, HAND_W)


def hand_render(scene, cam, bg=(0.0, 0.0, 0.0)):
    return splat.render(scene, cam, background=bg, capacity=HAND_CAP)


def at_pixel(i: float, j: float, z: float) -> list[float]:
    """World point (camera at origin, f = 32, c = 16) projecting onto pixel centre (i, j)."""
    return [(i + 0.5 - 16) * z / 32, (j + 0.5 - 16) * z / 32, z]


def test_single_isotropic_gaussian_centre_pixel():
    colour = np.array([0.8, 0.4, 0.2])
    sc = hand_scene([at_pixel(15, 15, 5.0)], [0.1], [0.7], [rgb_to_dc(colour)])
    out = hand_render(sc, front_camera())
    img = np.asarray(out.image)
    np.testing.assert_allclose(img[15, 15], 0.7 * colour, rtol=1e-5)
    assert float(out.alpha[15, 15]) == pytest.approx(0.7, rel=1e-5)
    # symmetric falloff around the centre pixel
    np.testing.assert_allclose(img[15, 14], img[15, 16], rtol=1e-5)
    np.testing.assert_allclose(img[14, 15], img[16, 15], rtol=1e-5)
    assert np.all(img[15, 14] < img[15, 15])


def test_alpha_is_capped_at_099():
    sc = hand_scene([at_pixel(15, 15, 5.0)], [0.1], [0.9999], [rgb_to_dc([1.0, 1.0, 1.0])])
    out = hand_render(sc, front_camera())
    assert float(out.alpha[15, 15]) == pytest.approx(0.99, rel=1e-6)


@pytest.mark.parametrize("chunk", [1, 5, 16, 17, 48, 64, 96])
def test_running_products_and_sums_equal_numpy(chunk):
    # the compositor's two-level chains against NumPy's float64 cumulative product and sum,
    # for chunk sizes that are, are not, and are several times a multiple of the block
    x = np.random.default_rng(chunk).uniform(0.5, 1.0, (3, chunk, 7)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(splat._inclusive_products(jnp.asarray(x))),
                               np.cumprod(x.astype(np.float64), axis=1), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(splat._inclusive_sums(jnp.asarray(x))),
                               np.cumsum(x.astype(np.float64), axis=1), rtol=1e-6)


def test_two_gaussians_composited_in_depth_order():
    red, green = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    # listed far one first: the renderer must sort by depth
    sc = hand_scene([at_pixel(15, 15, 6.0), at_pixel(15, 15, 5.0)], [0.12, 0.1], [0.5, 0.6],
                    [rgb_to_dc(green), rgb_to_dc(red)])
    bg = np.array([0.0, 0.0, 1.0])
    out = hand_render(sc, front_camera(), bg)
    expect = 0.6 * red + 0.4 * 0.5 * green + 0.4 * 0.5 * bg
    np.testing.assert_allclose(np.asarray(out.image[15, 15]), expect, rtol=1e-5, atol=1e-6)


def test_transmittance_stop_excludes_the_rest():
    cols = np.eye(3)
    # three opaque-ish Gaussians: T goes 1 -> 0.03 -> 9e-4 -> (2.7e-5 < 1e-4: stop)
    sc = hand_scene([at_pixel(15, 15, z) for z in (5.0, 6.0, 7.0, 8.0)], [0.1] * 4,
                    [0.97, 0.97, 0.97, 0.5],
                    [rgb_to_dc(cols[0]), rgb_to_dc(cols[1]), rgb_to_dc(cols[2]),
                     rgb_to_dc([1.0, 1.0, 1.0])])
    bg = np.array([1.0, 1.0, 1.0])
    out = hand_render(sc, front_camera(), bg)
    t = 0.03 * 0.03
    expect = 0.97 * cols[0] + 0.03 * 0.97 * cols[1] + t * bg
    np.testing.assert_allclose(np.asarray(out.image[15, 15]), expect, rtol=2e-5, atol=1e-7)
    assert float(out.alpha[15, 15]) == pytest.approx(1 - t, abs=1e-7)


def test_sh_degree1_colour_depends_on_view_direction():
    mean = np.array([0.0, 0.0, 5.0])
    rest = np.zeros((1, 3, 3))
    rest[0, 0] = [0.3, 0.0, 0.0]  # Y_1^-1 (the -C1 y term), red only
    rest[0, 2] = [0.0, 0.2, 0.0]  # the -C1 x term, green only
    dc = rgb_to_dc([0.5, 0.5, 0.5])[None]
    sc = hand_scene([mean], [0.1], [0.8], dc, rest)
    values = []
    for eye in ([0.0, -3.0, 0.0], [0.0, 3.0, 0.0], [3.0, 0.0, 2.0]):
        R, t = look_at(eye, mean, up=[0.0, -1.0, 0.0] if eye[0] == 3.0 else [1.0, 0.0, 0.0])
        cam = make_camera(R, t, 32.0, 32.0, HAND_W, HAND_W, cx=15.5, cy=15.5)
        out = hand_render(sc, cam)
        d = mean - np.asarray(eye)
        d /= np.linalg.norm(d)
        c1 = 0.4886025119029199
        rgb = 0.5 + np.array([-c1 * d[1] * 0.3, -c1 * d[0] * 0.2, 0.0])
        np.testing.assert_allclose(np.asarray(out.image[15, 15]), 0.8 * rgb, rtol=1e-5)
        values.append(np.asarray(out.image[15, 15]))
    assert abs(values[0][0] - values[1][0]) > 0.1  # above vs below: red changes
    assert abs(values[2][1] - values[0][1]) > 0.05  # from the side: green changes


def test_gaussians_behind_camera_or_inside_near_plane_contribute_nothing():
    sc = hand_scene([[0.0, 0.0, -5.0], [0.0, 0.0, 0.15], [0.0, 0.0, -0.5]], [2.0, 0.05, 1.0],
                    [0.9, 0.9, 0.9], [rgb_to_dc([1.0, 1.0, 1.0])] * 3)
    bg = np.array([0.2, 0.4, 0.6])
    out = hand_render(sc, front_camera(), bg)
    np.testing.assert_array_equal(np.asarray(out.alpha), 0.0)
    np.testing.assert_allclose(np.asarray(out.image), np.broadcast_to(bg, (32, 32, 3)), rtol=1e-7)


def test_background_shows_where_nothing_is():
    sc = hand_scene([at_pixel(15, 15, 5.0)], [0.02], [0.9], [rgb_to_dc([1.0, 0.0, 0.0])])
    bg = np.array([0.25, 0.5, 0.75])
    out = hand_render(sc, front_camera(), bg)
    img = np.asarray(out.image)
    np.testing.assert_allclose(img[0, 0], bg, rtol=1e-7)
    np.testing.assert_allclose(img[31, 5], bg, rtol=1e-7)
    assert float(out.alpha[0, 0]) == 0.0
    np.testing.assert_allclose(img[15, 15], 0.9 * np.array([1, 0, 0]) + 0.1 * bg, rtol=1e-5)


def test_empty_scene_renders_background():
    sc = Scene(means=np.zeros((0, 3), np.float32), log_scales=np.zeros((0, 3), np.float32),
               quats=np.zeros((0, 4), np.float32), opacity_logits=np.zeros(0, np.float32),
               sh_dc=np.zeros((0, 3), np.float32), sh_rest=np.zeros((0, 0, 3), np.float32))
    out = splat.render(sc, front_camera(), background=BG)
    np.testing.assert_allclose(np.asarray(out.image), np.broadcast_to(BG, (32, 32, 3)), rtol=1e-7)
    assert float(np.max(out.alpha)) == 0.0


def test_odd_image_size_and_principal_point():
    rng = np.random.default_rng(4)
    m = 60
    sc = Scene(means=rng.normal(size=(m, 3)).astype(np.float32) * 0.5,
               log_scales=np.full((m, 3), -2.5, np.float32),
               quats=rng.normal(size=(m, 4)).astype(np.float32),
               opacity_logits=rng.normal(size=m).astype(np.float32),
               sh_dc=rng.normal(size=(m, 3)).astype(np.float32),
               sh_rest=np.zeros((m, 0, 3), np.float32))
    R, t = look_at([0.3, -0.2, -4.0], [0, 0, 0], [0, -1, 0])
    cam = make_camera(R, t, 30.0, 34.0, 27, 19, cx=12.0, cy=10.5)
    out = splat.render(sc, cam, background=BG)
    ref, ref_alpha = reference_render(sc, cam, BG)
    assert out.image.shape == (19, 27, 3)
    assert psnr(out.image, ref) > 60 and psnr(out.alpha, ref_alpha) > 60


def test_a_canvas_renders_every_size_with_one_program(real_cases):
    """Images of any size rendered on one canvas (the size traced) are those rendered at
    their own size, bit for bit (odd sizes and off-centre principal points included), and
    the sizes share one compiled program."""
    cases, _ = real_cases
    scene = cases["sh3"][0]
    cams = [c.replace(width=w, height=h, cx=c.cx * w / c.width + 1.5, cy=c.cy * h / c.height)
            for c in cases["sh3"][2] for w, h in ((40, 24), (27, 19), (64, 64))]
    cap = splat.estimate_capacity(scene, cams)
    splat.render_with_capacity(scene, cams[0], capacity=cap, canvas=64, background=BG)
    before = splat._render_jit._cache_size()
    for cam in cams:
        got, used = splat.render_with_capacity(scene, cam, capacity=cap, canvas=64,
                                               background=BG)
        want = splat.render(scene, cam, background=BG, capacity=cap)
        assert used == cap and got.image.shape == (cam.height, cam.width, 3)
        np.testing.assert_array_equal(np.asarray(got.image), np.asarray(want.image))
        np.testing.assert_array_equal(np.asarray(got.alpha), np.asarray(want.alpha))
        assert float(np.mean(np.asarray(want.alpha))) > 0.05  # the scene is in view
    # the canvas program is the one compiled above; each own size compiled its own
    assert splat._render_jit._cache_size() - before == 3
    with pytest.raises(ValueError, match="canvas"):
        splat.render_with_capacity(scene, cams[-1], capacity=cap, canvas=32)
    assert splat.canvas_side(27, 19) == splat.canvas_side(512, 100) == 512
    assert splat.canvas_side(513, 10) == 1024


@pytest.mark.parametrize("config", [
    splat.RenderConfig(tile_size=16, chunk_size=32, chunk_batch=8),
    splat.RenderConfig(footprint="max", chunk_size=16),
], ids=["tile16", "footprint_max"])
def test_tiling_and_footprint_do_not_change_the_image(real_cases, config):
    cases, cap = real_cases
    _, padded, cams = cases["sh3"]
    default = splat.render(padded, cams[1], background=BG, capacity=cap)
    other = splat.render(padded, cams[1], background=BG, config=config)
    np.testing.assert_allclose(np.asarray(other.image), np.asarray(default.image), atol=2e-6)
    np.testing.assert_allclose(np.asarray(other.alpha), np.asarray(default.alpha), atol=2e-6)


# --------------------------------------------------------------------------- capacity

def test_capacity_overflow_is_grown_not_truncated(real_cases):
    cases, _ = real_cases
    scene, padded, cams = cases["donut"]
    cam = cams[0]
    tiny = splat.Capacity(intersections=1024, chunks=16)
    out, needed = splat._render_jit(padded, cam, jnp.asarray(BG), tiny, CONFIG)
    assert not splat.fits(needed, tiny)
    with pytest.raises(splat.CapacityError, match="intersections"):
        splat.check_capacity(needed, tiny)
    grown_out, grown = splat.render_with_capacity(padded, cam, background=BG, capacity=tiny)
    assert grown.intersections > tiny.intersections and splat.fits(needed, grown)
    ref, _ = reference_render(scene, cam, BG)
    assert psnr(grown_out.image, ref) >= 45.0
    assert psnr(out.image, ref) < 40.0  # the truncated render really was incomplete
    with pytest.raises(splat.CapacityError):
        splat.render(padded, cam, background=BG, capacity=tiny, max_retries=0)


# --------------------------------------------------------------------------- gradients

GRAD_W = 16


def smooth_scene(seed: int = 0, m: int = 12) -> Scene:
    """Large, semi-transparent Gaussians: every pixel is far inside every footprint and the
    transmittance stays far above 1e-4, so the image is smooth in every parameter."""
    rng = np.random.default_rng(seed)
    return Scene(means=(rng.normal(size=(m, 3)) * [0.3, 0.3, 0.5] + [0, 0, 4]).astype(np.float32),
                 log_scales=np.log(rng.uniform(1.5, 2.0, (m, 3))).astype(np.float32),
                 quats=rng.normal(size=(m, 4)).astype(np.float32),
                 opacity_logits=rng.uniform(-2.0, -0.5, m).astype(np.float32),
                 sh_dc=rng.normal(size=(m, 3)).astype(np.float32) * 0.5,
                 sh_rest=rng.normal(size=(m, 15, 3)).astype(np.float32) * 0.1)


def grad_cameras():
    cams = []
    for eye in ([0.0, 0.0, 0.0], [0.4, -0.2, 0.1], [-0.3, 0.3, -0.2]):
        R, t = look_at(eye, [0, 0, 4], [0, -1, 0])
        cams.append(make_camera(R, t, 20.0, 20.0, GRAD_W, GRAD_W))
    return cams


WEIGHTS = np.random.default_rng(9).uniform(0, 1, (GRAD_W, GRAD_W, 3)).astype(np.float32)


@jax.jit
@functools.partial(chex.assert_max_traces, n=1)
def appearance_loss_and_grad(sh_dc, sh_rest, logits, prepared):
    def loss(dc, rest, lg):
        out = splat.render_prepared(prepared, dc, rest, lg, background=BG)
        return jnp.sum(out.image * WEIGHTS)
    return jax.value_and_grad(loss, argnums=(0, 1, 2))(sh_dc, sh_rest, logits)


def _central_difference(f, x, index, eps):
    xp = np.array(x, np.float32, copy=True)
    xm = np.array(x, np.float32, copy=True)
    xp[index] += eps
    xm[index] -= eps
    return (float(f(xp)) - float(f(xm))) / (2 * eps)


def _check_gradients(loss, inputs, grads, *, seed, eps, rel, abs_tol, labels, samples=4):
    """Compare `grads` of `loss(*inputs)` with central differences at random entries."""
    rng = np.random.default_rng(seed)
    for which in range(3):
        for _ in range(samples):
            index = tuple(rng.integers(0, s) for s in inputs[which].shape)

            def f(x, which=which):
                a = list(inputs)
                a[which] = x
                return loss(*a)

            fd = _central_difference(f, inputs[which], index, eps)
            got = float(np.asarray(grads[which])[index])
            assert got == pytest.approx(fd, rel=rel, abs=abs_tol), (labels[which], index)


@pytest.fixture(scope="module")
def prepared_rig():
    scene = smooth_scene()
    preps, cap = splat.prepare_cameras(scene, grad_cameras())
    assert all(p.bins.gids.shape == (cap.chunks, 64) for p in preps)
    return scene, preps


def test_appearance_gradients_match_finite_differences(prepared_rig):
    scene, preps = prepared_rig
    prep = preps[0]
    args = [np.asarray(scene.sh_dc), np.asarray(scene.sh_rest), np.asarray(scene.opacity_logits)]
    _, grads = appearance_loss_and_grad(*args, prep)
    # the prepared render equals the plain one
    full = splat.render(scene, prep.camera, background=BG)
    ref, _ = reference_render(scene, prep.camera, BG)
    assert psnr(full.image, ref) > 60
    np.testing.assert_allclose(np.asarray(splat.render_prepared(prep, *args, background=BG).image),
                               np.asarray(full.image), atol=1e-6)
    assert float(np.min(np.asarray(full.alpha))) > 0.5 and float(np.max(full.alpha)) < 0.999
    _check_gradients(lambda *a: appearance_loss_and_grad(*a, prep)[0], args, grads, seed=1,
                     eps=1e-2, rel=2e-2, abs_tol=5e-3, labels=range(3))


def test_prepared_bins_stay_exact_when_opacity_grows(prepared_rig, real_cases):
    cases, cap = real_cases
    _, padded, cams = cases["biker"]
    prep = splat.prepare(padded, cams[0])  # footprint "max"
    logits = np.asarray(padded.opacity_logits) + 3.0  # every opacity grows
    grown = padded.replace(opacity_logits=logits)
    want = splat.render(grown, cams[0], background=BG, capacity=None)
    got = splat.render_prepared(prep, padded.sh_dc, padded.sh_rest, logits, background=BG)
    np.testing.assert_allclose(np.asarray(got.image), np.asarray(want.image), atol=2e-6)


def test_training_step_does_not_recompile(prepared_rig):
    scene, preps = prepared_rig
    args = [np.asarray(scene.sh_dc), np.asarray(scene.sh_rest), np.asarray(scene.opacity_logits)]
    losses = []
    for step in range(2):
        for prep in preps:  # three cameras, one compiled step (assert_max_traces n=1)
            loss, _ = appearance_loss_and_grad(*args, prep)
            losses.append(float(loss))
        args[0] = args[0] + 0.01
    assert len(set(losses)) == len(losses)


def test_geometry_gradients_match_finite_differences():
    scene = smooth_scene(seed=3, m=8)
    cam = grad_cameras()[1]
    cap = splat.estimate_capacity(scene, cam)
    fields = ("means", "log_scales", "quats", "opacity_logits", "sh_dc")

    @jax.jit
    def loss_and_grad(*leaves):
        def loss(*lv):
            sc = scene.replace(**dict(zip(fields, lv)))
            out, _ = splat.render_jit(sc, cam, jnp.asarray(BG), cap, CONFIG)
            return jnp.sum(out.image * WEIGHTS)
        return jax.value_and_grad(loss, argnums=tuple(range(len(fields))))(*leaves)

    leaves = [np.asarray(getattr(scene, f)) for f in fields]
    _, grads = loss_and_grad(*leaves)
    _check_gradients(lambda *lv: loss_and_grad(*lv)[0], leaves, grads, seed=2, eps=3e-3,
                     rel=3e-2, abs_tol=1e-2, labels=fields)


def test_screen_render_gradient_radius_and_visibility():
    # render_screen_jit: the image of render_jit, d loss / d uv_shift against central
    # differences in pixels, radii against NumPy eigenvalues of the inverse conic
    scene = smooth_scene(seed=4, m=8)
    means = np.asarray(scene.means).copy()
    means[0] = [40.0, 0.0, 4.0]  # ~200 px right of a 16 px image: touches no tile
    scene = scene.replace(means=means)
    cam = grad_cameras()[0]
    cap = splat.estimate_capacity(scene, cam)

    @jax.jit
    def loss_and_grad(shift):
        def loss(s):
            out = splat.render_screen_jit(scene, cam, jnp.asarray(BG), s, cap, CONFIG)
            return jnp.sum(out.output.image * WEIGHTS), out
        return jax.value_and_grad(loss, has_aux=True)(shift)

    zero = np.zeros((scene.count, 2), np.float32)
    (_, out), g_uv = loss_and_grad(zero)
    plain, _ = splat.render_jit(scene, cam, jnp.asarray(BG), cap, CONFIG)
    np.testing.assert_allclose(np.asarray(out.output.image), np.asarray(plain.image), atol=1e-6)
    for index in [(1, 0), (3, 1), (6, 0), (7, 1)]:
        fd = _central_difference(lambda x: loss_and_grad(x)[0][0], zero, index, 0.05)
        assert float(g_uv[index]) == pytest.approx(fd, rel=2e-2, abs=1e-3), index
    assert float(np.abs(np.asarray(g_uv[0])).max()) == 0.0
    visible = np.asarray(out.visible)
    assert visible.tolist() == [False] + [True] * 7
    conic = np.asarray(splat.project(scene, cam, CONFIG).conic, np.float64)
    want = [3.0 * np.sqrt(np.linalg.eigvalsh(np.linalg.inv([[a, b], [b, c]])).max())
            for a, b, c in conic[1:]]
    np.testing.assert_allclose(np.asarray(out.radius)[1:], want, rtol=1e-4)
    assert float(out.radius[0]) == 0.0


# --------------------------------------------------------------------------- vmap and depth

def test_vmap_over_stacked_cameras_and_depth():
    scene = smooth_scene(seed=5)
    cams = grad_cameras()[:2]
    cfg = splat.RenderConfig(return_depth=True)
    cap = splat.estimate_capacity(scene, cams, cfg)
    batched = jax.jit(jax.vmap(lambda c: splat.render_jit(scene, c, jnp.zeros(3), cap, cfg),
                               in_axes=0))
    outs, needed = batched(stack_cameras(cams))
    assert outs.image.shape == (2, GRAD_W, GRAD_W, 3) and needed.shape == (2, 2)
    for i, cam in enumerate(cams):
        single = splat.render(scene, cam, config=cfg, capacity=cap)
        np.testing.assert_allclose(np.asarray(outs.image[i]), np.asarray(single.image), atol=1e-6)
        depth = np.asarray(single.depth) / np.asarray(single.alpha)
        p = np.asarray(scene.means) @ np.asarray(cam.R).T + np.asarray(cam.t)
        assert p[:, 2].min() - 0.5 < depth.min() and depth.max() < p[:, 2].max() + 0.5


def test_analytic_backward_matches_autodiff_on_real_scene():
    """The hand-written backward pass against JAX autodiff of the forward scan, on a real
    scene where skips, caps and the transmittance stop all occur."""
    scene = subsample(load_ply_scene(BIKER), 3000, seed=7)
    cam = orbit_cameras(scene, 1, 24, 24, seed=3)[0]
    weights = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (24, 24, 3)), jnp.float32)
    grads = {}
    for backward in ("analytic", "autodiff"):
        cfg = splat.RenderConfig(backward=backward)
        cap = splat.estimate_capacity(scene, cam, cfg)

        def loss(sc, cfg=cfg, cap=cap):
            out, _ = splat.render_jit(sc, cam, jnp.asarray(BG), cap, cfg)
            return jnp.sum(out.image * weights) + 3.0 * jnp.sum(out.alpha * weights[..., 0])

        grads[backward] = jax.jit(jax.grad(loss))(jax.tree_util.tree_map(jnp.asarray, scene))
    for field in ("means", "log_scales", "quats", "opacity_logits", "sh_dc"):
        a = np.asarray(getattr(grads["analytic"], field))
        b = np.asarray(getattr(grads["autodiff"], field))
        assert np.linalg.norm(b) > 0
        assert np.linalg.norm(a - b) <= 1e-4 * np.linalg.norm(b), field


# --------------------------------------------------------------------------- contributions

CONTRIB_N, CONTRIB_W = 200, 32


@pytest.mark.parametrize("name,path", [("biker", BIKER), ("donut", DONUT), ("sh3", SH3)])
def test_contributions_match_brute_force_reference(name, path):
    scene = subsample(load_ply_scene(path), CONTRIB_N, seed=3)
    cams = list(orbit_cameras(scene, 2, CONTRIB_W, CONTRIB_W, seed=4))
    ref = sum(reference_contributions(scene, cam) for cam in cams)
    got, images = splat.contributions(scene, cams, return_images=True)
    got = np.asarray(got)
    assert got.shape == (CONTRIB_N,) and got.dtype == np.float32
    # the pass's images are the renderer's, on a black background (SH-3: view dependent)
    for cam, image in zip(cams, images):
        want, _ = reference_render(scene, cam, np.zeros(3))
        assert image.shape == (CONTRIB_W, CONTRIB_W, 3) and float(np.mean(want)) > 0.01
        np.testing.assert_allclose(np.asarray(image), want, atol=2e-4)
    np.testing.assert_array_equal(np.asarray(splat.contributions(scene, cams)), got)
    assert np.count_nonzero(ref) > CONTRIB_N // 2  # most of the subset is seen
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=2e-5)
    # Summed over the Gaussians: each pixel's accumulated opacity 1 - T.
    alpha = sum(np.asarray(splat.render(scene, cam).alpha, np.float64).sum() for cam in cams)
    assert float(got.sum()) == pytest.approx(alpha, rel=1e-4)


def test_contributions_grow_a_too_small_capacity():
    scene = subsample(load_ply_scene(BIKER), CONTRIB_N, seed=3)
    cams = list(orbit_cameras(scene, 2, CONTRIB_W, CONTRIB_W, seed=4))
    tiny = splat.Capacity(intersections=64, chunks=CONFIG.chunk_batch)
    assert not splat.fits(np.asarray(needed_at_own_size(scene, cams[0], CONFIG)), tiny)
    np.testing.assert_array_equal(np.asarray(splat.contributions(scene, cams, capacity=tiny)),
                                  np.asarray(splat.contributions(scene, cams)))


@pytest.mark.parametrize("case", ["unseen", "occluded"])
def test_contributions_are_exactly_zero_where_nothing_is_composited(case):
    white = rgb_to_dc([1.0, 1.0, 1.0])
    if case == "unseen":
        # in view; behind the camera; far outside the view; opacity below 1/255
        sc = hand_scene([at_pixel(15, 15, 5.0), [0.0, 0.0, -5.0], [100.0, 0.0, 5.0],
                         at_pixel(10, 10, 5.0)], [0.1, 2.0, 0.1, 0.5],
                        [0.9, 0.9, 0.9, 0.003], [white] * 4)
        zero = [1, 2, 3]
    else:
        # two wide flat layers (256 px std: alpha 0.99, then >= 0.896 on every pixel) leave
        # T <= 1.04e-3; the third (alpha >= 0.946) would take T below 1e-4, so every pixel
        # stops there: it and the small Gaussian behind it are never composited.
        sc = hand_scene([[0.0, 0.0, 5.0], [0.0, 0.0, 6.0], [0.0, 0.0, 7.0],
                         at_pixel(15, 15, 8.0)], [40.0, 48.0, 56.0, 0.1],
                        [0.9999, 0.9, 0.95, 0.9], [white] * 4)
        zero = [2, 3]
    cam = front_camera()
    got = np.asarray(splat.contributions(sc, cam, capacity=HAND_CAP))
    ref = reference_contributions(sc, cam)
    np.testing.assert_array_equal(got[zero], 0.0)
    np.testing.assert_array_equal(ref[zero], 0.0)  # the reference agrees on the setup
    live = [i for i in range(HAND_N) if i not in zero]
    assert np.all(got[live] > 0.1)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)
