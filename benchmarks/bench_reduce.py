"""Time and memory of the GHAP reduction; writes its section of benchmarks/RESULTS.md.

    python benchmarks/bench_reduce.py            # the full table (several minutes)
    python benchmarks/bench_reduce.py --quick    # the biker only

Every configuration runs in a fresh subprocess, so peak RSS is its own. Compile time is
the first call minus the median of the repeated calls; "run" is that median (after
compilation). The first call's start-up is split by JAX's own monitoring events
(`ghap_jax.profiling.CompileLog`) into tracing, lowering, XLA compilation and persistent-
cache loads, with the number of programs compiled; each size is run once more in two fresh
processes sharing a persistent compilation cache (the second one "warm"). In the same
process, `functional.reduce` inside a user's `jax.jit` is timed against warm `gj.reduce`. Scenes above 152,746 Gaussians are children of the biker's Gaussians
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


def _functional_vs_driver(scene, count: int, config, repeats: int) -> dict:
    """Warm `functional.reduce` inside a jitted function against warm `gj.reduce`."""
    import jax

    import ghap_jax as gj
    from ghap_jax import functional

    @jax.jit
    def users_step(scene, key):  # a user's own jitted function calling GHAP
        reduced, stats = functional.reduce(scene, count, config=config, key=key)
        return reduced, stats.iterations.mean()

    scene_dev, key = jax.device_put((scene, jax.random.PRNGKey(config.seed)))
    t0 = time.perf_counter()
    jax.block_until_ready(users_step(scene_dev, key))
    first = time.perf_counter() - t0
    times, host = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(users_step(scene_dev, key))
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        gj.reduce(scene, count=count, config=config)
        host.append(time.perf_counter() - t0)
    return dict(functional_first_s=first, functional_s=statistics.median(times),
                driver_s=statistics.median(host))


def worker(n: int, ratio: float, cost: str, repeats: int, cache: str = "",
           functional: bool = False) -> dict:
    """One configuration, in this process: build the scene, reduce it 1 + repeats times."""
    import jax

    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    from synthetic import biker, children_of

    from ghap_jax import ReduceConfig, reduce
    from ghap_jax.profiling import CompileLog

    scene = children_of(biker(), n)
    default = ReduceConfig()
    config = dataclasses.replace(default, gmr=dataclasses.replace(default.gmr, cost=cost))
    before = _rss_mb()
    t0 = time.perf_counter()
    with CompileLog() as log:
        _, first = reduce(scene, ratio=ratio, config=config)
    first_s = time.perf_counter() - t0
    runs = [reduce(scene, ratio=ratio, config=config)[1] for _ in range(repeats)]
    median = {k: statistics.median(r.seconds[k] for r in runs) for k in runs[0].seconds}
    row = dict(n=n, ratio=ratio, cost=cost, out=first.output_count, depth=first.depth,
               block=first.block_size, first_s=first_s, run_s=median["total"],
               compile_s=first_s - median["total"], stages=median,
               startup={**{k: round(v, 3) for k, v in log.seconds.items()},
                        "compile": round(log.compile_seconds, 3)},
               programs=log.compiled, cache_loads=log.counts["cache_load"],
               iters=first.iterations_mean, iters_max=first.iterations_max,
               objective=first.objective, reseeded=first.reseeded, filled=first.filled,
               rss_before_mb=before, peak_rss_mb=_rss_mb(), cache=bool(cache))
    if functional:
        row.update(_functional_vs_driver(scene, first.output_count, config, repeats))
    return row


def run_worker(n: int, ratio: float, cost: str, repeats: int, cache: str = "",
               functional: bool = False) -> dict:
    cmd = [sys.executable, __file__, "--worker", str(n), str(ratio), cost, str(repeats),
           "--cache", cache] + (["--functional"] if functional else [])
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True,
                          env={**os.environ, "GHAP_JAX_CACHE": "off"})
    return json.loads(proc.stdout.strip().splitlines()[-1])


def warm_process(n: int) -> dict:
    """The first `reduce` of n Gaussians (ratio 0.1, frobenius) in a fresh process whose
    persistent compilation cache a previous process filled."""
    with tempfile.TemporaryDirectory() as tmp:
        run_worker(n, 0.1, "frobenius", 1, cache=tmp)
        return run_worker(n, 0.1, "frobenius", 1, cache=tmp)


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

    from ghap_jax import ReduceConfig, gmr, partition, reduce, reference
    from ghap_jax.functional import pad_blocks
    from ghap_jax.plan import make_plan
    from ghap_jax.scene import covariances, opacities

    scene = biker()
    base = ReduceConfig.reference() if preset == "reference" else ReduceConfig(
        partition=partition.PartitionConfig(depth=10))
    config = dataclasses.replace(base, gmr=dataclasses.replace(base.gmr, cost=cost))
    n, count = scene.count, int(0.1 * scene.count)
    reduce(scene, count=count, config=config)
    runs = [reduce(scene, count=count, config=config)[1] for _ in range(3)]
    ours_s = statistics.median(r.seconds["total"] for r in runs)
    plan = make_plan(n, config, count=count)  # the driver's padded block shape
    blocks = pad_blocks(partition.kd_blocks(jnp.asarray(scene.means), plan.depth),
                        plan.block_size)
    quotas = plan.quotas
    keys = jax.random.split(jax.random.PRNGKey(config.seed), len(quotas))
    m = plan.components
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


def _startup(r: dict) -> str:
    st = r["startup"]
    return " / ".join(f"{st.get(k, 0.0):.2f}" for k in ("trace", "lower", "compile",
                                                          "cache_load"))


def render(rows: list[dict], warm: list[dict], cli: dict, loops: list[dict],
           header: str) -> str:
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
    lines += ["First call in a fresh process, split by JAX's monitoring events (seconds; "
              "programs = XLA programs compiled, loads = persistent-cache hits):", "",
              "| n | ρ | cost | cache | first call s | trace / lower / compile / cache load s "
              "| programs | loads |", "|" + "---|" * 8]
    for r in rows + warm:
        lines.append(f"| {r['n']:,} | {r['ratio']} | {r['cost']} | "
                     f"{'warm' if r['cache'] else 'none'} | {r['first_s']:.2f} | "
                     f"{_startup(r)} | {r['programs']} | {r['cache_loads']} |")
    lines.append("")
    for r in rows:
        if "functional_s" in r:
            lines += [f"`functional.reduce` {r['n']:,} → {r['out']:,} inside a jitted "
                      f"function: {r['functional_s']:.3f} s warm (first call "
                      f"{r['functional_first_s']:.2f} s) vs warm `gj.reduce` "
                      f"{r['driver_s']:.3f} s, same process ({r['cost']}).", ""]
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
    parser.add_argument("--cache", default="", help="(worker) persistent cache folder")
    parser.add_argument("--functional", action="store_true",
                        help="(worker) also time functional.reduce inside jax.jit")
    parser.add_argument("--no-loops", action="store_true",
                        help="skip the per-block NumPy loop comparison")
    parser.add_argument("--quick", action="store_true", help="the biker only")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=HERE / "RESULTS.md")
    args = parser.parse_args()
    if args.worker:
        n, ratio, cost, repeats = args.worker
        print(json.dumps(worker(int(n), float(ratio), cost, int(repeats), args.cache,
                                args.functional)))
        return
    sizes = SIZES[:1] if args.quick else SIZES
    rows = []
    for n in sizes:
        for ratio in RATIOS:
            for cost in COSTS:
                rows.append(run_worker(n, ratio, cost, args.repeats,
                                       functional=(n, ratio) == (SIZES[0], 0.1)))
                print(json.dumps(rows[-1]), flush=True)
    warm = [warm_process(n) for n in sizes]
    print(json.dumps(warm), flush=True)
    cli = cli_timing()
    print(cli, flush=True)
    loops = [] if args.no_loops else [reference_loop("frobenius", "reference"),
                                      reference_loop("frobenius", "default"),
                                      reference_loop("kl", "default")]
    for r in loops:
        print(r, flush=True)
    header = (f"Machine: {machine()}. Measured {time.strftime('%Y-%m-%d')}; median of "
              f"{args.repeats} runs after a first (compiling) call; persistent compilation "
              "cache off for the table. Default settings (block size ≤ 256, relative "
              "tolerance 3e-3 with the cycle stop, at most 100 rounds, moment-matched "
              "covariances, blended colour, mass-preserving opacity).")
    write_section("bench_reduce", render(rows, warm, cli, loops, header), args.out)


if __name__ == "__main__":
    main()
