"""Error-driven block quotas (ghap_jax.allocation) and the fit opacity rule: hand-computed
cases, quadrature and a closed-form field error in NumPy."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ghap_jax as gj
from ghap_jax.allocation import error_driven_quotas, probe_quotas
from ghap_jax.appearance import overlap_ratios


def test_steep_block_gets_the_components():
    # block A: error 9 at 1, 1 at 5, 0 at 10 -> decreases of 2/component then 0.2;
    # block B: 1 at 1, 0.5 at 5, 0 at 10 -> 0.125 then 0.1. Six to share beyond the minimum:
    # A takes its first 4 (slope 2), then 2 of the next segment (0.2 > 0.125): A 7, B 1
    q = error_driven_quotas([10, 10], [[1, 5], [1, 5]], [[9.0, 1.0], [1.0, 0.5]], 8)
    np.testing.assert_array_equal(q, [7, 1])
    # with 14 to keep: A 5 + 5 (its whole second segment at 0.2), then B's 0.125 segment: 4
    q = error_driven_quotas([10, 10], [[1, 5], [1, 5]], [[9.0, 1.0], [1.0, 0.5]], 14)
    np.testing.assert_array_equal(q, [10, 4])


def test_non_convex_curve_uses_its_lower_envelope():
    # (1, 10), (2, 9.9), (3, 0): the envelope skips k = 2 (decrease 5 per component on
    # [1, 3]); the other block falls 1 per component, so the first block is filled first
    q = error_driven_quotas([3, 4], [[1, 2], [1, 2]], [[10.0, 9.9], [3.0, 2.0]], 5)
    np.testing.assert_array_equal(q, [3, 2])


def test_equal_blocks_split_evenly_ties_to_lower_index():
    q = error_driven_quotas([6, 6, 6], [[1, 3]] * 3, [[4.0, 1.0]] * 3, 8)
    # minimum 1 each, 5 left; every block's first segment falls 1.5 per component (2 of
    # them): blocks 0 and 1 fill theirs (ties go to the lower index), block 2 gets the last
    np.testing.assert_array_equal(q, [3, 3, 2])
    assert q.sum() == 8


def test_bounds_minimum_and_errors():
    q = error_driven_quotas([1, 5], [[1, 1], [2, 4]], [[0.0, 0.0], [3.0, 1.0]], 3, min_quota=1)
    np.testing.assert_array_equal(q, [1, 2])  # the 1-Gaussian block stays whole
    q = error_driven_quotas([4, 4], [[1, 2], [1, 2]], [[1.0, 0.5], [2.0, 1.0]], 8)
    np.testing.assert_array_equal(q, [4, 4])  # everything kept
    with pytest.raises(ValueError, match="outside"):
        error_driven_quotas([4, 4], [[1, 2]] * 2, [[1.0, 0.5]] * 2, 9)
    with pytest.raises(ValueError, match="outside"):
        error_driven_quotas([4, 4], [[1, 2]] * 2, [[1.0, 0.5]] * 2, 1)
    with pytest.raises(ValueError, match="must both be"):
        error_driven_quotas([4, 4], [[1, 2]], [[1.0, 0.5]], 4)


def test_caps_stop_a_block_at_its_largest_probed_size():
    # as in the first case, but block A may keep at most 5: it takes its 4 at slope 2, then
    # the remaining 2 go to B's 0.125 segment
    q = error_driven_quotas([10, 10], [[1, 5], [1, 5]], [[9.0, 1.0], [1.0, 0.5]], 8,
                            max_quotas=[5, 10])
    np.testing.assert_array_equal(q, [5, 3])
    with pytest.raises(ValueError, match="outside"):  # caps below the count
        error_driven_quotas([10, 10], [[1, 5]] * 2, [[9.0, 1.0]] * 2, 12, max_quotas=[5, 5])


def test_probe_sizes_are_clipped_multiples_of_the_proportional_quota():
    # q = 2, 0, 10 in blocks of 10, 3, 20: round(f q) for f = 0.5, 1, 2, 4, within [1, n]
    k = probe_quotas([2, 0, 10], [10, 3, 20])
    np.testing.assert_array_equal(k, [[1, 1, 5], [2, 1, 10], [4, 1, 20], [8, 1, 20]])


def test_overlap_ratio_hand_computed_and_by_quadrature():
    # isotropic a^2 I against b^2 I at distance |d|: 2^1.5 a^3 (a^2 + b^2)^-1.5
    # exp(-|d|^2 / (2 (a^2 + b^2))); equal Gaussians give 1
    iso = lambda v: np.array([v, v, v, 0.0, 0.0, 0.0], np.float32)  # noqa: E731
    means = np.array([[0.0, 0, 0], [1.0, 0, 0]], np.float32)
    got = overlap_ratios(means, np.stack([iso(1.0), iso(1.0)]), np.zeros((2, 3), np.float32),
                         np.stack([iso(1.0), iso(4.0)]))
    np.testing.assert_allclose(got, [1.0, 2 ** 1.5 * 5 ** -1.5 * np.exp(-0.1)], rtol=1e-5)
    # an anisotropic pair against the ratio of grid sums of the kernels' products
    s_i = np.array([[0.3, 0.1, 0.0], [0.1, 0.5, 0.05], [0.0, 0.05, 0.2]])
    s_m = np.array([[0.9, -0.2, 0.1], [-0.2, 0.7, 0.0], [0.1, 0.0, 0.6]])
    mu_i = np.array([0.3, -0.2, 0.1])
    axis = np.linspace(-4, 4, 49)  # spacing 1/6, under half the products' smallest sigma
    x = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)

    def kernel(mu, cov):
        d = x - mu
        return np.exp(-0.5 * np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d))

    g_m = kernel(np.zeros(3), s_m)
    expected = np.sum(kernel(mu_i, s_i) * g_m) / np.sum(g_m * g_m)
    six = lambda c: np.array([c[0, 0], c[1, 1], c[2, 2], c[0, 1], c[0, 2], c[1, 2]],  # noqa
                             np.float32)
    got = overlap_ratios(mu_i[None].astype(np.float32), six(s_i)[None],
                         np.zeros((1, 3), np.float32), six(s_m)[None])
    np.testing.assert_allclose(got, [expected], rtol=1e-3)


def _scene(means, sigmas, alphas):
    n = len(means)
    return gj.Scene(means=np.asarray(means, np.float32),
                    log_scales=np.log(np.repeat(np.asarray(sigmas, np.float32)[:, None], 3, 1)),
                    quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                    opacity_logits=np.log(np.asarray(alphas) / (1 - np.asarray(alphas))
                                          ).astype(np.float32),
                    sh_dc=np.zeros((n, 3), np.float32), sh_rest=np.zeros((n, 0, 3), np.float32))


def test_fit_opacity_hand_computed():
    # two unit Gaussians at x = -1, +1, alpha 0.2, merged into one: mean 0, covariance
    # diag(2, 1, 1) (moment matching); each member's ratio 2^1.5 |I + S_m|^-.5 exp(-(1/3)/2)
    # = 2^1.5 / sqrt(12) exp(-1/6), so alpha = 0.4 x that = 0.276 (below the union, 0.36)
    scene = _scene([[-1.0, 0, 0], [1.0, 0, 0]], [1.0, 1.0], [0.2, 0.2])
    out, _ = gj.reduce(scene, count=1, config=gj.ReduceConfig(opacity="fit", opacity_choice=()))
    expected = 0.4 * 2 ** 1.5 / np.sqrt(12.0) * np.exp(-1 / 6)
    np.testing.assert_allclose(np.asarray(gj.opacities(out)), [expected], rtol=1e-4)
    # stacked: the fit (0.4) is capped at the union, 1 - 0.8^2 = 0.36
    stacked = _scene([[0.0, 0, 0], [0.0, 0, 0]], [1.0, 1.0], [0.2, 0.2])
    out, _ = gj.reduce(stacked, count=1, config=gj.ReduceConfig(opacity="fit", opacity_choice=()))
    np.testing.assert_allclose(np.asarray(gj.opacities(out)), [0.36], rtol=1e-4)


def _field_l2(a: gj.Scene, b: gj.Scene) -> float:
    """|sum_i alpha_i G_i - sum_k beta_k H_k|^2 over R^3 in closed form (NumPy, float64):
    the kernels' pairwise products (2 pi)^1.5 |S|^.5 |S'|^.5 |S + S'|^-.5 exp(-d^T (S +
    S')^-1 d / 2)."""
    def parts(s):
        cov = np.asarray(gj.covariances(s), np.float64)
        return (np.asarray(s.means, np.float64), cov,
                np.asarray(gj.opacities(s), np.float64))

    def gram(p, q):
        (m1, c1, a1), (m2, c2, a2) = p, q
        both = c1[:, None] + c2[None]
        d = m1[:, None] - m2[None]
        maha = np.einsum("ijk,ijkl,ijl->ij", d, np.linalg.inv(both), d)
        k = ((2 * np.pi) ** 1.5 * np.sqrt(np.linalg.det(c1)[:, None] * np.linalg.det(c2)[None]
                                          / np.linalg.det(both)) * np.exp(-0.5 * maha))
        return a1 @ k @ a2

    pa, pb = parts(a), parts(b)
    return gram(pa, pa) - 2 * gram(pa, pb) + gram(pb, pb)


def test_error_allocation_beats_size_proportional_on_large_soft_gaussians():
    # block 0: 32 small opaque Gaussians packed in a ball; block 1: 32 large soft ones on a
    # grid. Proportional quotas merge both 4:1; the error-driven ones spend the count on
    # the large ones, whose merging changes far more of the rendered field.
    rng = np.random.default_rng(0)
    small = rng.normal(size=(32, 3)) * 0.15 + [-8.0, 0, 0]
    grid = np.stack(np.meshgrid(*[np.arange(4.0)] * 2, np.arange(2.0), indexing="ij"),
                    -1).reshape(-1, 3) * 1.2 + [5.0, 0, 0]
    scene = _scene(np.concatenate([small, grid]), [0.05] * 32 + [0.6] * 32,
                   [0.8] * 32 + [0.3] * 32)
    config = gj.ReduceConfig(partition=gj.PartitionConfig(block_size=32), prune=0.0)
    by_size, _ = gj.reduce(scene, count=16, config=config)
    by_error, _ = gj.reduce(scene, count=16,
                            config=dataclasses.replace(config, allocation="error"))
    big = lambda s: int(np.sum(np.asarray(s.means)[:, 0] > 0))  # noqa: E731
    assert big(by_size) == 8 and big(by_error) > 8
    # (measured: 1.03 against 1.40; equal quotas cannot pass this)
    assert _field_l2(scene, by_error) < 0.85 * _field_l2(scene, by_size)
