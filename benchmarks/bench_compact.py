"""Compaction benchmark: GHAP reduction then data-free refinement of the biker scene.

For each ratio (default 0.1 and 0.2), in a fresh subprocess: reduce the biker, render the full
scene (the teacher) from training orbit views and from 24 held-out orbit views (another
rig seed), score the reduced scene on the held-out views, refine it (frozen geometry) and score
it again, with held-out PSNR every --eval-every steps. Records stage wall times and the peak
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
    from ghap_jax.cameras import orbit_cameras
    from ghap_jax.io import read_scene
    from ghap_jax import reduce
    from ghap_jax.refine import RefineConfig, evaluate, refine, teacher_views

    full = read_scene(BIKER)
    t0 = time.perf_counter()
    reduced, info = reduce(full, ratio=ratio)
    t_reduce = time.perf_counter() - t0
    t0 = time.perf_counter()
    train = teacher_views(full, orbit_cameras(full, views, size, size, seed=0).cameras)
    held = teacher_views(full, orbit_cameras(full, heldout, size, size, seed=1).cameras)
    t_teacher = time.perf_counter() - t0
    lp = metrics.lpips_available()
    before = evaluate(reduced, held, with_lpips=lp)
    config = RefineConfig(steps=steps, eval_every=eval_every)
    print(f"rho {ratio}: reduce {t_reduce:.1f} s, teacher {t_teacher:.1f} s, before "
          f"{before.psnr:.2f} dB", file=sys.stderr, flush=True)
    t0 = time.perf_counter()

    def progress(step, total, loss, psnr):
        if step % 100 == 0:
            print(f"  step {step}/{total} loss {loss:.4f} held-out {psnr} "
                  f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    refined, hist = refine(reduced, train.images, train.cameras, config, heldout=held,
                           progress=progress)
    t_refine = time.perf_counter() - t0
    after = evaluate(refined, held, with_lpips=lp)
    return {
        "ratio": ratio, "input_count": full.count, "output_count": reduced.count,
        "size": size, "train_views": views, "heldout_views": heldout, "steps": steps,
        "reduce_s": round(t_reduce, 2), "teacher_s": round(t_teacher, 2),
        "refine_s": round(t_refine, 2), "prepare_s": round(hist.prepare_seconds, 2),
        "step_ms": round(1000 * hist.seconds / max(steps, 1), 1),
        "before": before.as_dict(), "after": after.as_dict(),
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
    p.add_argument("--heldout", type=int, default=24)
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


if __name__ == "__main__":
    main()
