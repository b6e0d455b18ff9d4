"""SSIM benchmark: the value and the gradient of the refinement's 1 - SSIM, per image size.

Times the library's filter (`metrics._filter`, blocked matrix products) against the
`lax.conv_general_dilated` form it replaced (restated here as the baseline), on random
images; compile time separately, the median of 9 runs after it, one process.

Usage:
  python benchmarks/bench_ssim.py            # writes its section of RESULTS.md
  taskset -c 0 python benchmarks/bench_ssim.py --print   # one core, table on stdout only
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _results import machine, write_section  # noqa: E402
from ghap_jax import metrics  # noqa: E402

SIZES = ((64, 64), (128, 128), (256, 256), (768, 1024))


def conv_filter(x: jax.Array, window: np.ndarray) -> jax.Array:
    """The baseline: separable "same" convolution with one input channel per plane."""
    k = window.shape[0]
    planes = x[:, None]
    dn = ("NCHW", "OIHW", "NCHW")
    out = jax.lax.conv_general_dilated(planes, jnp.asarray(window).reshape(1, 1, k, 1), (1, 1),
                                       [(k // 2, k // 2), (0, 0)], dimension_numbers=dn)
    out = jax.lax.conv_general_dilated(out, jnp.asarray(window).reshape(1, 1, 1, k), (1, 1),
                                       [(0, 0), (k // 2, k // 2)], dimension_numbers=dn)
    return out[:, 0]


def ssim_with(filt):
    """1 - SSIM of two images with `filt` as the Gaussian filter (metrics' formula)."""
    def loss(a, b):
        original = metrics._filter
        metrics._filter = filt  # only while tracing: the jitted program keeps `filt`
        try:
            return 1.0 - metrics.ssim(a, b)
        finally:
            metrics._filter = original
    return loss


def timed(fn, *args) -> tuple[float, float]:
    """(compile + first run s, median of 9 later runs ms)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(9):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return first, 1000 * float(np.median(runs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--print", action="store_true", help="print only, do not write")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = ["| image | conv value ms | blocked value ms | conv gradient ms | blocked gradient "
            "ms | blocked compile s | max abs difference |", "|---|---|---|---|---|---|---|"]
    for h, w in SIZES:
        a = jnp.asarray(rng.random((h, w, 3), np.float32))
        b = jnp.asarray(np.clip(np.asarray(a) * 0.8 + 0.1, 0, 1))
        cells, values = [], []
        for kind in ("value", "grad"):
            for filt in (conv_filter, metrics._filter):
                f = ssim_with(filt)
                fn = jax.jit(f if kind == "value" else jax.grad(f))
                compile_s, ms = timed(fn, a, b)
                cells.append((compile_s, ms))
                if kind == "value":
                    values.append(float(fn(a, b)))
        rows.append(f"| {w}x{h} | {cells[0][1]:.2f} | {cells[1][1]:.2f} | {cells[2][1]:.2f} | "
                    f"{cells[3][1]:.2f} | {cells[3][0]:.2f} | {abs(values[0] - values[1]):.1e} |")
    text = "\n".join([f"Machine: {machine()}.", "", *rows])
    print(text)
    if not args.print:
        write_section("bench_ssim", text)


if __name__ == "__main__":
    main()
