"""Adaptive density control on hand-built cases (which Gaussians, the children's values)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ghap_jax import density
from ghap_jax.density import DensityConfig, DensityStats

EXTENT = 10.0  # percent_dense 0.01 -> clone below scale 0.1; max_world_size 0.1 -> prune > 1
N = 10


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """NumPy restatement of a (w, x, y, z) quaternion's rotation matrix."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _case():
    """Slots 0-5 alive, 6-9 free.

    0: small, high gradient -> clone     1: large, high gradient -> split
    2: opacity 0.003 -> pruned            3: scale 2 > 0.1 x extent -> pruned
    4: screen radius 25 px -> pruned only with prune_screen
    5: gradient just below the threshold -> untouched
    """
    rng = np.random.default_rng(0)
    log_scales = np.log(np.array([[0.05, 0.02, 0.08], [0.5, 0.3, 0.2], [0.05] * 3, [2.0, .1, .1],
                                  [0.05] * 3, [0.05] * 3] + [[0.01] * 3] * 4))
    logit = lambda p: math.log(p / (1 - p))  # noqa: E731
    params = {
        "means": rng.normal(size=(N, 3)), "log_scales": log_scales,
        "quats": rng.normal(size=(N, 4)),
        "opacity_logits": np.array([logit(0.5), logit(0.7), logit(0.003)] + [logit(0.5)] * 7),
        "sh_dc": rng.normal(size=(N, 3)), "sh_rest": rng.normal(size=(N, 3, 3)),
    }
    params = {k: jnp.asarray(v, jnp.float32) for k, v in params.items()}
    active = jnp.asarray(np.arange(N) < 6)
    views = np.array([4, 2, 1, 1, 1, 5, 0, 0, 0, 0], np.float32)
    avg = np.array([3e-4, 5e-4, 0, 0, 0, 1.9e-4, 0, 0, 0, 0], np.float32)
    radius = np.array([3, 3, 0, 0, 25, 19, 0, 0, 0, 0], np.float32)
    stats = DensityStats(jnp.asarray(avg * views), jnp.asarray(views), jnp.asarray(radius))
    return params, active, stats


def _run(prune_screen=False, config=DensityConfig(), key=jax.random.PRNGKey(3)):
    params, active, stats = _case()
    out = density.densify_and_prune(params, active, stats, key, EXTENT, config,
                                    prune_screen=prune_screen)
    return params, out


def test_clone_split_prune_follow_the_rules():
    params, out = _run()
    p = {k: np.asarray(v) for k, v in params.items()}
    o = {k: np.asarray(v) for k, v in out.params.items()}
    # alive: 0 (clone original), 1 (split child A), 4, 5, and slots 6 (clone), 7 (child B)
    np.testing.assert_array_equal(np.asarray(out.active),
                                  [1, 1, 0, 0, 1, 1, 1, 1, 0, 0])
    assert (int(out.cloned), int(out.split), int(out.pruned)) == (1, 1, 2)
    np.testing.assert_array_equal(np.asarray(out.fresh), [0, 1, 0, 0, 0, 0, 1, 1, 0, 0])
    for k in p:  # the clone is an exact copy; the untouched ones are unchanged
        np.testing.assert_array_equal(o[k][6], p[k][0])
        np.testing.assert_array_equal(o[k][0], p[k][0])
        np.testing.assert_array_equal(o[k][5], p[k][5])
    for slot in (1, 7):  # split children: scales / 1.6, everything but the mean copied
        np.testing.assert_allclose(np.exp(o["log_scales"][slot]),
                                   np.exp(p["log_scales"][1]) / 1.6, rtol=1e-5)
        for k in ("quats", "opacity_logits", "sh_dc", "sh_rest"):
            np.testing.assert_array_equal(o[k][slot], p[k][1])
    assert not np.allclose(o["means"][1], o["means"][7])


def test_screen_radius_prunes_only_when_asked():
    _, out = _run(prune_screen=True)
    assert not bool(out.active[4]) and int(out.pruned) == 3


def test_cap_serves_the_highest_gradient_first():
    # 6 alive, cap 7: one free slot; slot 1 (gradient 5e-4) beats slot 0 (3e-4)
    _, out = _run(config=DensityConfig(max_count=7))
    assert (int(out.cloned), int(out.split)) == (0, 1)
    np.testing.assert_array_equal(np.asarray(out.active), [1, 1, 0, 0, 1, 1, 1, 0, 0, 0])


def test_split_children_are_drawn_from_the_parent():
    """Offsets of many children, in the parent's local frame, have covariance diag(s^2)."""
    n = 4000
    scale = np.array([0.5, 0.2, 0.1])
    q = np.array([0.8, 0.2, -0.4, 0.3])
    mean = np.array([1.0, -2.0, 3.0])
    params = {"means": np.tile(mean, (2 * n, 1)), "log_scales": np.tile(np.log(scale), (2 * n, 1)),
              "quats": np.tile(q, (2 * n, 1)), "opacity_logits": np.zeros(2 * n),
              "sh_dc": np.zeros((2 * n, 3)), "sh_rest": np.zeros((2 * n, 0, 3))}
    params = {k: jnp.asarray(v, jnp.float32) for k, v in params.items()}
    active = jnp.asarray(np.arange(2 * n) < n)
    stats = DensityStats(jnp.ones(2 * n), jnp.ones(2 * n), jnp.zeros(2 * n))
    out = density.densify_and_prune(params, active, stats, jax.random.PRNGKey(0), 20.0,
                                    DensityConfig())
    assert int(out.split) == n and bool(jnp.all(out.active))
    local = (np.asarray(out.params["means"], np.float64) - mean) @ _quat_matrix(q)
    cov = np.cov(local.T)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), scale, rtol=0.05)
    assert np.all(np.abs(cov - np.diag(np.diag(cov))) < 0.05 * np.outer(scale, scale).max())
    np.testing.assert_allclose(local.mean(0), 0.0, atol=4 * scale.max() / math.sqrt(2 * n))


def test_accumulate_and_average():
    stats = density.empty_stats(3)
    stats = density.accumulate(stats, jnp.asarray([1.0, 2.0, 3.0]),
                               jnp.asarray([True, False, True]), jnp.asarray([0.1, 0.9, 0.2]))
    stats = density.accumulate(stats, jnp.asarray([3.0, 2.0, 5.0]),
                               jnp.asarray([True, False, False]), jnp.asarray([0.05, 0.9, 0.7]))
    np.testing.assert_allclose(np.asarray(density.average_gradient(stats)), [2.0, 0.0, 3.0])
    np.testing.assert_allclose(np.asarray(stats.max_radius), [0.1, 0.0, 0.2])


def test_reset_opacity_caps_at_one_percent():
    logits = jnp.asarray([-10.0, 0.0, 5.0])
    out = np.asarray(jax.nn.sigmoid(density.reset_opacity(logits, DensityConfig())))
    np.testing.assert_allclose(out, [1 / (1 + math.exp(10)), 0.01, 0.01], rtol=1e-5)
