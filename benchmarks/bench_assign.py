"""The assignment step at 1.5M Gaussians against the matrix-product limit.

Run from the repository root: `python benchmarks/bench_assign.py [--n 1527460]`. Takes one
batch of real blocks (the biker split into children, `ReduceConfig()` partition and
quotas) and times, per round: the (s, m) cost table + argmin in the direct form and in the
product form, one whole solver round in each, and a large float32 matmul of this machine
(the rate a BLAS reaches; the limit the assignment's 2 s m 9 flops per block are held to).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import synthetic
from ghap_jax import appearance, driver, gmr
from ghap_jax.plan import ReduceConfig, make_plan
from ghap_jax.scene import covariances, take


def _best(fn, *args, repeats: int = 10) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_527_460)
    parser.add_argument("--batch", type=int, default=256)
    args = parser.parse_args()
    scene = synthetic.children_of(synthetic.biker(), args.n)
    config = ReduceConfig()
    plan = make_plan(scene.count, config, ratio=0.1)
    blocks = driver.kd_partition(np.asarray(scene.means), plan.depth, config.partition.axis)
    index, mask = blocks.index[:args.batch], blocks.mask[:args.batch]
    rows = take(scene, index.reshape(-1))
    b, s_real = index.shape
    weights = appearance.clustering_weights(rows, config.weight, config.min_weight)
    m = plan.components
    frames = jax.jit(jax.vmap(functools.partial(gmr.block_frame, m=m, config=config.gmr)))(
        jnp.asarray(rows.means).reshape(b, s_real, 3), covariances(rows).reshape(b, s_real, 3, 3),
        jnp.where(mask, weights.reshape(b, s_real), 0.0), jnp.asarray(mask),
        jnp.asarray(plan.quotas[:args.batch]))
    keys = jax.random.split(jax.random.PRNGKey(0), plan.num_blocks)[:args.batch]
    s = frames.x.shape[1]
    init = jax.vmap(lambda k, f: gmr.random_init(k, f.valid, m))(keys, frames)
    comps = jax.vmap(lambda f, i: (f.x[i], f.covs6[i]))(frames, init)
    print(f"n={args.n} blocks={plan.num_blocks} s={s} m={m} batch={args.batch} "
          f"loadavg={os.getloadavg()[0]:.2f}")
    flops = 2.0 * args.batch * s * m * 9
    rows = {}
    for form in ("direct", "features"):
        cfg = dataclasses.replace(config.gmr, cost_form=form)

        def table(frame, means, covs6, cfg=cfg):
            rows_ = gmr._rows(frame, cfg)
            no_colours = jnp.zeros((means.shape[0], 0))
            return jnp.argmin(gmr._costs(frame, rows_, means, covs6, no_colours, cfg), axis=1)

        def one_round(frame, index, cfg=cfg):
            state = gmr.start_state(frame, index, cfg)
            return gmr.iterate(frame, state, dataclasses.replace(cfg, stop_on_cycle=False,
                                                                 rtol=0.0), max_iters=1)

        rows[form] = (_best(jax.jit(jax.vmap(table)), frames, *comps),
                      _best(jax.jit(jax.vmap(one_round)), frames, init))
    big = jnp.asarray(np.random.default_rng(0).normal(size=(1024, 1024)), jnp.float32)
    gemm = _best(jax.jit(lambda a: a @ a), big)
    peak = 2 * 1024**3 / gemm
    print(f"sgemm 1024^3: {peak / 1e9:.1f} GFLOP/s; the batch's assignment flops at that "
          f"rate: {flops / peak * 1e3:.3f} ms")
    for form, (t_table, t_round) in rows.items():
        print(f"{form:8s} cost table + argmin {t_table * 1e3:7.3f} ms "
              f"({flops / t_table / peak:.1%} of the sgemm rate), "
              f"one whole round {t_round * 1e3:7.3f} ms")


if __name__ == "__main__":
    main()
