"""ghap_jax: compact trained 3D Gaussian Splatting scenes with GHAP, in JAX."""

from ghap_jax.scene import (
    Scene,
    covariances,
    covariances_from,
    opacities,
    quat_to_rotmat,
    rotmat_to_quat,
    scale_rotation_from_covariances,
    take,
)

__all__ = [
    "Scene",
    "covariances",
    "covariances_from",
    "opacities",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "scale_rotation_from_covariances",
    "take",
]
