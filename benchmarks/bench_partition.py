"""KD partition: the jitted single program, the stepwise build and the NumPy host build.

Run from the repository root: `python benchmarks/bench_partition.py [--sizes 152746 1527460]`.
Prints compile and run seconds of each build (fresh process: no compilation cache) and
checks that all three give the same blocks.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import synthetic
from ghap_jax import partition as P


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def bench(means: np.ndarray, axis: str, repeats: int) -> dict:
    n = means.shape[0]
    depth = P.PartitionConfig().resolve_depth(n)
    presorted = P.axis_orders(means)
    device_means = jnp.asarray(means)
    t0 = time.perf_counter()
    compiled = jax.jit(P.kd_blocks, static_argnums=(1, 2)).lower(
        device_means, depth, axis, presorted).compile()
    compile_s = time.perf_counter() - t0
    jitted = compiled(device_means, presorted)
    row = dict(n=n, depth=depth, axis=axis, jit_compile_s=compile_s,
               jit_run_s=_best(lambda: compiled(device_means, presorted), repeats))
    t0 = time.perf_counter()
    stepwise = P.kd_blocks_stepwise(device_means, depth, axis, presorted)
    row["stepwise_first_s"] = time.perf_counter() - t0
    row["stepwise_run_s"] = _best(
        lambda: P.kd_blocks_stepwise(device_means, depth, axis, presorted), repeats)
    row["axis_orders_s"] = _best(lambda: P.axis_orders(means), repeats)
    row["host_s"] = _best(lambda: P.kd_blocks_host(means, depth, axis, presorted), repeats)
    host = P.kd_blocks_host(means, depth, axis, presorted)
    row["identical"] = all(np.array_equal(np.asarray(b.index), host.index) and
                           np.array_equal(np.asarray(b.mask), host.mask)
                           for b in (jitted, stepwise))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[152_746, 1_527_460])
    parser.add_argument("--axis", nargs="+", default=["cycle", "widest"])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    base = synthetic.biker()
    print(f"backend {jax.default_backend()}, loadavg {os.getloadavg()}")
    for n in args.sizes:
        means = np.asarray(synthetic.children_of(base, n).means, np.float32)
        for axis in args.axis:
            row = bench(means, axis, args.repeats)
            print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in row.items()), flush=True)


if __name__ == "__main__":
    main()
