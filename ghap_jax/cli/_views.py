"""Helpers shared by `refine`, `compact` and `eval`: view options, targets, the refinement
stage with its progress bar, and the score report."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ghap_jax.cli._common import (
    EXIT_OK,
    UsageError,
    add_json,
    parse_rgb,
    positive_int,
    print_json,
    tqdm_bar,
    write_scene,
)

DEFAULT_VIEWS = 48        # data-free teacher views for training
DEFAULT_HELDOUT = 12      # held-out views (never trained on)
DEFAULT_RESOLUTION = 256  # orbit image size (before --downscale)
DEFAULT_STEPS = 1000
COMPACT_STEPS = 300  # biker rho 0.1: +2.9 dB held-out after 100 steps (RESULTS_compact.md)


def add_view_options(p: argparse.ArgumentParser, *, training: bool, seed: bool = True) -> None:
    """Image size, background and held-out options shared by refine, compact and eval."""
    p.add_argument("--resolution", type=positive_int, default=DEFAULT_RESOLUTION,
                   help=f"orbit image size in pixels before --downscale "
                        f"(default {DEFAULT_RESOLUTION})")
    p.add_argument("--downscale", type=positive_int, default=1,
                   help="shrink images and cameras by this integer factor (default 1)")
    p.add_argument("--background", type=parse_rgb, default=(0.0, 0.0, 0.0), metavar="R,G,B",
                   help="background composited behind scenes and transparent photos "
                        "(default 0,0,0; NeRF-synthetic uses 1,1,1)")
    if training:
        p.add_argument("--heldout", type=positive_int, default=DEFAULT_HELDOUT,
                       help=f"held-out views scored before/after (default {DEFAULT_HELDOUT})")
        p.add_argument("--eval-every", type=int, default=0,
                       help="also score held-out views every K steps (default: only "
                            "before and after)")
        p.add_argument("--train-geometry", action="store_true",
                       help="also train means, scales and rotations (default: frozen)")
        if seed:
            p.add_argument("--seed", type=int, default=None, help="camera rig and order seed")
    add_json(p)


def orbit_size(args: argparse.Namespace) -> int:
    """Square orbit image side: --resolution shrunk by --downscale."""
    return max(1, args.resolution // args.downscale)


def targets(args: argparse.Namespace, teacher) -> tuple:
    """(training Views, held-out Views) from --images or from renders of `teacher`."""
    from ghap_jax.refine import image_views, teacher_split

    if getattr(args, "images", None):
        return image_views(args.images, background=args.background, downscale=args.downscale,
                           limit=args.views, heldout=args.heldout)
    return teacher_split(teacher, views=args.views or DEFAULT_VIEWS, heldout=args.heldout,
                         size=orbit_size(args), seed=args.seed or 0,
                         background=args.background)


def refine_config(args: argparse.Namespace, steps: int):
    """The `RefineConfig` of the parsed options (a refused value is a `UsageError`)."""
    from ghap_jax.refine import RefineConfig

    try:
        return RefineConfig(steps=steps, train_geometry=args.train_geometry,
                            eval_every=max(args.eval_every, 0), background=args.background,
                            seed=args.seed or 0)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _refine_with_progress(scene, train, heldout, config):
    """`ghap_jax.refine.refine` with a step progress bar (loss, held-out PSNR) on stderr."""
    from ghap_jax.refine import refine

    with tqdm_bar(config.steps, "refining", "step") as bar:
        def progress(step: int, total: int, loss: float, psnr) -> None:
            bar.update(step - bar.n)
            if step % 10 == 0 or step == total:
                bar.set_postfix(loss=f"{loss:.4f}",
                                psnr="-" if psnr is None else f"{psnr:.2f}", refresh=False)

        return refine(scene, train.images, train.cameras, config, heldout=heldout,
                      progress=progress)


def refine_stage(scene, train, heldout, args, config) -> tuple:
    """Score, refine, score again: (refined scene, history, report fields)."""
    from ghap_jax.refine import score_report

    steps = config.steps
    before = score_report(scene, heldout, background=args.background)
    refined, history = _refine_with_progress(
        scene, train, heldout=heldout if config.eval_every else None, config=config)
    after = score_report(refined, heldout, background=args.background)
    fields = {
        "steps": steps, "train_views": len(train), "heldout_views": len(heldout),
        "resolution": [train.cameras[0].width, train.cameras[0].height],
        "background": list(args.background), "train_geometry": args.train_geometry,
        "refine_seconds": round(history.seconds + history.prepare_seconds, 3),
        "loss_first": round(float(history.loss[:10].mean()), 5) if steps else None,
        "loss_last": round(float(history.loss[-10:].mean()), 5) if steps else None,
        "before": before, "after": after,
    }
    return refined, history, fields


def print_scores(report: dict) -> None:
    """Print the scores of a refine/compact report (before/after) or an eval report."""
    def line(s: dict) -> str:
        text = f"PSNR {s['psnr']} dB (masked {s['psnr_masked']}), SSIM {s['ssim']}"
        return text + (f", LPIPS {s['lpips']}" if s.get("lpips") is not None else "")

    if "before" in report:
        print(f"held-out ({report['heldout_views']} views, {report['resolution'][0]}x"
              f"{report['resolution'][1]}, background {report['background']}):")
        print(f"  before refinement: {line(report['before'])}")
        print(f"  after  refinement: {line(report['after'])}")
    else:
        print(f"{report['views']} views, {report['resolution'][0]}x{report['resolution'][1]}, "
              f"background {report['background']}: {line(report['scores'])}")
    if not report.get("lpips_available", True):
        from ghap_jax.metrics import LPIPS_MISSING
        print(f"  ({LPIPS_MISSING})")


def write_refined(args: argparse.Namespace, refined, out: Path, t0: float, summary: str,
                  **fields) -> int:
    """Write a refined scene, then print its report (JSON, or a summary and the scores)."""
    from ghap_jax.metrics import lpips_available

    write_scene(refined, out)
    report = {"input": str(args.input), "output": str(out),
              "targets": "images" if args.images else "teacher", **fields,
              "seconds": round(time.perf_counter() - t0, 3),
              "lpips_available": lpips_available()}
    if args.json:
        print_json(report)
    else:
        print(summary)
        print_scores(report)
    return EXIT_OK
