"""Training benchmark: 3DGS training with GHAP during training against pruning baselines.

Stages, each in a fresh subprocess (so its peak RSS is its own), sharing checkpoints:
  a     full training for --steps; the state at steps/2 is saved for the others;
  ghap  from that state: GHAP to --ratio, then train the rest with densification off;
  random, opacity, significance: the same with a pruning baseline at the same step and count;
  post  post-hoc compaction of (a): GHAP to --ratio, then `refine` (frozen geometry) on the
        training photographs for steps/2 steps (what `compact --images` does).
Test PSNR / SSIM / LPIPS on the test split, Gaussian count, wall time (compilation
included) and peak RSS per stage go to one JSON line each (and --out/<stage><tag>.json).
The reduction stages take GHAP's opacity and colour rules, a pre-reduction opacity floor
and a restarted position learning rate (--reduce-opacity, --reduce-colour, --min-opacity,
--restart-lr; --tag names the variant's file).
The extra stage `buffers` times --buffer-steps steps with fixed-capacity buffers (the cap's
size, one trace) and with power-of-two buckets.

  PYTHONPATH=. python benchmarks/bench_train.py --scene lego --downscale 8 --steps 3000 \
      --out /tmp/bench_train_lego8 [--stages a ghap random opacity significance post]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
SCENES = {"lego": (DATA / "nerf_synthetic_lego", (1.0, 1.0, 1.0)),
          # transforms.json lists 67 frames; the loader skips the 17 whose images do not ship
          # (as instant-ngp does), leaving the 50 of transforms_present.json (its SOURCE.md)
          "fox": (DATA / "instant_ngp_fox", (0.0, 0.0, 0.0))}
STAGES = ("a", "ghap", "random", "opacity", "significance", "post")
EXTRA_STAGES = ("buffers",)  # run on request: fixed against bucket buffers


def _scores(scene, dataset, background) -> dict:
    from ghap_jax import metrics
    from ghap_jax.refine import evaluate

    s = evaluate(scene, dataset.test, background=background,
                 with_lpips=metrics.lpips_available())
    return {"psnr": round(s.psnr, 3), "ssim": round(s.ssim, 4),
            "lpips": None if s.lpips is None else round(s.lpips, 4)}


def run_stage(stage: str, args: argparse.Namespace) -> dict:
    from ghap_jax import train
    from ghap_jax.datasets import load_dataset
    from ghap_jax.density import DensityConfig
    from ghap_jax.io import read_scene, write_scene

    path, background = SCENES[args.scene]
    out = Path(args.out)
    dataset = load_dataset(path, downscale=args.downscale, background=background)
    half = args.steps // 2
    config = train.TrainConfig(steps=args.steps, background=background,
                               init_points=args.init_points, buffer=args.buffer,
                               eval_every=args.eval_every, seed=args.seed,
                               density=DensityConfig(max_count=args.cap))
    t0 = time.perf_counter()
    detail: dict = {}
    if stage == "a":
        _, state, h1 = train.train(dataset, config, stop_at=half, progress=_log(stage))
        train.save_checkpoint(out / "half.npz", state)
        scene, state, h2 = train.train(dataset, config, state=state, progress=_log(stage))
        write_scene(scene, out / "a.ply")
        detail = {"count_at_half": int(h1.counts[-1]), "traces": h1.traces + h2.traces,
                  "buffer": h2.buffer, "densify_events": sum(e.kind == "densify" for e in
                                                             h1.events + h2.events)}
    elif stage == "buffers":
        # fixed-capacity buffers (one trace) against power-of-two buckets, same run
        detail = {}
        for buffer in ("fixed", "bucket"):
            cfg = train.dataclasses.replace(config, buffer=buffer, eval_every=0)
            t1 = time.perf_counter()
            scene, state, hist = train.train(dataset, cfg, stop_at=args.buffer_steps,
                                             progress=_log(buffer))
            detail[buffer] = {"seconds": round(time.perf_counter() - t1, 1),
                              "traces": hist.traces, "buffer": hist.buffer,
                              "count": int(scene.count),
                              "loss_last": round(float(hist.loss[-10:].mean()), 5)}
    elif stage == "post":
        from ghap_jax.refine import RefineConfig, refine

        full = read_scene(out / "a.ply")
        count = int(full.count * args.ratio)
        reduced = train.reduce_scene(full, count, "ghap")
        detail["reduced"] = _scores(reduced, dataset, background)
        scene, hist = refine(reduced, dataset.train.images, dataset.train.cameras,
                             RefineConfig(steps=args.steps - half, background=background,
                                          eval_every=0, train_geometry=args.train_geometry))
        detail["refine_seconds"] = round(hist.seconds, 1)
    else:
        from ghap_jax.plan import ReduceConfig

        state = train.load_checkpoint(out / "half.npz")
        method = "ghap" if stage == "ghap" else stage
        config = train.dataclasses.replace(config, reduce=train.ReduceAt(
            step=half, ratio=args.ratio, method=method, seed=args.seed,
            config=ReduceConfig(opacity=args.reduce_opacity, colour=args.reduce_colour,
                                opacity_choice=()),
            min_opacity=args.min_opacity, restart_lr=args.restart_lr))
        scene, state, hist = train.train(dataset, config, state=state, progress=_log(stage))
        detail = {"traces": hist.traces,
                  "reduce": [e.detail for e in hist.events if e.kind == "reduce"]}
    seconds = time.perf_counter() - t0
    row = {"stage": stage, "scene": args.scene, "downscale": args.downscale,
           "steps": args.steps, "count": int(scene.count), "seconds": round(seconds, 1),
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
           **_scores(scene, dataset, background), **detail}
    (out / f"{stage}{args.tag}.json").write_text(json.dumps(row))
    return row


def _log(stage: str):
    def progress(step, total, loss, psnr, count):
        if step % 100 == 0 or step == total:
            shown = "-" if psnr is None else f"{psnr:.2f}"  # None: no evaluation yet
            print(f"[{stage}] {step}/{total} loss {loss:.4f} psnr {shown} n {count}",
                  file=sys.stderr, flush=True)
    return progress


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", choices=sorted(SCENES), default="lego")
    parser.add_argument("--downscale", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--ratio", type=float, default=0.1)
    parser.add_argument("--init-points", type=int, default=10_000)
    parser.add_argument("--cap", type=int, default=200_000)
    parser.add_argument("--buffer", choices=("fixed", "bucket"), default="bucket")
    parser.add_argument("--eval-every", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True)
    parser.add_argument("--buffer-steps", type=int, default=300,
                        help="steps of each run of the buffers stage")
    from ghap_jax.plan import OPACITY_RULES, ReduceConfig

    parser.add_argument("--reduce-opacity", default=ReduceConfig().opacity,
                        choices=OPACITY_RULES,
                        help="GHAP's opacity rule (ReduceConfig.opacity; default: its default)")
    parser.add_argument("--reduce-colour", default="blend", choices=("nearest", "blend"),
                        help="GHAP's colour rule (ReduceConfig.colour)")
    parser.add_argument("--min-opacity", type=float, default=0.0,
                        help="drop Gaussians below this opacity before reducing "
                             "(ReduceAt.min_opacity; every method)")
    parser.add_argument("--train-geometry", action="store_true",
                        help="(post) also refine means, scales and rotations")
    parser.add_argument("--restart-lr", action="store_true",
                        help="restart the position learning-rate decay after the reduction")
    parser.add_argument("--tag", default="",
                        help="suffix of the stage's JSON file (variants of one stage)")
    parser.add_argument("--stages", nargs="+", choices=STAGES + EXTRA_STAGES,
                        default=list(STAGES))
    parser.add_argument("--stage", choices=STAGES + EXTRA_STAGES, help=argparse.SUPPRESS)
    args = parser.parse_args()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    if args.stage:
        print(json.dumps(run_stage(args.stage, args)), flush=True)
        return
    base = [a for a in sys.argv[1:]]
    if "--stages" in base:
        i = base.index("--stages")
        j = i + 1
        while j < len(base) and not base[j].startswith("--"):
            j += 1
        base = base[:i] + base[j:]
    for stage in args.stages:
        subprocess.run([sys.executable, __file__, *base, "--stage", stage], check=True)


if __name__ == "__main__":
    main()
