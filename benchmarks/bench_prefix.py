"""Prefix-sum benchmark: `prefix.prefix_sum` and `segment_of_slot` against `jnp.cumsum` and
`jnp.repeat`, which the renderer's binning and the KD-tree used before.

Compile time (the median of 3 compiles, JAX's caches cleared before each) separately from
run time (the median of 9 runs), int32 inputs of the sizes a binning meets (a scene's
Gaussians, a view's intersections); results are checked equal. Then the compile of one
render (donut, 256²) and of the jitted KD-tree (biker, depth 10) with the library as it is.

Usage:
  python benchmarks/bench_prefix.py            # writes its section of RESULTS.md
  taskset -c 0 python benchmarks/bench_prefix.py --print   # one core, stdout only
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
from ghap_jax import partition, splat  # noqa: E402
from ghap_jax.cameras import orbit_cameras  # noqa: E402
from ghap_jax.io import read_scene  # noqa: E402
from ghap_jax.prefix import prefix_sum, segment_of_slot  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
SIZES = (45_624, 147_456, 4_000_000)


def compile_seconds(fn, *args) -> float:
    """Median of 3 compiles of `fn` at `args` (caches cleared before each)."""
    times = []
    for _ in range(3):
        jax.clear_caches()
        lowered = jax.jit(fn).lower(*args)
        t0 = time.perf_counter()
        lowered.compile()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run_ms(fn, *args) -> tuple[float, np.ndarray]:
    """(median of 9 runs in ms, the result) of the jitted `fn`."""
    jitted = jax.jit(fn)
    out = jax.block_until_ready(jitted(*args))
    runs = []
    for _ in range(9):
        t0 = time.perf_counter()
        jax.block_until_ready(jitted(*args))
        runs.append(time.perf_counter() - t0)
    return 1000 * float(np.median(runs)), np.asarray(out)


def primitives() -> list[str]:
    rows = ["| op | n | before: compile s | after: compile s | before: run ms | after: run ms |",
            "|---|---|---|---|---|---|"]
    rng = np.random.default_rng(0)
    for n in SIZES:
        counts = jnp.asarray(rng.integers(0, 8, n), jnp.int32)
        total = int(np.asarray(counts).sum())
        pairs = {
            "cumsum": (jnp.cumsum, prefix_sum),
            "repeat": (lambda c: jnp.repeat(jnp.arange(n, dtype=jnp.int32), c,
                                            total_repeat_length=total),
                       lambda c: segment_of_slot(prefix_sum(c), total)),
        }
        for name, (before, after) in pairs.items():
            (ms_b, out_b), (ms_a, out_a) = run_ms(before, counts), run_ms(after, counts)
            if not np.array_equal(out_b, out_a):
                raise AssertionError(f"{name} at {n}: results differ")
            rows.append(f"| {name} | {n:,} | {compile_seconds(before, counts):.2f} | "
                        f"{compile_seconds(after, counts):.2f} | {ms_b:.2f} | {ms_a:.2f} |")
    return rows


def programs() -> list[str]:
    donut = read_scene(DATA / "3dgs_v3dg_donut" / "fused.ply")
    camera = orbit_cameras(donut, 1, 256, 256).cameras[0]
    config = splat.RenderConfig()
    capacity = splat.estimate_capacity(donut, [camera], config)
    background = jnp.zeros(3)
    render = compile_seconds(
        lambda s, c, b: splat.render_jit(s, c, b, capacity, config)[0].image,
        donut, camera, background)
    biker = read_scene(DATA / "3dgs_playcanvas_biker" / "biker_decoded_inria_sh0.ply")
    kd = compile_seconds(lambda x: partition.kd_blocks(x, 10, "cycle"),
                         jnp.asarray(biker.means))
    return ["| program | compile s (median of 3) |", "|---|---|",
            f"| render_jit, donut (45,624), 256² | {render:.2f} |",
            f"| kd_blocks, biker (152,746), depth 10 | {kd:.2f} |"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--print", action="store_true", help="print only, do not write")
    args = parser.parse_args()
    text = "\n".join([f"Machine: {machine()}.", "", *primitives(), "", *programs()])
    print(text)
    if not args.print:
        write_section("bench_prefix", text)


if __name__ == "__main__":
    main()
