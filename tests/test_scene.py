"""Scene model: activations and covariance <-> scale/rotation, against SciPy and by hand."""

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ghap_jax import scene as S


def _random(n=500, seed=0):
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n, 4)).astype(np.float32) * rng.uniform(0.5, 2, (n, 1))
    log_scales = rng.uniform(-6, 0, size=(n, 3)).astype(np.float32)
    return log_scales, quats.astype(np.float32)


def test_quat_to_rotmat_matches_scipy():
    _, q = _random()
    ours = np.asarray(S.quat_to_rotmat(q))
    theirs = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # SciPy is (x, y, z, w)
    np.testing.assert_allclose(ours, theirs, atol=2e-6)


def test_rotmat_to_quat_inverts():
    _, q = _random()
    mats = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix().astype(np.float32)
    back = np.asarray(S.rotmat_to_quat(mats))
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    unit *= np.sign(unit[:, :1])
    np.testing.assert_allclose(back, unit, atol=3e-6)
    assert np.all(back[:, 0] >= 0)


def test_covariance_by_hand():
    # 90 degrees about z swaps the x and y variances.
    q = np.array([[np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]], np.float32)
    cov = np.asarray(S.covariances_from(np.log([[1.0, 2.0, 3.0]]).astype(np.float32), q))[0]
    np.testing.assert_allclose(cov, np.diag([4.0, 1.0, 9.0]), atol=1e-5)


def test_scale_rotation_round_trip():
    log_scales, q = _random()
    cov = S.covariances_from(log_scales, q)
    ls2, q2 = S.scale_rotation_from_covariances(cov)
    back = np.asarray(S.covariances_from(ls2, q2))
    scale = np.abs(np.asarray(cov)).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(back / scale, np.asarray(cov) / scale, atol=2e-6)
    np.testing.assert_allclose(np.linalg.det(np.asarray(S.quat_to_rotmat(q2))), 1.0, atol=1e-5)


@pytest.mark.parametrize("floor", [1e-6, 1e-2])
def test_eigenvalue_floor(floor):
    flat = np.diag([1.0, 1e-3, 0.0]).astype(np.float32)[None]
    log_scales, _ = S.scale_rotation_from_covariances(flat, min_variance=floor)
    var = np.sort(np.exp(2 * np.asarray(log_scales[0])))
    np.testing.assert_allclose(var, np.sort([1.0, max(1e-3, floor), floor]), rtol=1e-4)


def test_scene_is_a_pytree_with_static_degree(sh3):
    leaves = jax.tree_util.tree_leaves(sh3)
    assert len(leaves) == 6 + len(sh3.extras)
    assert sh3.sh_degree == 3 and sh3.sh_rest.shape[1:] == (15, 3)
    moved = jax.jit(lambda s: s.replace(means=s.means + 1.0))(sh3)
    np.testing.assert_array_equal(np.asarray(moved.means), sh3.means + 1.0)
    sub = S.take(sh3, np.array([3, 1]))
    np.testing.assert_array_equal(np.asarray(sub.extras["nx"]), sh3.extras["nx"][[3, 1]])


def test_opacities_are_sigmoid(donut):
    np.testing.assert_allclose(np.asarray(S.opacities(donut)),
                               1 / (1 + np.exp(-donut.opacity_logits.astype(np.float64))),
                               rtol=1e-6)
