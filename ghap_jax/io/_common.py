"""What every scene format shares: the error type, validation and atomic writes."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np

from ghap_jax.scene import OPACITY_LOGIT_LIMIT


class SceneFormatError(ValueError):
    """A scene file is missing, unreadable or holds invalid data (message names the file)."""


def fail(path: Path, problem: str) -> SceneFormatError:
    """The error for `problem` in the file `path`, on one line."""
    return SceneFormatError(f"{path}: {problem}")


def check_finite(path: Path, **arrays: np.ndarray) -> None:
    """Raise naming the first attribute with NaN or infinite entries (per-Gaussian rows)."""
    for label, arr in arrays.items():
        bad = ~np.isfinite(arr).reshape(len(arr), -1).all(axis=1)
        if bad.any():
            raise fail(path, f"{int(bad.sum())} Gaussians with NaN or infinite {label} "
                             f"(first at index {int(np.argmax(bad))})")


def logit_from_alpha(alpha: np.ndarray) -> np.ndarray:
    """float32 opacity logits of alphas in [0, 1]; 0 and 1 map to the clamped limit."""
    alpha = np.asarray(alpha, np.float64)
    with np.errstate(divide="ignore"):
        logit = np.log(alpha) - np.log1p(-alpha)
    return np.clip(logit, -OPACITY_LOGIT_LIMIT, OPACITY_LOGIT_LIMIT).astype(np.float32)


def alpha_from_logit(logit: np.ndarray) -> np.ndarray:
    """Alphas in [0, 1] of opacity logits (float64)."""
    return 1.0 / (1.0 + np.exp(-np.asarray(logit, np.float64)))


def check_count(path: Path, count: int, bytes_each: int, available: int) -> None:
    """Refuse a header whose Gaussian count needs more bytes than the file holds."""
    if count == 0:
        raise fail(path, "the scene has no Gaussians")
    if count * bytes_each > available:
        raise fail(path, f"header says {count:,} Gaussians ({count * bytes_each:,} bytes) but "
                         f"only {available:,} bytes of data follow (truncated or lying header)")


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent or ".")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
