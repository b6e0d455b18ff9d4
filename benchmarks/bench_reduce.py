"""Time and memory of the GHAP reduction; writes its section of benchmarks/RESULTS.md.

    python benchmarks/bench_reduce.py            # the full table (several minutes)
    python benchmarks/bench_reduce.py --quick    # the biker only

Every configuration runs in a fresh subprocess, so peak RSS is its own. Compile time is
the first call minus the median of the repeated calls; "run" is that median (after
compilation). Scenes above 152,746 Gaussians are children of the biker's Gaussians
(benchmarks/synthetic.py). In the same run, a plainly written per-block loop (NumPy, one
block after another, as the released code is structured) reduces the biker with the same
blocks, initialisation and stopping rule, for the time ratio and both objectives.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _results import machine, write_section  # noqa: E402

SIZES = [152_746, 500_000, 1_500_000, 3_000_000]
RATIOS = [0.1, 0.2]
COSTS = ["frobenius", "kl"]


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker(n: int, ratio: float, cost: str, repeats: int) -> dict:
    """One configuration, in this process: build the scene, reduce it 1 + repeats times."""
    from synthetic import biker, children_of

    from ghap_jax.reduce import ReduceConfig, reduce

    scene = children_of(biker(), n)
    default = ReduceConfig()
    config = dataclasses.replace(default, gmr=dataclasses.replace(default.gmr, cost=cost))
    before = _rss_mb()
    t0 = time.perf_counter()
    _, first = reduce(scene, ratio=ratio, config=config)
    first_s = time.perf_counter() - t0
    runs = [reduce(scene, ratio=ratio, config=config)[1] for _ in range(repeats)]
    median = {k: statistics.median(r.seconds[k] for r in runs) for k in runs[0].seconds}
    return dict(n=n, ratio=ratio, cost=cost, out=first.output_count, depth=first.depth,
                block=first.block_size, first_s=first_s, run_s=median["total"],
                compile_s=first_s - median["total"], stages=median,
                iters=first.iterations_mean, iters_max=first.iterations_max,
                objective=first.objective, reseeded=first.reseeded,
                rss_before_mb=before, peak_rss_mb=_rss_mb())


def run_worker(n: int, ratio: float, cost: str, repeats: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", str(n), str(ratio), cost, str(repeats)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True,
                          env={**os.environ, "GHAP_JAX_CACHE": "off"})
    return json.loads(proc.stdout.strip().splitlines()[-1])


def cli_timing() -> dict:
    """Wall time of `ghap-jax reduce biker --ratio 0.1` as a user sees it, cold and warm."""
    from synthetic import BIKER

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "GHAP_JAX_CACHE": str(Path(tmp) / "cache")}
        for label in ("cold cache", "warm cache", "warm cache again"):
            target = Path(tmp) / "out.ply"
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "ghap_jax.cli", "reduce", str(BIKER),
                            str(target), "--ratio", "0.1", "--force", "--json"],
                           check=True, capture_output=True, env=env)
            out[label] = time.perf_counter() - t0
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import ghap_jax"], check=True, env=env)
        out["import only"] = time.perf_counter() - t0
    return out


def reference_loop(cost: str, preset: str) -> dict:
    """The per-block NumPy loop against ghap_jax on the biker, same blocks, init and rule."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from synthetic import biker

    from ghap_jax import gmr, partition, reference
    from ghap_jax.reduce import ReduceConfig, block_quotas, reduce
    from ghap_jax.scene import covariances, opacities

    scene = biker()
    base = ReduceConfig.reference() if preset == "reference" else ReduceConfig(
        partition=partition.PartitionConfig(depth=10))
    config = dataclasses.replace(base, gmr=dataclasses.replace(base.gmr, cost=cost))
    n, count = scene.count, int(0.1 * scene.count)
    reduce(scene, count=count, config=config)
    runs = [reduce(scene, count=count, config=config)[1] for _ in range(3)]
    ours_s = statistics.median(r.seconds["total"] for r in runs)
    depth = config.partition.resolve_depth(n)
    blocks = partition.kd_blocks(jnp.asarray(scene.means), depth)
    quotas = block_quotas(n, depth, count)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), len(quotas))
    m = int(quotas.max())
    inits = np.asarray(jax.vmap(lambda k, v: gmr.random_init(k, v, m))(keys, blocks.mask))
    index, mask = np.asarray(blocks.index), np.asarray(blocks.mask)
    means, covs = np.asarray(scene.means), np.asarray(covariances(scene))
    weights = np.maximum(np.asarray(opacities(scene)), config.min_weight)
    g = config.gmr
    total, iters = 0.0, []
    t0 = time.perf_counter()
    for b in range(len(quotas)):
        rows = index[b][mask[b]]
        mu, cov = means[rows], covs[rows]
        if cost == "frobenius" and g.frobenius_unit > 0:
            # The cost in block units, restated: centred, lengths over k x the rms size.
            w = weights[rows] / weights[rows].sum()
            unit = g.frobenius_unit * np.sqrt(np.sum(w * np.trace(cov, axis1=1, axis2=2)) / 3)
            mu, cov = (mu - w @ mu) / unit, cov / unit**2
        res = reference.reduce_block(mu, cov, weights[rows],
                                     inits[b][:quotas[b]], cost=cost,
                                     moment=g.moment_matching, max_iters=g.max_iters,
                                     rtol=g.rtol, atol=g.atol, stop_on_rise=g.stop_on_rise,
                                     stop_on_cycle=g.stop_on_cycle)
        total += res["objective"]
        iters.append(res["iterations"])
    loop_s = time.perf_counter() - t0
    return dict(cost=cost, preset=preset, ours_s=ours_s, loop_s=loop_s,
                ours_objective=runs[0].objective, loop_objective=total,
                ours_iters=runs[0].iterations_mean, loop_iters=float(np.mean(iters)))


def render(rows: list[dict], cli: dict, loops: list[dict], header: str) -> str:
    lines = ["## Reduction (`benchmarks/bench_reduce.py`)", "", header, ""]
    lines += ["| n | ρ | cost | out | depth / block | first call s | compile s | run s "
              "(partition / solve / assemble) | iters mean / max | objective | reseeded "
              "| peak RSS MB |", "|" + "---|" * 12]
    for r in rows:
        st = r["stages"]
        synth = "" if r["n"] == 152_746 else " ✱"
        lines.append(
            f"| {r['n']:,}{synth} | {r['ratio']} | {r['cost']} | {r['out']:,} | "
            f"{r['depth']} / {r['block']} | {r['first_s']:.2f} | {r['compile_s']:.2f} | "
            f"**{r['run_s']:.3f}** ({st['partition']:.3f} / {st['solve']:.3f} / "
            f"{st['assemble']:.3f}) | {r['iters']:.1f} / {r['iters_max']} | "
            f"{r['objective']:.6g} | {r['reseeded']} | {r['peak_rss_mb']:.0f} |")
    lines += ["", "✱ children of the biker's Gaussians (each split into jittered children "
              "drawn inside its own covariance; benchmarks/synthetic.py). Peak RSS is the "
              "whole process (Python, JAX, the scene and its construction).", ""]
    if cli:
        lines += ["`ghap-jax reduce biker.ply out.ply --ratio 0.1` as a process (read, reduce, "
                  "write, exit): " + ", ".join(f"{k} {v:.2f} s" for k, v in cli.items()) + ".",
                  ""]
    if loops:
        lines += ["Per-block NumPy loop (one block after another, float64, the released "
                  "code's structure) vs ghap_jax on the biker at ρ = 0.1, depth 10, same "
                  "blocks, initial components and stopping rule:", "",
                  "| cost | settings | loop s | ghap_jax s | speed-up | loop objective | "
                  "ghap_jax objective | iters loop / ours |", "|" + "---|" * 8]
        for r in loops:
            lines.append(
                f"| {r['cost']} | {r['preset']} | {r['loop_s']:.2f} | {r['ours_s']:.3f} | "
                f"{r['loop_s'] / r['ours_s']:.0f}× | {r['loop_objective']:.6g} | "
                f"{r['ours_objective']:.6g} | {r['loop_iters']:.2f} / {r['ours_iters']:.2f} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--worker", nargs=4, metavar=("N", "RATIO", "COST", "REPEATS"))
    parser.add_argument("--quick", action="store_true", help="the biker only")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=HERE / "RESULTS.md")
    args = parser.parse_args()
    if args.worker:
        n, ratio, cost, repeats = args.worker
        print(json.dumps(worker(int(n), float(ratio), cost, int(repeats))))
        return
    sizes = SIZES[:1] if args.quick else SIZES
    rows = []
    for n in sizes:
        for ratio in RATIOS:
            for cost in COSTS:
                rows.append(run_worker(n, ratio, cost, args.repeats))
                print(json.dumps(rows[-1]), flush=True)
    cli = cli_timing()
    print(cli, flush=True)
    loops = [reference_loop("frobenius", "reference"), reference_loop("frobenius", "default"),
             reference_loop("kl", "default")]
    for r in loops:
        print(r, flush=True)
    header = (f"Machine: {machine()}. Measured {time.strftime('%Y-%m-%d')}; median of "
              f"{args.repeats} runs after a first (compiling) call; persistent compilation "
              "cache off for the table. Default settings (block size ≤ 256, relative "
              "tolerance 1e-4, at most 100 rounds, moment-matched covariances, blended colour, "
              "mass-preserving opacity).")
    write_section("bench_reduce", render(rows, cli, loops, header), args.out)


if __name__ == "__main__":
    main()
