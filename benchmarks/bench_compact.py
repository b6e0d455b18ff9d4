"""Compaction benchmark: GHAP reduction then data-free refinement of the biker scene.

For each ratio (default 0.1 and 0.2), in a fresh subprocess: reduce the biker, render the full
scene (the teacher) from the `compact` rigs (`ghap_jax.targets.teacher_targets`: the sampled
training rig at 0.5x-2x of --size, a same-family held-out rig, validation views, and the
cross-family rig: 4:3 images at 0.5x, 1x, 1.5x with a narrow far and a wide close lens), score
the reduced scene on both families, refine it (frozen geometry, mixed sizes, early stopping
on the validation views) and score it again, with held-out PSNR every --eval-every steps. Records stage wall times and the peak
RSS of the process. Prints one JSON line per ratio and a Markdown table.

  PYTHONPATH=. python benchmarks/bench_compact.py [--ratios 0.1 0.2] [--steps 3000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIKER = ROOT / ".." / "shared" / "data" / "3dgs_playcanvas_biker" / "biker_decoded_inria_sh0.ply"


def one(ratio: float, steps: int, views: int, heldout: int, size: int, eval_every: int) -> dict:
    import jax

    from ghap_jax import metrics
    from ghap_jax.io import read_scene
    from ghap_jax import reduce
    from ghap_jax.refine import RefineConfig, refine_views
    from ghap_jax.targets import TargetConfig, score_families, teacher_targets

    full = read_scene(BIKER)
    t0 = time.perf_counter()
    reduced, info = reduce(full, ratio=ratio)
    t_reduce = time.perf_counter() - t0
    t0 = time.perf_counter()
    targets = teacher_targets(full, TargetConfig(views=views, heldout=heldout, resolution=size))
    t_teacher = time.perf_counter() - t0
    lp = metrics.lpips_available()
    before = score_families(reduced, targets, with_lpips=lp)
    config = RefineConfig(steps=steps, eval_every=eval_every)
    print(f"rho {ratio}: reduce {t_reduce:.1f} s, teacher {t_teacher:.1f} s, before "
          f"{before['same_family']['psnr']:.2f} dB", file=sys.stderr, flush=True)
    t0 = time.perf_counter()

    def progress(step, total, loss, psnr):
        if step % 100 == 0:
            print(f"  step {step}/{total} loss {loss:.4f} held-out {psnr} "
                  f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    refined, hist = refine_views(reduced, targets.train, config, heldout=targets.same_family,
                                 validation=targets.validation, progress=progress)
    t_refine = time.perf_counter() - t0
    after = score_families(refined, targets, with_lpips=lp)
    return {
        "ratio": ratio, "input_count": full.count, "output_count": reduced.count,
        "size": size, "train_views": views, "heldout_views": heldout, "steps": steps,
        "reduce_s": round(t_reduce, 2), "teacher_s": round(t_teacher, 2),
        "refine_s": round(t_refine, 2), "prepare_s": round(hist.prepare_seconds, 2),
        "step_ms": round(1000 * hist.seconds / max(steps, 1), 1),
        "before": before["same_family"], "after": after["same_family"],
        "cross_before": before["cross_family"], "cross_after": after["cross_family"],
        "best_step": hist.best_step,
        "curve": [[int(s), round(float(p), 3)] for s, p in zip(hist.eval_steps,
                                                                 hist.eval_psnr)],
        "traces": hist.traces, "peak_rss_mb": round(
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "backend": jax.default_backend(),
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--ratios", type=float, nargs="+", default=[0.1, 0.2])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--views", type=int, default=48)
    p.add_argument("--heldout", type=int, default=12)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        print(json.dumps(one(args.ratios[0], args.steps, args.views, args.heldout, args.size,
                             args.eval_every)))
        return
    print(f"machine: {platform.processor() or platform.machine()}, nproc={os.cpu_count()}, "
          f"python {platform.python_version()}, load average {os.getloadavg()}", flush=True)
    rows = []
    for ratio in args.ratios:
        cmd = [sys.executable, __file__, "--one", "--ratios", str(ratio), "--steps",
               str(args.steps), "--views", str(args.views), "--heldout", str(args.heldout),
               "--size", str(args.size), "--eval-every", str(args.eval_every)]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True, env=env).stdout
        row = json.loads(out.strip().splitlines()[-1])
        print(json.dumps(row), flush=True)
        rows.append(row)
    print("\n| ρ | Gaussians | reduce s | teacher s | refine s (ms/step) | steps | PSNR before → after"
          " (masked) | SSIM before → after | LPIPS before → after | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        b, a = r["before"], r["after"]
        lpips = (f"{b['lpips']:.4f} → {a['lpips']:.4f}" if b.get("lpips") is not None
                 else "not installed")
        print(f"| {r['ratio']} | {r['output_count']:,} | {r['reduce_s']} | {r['teacher_s']} | "
              f"{r['refine_s']} ({r['step_ms']}) | {r['steps']} | {b['psnr']:.2f} → "
              f"{a['psnr']:.2f} ({b['psnr_masked']:.2f} → {a['psnr_masked']:.2f}) | "
              f"{b['ssim']:.4f} → {a['ssim']:.4f} | {lpips} | {r['peak_rss_mb']} |")
    print("\nCross-family PSNR (dB), reduce → compact, per cell:\n")
    cells = list(rows[0]["cross_before"]) if rows else []
    print("| ρ | " + " | ".join(cells) + " |")
    print("|---|" + "---|" * len(cells))
    for r in rows:
        print(f"| {r['ratio']} | " + " | ".join(
            f"{r['cross_before'][c]['psnr']:.2f} → {r['cross_after'][c]['psnr']:.2f}"
            for c in cells) + " |")


if __name__ == "__main__":
    main()
